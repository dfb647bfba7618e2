"""The obstacle terms (18)-(28) of a boundary design: delta_*, kappa_p, k1, k2 and Line 0,
scaled from Sec. IV's Case II for another camera, follower radius and leader speed
(``design_obstacles``; docs/design.md §7, "Scaling the obstacle terms"). The ``[boundary]``
table itself is derived by ``ftibvs_jax.design``, which re-exports these names; Assumption 3
at t = 0 is ``ftibvs_jax.design_check``.

Pure Python (no jit, no tracing); the result is a frozen ``ObstacleDesign``.
"""
from __future__ import annotations

import dataclasses
import math

from .checks import number

# Activation widths of (24)-(26): not derived (Remark 5: set by the LiDAR's range);
# the defaults are Sec. IV's (the [boundary] table's defaults, ftibvs_jax.design).
DELTA_DEFAULTS = {"delta11": 1.8, "delta12": 0.2, "delta21": 1.0, "delta22": 0.2, "delta_d": 5.0}

# Sec. IV, Case II: the inputs the rules are anchored to, and the values they reproduce.
CASE2_INPUTS = dict(a_m=376.1587, a_n=376.1587, m0=320.0, n0=240.0, m_d=480.0, n_d=200.0, h=0.3, r_f=0.8,
                    speed=1.0, control_period=0.01)
CASE2_OBSTACLE_TERMS = dict(delta11=1.8, delta12=0.2, delta21=1.0, delta22=0.2, delta_d=5.0,
                            kappa_p=2.0, k1=40.0, k2=0.1)
OBSTACLE_GAIN_KEYS = ("kappa_p", "k1", "k2")
RAMP_MIN_PERIODS = 10      # every activation ramp spans at least this many control periods
# The success rates behind line0 = "segment" for user scenarios (docs/design.md §7.11):
# sweeps/specs/case2_obstacle_fields.toml with n = 200 and line0 = "line" / "segment" (float32;
# seeds 2 and 3 at 40 s with along = [5, 38]; seed 2 at its own 100 s).
LINE0_MEASURED = ("measured on 200 random Case II obstacle fields: ok 48.5 % with 'line' vs 66.0 % with 'segment' "
                  "(40 s), 55.0 vs 72.0 % (another seed), 49.0 vs 60.5 % (100 s)")


def _sig(x: float, digits: int = 4) -> float:
    """``x`` rounded to ``digits`` significant digits (the proposals are design values,
    not measurements; Case II's inputs give Case II's round numbers back exactly)."""
    return float(f"{x:.{digits - 1}e}")


def _geometry(a_m, a_n, m0, n0, m_d, n_d, h):
    x = a_n * h / (n0 - n_d)
    return x, (m0 - m_d) * x / a_m


@dataclasses.dataclass(frozen=True)
class ObstacleDesign:
    """Proposed parameters of the obstacle terms (18)-(28) and Line 0, with the reasons.

    Attributes:
      values: delta11, delta12, delta21, delta22, delta_d ([boundary]); kappa_p, k1, k2
        ([gains]); line0 ([sim]).
      reasons: one line per parameter: the value, the rule and the numbers it came from.
      d_lf: the desired leader-follower distance (m) the lambda-widths are measured in.
    """
    values: dict
    reasons: tuple
    d_lf: float

    @property
    def boundary(self) -> dict:
        """The activation widths, keys of the ``[boundary]`` table."""
        return {k: self.values[k] for k in DELTA_DEFAULTS}

    @property
    def gains(self) -> dict:
        """kappa_p, k1, k2, keys of the ``[gains]`` table."""
        return {k: self.values[k] for k in OBSTACLE_GAIN_KEYS}

    def report(self) -> str:
        return "\n".join(["obstacle terms (18)-(28), proposed (scaled from Sec. IV Case II):"]
                         + [f"  {r}" for r in self.reasons])


