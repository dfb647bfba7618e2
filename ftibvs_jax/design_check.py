"""Assumption 3 at t = 0 for a boundary design (``check_assumption3``, what
``ftibvs_jax.design.design_boundary`` reports for given initial poses): the feature in front
of the camera, its pixel in the box (10), e(0) inside beta(0) (14), no collision, no
occlusion, with (5)-(7) in NumPy. ``ftibvs_jax.design`` re-exports it.
"""
from __future__ import annotations

import math

import numpy as np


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
        fails += _obstacle_failures(L, F, obstacles, r_l=r_l, r_f=r_f)
    return {"pixel": (m, n), "error": e, "x_pf": x_pf, "d_lf": d_lf, "failures": fails}


def _obstacle_failures(L, F, obstacles, *, r_l, r_f) -> list:
    """The obstacle parts of Assumption 3 at t = 0 (r_jf > r_f, leader clearance > r_l,
    d_j > 0 for 0 < lambda_j < 1 on Line 0): one message per failure."""
    fails = []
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
    return fails
