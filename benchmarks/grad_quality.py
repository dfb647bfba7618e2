"""Gradient quality on random obstacle fields: the exact law against the surrogate (issue 14).

    nice -n 10 env PYTHONPATH=. python benchmarks/grad_quality.py [--n 64 --k 4 --duration 15]

Scenarios: ``--n`` random Case II obstacle fields (the sweeps' ``obstacle_field`` generator
as in ``tuning/configs/obstacles_safety.toml``, with ``--count`` obstacles of radius
0.6-1.2 m beside the leader's path, h and the follower's lateral start varied).
Cost: that config's tuning objective per scenario (``tuning.objective.Objective.costs``,
normalised at the paper gains; ``--barrier W`` adds W * metrics.barrier), as a function of
the 7 tuned gains (9 numbers, z = log-space coordinates of tuning.params).

Per scenario i and law (exact: sim.select_tau = smooth_sig = 0; surrogate: the given
tau / eps), at the paper gains z0:
  * direction stability: the gradients at z0 and at K points z0 + delta u_p (u_p random
    unit vectors, ``--delta`` in z) and the mean cosine similarity of all pairs of them
    (1 = the gradient direction does not change nearby; ~0 = noise);
  * finite differences along one random unit direction v: central differences at h =
    1e-5 and 1e-7 against AD (jvp) at z0: the jump |FD(1e-5) - FD(1e-7)| / |AD| and the
    agreement |FD(1e-4) - AD| / |AD|;
  * gradient norm at z0;
  * cost bias of the surrogate |J_sur - J_exact| / J_exact at z0.
Rows: all fields, then those where the exact law fails (an event within the horizon) at
none of the difference points around z0 and those where it does.
The table prints the median and the 10 % / 90 % quantiles over the scenarios. Every number
is from one run of this script; the sizes are printed with the table.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
jax.config.update("jax_enable_x64", True)

import ftibvs_jax as fj  # noqa: E402
from ftibvs_jax import metrics  # noqa: E402


def build(n: int, count: int, duration: float, seed: int):
    """(Objective, z0, base gains, batch [n], scales) of the obstacles_safety problem on
    ``n`` fields of ``count`` obstacles over ``duration`` s (no held-out set)."""
    import tomllib

    from tuning.problem import build_problem
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    with open(os.path.join(root, "tuning", "configs", "obstacles_safety.toml"), "rb") as fh:
        raw = tomllib.load(fh)
    raw = copy.deepcopy(raw)
    raw.pop("heldout", None)
    raw.pop("paper", None)
    raw["cmaes"] = {"enabled": False}
    raw["train"].update(n=n, seed=seed)
    raw["train"]["sim"] = dict(raw["train"]["sim"], duration=duration)
    raw["train"]["obstacle_field"] = dict(raw["train"]["obstacle_field"], count=count,
                                          along=[2.0, duration - 1.0])
    prob = build_problem(raw)
    base, batch, scales, _, _ = prob.args("train")
    return prob.obj, jnp.asarray(prob.theta0), base, batch, scales


def per_scenario_cost(obj, barrier_w: float, with_status: bool = False):
    def cost(z, base, sc, scales):
        g = obj.spec.gains_of(z, base)
        st, run, _ = fj.rollout(sc.replace(gains=g), obj.cfg)
        run1 = jax.tree_util.tree_map(lambda x: x[None], run)
        c, _ = obj.costs(run1, scales)
        J = c[0] + barrier_w * metrics.barrier(run1)[0]
        return (J, st.status) if with_status else J
    return cost


def measure(obj, z0, base, batch, scales, K, delta, barrier_w, seed):
    """{name: [n]} per-scenario quality numbers of one law (see the module docstring)."""
    cost = per_scenario_cost(obj, barrier_w)
    D = z0.shape[0]
    rng = np.random.default_rng(seed)
    U = rng.normal(size=(K, D))
    U /= np.linalg.norm(U, axis=1, keepdims=True)
    Z = jnp.asarray(np.concatenate([np.zeros((1, D)), delta * U]) + np.asarray(z0))   # [K+1, D]
    v = rng.normal(size=D)
    v /= np.linalg.norm(v)
    hs = np.array([1e-4, 1e-5, 1e-7])
    Zfd = jnp.asarray(np.concatenate([hs[:, None] * v, -hs[:, None] * v]) + np.asarray(z0))  # [6, D]

    cost_st = per_scenario_cost(obj, barrier_w, True)
    grad = jax.grad(cost)
    g_all = jax.jit(jax.vmap(lambda sc: jax.vmap(lambda z: grad(z, base, sc, scales))(Z)))
    fd_all = jax.jit(jax.vmap(lambda sc: (jax.vmap(lambda z: cost_st(z, base, sc, scales))(Zfd),
                                          jax.jvp(lambda z: cost(z, base, sc, scales), (z0,), (jnp.asarray(v),)))))
    t0 = time.time()
    G = np.asarray(g_all(batch))                         # [n, K+1, D]
    t_grad = time.time() - t0
    t0 = time.time()
    (vals, stat), (J0, ad) = fd_all(batch)
    t_fd = time.time() - t0
    vals, J0, ad, stat = np.asarray(vals), np.asarray(J0), np.asarray(ad), np.asarray(stat)
    fd = (vals[:, :3] - vals[:, 3:]) / (2 * hs)          # [n, 3]
    nrm = np.linalg.norm(G, axis=-1)
    Gn = G / np.maximum(nrm, 1e-300)[..., None]
    C = np.einsum("ipd,iqd->ipq", Gn, Gn)
    iu = np.triu_indices(K + 1, 1)
    cos = C[:, iu[0], iu[1]].mean(-1)
    aad = np.maximum(np.abs(ad), 1e-300)
    return {"cos": cos, "fd_jump": np.abs(fd[:, 1] - fd[:, 2]) / aad, "fd_err": np.abs(fd[:, 0] - ad) / aad,
            "gnorm": nrm[:, 0], "J": J0, "finite": np.all(np.isfinite(G), axis=(1, 2)),
            "fails": np.any(stat != 0, axis=1),                # near z0 (the +-h points)
            "t_grad": t_grad, "t_fd": t_fd}


def _q(x):
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return "n/a"
    a, b, c = np.quantile(x, [0.1, 0.5, 0.9])
    return f"{b:.3g} [{a:.3g}, {c:.3g}]"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=64, help="random obstacle fields")
    ap.add_argument("--count", type=int, default=3, help="obstacles per field")
    ap.add_argument("--duration", type=float, default=15.0, help="horizon (s)")
    ap.add_argument("--k", type=int, default=4, help="nearby points per scenario (besides z0)")
    ap.add_argument("--delta", type=float, default=1e-3, help="distance of the nearby points in z")
    ap.add_argument("--taus", default="0.02,0.1", help="select_tau values of the surrogates (m)")
    ap.add_argument("--eps", type=float, default=0.01, help="smooth_sig of the surrogates")
    ap.add_argument("--barrier", type=float, default=0.0, help="weight of metrics.barrier in the cost")
    ap.add_argument("--seed", type=int, default=7)
    a = ap.parse_args(argv)

    t0 = time.time()
    obj, z0, base, batch, scales = build(a.n, a.count, a.duration, a.seed)
    print(f"built {a.n} fields of {a.count} obstacles, {a.duration:g} s, in {time.time() - t0:.0f} s; "
          f"K = {a.k} nearby points at delta = {a.delta:g} (z), D = {z0.shape[0]}", flush=True)
    laws = [("exact", obj.cfg.exact_law())] + [
        (f"surrogate tau={float(t):g} eps={a.eps:g}", obj.cfg.replace(select_tau=float(t), smooth_sig=a.eps))
        for t in a.taus.split(",") if t.strip()]
    res = {}
    for name, cfg in laws:
        o = dataclasses.replace(obj, cfg=cfg)
        res[name] = measure(o, z0, base, batch, scales, a.k, a.delta, a.barrier, a.seed)
        r = res[name]
        print(f"  {name}: grads {r['t_grad']:.0f} s, differences {r['t_fd']:.0f} s", flush=True)

    J_ex = res["exact"]["J"]
    head = ("law, fields", "mean cos(grad) nearby", "cos < 0.9", "FD jump 1e-5 vs 1e-7 (/|AD|)",
            "|FD(1e-4) - AD| / |AD|", "|grad| at z0", "|J - J_exact| / J_exact")
    rows = []
    ok = ~res["exact"]["fails"]
    for sub, m in (("all", np.ones_like(ok)), (f"no exact failure ({int(ok.sum())})", ok),
                   (f"exact failure ({int((~ok).sum())})", ~ok)):
        if not m.any():
            continue
        for name, r in res.items():
            bias = np.abs(r["J"] - J_ex) / np.abs(J_ex)
            rows.append((f"{name}, {sub}", _q(r["cos"][m]), f"{np.mean(r['cos'][m] < 0.9):.0%}", _q(r["fd_jump"][m]),
                         _q(r["fd_err"][m]), _q(r["gnorm"][m]), "0" if name == "exact" else _q(bias[m])))
    print(f"\nGradient quality on {a.n} random obstacle fields ({a.count} obstacles, {a.duration:g} s, "
          f"obstacles_safety objective{f' + {a.barrier:g} barrier' if a.barrier else ''}, paper gains): "
          f"median [10 %, 90 %] over the fields")
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for row in rows:
        print("| " + " | ".join(row) + " |")
    nf = {k: int(np.sum(~r["finite"])) for k, r in res.items()}
    print(f"non-finite gradients: {nf}")


if __name__ == "__main__":
    main()
