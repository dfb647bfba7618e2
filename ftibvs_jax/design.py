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
``table`` is the ``[boundary]`` table and ``toml()`` its text.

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

# Activation widths of (24)-(26): not derived (Remark 5: set by the LiDAR's range);
# the defaults are Sec. IV's.
DELTA_DEFAULTS = {"delta11": 1.8, "delta12": 0.2, "delta21": 1.0, "delta22": 0.2, "delta_d": 5.0}
BOUNDARY_KEYS = ("m_d", "n_d", "m_min", "m_max", "n_min", "n_max", "beta0", "beta_inf_m", "beta_inf_n",
                 "epsilon", "delta11", "delta12", "delta21", "delta22", "delta_d")
BETA_NAMES = ("beta_mL", "beta_mH", "beta_nL", "beta_nH")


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
    a_m, a_n = _num("a_m", a_m, True), _num("a_n", a_n, True)
    m0, n0 = _num("m0", m0), _num("n0", n0)
    width, height = _num("width", width, True), _num("height", height, True)
    r_l, r_f, h = _num("r_l", r_l, True), _num("r_f", r_f, True), _num("h", h, True)
    m_d, n_d = _num("m_d", m_d), _num("n_d", n_d)
    bm, bn = _num("beta_inf_m", beta_inf_m, True), _num("beta_inf_n", beta_inf_n, True)
    eps = _num("epsilon", epsilon, True)
    bad = set(deltas) - set(DELTA_DEFAULTS)
    if bad:
        raise ValueError(f"unknown argument(s) {sorted(bad)}; the activation widths are {sorted(DELTA_DEFAULTS)}")
    dl = {k: _num(k, deltas.get(k, v), True) for k, v in DELTA_DEFAULTS.items()}
    if not 0 < n0 < height:
        raise ValueError(f"n0 must lie inside the image (0, height) = (0, {height:g}) px, got {n0:g}")
    if not 0 < m0 < width:
        raise ValueError(f"m0 must lie inside the image (0, width) = (0, {width:g}) px, got {m0:g}")
    notes = []

    m_min = 0.0 if m_min is None else _num("m_min", m_min)
    m_max = width if m_max is None else _num("m_max", m_max)
    if not 0 <= m_min < m_max <= width:
        raise ValueError(f"m_min, m_max must satisfy 0 <= m_min < m_max <= width = {width:g} px, "
                         f"got {m_min:g}, {m_max:g}")
    n_coll = n0 - a_n * h / (r_l + r_f)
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
    if not 0 <= n_min < n_max <= height:
        raise ValueError(f"n_min, n_max must satisfy 0 <= n_min < n_max <= height = {height:g} px, "
                         f"got {n_min:g}, {n_max:g}")
    if n_max > n0:
        notes.append(f"n_max = {n_max:g} px lies below the horizon row n0 = {n0:g}: for h > 0 the feature "
                     f"never has n > n0, so the rows above n0 are unused (and G of (33) is singular at n = n0)")

    for s, lo, d, hi, binf in (("m", m_min, m_d, m_max, bm), ("n", n_min, n_d, n_max, bn)):
        if not lo < d < hi:
            raise ValueError(f"{s}_d must lie strictly inside the box ({s}_min, {s}_max) = ({lo:g}, {hi:g}) px, "
                             f"got {d:g}")
        room = min(d - lo, hi - d) - eps
        # the steady tube (-beta_inf, beta_inf) must sit where p of (22) is <= 0
        if binf > room:
            raise ValueError(f"beta_inf_{s} = {binf:g} px is too wide for the box: it must be <= "
                             f"min({s}_d - {s}_min, {s}_max - {s}_d) - epsilon = {room:g} px")

    lower = (m_d - m_min - eps, m_d - m_min - 2 * bm - eps, n_d - n_min - eps, n_d - n_min - 2 * bn - eps)
    upper = (m_max - m_d - 2 * bm - eps, m_max - m_d - eps, n_max - n_d - 2 * bn - eps, n_max - n_d - eps)
    intervals = tuple((-lo - eps, hi + eps) for lo, hi in zip(lower, upper))
    if beta0 is None:
        beta0 = (m_min - m_d, m_max - m_d, n_min - n_d, n_max - n_d)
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
    beta0 = tuple(float(x) for x in beta0)

    x_d = a_n * h / (n0 - n_d) if n_d < n0 else math.inf
    y_d = (m0 - m_d) * x_d / a_m
    x_lo = a_n * h / (n0 - n_min)
    x_hi = a_n * h / (n0 - n_max) if n_max < n0 else math.inf

    table = {"m_d": m_d, "n_d": n_d, "m_min": m_min, "m_max": m_max, "n_min": n_min, "n_max": n_max,
             "beta0": list(beta0), "beta_inf_m": bm, "beta_inf_n": bn, "epsilon": eps, **dl}
    a3 = None
    if (leader0 is None) != (follower0 is None):
        raise ValueError("give both leader0 and follower0 (or neither) to check Assumption 3")
    if leader0 is not None:
        a3 = check_assumption3(_pose("leader0", leader0), _pose("follower0", follower0), table,
                               a_m=a_m, a_n=a_n, m0=m0, n0=n0, r_l=r_l, r_f=r_f, h=h, obstacles=obstacles)
    return BoundaryDesign(table=table, n_collision=n_coll, n_image_max=height, lower=lower, upper=upper,
                          intervals=intervals, desired_relative=(x_d, y_d), x_pf_range=(x_lo, x_hi),
                          assumption3=a3, notes=tuple(notes))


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


