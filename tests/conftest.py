"""Test setup: float64 JAX (reproduction tolerances) and the repository root on sys.path
so ``tests.reference`` (the independent NumPy model) imports."""
import os
import sys

# The suite compiles a few hundred programs and runs most of them for a few seconds of
# simulated time, so compilation is most of its time. Two XLA:CPU settings cut it:
# backend (LLVM) optimisation off, and the older elemental fusion emitters instead of the
# MLIR ones (measured on the Case II value-and-grad program: 6.2 s -> 4.0 s to compile;
# the value program 1.3 s -> 0.55 s; the whole suite 307 s -> 176 s). Neither enables
# fast-math; tests/test_core_compiled.py checks that the default compiler gives the same
# trajectory and gradient (1e-14) and that its optimised program keeps its shape.
# FTIBVS_TEST_XLA_OPT=1 keeps the default compiler.
if os.environ.get("FTIBVS_TEST_XLA_OPT") != "1":
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false").strip()

import jax

jax.config.update("jax_enable_x64", True)
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)
