"""Gradient memory/time benchmark over a long horizon (issue 4; design §8).

A gradient of a tracking cost with respect to the gains over K control instants
for B scenarios (Case I, or ``--scenario case2`` with obstacles active part of the time;
float64, dt = T_c = 1e-2 s, metrics-only rollout),
with a plain scan and with the checkpointed scan (``SimConfig.checkpoint``:
each block of 100 instants, and each instant inside it, rematerialised in the backward pass).
Forward mode with respect to the first D of the 13 gain entries (K1, K2, gamma1, ...):
``jvpD`` (e.g. ``jvp1``, ``jvp4``) with ``fj.forward_jacobian`` (one JVP per entry in
sequence), ``jacfwd4`` with ``jax.jacfwd`` (all 4 directions at once). Every
variant runs in its own subprocess so its peak RSS (``ru_maxrss`` of the child)
is its own; the table prints compile time, run time (best of ``--repeat``) and
peak RSS, and the ratio of each gradient's run time to the forward's.

    PYTHONPATH=. python3 benchmarks/bench_grad_memory.py            # T=20000, B=256
    PYTHONPATH=. python3 benchmarks/bench_grad_memory.py --steps 2000 --batch 32 --variants fwd,ckpt
    PYTHONPATH=. python3 benchmarks/bench_grad_memory.py --scenario case2 --steps 2000 \
        --variants fwd,ckpt,jvp1,jvp2,jvp4,jacfwd4     # the forward/reverse crossover in D

The plain variant needs ~10 GB at the default size: never run it in tests.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

VARIANTS = ("fwd", "ckpt", "plain", "jacfwd4")     # and jvpD, D = 1..13


def _known(v: str) -> bool:
    return v in VARIANTS or (v.startswith("jvp") and v[3:].isdigit() and 1 <= int(v[3:]) <= 13)


def child(variant: str, steps: int, batch: int, repeat: int, scenario: str = "case1") -> dict:
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import ftibvs_jax as fj
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    from benchmarks.targets import grad_problem

    B = batch
    loss, gains, sc_b, cfg = grad_problem(scenario, B, steps, "float64", checkpoint=(variant == "ckpt"))
    assert cfg.n_control == steps

    if variant == "fwd":
        fn = jax.jit(loss)
    elif variant == "jacfwd4" or variant.startswith("jvp"):
        # forward mode over the first D gain entries: no residuals, memory ~ forward
        from jax.flatten_util import ravel_pytree
        D = 4 if variant == "jacfwd4" else int(variant[3:])
        jac = jax.jacfwd if variant == "jacfwd4" else fj.forward_jacobian

        def fn(gains, sc_b):
            flat, unravel = ravel_pytree(gains)
            def lossD(th):                     # the loss as aux: no extra forward for the value
                v = loss(unravel(jnp.concatenate([th, flat[D:]])), sc_b)
                return v, v
            g, v = jac(lossD, has_aux=True)(flat[:D])
            return v, g
        fn = jax.jit(fn)
    else:
        fn = jax.jit(jax.value_and_grad(loss))
    t0 = time.perf_counter()
    compiled = fn.lower(gains, sc_b).compile()
    t_compile = time.perf_counter() - t0
    rss_compiled = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    try:  # XLA's own account of the buffers the program needs (temporaries + in/out)
        ma = compiled.memory_analysis()
        xla_mb = (ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes) / 2 ** 20
    except Exception:  # noqa: BLE001 - not every backend reports it
        xla_mb = float("nan")
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(gains, sc_b))
    t_first = time.perf_counter() - t0 + t_compile
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(gains, sc_b))
        times.append(time.perf_counter() - t0)
    val = out if variant == "fwd" else out[0]
    gnorm = None if variant == "fwd" else float(jnp.sqrt(sum(jnp.sum(x ** 2) for x in jax.tree_util.tree_leaves(out[1]))))
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    active = float(jnp.mean(run_active(sc_b, cfg))) if scenario != "case1" else 0.0
    return {"variant": variant, "scenario": scenario, "obstacle_active_fraction": active, "steps": steps, "batch": B, "first_s": t_first,
            "compile_s": t_compile, "run_s": min(times), "rss_mb": rss_mb,
            "rss_after_compile_mb": rss_compiled, "xla_buffers_mb": xla_mb, "loss": float(val), "grad_norm": gnorm}


def run_active(sc_b, cfg):
    """Fraction of the recorded instants (every 100th) with an obstacle selected, per scenario."""
    import jax
    import jax.numpy as jnp
    import ftibvs_jax as fj
    rec = jax.jit(jax.vmap(lambda s: fj.rollout(s, cfg.replace(record_every=100, checkpoint=False))[2]))(sc_b)
    return jnp.mean(jnp.any(rec["f"] > 0, axis=-1), axis=-1)


def run_variant(variant, steps, batch, repeat, scenario="case1") -> dict:
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    env = dict(os.environ)
    env.setdefault("PYTHONPATH", os.getcwd())
    p = subprocess.run([sys.executable, __file__, "--child", variant, "--steps", str(steps),
                        "--batch", str(batch), "--repeat", str(repeat), "--scenario", scenario],
                       capture_output=True, text=True, env=env)
    if p.returncode != 0:
        return {"variant": variant, "error": p.stderr.strip().splitlines()[-1:] or [f"rc {p.returncode}"]}
    res = json.loads(p.stdout.strip().splitlines()[-1])
    after = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    res["rss_children_mb"] = after / 1024.0 if after > before else None
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20000, help="control instants K (dt = 1e-2 s)")
    ap.add_argument("--batch", type=int, default=256, help="scenarios B")
    ap.add_argument("--repeat", type=int, default=2, help="timed runs after the first (best kept)")
    ap.add_argument("--variants", default="fwd,ckpt,plain,jacfwd4", help=f"comma list of {VARIANTS} or jvpD (D = 1..13)")
    ap.add_argument("--scenario", default="case1", help="case1, or case2 (obstacles active part of the time)")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--json", default=None, help="also write the rows to this JSON file")
    a = ap.parse_args(argv)
    if a.child:
        print(json.dumps(child(a.child, a.steps, a.batch, a.repeat, a.scenario)))
        return 0
    rows = []
    for v in a.variants.split(","):
        if not _known(v):
            raise ValueError(f"unknown variant {v!r}; allowed: {VARIANTS} or jvpD (D = 1..13)")
        r = run_variant(v, a.steps, a.batch, a.repeat, a.scenario)
        rows.append(r)
        print(json.dumps(r), file=sys.stderr, flush=True)
    fwd = next((r for r in rows if r.get("variant") == "fwd" and "run_s" in r), None)
    act = next((r.get("obstacle_active_fraction") for r in rows if "run_s" in r), 0.0)
    print(f"\nGradient over K = {a.steps} instants, B = {a.batch} scenarios ({a.scenario}, float64, metrics-only; "
          f"an obstacle selected at {100 * act:.0f}% of the instants)")
    print(f"{'variant':<8} {'compile (s)':>12} {'run (s)':>9} {'x fwd':>6} {'peak RSS (MB)':>14} "
          f"{'RSS after compile':>18} {'XLA buffers (MB)':>17}")
    for r in rows:
        if "error" in r:
            print(f"{r['variant']:<8} failed: {r['error']}")
            continue
        ratio = r["run_s"] / fwd["run_s"] if fwd else float("nan")
        print(f"{r['variant']:<8} {r['compile_s']:>12.2f} {r['run_s']:>9.2f} {ratio:>6.2f} {r['rss_mb']:>14.0f} "
              f"{r['rss_after_compile_mb']:>18.0f} {r['xla_buffers_mb']:>17.1f}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
