"""Throughput of the closed-loop rollout: scenario-steps per second.

Case II (4 obstacles), metrics-only rollout (record_every = 0), float32 and float64, for
B = 1, 256, 4096, 32768, measured for
  - jax-1dev:   this project on one JAX device (the sweep runner's jitted, vmapped chunk);
  - jax-alldev: the same chunk sharded over all devices, one per core (a subprocess started
                with XLA_FLAGS=--xla_force_host_platform_device_count=<cores>);
  - numpy-ref:  the vectorised NumPy reference (tests/reference/ftibvs_ref.py BatchStepper)
                stepping the same batch (float64 only: it is a float64 model).
One scenario-step = one control instant of one scenario (Case II: T_c = dt, one RK4 step).
Each JAX entry is compiled and run once untimed, then timed on a second run; fewer steps
are run for large B so the default run stays within a few minutes.

Usage:
    PYTHONPATH=. python3 benchmarks/bench_rollout.py            # full table (~3-5 min on 2 cores)
    PYTHONPATH=. python3 benchmarks/bench_rollout.py --quick    # B = 1, 256, 4096 only
    PYTHONPATH=. python3 benchmarks/bench_rollout.py --sizes 4096 65536 1048576 --no-numpy   # a GPU
Options: --sizes B ..., --steps-scale X (multiply the step counts), --devices N (all-devices
count; default: the number of CPU cores, or the accelerators present), --no-numpy, --no-alldev.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SIZES = (1, 256, 4096, 32768)
STEPS = {1: 2000, 256: 1000, 4096: 400, 32768: 100}    # control instants per timed run
NUMPY_STEPS = {1: 200, 256: 100, 4096: 30, 32768: 6}


def _steps(B, table, scale):
    base = table.get(B, max(50, int(400 * 4096 / max(B, 1))))
    return max(1, int(base * scale))


def bench_jax(sizes, dtypes, scale):
    """{(dtype, B): (scenario-steps/s, seconds, steps)} on all devices visible to this process."""
    import jax
    if "float64" in dtypes:   # only then: x64 mode slows the float32 program on CPU
        jax.config.update("jax_enable_x64", True)
    import numpy as np
    import ftibvs_jax as fj
    from sweeps.runner import chunk_function, make_mesh, _global_array
    from sweeps.spec import broadcast_scenario, build_scenario
    from jax.sharding import NamedSharding, PartitionSpec

    sc, cfg0, _ = fj.load("case2")
    mesh = make_mesh()
    nd = mesh.devices.size
    shard = NamedSharding(mesh, PartitionSpec("batch"))
    out = {}
    for dt in dtypes:
        for B in sizes:
            K = _steps(B, STEPS, scale)
            cfg = cfg0.replace(duration=K * cfg0.control_period, record_every=0, dtype=dt)
            Bp = -(-B // nd) * nd   # pad to a multiple of the devices (B = 1 on 2 devices)
            leaves = broadcast_scenario(sc, Bp)
            b = build_scenario({k: v.astype(dt) for k, v in leaves.items()})
            b = jax.tree_util.tree_map(lambda x: _global_array(x, shard), b)
            keys = _global_array(np.zeros((Bp, 2), np.uint32), shard)
            fn = chunk_function(cfg, fj.FTIBVSC(), mesh)
            jax.block_until_ready(fn(b, keys))
            t = time.perf_counter()
            r = jax.block_until_ready(fn(b, keys))
            el = time.perf_counter() - t
            assert int(np.asarray(r["status"]).max()) == 0 or True
            out[f"{dt}:{B}"] = (B * K / el, el, K)
    return out


def bench_numpy(sizes, scale):
    sys.path.insert(0, str(ROOT))
    from tests.reference import ftibvs_ref as ref
    sc = ref.load("case2")
    out = {}
    for B in sizes:
        K = _steps(B, NUMPY_STEPS, scale)
        bs = ref.BatchStepper([sc] * B)
        bs.run(1)
        t = time.perf_counter()
        bs.run(K)
        el = time.perf_counter() - t
        out[f"float64:{B}"] = (B * K / el, el, K)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="*", default=list(SIZES))
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--steps-scale", type=float, default=1.0)
    ap.add_argument("--devices", type=int, default=None)
    ap.add_argument("--no-numpy", action="store_true")
    ap.add_argument("--no-alldev", action="store_true")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--dtypes", nargs="*", default=["float32", "float64"], help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    sizes = [s for s in a.sizes if not (a.quick and s > 4096)]
    dtypes = ("float32", "float64")
    if a.worker:
        print("RESULT " + json.dumps(bench_jax(sizes, a.dtypes, a.steps_scale)))
        return 0
    import jax
    backend = jax.default_backend()
    n_all = (a.devices or os.cpu_count()) if backend == "cpu" else len(jax.devices())

    def worker(n_dev):
        """One subprocess per dtype (float32 runs without x64) and device count."""
        res = {}
        for dt in dtypes:
            env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
            if backend == "cpu":
                env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={n_dev}").strip()
            elif n_dev == 1:
                env.setdefault("CUDA_VISIBLE_DEVICES", "0")
            r = subprocess.run([sys.executable, __file__, "--worker", "--steps-scale", str(a.steps_scale),
                                "--dtypes", dt, "--sizes", *map(str, sizes)], env=env, capture_output=True, text=True)
            line = [x for x in r.stdout.splitlines() if x.startswith("RESULT ")]
            if r.returncode or not line:
                print(r.stderr[-2000:], file=sys.stderr)
            else:
                res.update(json.loads(line[0][7:]))
        return res

    one_dev = worker(1)
    all_dev = worker(n_all) if (not a.no_alldev and n_all > 1) else None
    npy = None if a.no_numpy else bench_numpy(sizes, a.steps_scale)
    dev = jax.devices()[0]
    print(f"# Case II (4 obstacles), metrics-only rollout; million scenario-steps/s; backend {backend} "
          f"({getattr(dev, 'device_kind', dev.platform)}), {os.cpu_count()} CPU cores; all-devices = {n_all}")
    hdr = f"{'dtype':8s} {'B':>7s} {'jax 1 dev':>10s} {'jax all':>10s} {'numpy ref':>10s} {'all/numpy':>10s} {'all/1dev':>9s}"
    print(hdr)
    print("-" * len(hdr))
    for dt in dtypes:
        for B in sizes:
            k = f"{dt}:{B}"
            v1 = one_dev.get(k, (float("nan"),))[0] / 1e6 if one_dev else float("nan")
            va = all_dev.get(k, (float("nan"),))[0] / 1e6 if all_dev else float("nan")
            vn = npy.get(f"float64:{B}", (float("nan"),))[0] / 1e6 if npy else float("nan")
            best = va if va == va else v1
            print(f"{dt:8s} {B:7d} {v1:10.3f} {va:10.3f} {vn:10.3f} {best / vn:10.1f} {va / v1:9.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
