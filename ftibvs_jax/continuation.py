"""Continuation: anneal the differentiable surrogate of the law over the iterations of a
search (gain tuning, falsification), and keep the exact law (``SimConfig.exact_law``) for
everything reported. A model module (pure, no files) that tuning and falsify both use.

The surrogate is the exact law's ``SimConfig`` with some fields overridden (a config's
``[surrogate]`` table): ``smooth_sig`` (eps of the smoothed sig(x)^a, design §8),
``line0 = "segment"``, and whatever smoothing fields the core's ``SimConfig`` has (the soft
obstacle selection's temperature, the barrier penalties). A field is either a constant
(``line0 = "segment"``) or annealed, ``{ start = .., end = .. }``: over the N iterations of
the run the value moves from start to end in ``stages`` equal steps (``[continuation]``)::

    stage(k)   = min(stages - 1, floor(k * stages / N))            k = 0 .. N-1
    geometric: v(s) = start * (end / start) ** (s / (stages - 1))  (start, end > 0)
    linear:    v(s) = start + (end - start) * s / (stages - 1)

(one stage: v = start). Stages, not a value per iteration: every ``SimConfig`` field is
static, so each distinct value is one compiled program; a few stages bound the compiles.
The schedule is a pure function of (k, N), so a resumed run (same N, stored in its
checkpoint) continues on the same schedule.

Fields that change what is simulated (horizon, step, period, dtype, noise, delay, output)
cannot be overridden: the surrogate runs the same scenarios as the exact law.
"""
from __future__ import annotations

import dataclasses

from .checks import number
from .config import SimConfig

SCHEDULES = ("geometric", "linear")
CONT_KEYS = {"stages", "schedule"}
# SimConfig fields the surrogate may not change (the same rollouts, the same outputs)
FIXED_FIELDS = ("duration", "dt", "control_period", "dtype", "record_every", "checkpoint", "noise",
                "delay", "progress", "continuous")


def surrogate_fields() -> tuple:
    """The SimConfig fields a ``[surrogate]`` table may set (all but ``FIXED_FIELDS``)."""
    return tuple(f.name for f in dataclasses.fields(SimConfig) if f.name not in FIXED_FIELDS)


@dataclasses.dataclass(frozen=True)
class Continuation:
    """A surrogate schedule (static, hashable).

    fixed: ((field, value), ...) constant overrides; anneal: ((field, start, end), ...);
    stages: number of distinct values of the annealed fields (>= 1); schedule: "geometric"
    or "linear". ``enabled`` is False for an empty surrogate (the search runs the exact law).
    """
    fixed: tuple = ()
    anneal: tuple = ()
    stages: int = 1
    schedule: str = "geometric"

    @property
    def enabled(self) -> bool:
        return bool(self.fixed or self.anneal)

    def stage_of(self, k: int, n: int) -> int:
        """The stage of iteration k of n (0-based)."""
        if n <= 0:
            return 0
        return min(self.stages - 1, max(0, int(k) * self.stages // int(n)))

    def values(self, stage: int) -> dict:
        """{field: value} of every overridden field at ``stage``."""
        out = dict(self.fixed)
        for name, a, b in self.anneal:
            f = 0.0 if self.stages == 1 else stage / (self.stages - 1)
            out[name] = a * (b / a) ** f if self.schedule == "geometric" else a + (b - a) * f
        return out

    def is_exact(self, exact: SimConfig) -> bool:
        """True when no stage changes ``exact`` (e.g. ``smooth_sig = 0``): the search runs the exact law."""
        return all(self.config(exact, s) == exact for s in range(self.stages))

    def config(self, exact: SimConfig, stage: int) -> SimConfig:
        """The surrogate SimConfig of ``stage`` (the exact config when disabled)."""
        return exact.replace(**self.values(stage)) if self.enabled else exact

    def describe(self) -> str:
        if not self.enabled:
            return "exact law"
        parts = [f"{k} = {v!r}" for k, v in self.fixed]
        parts += [f"{k}: {a:g} -> {b:g}" for k, a, b in self.anneal]
        return ", ".join(parts) + (f" ({self.schedule}, {self.stages} stages)" if self.anneal else "")


def make_continuation(surrogate: dict | None, continuation: dict | None = None,
                      exact: SimConfig | None = None, where: str = "") -> Continuation:
    """Check and build a Continuation from the ``[surrogate]`` and ``[continuation]`` tables.

    Raises ValueError naming the key: an unknown or fixed SimConfig field, a start/end that
    is not a number (or not > 0 for the geometric schedule), a value SimConfig rejects, an
    unknown [continuation] key, stages < 1, an unknown schedule.
    """
    p = f"{where}." if where else ""
    s = dict(surrogate or {})
    c = dict(continuation or {})
    if not isinstance(surrogate or {}, dict):
        raise ValueError(f"[{p}surrogate] must be a table")
    if not isinstance(continuation or {}, dict):
        raise ValueError(f"[{p}continuation] must be a table")
    bad = set(c) - CONT_KEYS
    if bad:
        raise ValueError(f"unknown key(s) {sorted(bad)} in [{p}continuation]; allowed: {sorted(CONT_KEYS)}")
    stages = c.get("stages", 1)
    if isinstance(stages, bool) or not isinstance(stages, int) or stages < 1:
        raise ValueError(f"{p}continuation.stages must be an integer >= 1, got {stages!r}")
    schedule = c.get("schedule", "geometric")
    if schedule not in SCHEDULES:
        raise ValueError(f"{p}continuation.schedule must be one of {SCHEDULES}, got {schedule!r}")
    allowed = surrogate_fields()
    fixed, anneal = [], []
    for k, v in s.items():
        if k not in allowed:
            why = "it changes the simulated rollouts" if k in FIXED_FIELDS else "not a SimConfig field"
            raise ValueError(f"{p}surrogate.{k} cannot be set ({why}); allowed: {list(allowed)}")
        if isinstance(v, dict):
            extra = set(v) - {"start", "end"}
            if extra or not {"start", "end"} <= set(v):
                raise ValueError(f"{p}surrogate.{k} must be a value or {{ start = .., end = .. }}, got {v!r}")
            a, b = (float(number(f"{p}surrogate.{k}.{e}", v[e])) for e in ("start", "end"))
            if schedule == "geometric" and not (a > 0 and b > 0):
                raise ValueError(f"{p}surrogate.{k}: a geometric schedule needs start > 0 and end > 0, "
                                 f"got start = {a!r}, end = {b!r}")
            anneal.append((k, a, b))
        else:
            fixed.append((k, v))
    cont = Continuation(tuple(fixed), tuple(anneal), int(stages), schedule)
    base = exact or SimConfig(duration=1.0, dt=0.01, control_period=0.01)
    for st in {0, cont.stages - 1}:
        try:
            cont.config(base, st)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"[{p}surrogate]: {exc}") from None
    return cont
