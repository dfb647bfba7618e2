"""ftibvs-jax: a differentiable, batched JAX simulator of the fixed-time IBVS
controller of Dai, Liang, Lu and Jin (IEEE TCST 2024).

The public API (everything the study packages ``sweeps``, ``tuning`` and ``falsify`` use):
scenarios and their files (``load``, ``dump``, the pytrees, ``SCENARIO_SHAPES`` /
``SCENARIO_TABLES``: every leaf of a Scenario by table), gain sets (``with_gains``: a
scenario with the gains of tuned.json, a dict or a TOML file), the rollout (``rollout``,
``init_state``, ``Running``, ``STATUS_NAMES``), the validated entry points (``simulate``,
``simulate_batch``, ``validate_scenario``, ``check_batch``), and the modules ``baselines``
(other controllers), ``metrics`` (the names of every number), ``io`` (run files) and
``study`` (the studies' toolbox), and ``to_frame`` (any run or study as a pandas
DataFrame; pandas is optional), and ``use_cpu_cores`` (``devices``: ``import ftibvs_jax``
asks JAX for one CPU device per core, and ``simulate_batch`` splits its batch over them),
``grad_check`` (AD against finite differences, per-scenario norms, what to try),
``forward_jacobian`` (``autodiff``: forward mode one JVP per parameter, the cheaper gradient
for up to 3 parameters), and the
path helpers of ``paths`` (leader schedules from waypoints or curvature, obstacles placed
beside the path).
Matplotlib (``plotting``, ``animate``) is never imported here.
"""
from ._version import __version__

from .devices import cpu_cores, default_at_import as _default_devices, use_cpu_cores
from .devices import multi_output_fusion_at_import as _default_fusion

_default_devices()      # one CPU device per core, before anything starts JAX (devices.py)
_default_fusion()       # XLA:CPU's multi-output fusion if FTIBVS_MULTI_OUTPUT_FUSION=1, likewise (devices.py)

from . import baselines, io, metrics, study
from .config import SimConfig
from .controller import FTIBVSC, FTState, Observation
from .params import SHAPES as SCENARIO_SHAPES, TABLES as SCENARIO_TABLES
from .params import Boundary, Camera, Gains, Leader, Noise, Obstacles, Robots, Scenario
from .scenarios import NAMES, dump, dumps, gain_names, load, read_gains, read_toml, unbatched, with_gains
from .sim import STATUS_NAMES, Running, SimState, init_state, rollout
from .validation import check_batch, validate_batch, validate_scenario
from .api import Result, simulate, simulate_batch, stack
from .io import to_frame
from .gradcheck import grad_check
from .autodiff import forward_jacobian
from .paths import leader_from_curvature, leader_from_waypoints, obstacles_along_path

__all__ = [
    "SimConfig", "FTIBVSC", "FTState", "Observation", "Boundary", "Camera", "Gains", "Leader",
    "Noise", "Obstacles", "Robots", "Scenario", "SCENARIO_SHAPES", "SCENARIO_TABLES", "NAMES", "dump",
    "dumps", "load", "read_toml", "unbatched", "STATUS_NAMES", "Running", "SimState", "init_state",
    "rollout", "validate_scenario", "check_batch", "validate_batch", "Result", "simulate",
    "simulate_batch", "stack", "baselines", "io", "metrics", "study", "with_gains", "read_gains", "gain_names",
    "to_frame", "use_cpu_cores", "cpu_cores", "grad_check", "forward_jacobian", "leader_from_waypoints", "leader_from_curvature",
    "obstacles_along_path",
]
