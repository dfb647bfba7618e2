"""Print the core figures quoted in the README (run by hand, not a test):

  python benchmarks/report_core.py            # about 2-4 minutes on 2 cores

1. JAX float64 vs the independent NumPy reference (tests/reference) per scenario:
   max relative difference of each recorded field over the given horizon.
2. float32 vs float64 on the full horizons (max |difference| of e and of positions).
3. Gradient check: jax.grad of a tracking cost w.r.t. every gain vs central finite
   differences (float64), Case I (5 s) and Case II (11 s, an obstacle active).
4. Per scenario: status, minimum clearances and final errors on the full horizon.
"""
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import ftibvs_jax as fj  # noqa: E402
from tests.reference import ftibvs_ref as R  # noqa: E402

KEYS = ("leader", "follower", "pixel", "error", "beta", "control", "h_hat", "vartheta_hat")
GAINS = ("K1", "K2", "gamma1", "sigma1", "gamma2", "sigma2", "kappa_m", "kappa_n", "kappa_p", "k1", "k2")
LABELS = ["K1[0]", "K1[1]", "K2[0]", "K2[1]"] + list(GAINS[2:])


def rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / max(np.max(np.abs(b)), 1e-300))


def agreement(horizons):
    print("## JAX float64 vs NumPy reference (max relative difference over the horizon)\n")
    print("| scenario | horizon (s) | " + " | ".join(KEYS) + " | status equal |")
    print("|---|---|" + "---|" * (len(KEYS) + 1))
    for name, T in horizons.items():
        sc, cfg, _ = fj.load(name)
        res = fj.simulate(sc, cfg.replace(duration=T))
        ref = R.simulate(R.load(name), duration=T)
        errs = [f"{rel(res.record[k], ref[k]):.1e}" for k in KEYS]
        print(f"| {name} | {T:g} | " + " | ".join(errs) + f" | {bool(np.all(res.record['status'] == ref['status']))} |")


def f32_vs_f64():
    print("\n## float32 vs float64 on the full horizons\n")
    print("| scenario | max abs diff e (px) | max abs diff position (m) | status f32 | wall f64 (s) | wall f32 (s) |")
    print("|---|---|---|---|---|---|")
    for name in fj.NAMES:
        sc, cfg, _ = fj.load(name)
        fj.simulate(sc, cfg), fj.simulate(sc, cfg.replace(dtype="float32"))  # compile both first
        t0 = time.perf_counter(); a = fj.simulate(sc, cfg); t1 = time.perf_counter()
        b = fj.simulate(sc, cfg.replace(dtype="float32")); t2 = time.perf_counter()
        de = np.max(np.abs(a.record["error"] - b.record["error"]))
        dp = np.max(np.abs(a.record["follower"][:, :2] - b.record["follower"][:, :2]))
        print(f"| {name} | {de:.2e} | {dp:.2e} | {b.status_name} | {t1 - t0:.2f} | {t2 - t1:.2f} |")


def gradcheck(name, T):
    sc, cfg, _ = fj.load(name)
    cfg = cfg.replace(duration=T, record_every=0, checkpoint=True)

    def cost(logx):
        vals, i = {}, 0
        for k in GAINS:
            n = int(np.size(getattr(sc.gains, k)))
            vals[k] = jnp.exp(logx[i:i + n]).reshape(np.shape(getattr(sc.gains, k)))
            i += n
        _, run, _ = fj.rollout(sc.replace(gains=sc.gains.replace(**vals)), cfg)
        return (run.get("ise_m") + 10 * run.get("ise_n") + 100 * run.get("effort")) / T

    x0 = jnp.log(jnp.concatenate([jnp.ravel(getattr(sc.gains, k)) for k in GAINS]))
    g = np.asarray(jax.jit(jax.grad(cost))(x0))
    h = 1e-5
    E = h * jnp.eye(x0.size)
    v = np.asarray(jax.jit(jax.vmap(cost))(jnp.concatenate([x0 + E, x0 - E])))
    fd = (v[:x0.size] - v[x0.size:]) / (2 * h)
    return g, fd


def gradients():
    print("\n## d cost / d log(gain): jax.grad vs central finite differences (h = 1e-5, float64)\n")
    print("| gain | Case I grad | Case I rel. err | Case II grad | Case II rel. err |\n|---|---|---|---|---|")
    g1, f1 = gradcheck("case1", 5.0)
    g2, f2 = gradcheck("case2", 11.0)
    r = lambda g, f: abs(g - f) / abs(f) if f != 0 else (0.0 if g == 0 else float("inf"))
    for i, lab in enumerate(LABELS):
        print(f"| {lab} | {g1[i]:.6g} | {r(g1[i], f1[i]):.1e} | {g2[i]:.6g} | {r(g2[i], f2[i]):.1e} |")


def outcomes():
    print("\n## Full horizons (float64): status, minimum clearances, final errors\n")
    from ftibvs_jax.cli import HEADER, _line
    from ftibvs_jax.io import summary
    print(HEADER)
    for name in fj.NAMES:
        sc, cfg, meta = fj.load(name)
        res = fj.simulate(sc, cfg)
        print(_line(name, summary(res, cfg, meta)))


if __name__ == "__main__":
    agreement({"case1": 60.0, "case2": 100.0, "experiment": 120.0})
    f32_vs_f64()
    gradients()
    outcomes()