def design_obstacles(*, a_m, a_n, m0, n0, m_d, n_d, h, r_f, speed, control_period=0.01,
                     line0="segment") -> ObstacleDesign:
    """Propose delta11, delta12, delta21, delta22, delta_d, kappa_p, k1, k2 and line0 for
    a camera, a follower radius and a leader speed, by keeping what Case II's values mean
    physically (docs/design.md §7, "Scaling the obstacle terms"):

    * lambda of Line 0 is a fraction of the leader-follower distance d_lf (here the
      desired one, sqrt(x_pf^2 + y_pf^2) at the desired pixel). The ramp-in widths
      delta11, delta21 (f_j rises from lambda = -delta_j1, ahead of the leader) keep Case
      II's look-ahead *time* delta_j1 d_lf / v_l (5.519 s and 3.066 s); the ramp-out
      widths delta12, delta22 (behind the follower) keep Case II's ramp-out *distance* in
      follower radii, delta_j2 d_lf / r_f = 0.7665. Every ramp spans at least
      ``RAMP_MIN_PERIODS`` control periods of the leader's travel.
    * delta_d acts on f1 - f2 in [-1, 1]: dimensionless, Case II's 5 is kept.
    * kappa_p (1/m) multiplies the overlap rho (m): kappa_p r_f = 1.6 is kept.
    * k1 (px m^2/s): at the edge of full activation (f_j = 1, rho_j = 0, d_j = r_f,
      r_j = d_lf) the term k1/(d_j r_j) turns the leader's bearing at k1/(a_m r_f d_lf)
      rad/s, a lateral drift at the leader of k1/(a_m r_f) m/s: kept at Case II's
      0.1329 v_l.
    * k2 (px/s): between two obstacles ((1 - f12)(f1 + f2) = 2) the tube's n-edges move
      at 2 k2 px/s, an approach at 2 k2 x_pf^2/(a_n h) m/s: kept at Case II's 1.411 % of v_l.
    * line0: "segment" for user scenarios (measured, ``LINE0_MEASURED``); the paper's
      scenarios keep "line".

    Args:
      a_m, a_n, m0, n0: intrinsics (px); m_d, n_d: desired pixel (px), n_d < n0.
      h: feature height (m); r_f: follower safe radius (m).
      speed: the leader's top speed v_l (m/s, > 0); control_period: T_c (s).
      line0: "segment" (default) or "line".

    Returns:
      ObstacleDesign. Case II's inputs (``CASE2_INPUTS``) give ``CASE2_OBSTACLE_TERMS``
      exactly (tested).
    """
    pos = lambda k, v: float(number(k, v, lo=0, strict=True))
    a_m, a_n, h, r_f = (pos(k, v) for k, v in (("a_m", a_m), ("a_n", a_n), ("h", h), ("r_f", r_f)))
    m0, n0, m_d, n_d = (float(number(k, v)) for k, v in (("m0", m0), ("n0", n0), ("m_d", m_d), ("n_d", n_d)))
    v = float(number("speed (the leader's top speed v_l)", speed, lo=0, strict=True, unit="m/s"))
    tc = float(number("control_period", control_period, lo=0, strict=True, unit="s"))
    if line0 not in ("line", "segment"):
        raise ValueError(f"line0 must be 'line' or 'segment', got {line0!r}")
    if not n_d < n0:
        raise ValueError(f"n_d must be < n0 = {n0:g} px (the feature at a finite distance ahead), got {n_d:g}")
    x, y = _geometry(a_m, a_n, m0, n0, m_d, n_d, h)
    d = math.hypot(x, y)
    vals, why = {}, []
    _ramp_widths(vals, why, v=v, d=d, r_f=r_f, floor=RAMP_MIN_PERIODS * v * tc / d)
    _gain_terms(vals, why, a_m=a_m, a_n=a_n, h=h, r_f=r_f, v=v, x=x)
    vals["line0"] = line0
    why.append(f"line0 = \"{line0}\": " + (
        "distances to the leader-follower segment, so an obstacle ahead of the leader on the far side is not "
        "selected with a tiny d_j (design §7.11); " + LINE0_MEASURED if line0 == "segment" else
        "the paper's infinite Line 0 (design §7.11; 'segment' is measured better: " + LINE0_MEASURED + ")"))
    return ObstacleDesign(values=vals, reasons=tuple(why), d_lf=d)


def _case2():
    """(d_lf (m), x_pf (m), v_l (m/s), r_f (m)) of Case II's inputs, the anchor of every rule."""
    ref = CASE2_INPUTS
    xr, yr = _geometry(*(ref[k] for k in ("a_m", "a_n", "m0", "n0", "m_d", "n_d", "h")))
    return math.hypot(xr, yr), xr, ref["speed"], ref["r_f"]


