"""ftibvs-jax: a differentiable, batched JAX simulator of the fixed-time IBVS
controller of Dai, Liang, Lu and Jin (IEEE TCST 2024)."""
from .config import SimConfig
from .controller import FTIBVSC, FTState, Observation
from .params import Boundary, Camera, Gains, Leader, Noise, Obstacles, Robots, Scenario
from .scenarios import NAMES, dump, dumps, load
from .sim import STATUS_NAMES, Running, SimState, init_state, rollout, step
from .validation import check_batch, validate_batch, validate_scenario
from .api import Result, simulate, simulate_batch, stack

__all__ = [
    "SimConfig", "FTIBVSC", "FTState", "Observation", "Boundary", "Camera", "Gains", "Leader",
    "Noise", "Obstacles", "Robots", "Scenario", "NAMES", "dump", "dumps", "load", "STATUS_NAMES",
    "Running", "SimState", "init_state", "rollout", "step", "validate_scenario", "check_batch", "validate_batch", "Result",
    "simulate", "simulate_batch", "stack",
]
__version__ = "0.1.0"