def check_assumption3(leader0, follower0, table, *, a_m, a_n, m0, n0, r_l, r_f, h, obstacles=None) -> dict:
    """Assumption 3 at t = 0 (and the beta(0) condition of (14)), with (5)-(7) in NumPy.

    Args:
      leader0: [3] pose (x, y m, theta rad) of the leader at t = 0.
      follower0: [3] pose of the follower at t = 0.
      table: a ``[boundary]`` table (``BoundaryDesign.table``).
      a_m, a_n, m0, n0: intrinsics (px).
      r_l, r_f, h: safe radii and feature height (m).
      obstacles: optional (centers [N, 2], radii [N]) (m); Line 0 is the infinite
        line (the simulator's default ``line0 = "line"``).

    Returns:
      dict: pixel (m, n), error (e_m, e_n), x_pf, d_lf (m) and ``failures`` (list of str,
      empty when everything holds). The same conditions as the simulator's eager checks
      (``validate_scenario``), tested against them.
    """
    L, F = np.asarray(leader0, np.float64), np.asarray(follower0, np.float64)
    dx, dy = L[0] - F[0], L[1] - F[1]
    c, s = math.cos(F[2]), math.sin(F[2])
    x_pf, y_pf = c * dx + s * dy, -s * dx + c * dy                    # (5)
    d_lf = math.hypot(dx, dy)
    t = table
    fails = []
    if not x_pf > 0:
        fails.append(f"the feature is behind the camera (x_pf = {x_pf:.6g} m, must be > 0): turn the follower "
                     f"towards the leader")
        m = n = math.nan
    else:
        m, n = m0 - a_m * y_pf / x_pf, n0 - a_n * h / x_pf              # (7)
        if not t["m_min"] <= m <= t["m_max"]:
            fails.append(f"initial m = {m:.6g} px is outside [m_min, m_max] = [{t['m_min']:g}, {t['m_max']:g}] "
                         f"(the leader's bearing y_pf/x_pf = {y_pf / x_pf:.4g} must lie in "
                         f"[{(m0 - t['m_max']) / a_m:.4g}, {(m0 - t['m_min']) / a_m:.4g}])")
        if not t["n_min"] <= n <= t["n_max"]:
            x_lo = a_n * h / (n0 - t["n_min"])
            x_hi = a_n * h / (n0 - t["n_max"]) if t["n_max"] < n0 else math.inf
            fails.append(f"initial n = {n:.6g} px is outside [n_min, n_max] = [{t['n_min']:g}, {t['n_max']:g}] "
                         f"(the distance ahead x_pf = {x_pf:.4g} m must lie in [{x_lo:.4g}, {x_hi:.4g}] m)")
    e = (m - t["m_d"], n - t["n_d"])
    b = t["beta0"]
    if x_pf > 0 and not (b[0] < e[0] < b[1] and b[2] < e[1] < b[3]):
        fails.append(f"initial error (e_m, e_n) = ({e[0]:.6g}, {e[1]:.6g}) px must lie inside beta(0) (14): "
                     f"({b[0]:g}, {b[1]:g}) x ({b[2]:g}, {b[3]:g})")
    if not d_lf >= r_l + r_f:
        fails.append(f"the robots collide at t = 0 (d_lf = {d_lf:.6g} m, must be >= r_l + r_f = {r_l + r_f:g} m)")
    if obstacles is not None:
        C = np.asarray(obstacles[0], np.float64).reshape(-1, 2)
        R = np.asarray(obstacles[1], np.float64).reshape(-1)
        if C.shape[0] != R.shape[0]:
            raise ValueError(f"obstacles: {C.shape[0]} centers but {R.shape[0]} radii")
        u = F[:2] - L[:2]                      # Line 0: P(lam) = lam P_f + (1 - lam) P_l
        uu = float(u @ u)
        for j, (cj, rj) in enumerate(zip(C, R)):
            r_jf = math.hypot(*(F[:2] - cj)) - rj
            if not r_jf > r_f:
                fails.append(f"the follower is inside obstacle {j} at t = 0 (r_jf = {r_jf:.6g} m, must be > "
                             f"r_f = {r_f:g} m)")
            clr = math.hypot(*(L[:2] - cj)) - rj
            if not clr > r_l:
                fails.append(f"the leader is inside obstacle {j} at t = 0 (clearance {clr:.6g} m, must be > "
                             f"r_l = {r_l:g} m)")
            lam = float((cj - L[:2]) @ u) / uu if uu > 0 else 0.0
            foot = L[:2] + lam * u
            d_j = math.hypot(*(cj - foot)) - rj
            if 0 < lam < 1 and not d_j > 0:
                fails.append(f"obstacle {j} occludes the leader at t = 0 (d_j = {d_j:.6g} m, must be > 0)")
    return {"pixel": (m, n), "error": e, "x_pf": x_pf, "d_lf": d_lf, "failures": fails}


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