def _ramp_widths(vals: dict, why: list, *, v, d, r_f, floor) -> None:
    """delta11, delta21 (Case II's look-ahead time), delta12, delta22 (Case II's ramp-out
    distance in follower radii), each at least ``floor`` (RAMP_MIN_PERIODS control periods),
    then delta_d (kept): into ``vals`` with their reasons appended to ``why``."""
    dr, _, vr, rr = _case2()
    P = CASE2_OBSTACLE_TERMS
    fl = lambda val: (max(val, floor), val < floor)
    for k, side in (("delta11", "left"), ("delta21", "right")):
        T = P[k] * dr / vr                                     # s, Case II's look-ahead time
        val, low = fl(_sig(T * v / d))
        vals[k] = _sig(val)
        why.append(f"{k} = {vals[k]:g}: f ramps in from lambda = -{k} ({side} obstacle, (24)-(25)), "
                   f"{k}*d_lf/v_l = Case II's look-ahead {T:.4g} s; {T:.4g} s x v_l {v:g} m/s / d_lf {d:.4g} m"
                   + (f"; raised to {RAMP_MIN_PERIODS} control periods ({floor:.4g})" if low else ""))
    for k in ("delta12", "delta22"):
        c = P[k] * dr / rr                                     # ramp-out distance in follower radii
        val, low = fl(_sig(c * r_f / d))
        vals[k] = _sig(val)
        why.append(f"{k} = {vals[k]:g}: f ramps out until {k}*d_lf behind the follower = Case II's "
                   f"{c:.4g} r_f; {c:.4g} x r_f {r_f:g} m / d_lf {d:.4g} m"
                   + (f"; raised to {RAMP_MIN_PERIODS} control periods ({floor:.4g})" if low else ""))
    vals["delta_d"] = P["delta_d"]
    why.append(f"delta_d = {vals['delta_d']:g}: (26) acts on f1 - f2 in [-1, 1], no unit to scale: Case II's value "
               f"(with delta_d > 1, (1 - f12) is partly active beside one obstacle, design §7.8)")


def _gain_terms(vals: dict, why: list, *, a_m, a_n, h, r_f, v, x) -> None:
    """kappa_p (kappa_p r_f kept), k1 (the leader's sideways drift in v_l kept) and k2 (the
    n-tube's approach in v_l kept) into ``vals``, with their reasons appended to ``why``."""
    _, xr, vr, rr = _case2()
    ref, P = CASE2_INPUTS, CASE2_OBSTACLE_TERMS
    kp = P["kappa_p"] * rr
    vals["kappa_p"] = _sig(kp / r_f)
    why.append(f"kappa_p = {vals['kappa_p']:g} 1/m: exp(kappa_p rho) with rho in m, kappa_p*r_f = Case II's {kp:.4g}; "
               f"{kp:.4g} / r_f {r_f:g} m")
    c1 = P["k1"] / (ref["a_m"] * rr * vr)
    vals["k1"] = _sig(c1 * a_m * r_f * v)
    why.append(f"k1 = {vals['k1']:g} px m^2/s: at f = 1, rho = 0, d_j = r_f, r_j = d_lf the term k1/(d_j r_j) drifts "
               f"the leader sideways at k1/(a_m r_f) = Case II's {c1:.4g} v_l; {c1:.4g} x a_m {a_m:g} px x r_f {r_f:g} m "
               f"x v_l {v:g} m/s")
    c2 = 2 * P["k2"] * xr ** 2 / (ref["a_n"] * ref["h"] * vr)
    vals["k2"] = _sig(c2 * v * a_n * h / (2 * x * x))
    why.append(f"k2 = {vals['k2']:g} px/s: between two obstacles the n-tube moves at 2 k2 px/s, an approach at "
               f"2 k2 x_pf^2/(a_n h) = Case II's {100 * c2:.4g} % of v_l; {c2:.4g} x v_l {v:g} m/s x a_n {a_n:g} px "
               f"x h {h:g} m / (2 x_pf^2), x_pf {x:.4g} m")
