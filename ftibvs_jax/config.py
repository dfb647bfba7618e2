"""Static simulation configuration (hashable; Python scalars only, no jnp)."""
from __future__ import annotations

import dataclasses
import math

SELECTIONS = ("window", "strict")
LINE0 = ("line", "segment")
DTYPES = ("float64", "float32")


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Everything that changes the compiled program (DESIGN 3).

    Attributes:
      duration: simulated time (s), > 0; the rollout has ``n_control`` =
        round(duration / control_period) control instants t_k = k * T_c.
      dt: RK4 step of both unicycles (s), > 0.
      control_period: T_c (s), a whole multiple of dt.
      selection: obstacle selection rule, "window" (default) or "strict" (0 < lambda < 1).
      line0: "line" (the paper's infinite Line 0) or "segment" (distances to the
        leader-follower segment; DESIGN 6).
      dtype: "float64" (reproduction) or "float32" (speed).
      record_every: keep a record every this many control instants (>= 1), or 0
        for a metrics-only rollout.
      checkpoint: rematerialise each record block in the backward pass
        (memory ~ T / record_every + record_every instead of ~ T).
      smooth_sig: eps of the optional smoothing of sig(x)^a (0 = exact law, DESIGN 7).
      noise: apply the scenario's sensor-noise standard deviations (needs a key).
      delay: control delay in whole control periods (>= 0).
      progress: print progress (instants done, rate) to stderr about once a second
        from inside the scan (for long single runs; host callback per block).
    """

    duration: float = 60.0
    dt: float = 1e-3
    control_period: float = 1e-3
    selection: str = "window"
    line0: str = "line"
    dtype: str = "float64"
    record_every: int = 1
    checkpoint: bool = False
    smooth_sig: float = 0.0
    noise: bool = False
    delay: int = 0
    progress: bool = False

    def __post_init__(self):
        # SimConfig is static (not a pytree), so eager checks here are safe.
        for name in ("duration", "dt", "control_period"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"sim.{name} must be a finite number > 0 (s), got {v!r}")
        ratio = self.control_period / self.dt
        if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
            raise ValueError(
                f"sim.control_period must be a whole multiple (>= 1) of sim.dt; "
                f"got control_period={self.control_period!r}, dt={self.dt!r} (ratio {ratio:.6g})")
        if self.n_control < 1:
            raise ValueError(f"sim.duration must hold at least one control period "
                             f"({self.control_period} s), got {self.duration!r}")
        if self.selection not in SELECTIONS:
            raise ValueError(f"sim.selection must be one of {SELECTIONS}, got {self.selection!r}")
        if self.line0 not in LINE0:
            raise ValueError(f"sim.line0 must be one of {LINE0}, got {self.line0!r}")
        if self.dtype not in DTYPES:
            raise ValueError(f"sim.dtype must be one of {DTYPES}, got {self.dtype!r}")
        if not isinstance(self.record_every, int) or self.record_every < 0:
            raise ValueError(f"sim.record_every must be an integer >= 0, got {self.record_every!r}")
        if not isinstance(self.delay, int) or self.delay < 0:
            raise ValueError(f"sim.delay must be an integer >= 0 (control periods), got {self.delay!r}")
        if not (isinstance(self.smooth_sig, (int, float)) and self.smooth_sig >= 0):
            raise ValueError(f"sim.smooth_sig must be a number >= 0, got {self.smooth_sig!r}")

    @property
    def substeps(self) -> int:
        """RK4 steps per control period, S = T_c / dt."""
        return int(round(self.control_period / self.dt))

    @property
    def n_control(self) -> int:
        """Number of control instants K = round(duration / T_c)."""
        return int(round(self.duration / self.control_period))

    def replace(self, **kw) -> "SimConfig":
        return dataclasses.replace(self, **kw)
