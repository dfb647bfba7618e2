"""Guard on the compiled Case II step (issue 10): the XLA:CPU rules of sim.py hold.

The obstacle path used to compile into one huge kernel of scalar code (a stack of values
sharing the activation: its shared part was outlined into functions called per output
row) and, once split, into copies of the same cheap chains in every consumer kernel. The
rules in sim.py's docstring keep every kernel vectorised and small; this test compiles the
Case II chunk with an HLO/LLVM-IR dump (in a subprocess: XLA_FLAGS must be set before JAX
starts) and checks the three symptoms. Thresholds: the old program had a 337-op fusion and
outlined functions; now the largest is below 200 ops.

The suite's faster-compiling XLA flags (tests/conftest.py) are held to the default
compiler's numbers by tests/test_core_gradients.py (which compiles that gradient anyway).
"""
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MAX_FUSION_OPS = 260
# All fusions of one Case II step together (the program at B = 256): 5,211 ops when every
# value read by many kernels is stored once (design §4, rule 2); 9,540 when the new poses
# were not, and their RK4 step (~130 ops) was recomputed in each of ~40 state and metric
# updates (half the throughput). A producer chain duplicated again shows here first.
MAX_TOTAL_OPS = 6500

_SCRIPT = """
import json, shutil
from benchmarks import hlo_fusions as H
d = H.dump("benchmarks.targets:case2_f32_small")
rows = H.fusion_table(d)
shutil.rmtree(d, ignore_errors=True)
print("ROWS " + json.dumps([(n, k, v, o) for n, k, _, v, o, _ in rows]))
"""


def test_case2_step_kernels_are_small_vectorised_and_not_outlined():
    from tests._env import subprocess_env
    env = subprocess_env(default_compiler=True)
    r = subprocess.run([sys.executable, "-c", _SCRIPT], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = json.loads([x for x in r.stdout.splitlines() if x.startswith("ROWS ")][0][5:])
    assert len(rows) > 20                      # the dump was read (a test that cannot fail is a defect)
    big = max(rows, key=lambda x: x[1])
    assert big[1] <= MAX_FUSION_OPS, f"fusion {big[0]} has {big[1]} ops (duplicated chains?)"
    total = sum(k for _, k, _, _ in rows)
    assert total <= MAX_TOTAL_OPS, f"the step's fusions hold {total} ops (> {MAX_TOTAL_OPS}): a shared value is recomputed in its consumers"
    outlined = [(n, k) for n, k, v, o in rows if o > 0]
    assert not outlined, f"fusions with outlined per-element functions (scalar code): {outlined}"
    scalar = [(n, k) for n, k, v, o in rows if v == 0 and k >= 60]
    assert not scalar, f"large fusions without vector instructions: {scalar}"
