"""Static simulation configuration (hashable; Python scalars only, no jnp); its fields are
checked by the one validator module, ``ftibvs_jax.checks``."""
from __future__ import annotations

import dataclasses
import math

from .checks import boolean, integer, is_bool as _is_bool, real, short as _short

SELECTIONS = ("window", "strict")
LINE0 = ("line", "segment")
DTYPES = ("float64", "float32")
# Documented ranges (README, [sim]): T_c from 1 Hz to 10 kHz (the paper runs 100 Hz and
# 20 Hz; sweeps allow 10 Hz to 1 kHz), dt at least 1 us, and the whole rollout within the
# int32 counters of the scan (control instant k, RK4 step k * S + j in sim.step).
CONTROL_PERIOD_RANGE = (1e-4, 1.0)
DT_MIN = 1e-6
MAX_STEPS = 2**31 - 1

# Plausibility of the scenario's physical fields (human/robot scales, a px camera): the one
# table of these ranges (docs/guide.md lists it). A value outside is a ValueError naming the
# field, its value, its unit and the range (``validation._checks``), unless the field is named
# in ``SimConfig.implausible`` (TOML ``[sim] implausible = ["leader.v"]``). They catch values
# in the wrong unit: km/h for m/s, deg/s for rad/s, ms for s, mm or m for px, mm for m.
# field: (low, high, unit, the likely mistake); a bound applies to every element of the leaf.
PLAUSIBLE = {
    "leader.v": (-20.0, 20.0, "m/s", "a speed in km/h? divide by 3.6"),
    "leader.omega": (-5.0, 5.0, "rad/s", "a turn rate in deg/s? multiply by pi/180"),
    "leader.t": (0.0, None, "s", "times in ms? divide by 1000 (the bound is max(sim.duration, "
                                 "LEADER_T_CAP): a run shortened by sim.duration keeps its schedule)"),
    "robots.r_l": (0.02, 5.0, "m", "a radius in mm or cm?"),
    "robots.r_f": (0.02, 5.0, "m", "a radius in mm or cm?"),
    "robots.h": (0.01, 10.0, "m", "a feature height in mm or cm?"),
    "robots.h_hat0": (0.01, 10.0, "m", "a feature height in mm or cm?"),
    "obstacles.radii": (0.01, 100.0, "m", "a radius in mm or cm?"),
    "obstacles.centers": (-1e5, 1e5, "m", "a position in mm? the workspace is in metres"),
    "robots.leader0": (-1e5, 1e5, "m, m, rad", "a position in mm? the workspace is in metres"),
    "robots.follower0": (-1e5, 1e5, "m, m, rad", "a position in mm? the workspace is in metres"),
    "camera.a_m": (50.0, 20000.0, "px", "a focal length in mm or m? a_m = f / pixel pitch, in px"),
    "camera.a_n": (50.0, 20000.0, "px", "a focal length in mm or m? a_n = f / pixel pitch, in px"),
    "camera_model.a_m": (50.0, 20000.0, "px", "a focal length in mm or m? a_m = f / pixel pitch, in px"),
    "camera_model.a_n": (50.0, 20000.0, "px", "a focal length in mm or m? a_n = f / pixel pitch, in px"),
    "boundary.m_max": (8.0, 20000.0, "px", "an image size in mm or m? the FOV box (10) is in px"),
    "boundary.n_max": (8.0, 20000.0, "px", "an image size in mm or m? the FOV box (10) is in px"),
}
LEADER_T_CAP = 3600.0   # s: leader.t past max(sim.duration, this) is a schedule in ms


def plausible_range(field: str, duration: float) -> tuple:
    """(low, high, unit, hint) of a ``PLAUSIBLE`` field for a run of ``duration`` s."""
    lo, hi, unit, hint = PLAUSIBLE[field]
    if field == "leader.t":
        hi = max(float(duration), LEADER_T_CAP)
    return lo, hi, unit, hint


def override_hint(field: str) -> str:
    return (f"if you mean it, name the field in sim.implausible (TOML: [sim] implausible = [\"{field}\"]; "
            f"API: cfg.replace(implausible=(\"{field}\",)))")


