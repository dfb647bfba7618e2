"""Boundary design: eq. (31) the other way round, from a camera and two robots to the
``[boundary]`` table of a scenario file (the command ``ftibvs design``: ``design_cli``).

Given the intrinsics (a_m, a_n, m0, n0) and the image size, the safe radii r_l, r_f,
the feature height h, the desired pixel (m_d, n_d), beta_inf_m, beta_inf_n and epsilon,
``design_boundary`` derives

* the constraint box (10): m_min <= m <= m_max, n_ <= n <= n_max, with the
  collision bound of Sec. II-D, n_ >= n0 - a_n h / (r_l + r_f) (for h > 0 the
  feature's row is n = n0 - a_n h / x_pf, so x_pf >= r_l + r_f, and hence
  d_lf >= r_l + r_f (4), holds whenever n >= that bound);
* the top of the box: for h > 0 the feature is always above the optical axis,
  n < n0, so the usable box ends at n_max = min(image height, n0);
* beta(0), the widest tube that satisfies (29)-(30):
  (m_min - m_d, m_max - m_d, n_ - n_d, n_max - n_d);
* the bounds of (31) (lower bounds as positive numbers, design §7)
  and the admissible interval [-lower - eps, upper + eps] of each beta_*;
* Assumption 3 at t = 0 for given initial poses (and obstacles): feature in front
  of the camera, pixel in the box (10), e(0) inside beta(0) (14), no collision, no
  occlusion.

Pure NumPy (no jit, no tracing); the result is a frozen ``BoundaryDesign`` whose
``table`` is the ``[boundary]`` table and ``toml()`` its text. Two parts live in their own
modules and are re-exported here: the Assumption 3 check (``ftibvs_jax.design_check``) and
the proposals for the obstacle terms (18)-(28), scaled from Case II
(``ftibvs_jax.design_obstacles``: ``design_obstacles``, ``DELTA_DEFAULTS``).

**The paper's two parameter sets** (tested in tests/test_design.py):

* Sec. IV (Cases I, II; 640x480, a_m = a_n = 376.1587, (m0, n0) = (320, 240),
  r_l = r_f = 0.8 m, h = 0.3 m, (m_d, n_d) = (480, 200), beta_inf = (15, 3),
  eps = 2). The derived collision bound is 169.4702 px, exactly the n-bound printed
  in Sec. IV's box (10), "169.4702 <= n <= 480". But the (31) bounds printed there
  (23, 32, 17, 38 for the n-functions) and beta(0) = (-25, 40) follow only from an
  *effective* box 175 <= n <= 240: the top 240 is n0 (the derived n_max; 480 is
  the image height, which the feature never reaches for h > 0), while 175 is a
  choice above the collision bound that the paper does not explain. Pass
  ``n_min=175`` to reproduce ``case1.toml`` / ``case2.toml``; the default
  (n_ = the collision bound) gives a slightly wider n tube.
* Sec. V (the experiment; same camera, r_l = 0.3, r_f = 0.4, h = 0.205,
  (m_d, n_d) = (160, 160), beta_inf = (15, 10), eps = 3, box 20 <= m <= 460). The
  m box is the authors' choice (not the image's 0..640): pass it. The text says
  "n_ = 115" and then "120 <= n <= 240"; its (31) bounds (37, 57, 17, 77) follow
  from 120, which is *below* its own collision bound 240 - 376.1587 * 0.205 / 0.7
  = 129.84 px, so the box no longer implies d_lf >= r_l + r_f (the simulator checks
  d_lf directly, event ``collision_leader``). By default such an n_min is refused;
  ``allow_below_collision=True`` reproduces ``experiment.toml`` and records a note.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from .checks import number
# re-exported: the obstacle terms and the Assumption 3 check are parts of the design
from .design_check import check_assumption3
from .design_obstacles import (CASE2_INPUTS, CASE2_OBSTACLE_TERMS, DELTA_DEFAULTS, LINE0_MEASURED,
                               OBSTACLE_GAIN_KEYS, RAMP_MIN_PERIODS, ObstacleDesign, design_obstacles)

BOUNDARY_KEYS = ("m_d", "n_d", "m_min", "m_max", "n_min", "n_max", "beta0", "beta_inf_m", "beta_inf_n",
                 "epsilon", "delta11", "delta12", "delta21", "delta22", "delta_d")
BETA_NAMES = ("beta_mL", "beta_mH", "beta_nL", "beta_nH")
__all__ = ["BETA_NAMES", "BOUNDARY_KEYS", "BoundaryDesign", "design_boundary", "desired_pixel", "apply_to_scenario",
           "check_assumption3", "DELTA_DEFAULTS", "CASE2_INPUTS", "CASE2_OBSTACLE_TERMS", "LINE0_MEASURED",
           "OBSTACLE_GAIN_KEYS", "RAMP_MIN_PERIODS", "ObstacleDesign", "design_obstacles"]


@dataclasses.dataclass(frozen=True)
class BoundaryDesign:
    """A derived boundary design (all pixels unless stated).

    Attributes:
      table: the ``[boundary]`` table (keys of ``params.Boundary``; beta0 a [4] list).
      n_collision: n0 - a_n h / (r_l + r_f), the collision bound of (10) (px).
      n_image_max: the image's last row (the image height) (px).
      lower, upper: [4] bounds of (31) for (beta_mL, beta_mH, beta_nL, beta_nH),
        lower bounds as positive numbers.
      intervals: [4] admissible (low, high) = (-lower - eps, upper + eps) of each beta_*.
      desired_relative: (x_pf, y_pf) (m) of the leader's feature in the follower frame
        (5) at the desired pixel: where the follower is asked to keep the leader.
      x_pf_range: (min, max) distance ahead (m) for which n lies in [n_min, n_max].
      assumption3: None, or a dict with the initial pixel, error, d_lf and
        ``failures`` (a list of messages, empty when Assumption 3 holds).
      notes: warnings about choices that leave the paper's guarantees (e.g. n_min
        below the collision bound).
    """
    table: dict
    n_collision: float
    n_image_max: float
    lower: tuple
    upper: tuple
    intervals: tuple
    desired_relative: tuple
    x_pf_range: tuple
    assumption3: dict | None
    notes: tuple

    @property
    def ok(self) -> bool:
        """True when Assumption 3 was checked and holds (or was not asked for)."""
        return self.assumption3 is None or not self.assumption3["failures"]

    def toml(self) -> str:
        """The ``[boundary]`` table as TOML text (what ``ftibvs design`` writes)."""
        lines = ["[boundary]"]
        for k in BOUNDARY_KEYS:
            lines.append(f"{k} = {_fmt(self.table[k])}")
        return "\n".join(lines) + "\n"

    def report(self) -> str:
        """A human-readable account: box, collision bound, beta(0), (31), Assumption 3."""
        t = self.table
        f = lambda x: f"{x:.6g}"
        out = [f"box (10): {f(t['m_min'])} <= m <= {f(t['m_max'])}, {f(t['n_min'])} <= n <= {f(t['n_max'])} px",
               f"collision bound: n >= n0 - a_n h / (r_l + r_f) = {self.n_collision:.4f} px",
               f"desired pixel ({f(t['m_d'])}, {f(t['n_d'])}) = feature at x_pf = {self.desired_relative[0]:.4g} m "
               f"ahead and y_pf = {self.desired_relative[1]:.4g} m to the side (+ = left), eq. (5)",
               f"n in the box <=> x_pf >= {self.x_pf_range[0]:.4g} m" + (
                   "" if math.isinf(self.x_pf_range[1]) else f" and x_pf <= {self.x_pf_range[1]:.4g} m"),
               "beta(0) = (" + ", ".join(f(b) for b in t["beta0"]) + ")",
               "(31):"]
        for nm, lo, hi, (a, b) in zip(BETA_NAMES, self.lower, self.upper, self.intervals):
            out.append(f"  {nm}: lower {f(lo)}, upper {f(hi)}; admissible [{f(a)}, {f(b)}]")
        if self.assumption3 is not None:
            a = self.assumption3
            out.append(f"t = 0: pixel ({a['pixel'][0]:.4f}, {a['pixel'][1]:.4f}), error ({a['error'][0]:.4f}, "
                       f"{a['error'][1]:.4f}), d_lf = {a['d_lf']:.4f} m")
            out.append("Assumption 3: holds" if not a["failures"] else
                       "Assumption 3: FAILS\n" + "\n".join(f"  - {m}" for m in a["failures"]))
        out += [f"note: {n}" for n in self.notes]
        return "\n".join(out)


def _fmt(v) -> str:
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return repr(float(v))


def _num(name, v, positive=False):
    return float(number(name, v, lo=0 if positive else None, strict=positive))


def _pose(name, v):
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be [x (m), y (m), theta (rad)], 3 finite numbers, got {v!r}")
    return a


def design_boundary(*, a_m, a_n, m0, n0, width, height, r_l, r_f, h, m_d, n_d, beta_inf_m, beta_inf_n,
                    epsilon, m_min=None, m_max=None, n_min=None, n_max=None, beta0=None,
                    allow_below_collision=False, leader0=None, follower0=None, obstacles=None,
                    **deltas) -> BoundaryDesign:
    """Derive the FOV box (10), beta(0) and the intervals of (31); check Assumption 3.

    Args:
      a_m, a_n: focal scalings of (6) (px); m0, n0: principal point (px).
      width, height: image size (px); the pixel box is [0, width] x [0, height].
      r_l, r_f: safe radii (m) of (4); h: feature height above the optical centre (m, > 0).
      m_d, n_d: desired pixel (px), strictly inside the box.
      beta_inf_m, beta_inf_n: steady-state half-widths of the tube (px) of (18)-(21).
      epsilon: projection margin of (22) (px).
      m_min, m_max: the m box (default 0, width).
      n_min: the lower n-bound n_ (default max(0, collision bound)); a value below the
        collision bound raises unless ``allow_below_collision``.
      n_max: the upper n-bound (default min(height, n0)); at most n0 (the feature
        never goes below the horizon row for h > 0).
      beta0: [4] initial boundaries (default the box corners, (29)-(30)); each must lie
        in its admissible interval of (31) and beta_L(0) < 0 < beta_H(0).
      allow_below_collision: accept n_min below the collision bound (Sec. V does).
      leader0, follower0: [3] initial poses (x, y m, theta rad); when both are given
        Assumption 3 is checked at t = 0 with the model (5)-(7).
      obstacles: optional (centers [N, 2] m, radii [N] m) for the obstacle parts of
        Assumption 3 (r_jf > r_f, leader clearance > r_l, d_j > 0 for 0 < lambda_j < 1).
      **deltas: delta11, delta12, delta21, delta22, delta_d of (24)-(26), copied into
        the table (default Sec. IV's values, ``DELTA_DEFAULTS``).

    Returns:
      BoundaryDesign (``.table``, ``.toml()``, ``.report()``, ``.ok``).

    Raises:
      ValueError: naming the argument and its allowed range when no valid design
        exists (desired pixel outside the box, tube wider than the box, beta0 outside
        (31), ...). A failing Assumption 3 does not raise: it is listed in
        ``assumption3["failures"]``.
    """
    v = _scalars(a_m=a_m, a_n=a_n, m0=m0, n0=n0, width=width, height=height, r_l=r_l, r_f=r_f, h=h, m_d=m_d,
                 n_d=n_d, beta_inf_m=beta_inf_m, beta_inf_n=beta_inf_n, epsilon=epsilon, deltas=deltas)
    notes = []
    box, n_coll = _box(v, m_min, m_max, n_min, n_max, allow_below_collision, notes)
    _check_tube(v, box)
    lower, upper, intervals = _bounds31(v, box)
    beta0 = _beta0(beta0, v, box, intervals)
    a_m, a_n, m0, n0, h, m_d, n_d = (v[k] for k in ("a_m", "a_n", "m0", "n0", "h", "m_d", "n_d"))
    x_d = a_n * h / (n0 - n_d) if n_d < n0 else math.inf
    y_d = (m0 - m_d) * x_d / a_m
    x_lo = a_n * h / (n0 - box["n_min"])
    x_hi = a_n * h / (n0 - box["n_max"]) if box["n_max"] < n0 else math.inf
    table = {"m_d": m_d, "n_d": n_d, **box, "beta0": list(beta0), "beta_inf_m": v["beta_inf_m"],
             "beta_inf_n": v["beta_inf_n"], "epsilon": v["epsilon"], **v["deltas"]}
    a3 = None
    if (leader0 is None) != (follower0 is None):
        raise ValueError("give both leader0 and follower0 (or neither) to check Assumption 3")
    if leader0 is not None:
        a3 = check_assumption3(_pose("leader0", leader0), _pose("follower0", follower0), table,
                               **{k: v[k] for k in ("a_m", "a_n", "m0", "n0", "r_l", "r_f", "h")}, obstacles=obstacles)
    return BoundaryDesign(table=table, n_collision=n_coll, n_image_max=v["height"], lower=lower, upper=upper,
                          intervals=intervals, desired_relative=(x_d, y_d), x_pf_range=(x_lo, x_hi),
                          assumption3=a3, notes=tuple(notes))


def _scalars(*, deltas: dict, **kw) -> dict:
    """The numbers of ``design_boundary``, checked (ValueError naming the argument), with
    ``deltas`` (the activation widths, default ``DELTA_DEFAULTS``) as a dict."""
    positive = ("a_m", "a_n", "width", "height", "r_l", "r_f", "h", "beta_inf_m", "beta_inf_n", "epsilon")
    v = {k: _num(k, kw[k], k in positive) for k in ("a_m", "a_n", "m0", "n0", "width", "height", "r_l", "r_f", "h",
                                                     "m_d", "n_d", "beta_inf_m", "beta_inf_n", "epsilon")}
    bad = set(deltas) - set(DELTA_DEFAULTS)
    if bad:
        raise ValueError(f"unknown argument(s) {sorted(bad)}; the activation widths are {sorted(DELTA_DEFAULTS)}")
    v["deltas"] = {k: _num(k, deltas.get(k, d), True) for k, d in DELTA_DEFAULTS.items()}
    n0, m0, width, height = v["n0"], v["m0"], v["width"], v["height"]
    if not 0 < n0 < height:
        raise ValueError(f"n0 must lie inside the image (0, height) = (0, {height:g}) px, got {n0:g}")
    if not 0 < m0 < width:
        raise ValueError(f"m0 must lie inside the image (0, width) = (0, {width:g}) px, got {m0:g}")
    return v


def _box(v: dict, m_min, m_max, n_min, n_max, allow_below_collision: bool, notes: list) -> tuple[dict, float]:
    """({m_min, m_max, n_min, n_max} of the box (10), the collision bound (px)); a note is
    appended to ``notes`` for each choice that leaves the paper's guarantees."""
    width, height, n0 = v["width"], v["height"], v["n0"]
    m_min = 0.0 if m_min is None else _num("m_min", m_min)
    m_max = width if m_max is None else _num("m_max", m_max)
    if not 0 <= m_min < m_max <= width:
        raise ValueError(f"m_min, m_max must satisfy 0 <= m_min < m_max <= width = {width:g} px, "
                         f"got {m_min:g}, {m_max:g}")
    n_coll = n0 - v["a_n"] * v["h"] / (v["r_l"] + v["r_f"])
    if n_min is None:
        n_min = max(0.0, n_coll)
    else:
        n_min = _num("n_min", n_min)
        if n_min < n_coll:
            if not allow_below_collision:
                raise ValueError(
                    f"n_min = {n_min:g} px is below the collision bound n0 - a_n h / (r_l + r_f) = {n_coll:.4f} px "
                    f"of (10): choose n_min >= {n_coll:.4f} (or allow_below_collision / --allow-below-collision "
                    f"to keep it, as Sec. V does)")
            notes.append(f"n_min = {n_min:g} px is below the collision bound {n_coll:.4f} px: the box (10) no longer "
                         f"implies d_lf >= r_l + r_f (the simulator still checks d_lf, event collision_leader)")
    n_max = min(height, n0) if n_max is None else _num("n_max", n_max)
    if n_min >= n_max and n_coll >= n_max:
        raise ValueError(f"the collision bound of (10), n0 - a_n h / (r_l + r_f) = {n_coll:.6g} px, leaves no row "
                         f"below n_max = {n_max:g} px: the robots' radii r_l + r_f = {v['r_l'] + v['r_f']:.6g} m are "
                         f"too large for h = {v['h']:g} m and a_n = {v['a_n']:g} px (choose smaller r_l, r_f or a "
                         f"larger n_max)")
    if not 0 <= n_min < n_max <= height:
        raise ValueError(f"n_min, n_max must satisfy 0 <= n_min < n_max <= height = {height:g} px, "
                         f"got {n_min:g}, {n_max:g}")
    if n_max > n0:
        notes.append(f"n_max = {n_max:g} px lies below the horizon row n0 = {n0:g}: for h > 0 the feature "
                     f"never has n > n0, so the rows above n0 are unused (and G of (33) is singular at n = n0)")
    return {"m_min": m_min, "m_max": m_max, "n_min": n_min, "n_max": n_max}, n_coll


def _check_tube(v: dict, box: dict) -> None:
    """The desired pixel strictly inside the box, and the steady tube (-beta_inf, beta_inf)
    where p of (22) is <= 0 (at least epsilon inside each edge)."""
    eps = v["epsilon"]
    for s in ("m", "n"):
        lo, d, hi, binf = box[f"{s}_min"], v[f"{s}_d"], box[f"{s}_max"], v[f"beta_inf_{s}"]
        if not lo < d < hi:
            raise ValueError(f"{s}_d must lie strictly inside the box ({s}_min, {s}_max) = ({lo:g}, {hi:g}) px, "
                             f"got {d:g}")
        room = min(d - lo, hi - d) - eps
        if binf > room:
            raise ValueError(f"beta_inf_{s} = {binf:g} px is too wide for the box: it must be <= "
                             f"min({s}_d - {s}_min, {s}_max - {s}_d) - epsilon = {room:g} px")


def _bounds31(v: dict, box: dict) -> tuple[tuple, tuple, tuple]:
    """(lower, upper, intervals) of (31) for (beta_mL, beta_mH, beta_nL, beta_nH): lower
    bounds as positive numbers, admissible intervals (-lower - eps, upper + eps)."""
    eps, bm, bn, m_d, n_d = (v[k] for k in ("epsilon", "beta_inf_m", "beta_inf_n", "m_d", "n_d"))
    m_min, m_max, n_min, n_max = (box[k] for k in ("m_min", "m_max", "n_min", "n_max"))
    lower = (m_d - m_min - eps, m_d - m_min - 2 * bm - eps, n_d - n_min - eps, n_d - n_min - 2 * bn - eps)
    upper = (m_max - m_d - 2 * bm - eps, m_max - m_d - eps, n_max - n_d - 2 * bn - eps, n_max - n_d - eps)
    return lower, upper, tuple((-lo - eps, hi + eps) for lo, hi in zip(lower, upper))


def _beta0(beta0, v: dict, box: dict, intervals: tuple) -> tuple:
    """beta(0): the box corners (29)-(30) by default, else the given [4], each in its
    admissible interval of (31) and with beta_L(0) < 0 < beta_H(0)."""
    if beta0 is None:
        beta0 = (box["m_min"] - v["m_d"], box["m_max"] - v["m_d"], box["n_min"] - v["n_d"], box["n_max"] - v["n_d"])
    else:
        b = np.asarray(beta0, dtype=np.float64)
        if b.shape != (4,) or not np.all(np.isfinite(b)):
            raise ValueError(f"beta0 must be 4 finite numbers (beta_mL, beta_mH, beta_nL, beta_nH) px, got {beta0!r}")
        beta0 = tuple(float(x) for x in b)
        for j, (nm, (a, c)) in enumerate(zip(BETA_NAMES, intervals)):
            if not a <= beta0[j] <= c:
                raise ValueError(f"beta0[{j}] ({nm}) = {beta0[j]:g} must lie in its admissible interval of (31) "
                                 f"[{a:g}, {c:g}] px")
        for s, jl, jh in (("m", 0, 1), ("n", 2, 3)):
            if not beta0[jl] < 0 < beta0[jh]:
                raise ValueError(f"beta0 for e_{s} must satisfy beta_{s}L(0) < 0 < beta_{s}H(0), got "
                                 f"({beta0[jl]:g}, {beta0[jh]:g})")
    return tuple(float(x) for x in beta0)


def desired_pixel(x_pf, y_pf, *, a_m, a_n, m0, n0, h) -> tuple[float, float]:
    """The pixel (m_d, n_d) of (7) at which the leader's feature appears when it is x_pf
    metres ahead of the follower and y_pf metres to its left (5): the desired pixel for
    a desired relative position.

    Args:
      x_pf: distance ahead (m, > 0); y_pf: lateral offset (m, + = left).
      a_m, a_n, m0, n0: intrinsics (px); h: feature height (m).

    Returns:
      (m_d, n_d) in px.
    """
    x_pf = _num("x_pf", x_pf, True)
    return m0 - a_m * _num("y_pf", y_pf) / x_pf, n0 - a_n * h / x_pf


def apply_to_scenario(doc: dict, design: BoundaryDesign, *, camera: dict | None = None,
                      robots: dict | None = None) -> dict:
    """A scenario document (parsed TOML) with its ``[boundary]`` replaced by ``design``'s
    and optionally ``[camera]`` / ``[robots]`` keys updated (``camera_model`` follows
    ``camera`` unless the document has its own)."""
    doc = {k: (dict(v) if isinstance(v, dict) else v) for k, v in doc.items()}
    doc["boundary"] = dict(design.table)
    if camera:
        doc["camera"] = dict(doc.get("camera", {})) | camera
    if robots:
        doc["robots"] = dict(doc.get("robots", {})) | robots
    return doc
