"""Test setup: float64 JAX (reproduction tolerances) and the repository root on sys.path
so ``tests.reference`` (the independent NumPy model) imports."""
import os
import sys

# The suite compiles a few hundred programs and runs most of them for a few seconds of
# simulated time: XLA's LLVM optimisation costs more than it saves here. The numerics do
# not change (no fast-math either way); tests/test_core_compiled.py checks the optimised
# program in its own subprocess, without this flag. FTIBVS_TEST_XLA_OPT=1 keeps the default.
if os.environ.get("FTIBVS_TEST_XLA_OPT") != "1":
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

import jax

jax.config.update("jax_enable_x64", True)
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)