def _set(obj, name, value):
    object.__setattr__(obj, name, value)


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Everything that changes the compiled program (design §3).

    Every field is type-checked (a boolean is ``True``/``False``, a number is an int or
    float, never a bool or a string) and range-checked eagerly; a bad value is a
    ValueError naming ``sim.<field>`` and the allowed range.

    The fields fall in three groups, each under its own heading below (and in design §3):
    the time grid and arithmetic (which instants are simulated, how the loop is integrated
    between them, in which dtype), the law and loop options (what the controller and the
    loop around it do), and the outputs (what a rollout keeps and reports). Only the first
    two change what is simulated; the outputs leave the trajectory as it is.

    Attributes: Time grid and arithmetic
      duration: simulated time T (s), > 0 and a whole number K of control periods (a
        duration such as 10.003 s at T_c = 0.01 s is refused, naming the nearest valid
        ones, instead of being rounded); the rollout has ``n_control`` = K control
        instants t_k = k * T_c, k = 0..K-1, and ends in the state at t = T (design §5).
      dt: RK4 step of both unicycles (s), >= DT_MIN = 1e-6.
      control_period: T_c (s), a whole multiple of dt, in CONTROL_PERIOD_RANGE
        [1e-4, 1] s (1 Hz to 10 kHz). With ``continuous`` it must equal dt.
      continuous: integrate the paper's continuous-time closed loop instead of sampling
        it: the controller and its ODEs (17), (37), (38) are evaluated at every RK4
        stage and the plant, beta, h_hat and vartheta_hat advance jointly by RK4 with
        step dt (design §5). Needs control_period = dt (events, metrics and the record
        then run at every RK4 step), delay = 0 and noise = false.
      dtype: "float64" (reproduction) or "float32" (speed).

    Attributes: Law and loop options
      selection: obstacle selection rule, "window" (default) or "strict" (0 < lambda < 1).
      line0: "line" (the paper's infinite Line 0) or "segment" (distances to the
        leader-follower segment; design §7).
      smooth_sig: eps of the optional smoothing of sig(x)^a (finite, >= 0; 0 = exact
        law, design §8).
      select_tau: tau (m) of the surrogate's soft obstacle selection (finite, >= 0;
        0 = the paper's hard argmin; > 0 needs selection = "window"; design §8).
        ``smooth_sig > 0`` or ``select_tau > 0`` is the differentiable surrogate
        (``is_surrogate``); ``exact_law()`` is the same config with both 0.
      straight_through: with select_tau > 0, the straight-through soft selection: the
        forward pass is the paper's hard selection, the backward pass the soft one's.
      noise: apply the scenario's sensor-noise standard deviations (needs a key).
      delay: control delay in whole control periods (0 <= . < K).
      training: the unfrozen training rollout of gradient tuning and falsification
        (design §8): an event is recorded (status, event_time) but
        the scenario keeps integrating; the law is made total (the barrier transform (32)
        continued linearly just inside its domain, the depth clamped in front of the
        camera, the obstacle distances of the T_j terms floored) and the smooth penalties
        see negative margins down to ``sim.TRAIN_PEN_FLOOR`` scales. Only a non-finite
        value stops a scenario. Never used for a reported number; sampled-data loop only.

    Attributes: Outputs
      record_every: keep a record every this many control instants (1 <= . <= K), or 0
        for a metrics-only rollout.
      checkpoint: rematerialise each record block in the backward pass, and each
        instant inside it (memory ~ T / record_every + record_every carries instead of ~ T
        instants' residuals).
      progress: print progress (instants done, rate) to stderr about once a second
        from inside the scan (for long single runs; host callback per block).
      event_time: also carry the differentiable time of a margin event (the zero
        crossing of the worst normalised margin inside its control period,
        ``Running.event_frac``); the tuning objective's failure term then has a gradient.
        The rollout itself is unchanged.
      margin_windows: also carry the minima of the five margins over this many equal time
        windows of the horizon (``Running.windows`` [..., W, 5]: window w holds the control
        instants k with floor(k W / K) = w; ``metrics.window_margins``), a time-local
        margin for the falsification search (``[search] objective = "windows"``); 0 (the
        default): not carried, the compiled program is unchanged. The rollout itself is
        unchanged.
      implausible: names of ``PLAUSIBLE`` fields (e.g. ``["leader.v"]``) whose plausibility
        range is not checked (a value outside it is otherwise a ValueError naming the
        field, its unit and the range: a value in the wrong unit). Does not change the rollout.

    The horizon is limited by the scan's int32 counters: the instants the scan runs
    (``padded_instants``) times the RK4 substeps must not exceed MAX_STEPS = 2**31 - 1
    (``i0 = k * S`` in ``sim.step``).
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
    select_tau: float = 0.0
    noise: bool = False
    delay: int = 0
    progress: bool = False
    continuous: bool = False
    training: bool = False
    straight_through: bool = False
    event_time: bool = False
    margin_windows: int = 0
    implausible: tuple = ()

    def __post_init__(self):
        self._normalise()
        self._check_options()
        self._check_time_grid()

    def _normalise(self):
        """Each field checked for its type and range, and normalised to its Python type."""
        # SimConfig is static (not a pytree), so eager checks here are safe. Values are
        # normalised to their Python type (np.float64 -> float, np.int64 -> int) so that a
        # config read from a file, built in code or replaced compares and hashes equal.
        if not _is_bool(self.control_period) and isinstance(self.control_period, (int, float)) \
                and self.control_period == 0:
            raise ValueError("sim.control_period must be > 0 (s), got 0; for the continuous-time loop "
                             "set sim.continuous = true with sim.control_period = sim.dt")
        for name in ("duration", "dt", "control_period"):
            _set(self, name, real(f"sim.{name}", getattr(self, name), lo=0.0, lo_open=True, unit="s"))
        _set(self, "smooth_sig", real("sim.smooth_sig", self.smooth_sig, lo=0.0))
        _set(self, "select_tau", real("sim.select_tau", self.select_tau, lo=0.0, unit="m"))
        for name in ("checkpoint", "noise", "progress", "continuous", "training", "straight_through",
                     "event_time"):
            _set(self, name, boolean(f"sim.{name}", getattr(self, name)))
        _set(self, "record_every", integer("sim.record_every", self.record_every, lo=0,
                                           what="control instants; 0 = metrics only"))
        _set(self, "delay", integer("sim.delay", self.delay, lo=0, what="control periods"))
        _set(self, "margin_windows", integer("sim.margin_windows", self.margin_windows, lo=0,
                                             what="time windows of the horizon; 0 = off"))
        imp = self.implausible
        if not isinstance(imp, (list, tuple)) or not all(isinstance(x, str) and x in PLAUSIBLE for x in imp):
            raise ValueError(f"sim.implausible must be a list of field names from {sorted(PLAUSIBLE)} "
                             f"(fields whose plausibility range is not checked), got {_short(imp)}")
        _set(self, "implausible", tuple(sorted(set(imp))))

    def _check_options(self):
        """The control-law options and the combinations they allow."""
        for name, allowed in (("selection", SELECTIONS), ("line0", LINE0), ("dtype", DTYPES)):
            v = getattr(self, name)
            if not isinstance(v, str) or v not in allowed:
                raise ValueError(f"sim.{name} must be one of {allowed}, got {_short(v)}")
        if self.select_tau > 0 and self.selection != "window":
            raise ValueError(f"sim.select_tau = {self.select_tau!r} m (soft selection) needs "
                             f'sim.selection = "window" (the "strict" rule switches f_j on with a jump); '
                             f"got selection = {self.selection!r}; or set select_tau = 0")
        if self.straight_through and self.select_tau <= 0:
            raise ValueError("sim.straight_through = true needs the soft selection's temperature "
                             "sim.select_tau > 0 (m) for its backward pass; got select_tau = 0")
        if self.training and self.continuous:
            raise ValueError("sim.training = true (the unfrozen training rollout) runs the sampled-data loop: "
                             "set sim.continuous = false")

    def _check_time_grid(self):
        """The time grid: the control period, dt, the horizon and what they allow."""
        lo, hi = CONTROL_PERIOD_RANGE
        if not lo <= self.control_period <= hi:
            raise ValueError(f"sim.control_period must lie in [{lo:g}, {hi:g}] s (1 Hz to 10 kHz), "
                             f"got {self.control_period!r}")
        if self.dt < DT_MIN:
            raise ValueError(f"sim.dt must be >= {DT_MIN:g} s, got {self.dt!r}")
        ratio = self.control_period / self.dt
        if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
            raise ValueError(
                f"sim.control_period must be a whole multiple (>= 1) of sim.dt; "
                f"got control_period={self.control_period!r}, dt={self.dt!r} (ratio {ratio:.6g})")
        K = self.duration / self.control_period
        if not K < MAX_STEPS:  # also catches an overflow to inf before round() sees it
            raise ValueError(f"sim.duration = {self.duration!r} s is {K:.3g} control periods of "
                             f"{self.control_period:g} s, more than the int32 step counter allows "
                             f"({MAX_STEPS}); shorten sim.duration")
        K = self.n_control
        if K < 1:
            raise ValueError(f"sim.duration must hold at least one control period "
                             f"({self.control_period} s), got {self.duration!r}")
        whole = round(self.duration / self.control_period)
        if abs(self.duration / self.control_period - whole) > 1e-9 * max(1.0, whole):
            q = self.duration / self.control_period
            near = [f"{k * self.control_period:.12g}" for k in (math.floor(q), math.ceil(q)) if k >= 1]
            raise ValueError(f"sim.duration = {self.duration!r} s is not a whole number of control periods "
                             f"(sim.control_period = {self.control_period:g} s; {q:.6g} periods): use "
                             f"{' or '.join(near)} s")
        if self.continuous:
            if self.substeps != 1:
                raise ValueError(f"sim.continuous = true integrates the closed loop by RK4 steps of sim.dt and "
                                 f"checks events at every one: set sim.control_period = sim.dt; got "
                                 f"control_period={self.control_period!r}, dt={self.dt!r}")
            for name in ("delay", "noise"):
                if getattr(self, name):
                    raise ValueError(f"sim.{name} is not available with sim.continuous = true (the continuous-time "
                                     f"law has no sampling to delay or noisy samples); set sim.{name} = "
                                     f"{0 if name == 'delay' else 'false'} or sim.continuous = false")
        if self.record_every > K:
            raise ValueError(f"sim.record_every = {self.record_every} exceeds the number of control "
                             f"instants K = {K} (duration / control_period); use 1 <= record_every <= {K}, "
                             f"or 0 for metrics only")
        if self.margin_windows > K:
            raise ValueError(f"sim.margin_windows = {self.margin_windows} exceeds the number of control "
                             f"instants K = {K} (duration / control_period); use 0 <= margin_windows <= {K}")
        if self.delay >= K:
            raise ValueError(f"sim.delay = {self.delay} control periods must be < the number of control "
                             f"instants K = {K} (no control would ever be applied)")
        steps = self.padded_instants * self.substeps
        if steps > MAX_STEPS:
            raise ValueError(
                f"the rollout would take {steps:.4g} RK4 steps ({self.padded_instants} control instants "
                f"x {self.substeps} substeps of sim.dt), more than the int32 step counter allows "
                f"({MAX_STEPS}); shorten sim.duration or raise sim.dt (a divisor of control_period)")

    @property
    def is_surrogate(self) -> bool:
        """True if the differentiable surrogate is on (smooth_sig > 0, select_tau > 0 or training)."""
        return self.smooth_sig > 0 or self.select_tau > 0 or self.training or self.event_time

    def exact_law(self) -> "SimConfig":
        """This config with the surrogate off (smooth_sig = select_tau = 0, no training
        mode, no straight-through selection): the paper's law."""
        return dataclasses.replace(self, smooth_sig=0.0, select_tau=0.0, training=False, straight_through=False,
                                   event_time=False)

    @property
    def padded_instants(self) -> int:
        """Control instants the scan runs: K rounded up to whole blocks of ``sim.block_size``
        (record_every, or min(100, K) metrics-only); those beyond K are frozen no-ops."""
        B = self.record_every if self.record_every > 0 else min(100, self.n_control)
        return -(-self.n_control // B) * B

    @property
    def substeps(self) -> int:
        """RK4 steps per control period, S = T_c / dt."""
        return int(round(self.control_period / self.dt))

    @property
    def n_control(self) -> int:
        """Number of control instants K = duration / T_c (a whole number, checked)."""
        return int(round(self.duration / self.control_period))

    def replace(self, **kw) -> "SimConfig":
        return dataclasses.replace(self, **kw)
