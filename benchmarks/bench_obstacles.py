"""Cost of the obstacle count: compile time and throughput of Case II with N obstacles.

Case II's four obstacles (N < 4: the first N) plus far-away ones (N > 4; 60 m and more from
the path, so the trajectory and the event checks are Case II's) in a metrics-only rollout of
B scenarios, one device. For each N: the first call (trace + compile + one run, s) and the
best of ``--rounds`` timed runs (M scenario-steps/s). ``--unroll-max K`` sets
``obstacles.UNROLL_MAX`` (fields of more than K obstacles take the vector form); ``--both``
times the unrolled form too past K. Ratios, not absolute figures, carry over from
one machine (or load) to another.

    PYTHONPATH=. python benchmarks/bench_obstacles.py                       # N = 0 ... 64
    PYTHONPATH=. python benchmarks/bench_obstacles.py --n 4 8 16 32 --both
"""
from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("FTIBVS_CPU_DEVICES", "1")     # one device (before ftibvs_jax starts JAX)

import jax
import numpy as np

import ftibvs_jax as fj
from ftibvs_jax import obstacles


def field(N, rng):
    sc, cfg, _ = fj.load("case2")
    c, r = np.asarray(sc.obstacles.centers), np.asarray(sc.obstacles.radii)
    if N <= len(r):
        c, r = c[:N], r[:N]
    else:
        ang = rng.uniform(0, 2 * np.pi, N - len(r))
        far = np.stack([np.cos(ang), np.sin(ang)], -1) * rng.uniform(60, 200, (N - len(r), 1))
        c, r = np.concatenate([c, far]), np.concatenate([r, np.ones(N - len(r))])
    return sc.replace(obstacles=fj.Obstacles(c, r)), cfg


def build(N, B, K, dtype):
    """(jitted metrics-only rollout of B copies of the N-obstacle field, its argument)."""
    sc, cfg = field(N, np.random.default_rng(N))
    cfg = cfg.replace(duration=K * cfg.control_period, record_every=0, dtype=dtype)
    b = jax.tree_util.tree_map(lambda x: np.broadcast_to(np.asarray(x, dtype), (B,) + np.shape(x)).copy(), sc)
    return jax.jit(lambda b: jax.vmap(lambda s: fj.rollout(s, cfg)[0].status)(b)), b


def measure(cases, B, K, dtype, rounds):
    """{(N, form): (first call s, M scenario-steps/s, failed)} for cases [(N, unroll_max)]:
    every program is compiled first, then timed in interleaved rounds (the best round of
    each), so the rates saw the same load."""
    progs, first, failed = {}, {}, {}
    default = obstacles.UNROLL_MAX
    for N, umax in cases:
        obstacles.UNROLL_MAX = umax          # read when the program is traced (its first call)
        form = "none" if N == 0 else ("vector" if obstacles.vectorised(N) else "unrolled")
        fn, b = build(N, B, K, dtype)
        t = time.perf_counter()
        st = jax.block_until_ready(fn(b))
        key = (N, form)
        first[key], failed[key], progs[key] = time.perf_counter() - t, int((np.asarray(st) != 0).sum()), (fn, b)
        print(f"# N = {N} ({form}): first call {first[key]:.1f} s", flush=True)
    obstacles.UNROLL_MAX = default
    best = {k: np.inf for k in progs}
    for _ in range(rounds):
        for k, (fn, b) in progs.items():
            t = time.perf_counter()
            jax.block_until_ready(fn(b))
            best[k] = min(best[k], time.perf_counter() - t)
    return {k: (first[k], B * K / best[k] / 1e6, failed[k]) for k in progs}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, nargs="+", default=[0, 1, 2, 4, 8, 9, 16, 32, 64])
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--unroll-max", type=int, default=obstacles.UNROLL_MAX,
                    help="fields of more than this many obstacles take the vector form")
    ap.add_argument("--both", action="store_true", help="past --unroll-max, time the unrolled form too")
    a = ap.parse_args(argv)
    if a.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    obstacles.UNROLL_MAX = a.unroll_max
    cases = [(N, a.unroll_max) for N in a.n]
    if a.both:
        cases += [(N, 10 ** 6) for N in a.n if N > a.unroll_max]
    res = measure(cases, a.batch, a.steps, a.dtype, a.rounds)
    print(f"# Case II + far obstacles, B = {a.batch}, {a.steps} instants, {a.dtype}, 1 device, "
          f"UNROLL_MAX = {a.unroll_max}")
    print("| N | form | first call (s) | M scenario-steps/s | failed |")
    print("|---|---|---|---|---|")
    for (N, form), (first, rate, failed) in sorted(res.items()):
        print(f"| {N} | {form} | {first:.1f} | {rate:.2f} | {failed} |")
    got = {N: v for (N, form), v in res.items() if form != "unrolled" or not obstacles.vectorised(N)}
    if 4 in got and 32 in got:
        print(f"# 32 vs 4 obstacles ({obstacles.vectorised(32) and 'vector' or 'unrolled'} at 32): "
              f"compile {got[32][0] / got[4][0]:.2f}x, throughput {got[32][1] / got[4][1]:.2f}x")


if __name__ == "__main__":
    main()
