"""Independent float64 NumPy reference of the FTIBVS controller (Dai et al., IEEE TCST 2024).

Used as a test oracle for ``ftibvs_jax``; see ``ftibvs_ref.py``.
"""

from . import ftibvs_ref  # noqa: F401
from .ftibvs_ref import (  # noqa: F401
    STATUS_NAMES,
    BatchStepper,
    beta_dot,
    bounds31,
    check_events,
    controller,
    f,
    g,
    leader_inputs,
    load,
    mu,
    obstacle_terms,
    pixel_rate,
    project,
    rk4_leader_step,
    rk4_unicycle_step,
    simulate,
)
