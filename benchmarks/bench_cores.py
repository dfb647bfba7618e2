"""Why two CPU devices do not give 2x one (issue 22): the same Case II chunk (f32, K = 200
instants) timed in four setups, each in its own process, best of a 12 s loop:

  1 device, all cores      what a plain jit of the vmapped rollout gets;
  1 device, one core       ``taskset -c 0``: XLA:CPU's own intra-op parallelism removed;
  2 devices, one process   the batch sharded (``FTIBVS_CPU_DEVICES=2``), as the API does;
  2 processes, one core    two pinned processes at once (the hardware's own scaling).

    PYTHONPATH=. python benchmarks/bench_cores.py [--B 4096]
Needs Linux ``taskset``.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _child(devices: int, B: int) -> None:
    import jax
    sys.path.insert(0, str(ROOT))
    from benchmarks import targets
    make = targets.sharded_chunk if devices > 1 else targets.chunk
    fn, args = make("case2", B=B, K=200, dtype="float32")
    jax.block_until_ready(fn(*args))
    best, t_end = float("inf"), time.time() + 12
    while time.time() < t_end:
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t)
    print(f"{B * 200 / best / 1e6:.3f}", flush=True)


def _run(devices: int, B: int, cpus: str | None = None):
    env = dict(os.environ, FTIBVS_CPU_DEVICES=str(devices), PYTHONPATH=str(ROOT))
    cmd = ([ "taskset", "-c", cpus] if cpus else []) + [sys.executable, __file__, "--child", str(devices), "--B", str(B)]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, text=True)


def _value(p) -> float:
    out, _ = p.communicate()
    return float(out.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--B", type=int, default=4096)
    ap.add_argument("--child", type=int, default=0, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        return _child(a.child, a.B)
    one_all = _value(_run(1, a.B))
    one_core = _value(_run(1, a.B, "0"))
    two_dev = _value(_run(2, a.B))
    pair = [_run(1, a.B, "0"), _run(1, a.B, "1")]
    two_proc = sum(_value(p) for p in pair)
    print(f"Case II f32, B = {a.B}, M scenario-steps/s (best of a 12 s loop, one process each)")
    print(f"{'setup':<28}{'M/s':>8}{'/ 1 dev, 1 core':>18}")
    for name, v in (("1 device, all cores", one_all), ("1 device, one core", one_core),
                    ("2 devices, one process", two_dev), ("2 processes, one core each", two_proc)):
        print(f"{name:<28}{v:>8.2f}{v / one_core:>18.2f}")


if __name__ == "__main__":
    main()
