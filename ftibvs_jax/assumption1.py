"""The leader's closed-form path and Assumption 1 of the paper: the leader's path keeps a
clearance from every obstacle, and obstacles are far enough apart for R_f to pass between
them. One check with one set of reason codes, used by the sweeps' random obstacle fields
and by the falsification search (vectorised NumPy, float64)."""
from __future__ import annotations

import numpy as np

LEADER_CLEARANCE = "assumption1_leader_clearance"
OBSTACLE_SEPARATION = "assumption1_obstacle_separation"
REASONS = (LEADER_CLEARANCE, OBSTACLE_SEPARATION)


def leader_path(leader0, t, v, omega, duration: float, step: float = 0.05):
    """Leader poses sampled every ``step`` s on [0, duration].

    Args: leader0 [B, 3]; t, v, omega [B, S] (the schedule); duration (s).
    Returns (times [M], x [B, M], y [B, M], theta [B, M]), exact arcs between samples
    (the segment active at the start of a sample interval holds over it, so a switch
    inside an interval is off by at most v * step).
    """
    times = np.arange(0.0, duration + 0.5 * step, step)
    B = leader0.shape[0]
    seg = np.sum(times[None, :, None] >= t[:, None, :], axis=2) - 1          # [B, M]
    seg = np.clip(seg, 0, t.shape[1] - 1)
    vv = np.take_along_axis(v, seg, 1)[:, :-1]
    ww = np.take_along_axis(omega, seg, 1)[:, :-1]
    th0 = leader0[:, 2:3] + np.concatenate([np.zeros((B, 1)), np.cumsum(ww * step, 1)], 1)
    a, b = th0[:, :-1], th0[:, 1:]
    small = np.abs(ww) < 1e-9
    wsafe = np.where(small, 1.0, ww)
    dxs = np.where(small, vv * step * np.cos(a), vv / wsafe * (np.sin(b) - np.sin(a)))
    dys = np.where(small, vv * step * np.sin(a), -vv / wsafe * (np.cos(b) - np.cos(a)))
    x = leader0[:, 0:1] + np.concatenate([np.zeros((B, 1)), np.cumsum(dxs, 1)], 1)
    y = leader0[:, 1:2] + np.concatenate([np.zeros((B, 1)), np.cumsum(dys, 1)], 1)
    return times, x, y, th0


def assumption1(centers, radii, path_x, path_y, r_l, r_f, clearance: float, separation=None) -> np.ndarray:
    """Reason codes [B] ("" = Assumption 1 holds) of B obstacle layouts.

    Args:
      centers [B, N, 2], radii [B, N] (m): the obstacles; path_x, path_y [B, M] (m): the
        leader's path (``leader_path``); r_l, r_f [B] (m): the safe radii.
      clearance (m): least |c_j - p(t)| - r_Oj - r_l over the path and every obstacle
        (``LEADER_CLEARANCE`` otherwise).
      separation (m): least edge-to-edge distance between two obstacles; None: 2 r_f, so
        R_f passes between any two (``OBSTACLE_SEPARATION`` otherwise, checked only where
        the clearance holds).
    """
    C, R = np.asarray(centers, np.float64), np.asarray(radii, np.float64)
    B, N = R.shape
    why = np.full(B, "", dtype=object)
    if N == 0:
        return why
    dmin = np.full((B, N), np.inf)
    for a in range(0, path_x.shape[1], 256):
        dx = C[:, :, 0, None] - path_x[:, None, a:a + 256]
        dy = C[:, :, 1, None] - path_y[:, None, a:a + 256]
        dmin = np.minimum(dmin, np.sqrt(dx * dx + dy * dy).min(axis=2))
    ok1 = (dmin - R - np.asarray(r_l)[:, None] >= clearance).all(axis=1)
    why[~ok1] = LEADER_CLEARANCE
    if N > 1:
        dd = np.hypot(C[:, :, None, 0] - C[:, None, :, 0], C[:, :, None, 1] - C[:, None, :, 1]) \
            - R[:, :, None] - R[:, None, :]
        dd[:, np.arange(N), np.arange(N)] = np.inf
        need = 2.0 * np.asarray(r_f) if separation is None else np.full(B, float(separation))
        why[(why == "") & ~(dd.min(axis=(1, 2)) >= need)] = OBSTACLE_SEPARATION
    return why