# ---------------------------------------------------------------------------------------
# The obstacle terms (18)-(28): delta_*, kappa_p, k1, k2 and Line 0, scaled from Case II.
# ---------------------------------------------------------------------------------------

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
    a_m, a_n, h, r_f = (_num(k, v, True) for k, v in (("a_m", a_m), ("a_n", a_n), ("h", h), ("r_f", r_f)))
    m0, n0, m_d, n_d = (_num(k, v) for k, v in (("m0", m0), ("n0", n0), ("m_d", m_d), ("n_d", n_d)))
    v = float(number("speed (the leader's top speed v_l)", speed, lo=0, strict=True, unit="m/s"))
    tc = float(number("control_period", control_period, lo=0, strict=True, unit="s"))
    if line0 not in ("line", "segment"):
        raise ValueError(f"line0 must be 'line' or 'segment', got {line0!r}")
    if not n_d < n0:
        raise ValueError(f"n_d must be < n0 = {n0:g} px (the feature at a finite distance ahead), got {n_d:g}")
    x, y = _geometry(a_m, a_n, m0, n0, m_d, n_d, h)
    d = math.hypot(x, y)
    ref = CASE2_INPUTS
    xr, yr = _geometry(*(ref[k] for k in ("a_m", "a_n", "m0", "n0", "m_d", "n_d", "h")))
    dr, vr, rr = math.hypot(xr, yr), ref["speed"], ref["r_f"]
    P = CASE2_OBSTACLE_TERMS
    floor = RAMP_MIN_PERIODS * v * tc / d
    vals, why = {}, []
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
    vals["line0"] = line0
    why.append(f"line0 = \"{line0}\": " + (
        "distances to the leader-follower segment, so an obstacle ahead of the leader on the far side is not "
        "selected with a tiny d_j (design §7.11); " + LINE0_MEASURED if line0 == "segment" else
        "the paper's infinite Line 0 (design §7.11; 'segment' is measured better: " + LINE0_MEASURED + ")"))
    return ObstacleDesign(values=vals, reasons=tuple(why), d_lf=d)
