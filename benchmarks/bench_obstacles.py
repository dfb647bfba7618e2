"""Cost of the obstacle count: compile time and throughput of Case II with N obstacles.

Case II's four obstacles (N < 4: the first N) plus far-away ones (N > 4; 60 m and more from
the path, so the trajectory and the event checks are Case II's) in a metrics-only rollout of
B scenarios, one device. For each N: the first call (trace + compile + one run, s) and the
best of ``--rounds`` timed runs (M scenario-steps/s). ``--unroll-max K`` sets
``obstacles.UNROLL_MAX`` (fields of more than K obstacles take the vector form): run it with
a large K to see the unrolled form at every N. Ratios, not absolute figures, carry over from
one machine (or load) to another.

    PYTHONPATH=. python benchmarks/bench_obstacles.py                       # N = 0 ... 64
    PYTHONPATH=. python benchmarks/bench_obstacles.py --n 4 8 16 32 --unroll-max 64
"""
from __future__ import annotations

import argparse
import time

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


def measure(N, B, K, dtype, rounds):
    sc, cfg = field(N, np.random.default_rng(N))
    cfg = cfg.replace(duration=K * cfg.control_period, record_every=0, dtype=dtype)
    b = jax.tree_util.tree_map(lambda x: np.broadcast_to(np.asarray(x, dtype), (B,) + np.shape(x)).copy(), sc)
    fn = jax.jit(lambda b: jax.vmap(lambda s: fj.rollout(s, cfg)[0].status)(b))
    t = time.perf_counter()
    st = jax.block_until_ready(fn(b))
    first = time.perf_counter() - t
    best = np.inf
    for _ in range(rounds):
        t = time.perf_counter()
        jax.block_until_ready(fn(b))
        best = min(best, time.perf_counter() - t)
    return first, B * K / best / 1e6, int((np.asarray(st) != 0).sum())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, nargs="+", default=[0, 1, 2, 4, 8, 9, 16, 32, 64])
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--unroll-max", type=int, default=None)
    a = ap.parse_args(argv)
    if a.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    if a.unroll_max is not None:
        obstacles.UNROLL_MAX = a.unroll_max
    print(f"# Case II + far obstacles, B = {a.batch}, {a.steps} instants, {a.dtype}, 1 device, "
          f"UNROLL_MAX = {obstacles.UNROLL_MAX}")
    print("| N | form | first call (s) | M scenario-steps/s | failed |")
    print("|---|---|---|---|---|")
    rows = []
    for N in a.n:
        first, rate, failed = measure(N, a.batch, a.steps, a.dtype, a.rounds)
        rows.append((N, first, rate))
        form = "vector" if obstacles.vectorised(N) else ("none" if N == 0 else "unrolled")
        print(f"| {N} | {form} | {first:.1f} | {rate:.2f} | {failed} |", flush=True)
    ref = {N: (f, r) for N, f, r in rows}
    if 4 in ref and 32 in ref:
        print(f"# 32 vs 4 obstacles: compile {ref[32][0] / ref[4][0]:.2f}x, throughput {ref[32][1] / ref[4][1]:.2f}x")


if __name__ == "__main__":
    main()
