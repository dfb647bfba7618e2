"""Leader paths from waypoints or curvature, and obstacles placed relative to a path
(issue 23: what a researcher asked for next). NumPy; the results are plain arrays for a
scenario's ``[leader]``, ``robots.leader0`` and ``[obstacles]`` tables (or ``Leader`` /
``Obstacles`` via ``fj.Leader(**d)``).

The leader's schedule is piecewise-constant (v, omega) (``params.Leader``), so its paths are
straight segments and circular arcs: waypoints are joined by straight legs with each corner
rounded by an arc of the given turn radius (the arc is tangent to both legs), and a
curvature profile kappa(s) piecewise constant in arc length s gives omega = v kappa.

    lead, pose0 = fj.leader_from_waypoints([[0, 0], [20, 0], [20, 15]], speed=1.0, turn_radius=4.0)
    obs = fj.obstacles_along_path(lead, pose0, times=[12.0, 30.0], offsets=[1.5, -1.5], radii=[0.3, 0.3])
"""
from __future__ import annotations

import math

import numpy as np

from .assumption1 import _arc_end
from .checks import number, numbers


def _schedule(pieces, speed):
    """{"t", "v", "omega"} from [(duration s, omega rad/s)] at the constant ``speed``."""
    t, w = [0.0], []
    for T, om in pieces:
        w.append(om)
        t.append(t[-1] + T)
    return {"t": np.asarray(t[:-1]), "v": np.full(len(w), float(speed)), "omega": np.asarray(w)}


def leader_from_curvature(lengths, curvatures, speed: float) -> dict:
    """The leader schedule of a path of pieces of ``lengths`` (m) and constant
    ``curvatures`` (1/m; > 0 turns left, 0 straight) driven at ``speed`` (m/s):
    {"t" [S] (s), "v" [S] (m/s), "omega" [S] (rad/s)}, omega = speed x curvature."""
    speed = number("speed", speed, 0.0, strict=True, unit="m/s")
    L = numbers("lengths", lengths, lo=0.0, strict=True, unit="m")
    K = numbers("curvatures", curvatures, n=len(L), unit="1/m")
    return _schedule([(l / speed, speed * k) for l, k in zip(L, K)], speed)


def leader_from_waypoints(waypoints, speed: float, turn_radius: float):
    """(schedule, leader0): a path through ``waypoints`` ([P, 2], m, P >= 2) of straight
    legs whose corners are rounded by arcs of ``turn_radius`` (m) tangent to both legs,
    driven at ``speed`` (m/s). The path starts at the first waypoint heading along the first
    leg (leader0 = [x, y, theta]) and ends at the last; it passes each inner waypoint at
    R (1/cos(a/2) - 1) from it, a the corner's turn angle. A corner too sharp for the legs
    (the arc's tangent points beyond a leg's middle) is a ValueError naming it."""
    speed = number("speed", speed, 0.0, strict=True, unit="m/s")
    R = number("turn_radius", turn_radius, 0.0, strict=True, unit="m")
    if not isinstance(waypoints, (list, tuple, np.ndarray)) or len(waypoints) < 2:
        raise ValueError(f"waypoints must be a list of at least 2 points [x, y] (m), got {waypoints!r}")
    P = np.asarray([numbers(f"waypoints[{i}]", list(p) if isinstance(p, np.ndarray) else p, n=2, unit="m")
                    for i, p in enumerate(waypoints)])
    legs = np.diff(P, axis=0)
    lens = np.hypot(legs[:, 0], legs[:, 1])
    if np.any(lens <= 0):
        raise ValueError(f"waypoints[{int(np.argmin(lens)) + 1}] repeats the point before it")
    heads = np.arctan2(legs[:, 1], legs[:, 0])
    turns = (np.diff(heads) + math.pi) % (2 * math.pi) - math.pi        # in (-pi, pi]
    cut = R * np.tan(np.abs(turns) / 2)                                 # tangent length at each corner
    pieces = []
    for i, L in enumerate(lens):
        before = cut[i - 1] if i > 0 else 0.0
        after = cut[i] if i < len(turns) else 0.0
        if before + after > L + 1e-12:
            j = i if after > before else i - 1
            raise ValueError(f"waypoints[{j + 1}]: the turn of {math.degrees(turns[j]):.1f} deg needs "
                             f"{cut[j]:.3g} m of each leg at turn_radius {R:g} m; leg {i} is {L:.3g} m long "
                             f"(shorter turn_radius, or points further apart)")
        pieces.append(((L - before - after) / speed, 0.0))
        if i < len(turns) and turns[i] != 0:
            pieces.append((R * abs(turns[i]) / speed, speed / R * math.copysign(1.0, turns[i])))
    pieces = [p for p in pieces if p[0] > 0]
    return _schedule(pieces, speed), np.asarray([P[0, 0], P[0, 1], heads[0]])


def pose_at(schedule: dict, leader0, times) -> np.ndarray:
    """[len(times), 3] leader poses (x, y, theta) at ``times`` (s) on its exact path."""
    t, v, w = (np.asarray(schedule[k], np.float64) for k in ("t", "v", "omega"))
    times = np.asarray(numbers("times", list(np.atleast_1d(times)), lo=0.0, unit="s"))
    out = []
    for tau in times:
        x, y, th = (float(c) for c in leader0)
        for k in range(t.size):
            end = t[k + 1] if k + 1 < t.size else math.inf
            T = min(tau, end) - t[k]
            if T <= 0:
                break
            x, y, th = (float(c) for c in _arc_end(x, y, th, v[k], w[k], T))
        out.append((x, y, th))
    return np.asarray(out)


def obstacles_along_path(schedule: dict, leader0, times, offsets, radii) -> dict:
    """{"centers" [N, 2] (m), "radii" [N] (m)}: obstacle j beside the leader's path at
    ``times[j]`` (s), ``offsets[j]`` (m) along the path's left normal (> 0 left, < 0 right;
    the centre's distance from the path: keep |offset| - radius > r_l for Assumption 1)."""
    times = numbers("times", list(np.atleast_1d(times)), lo=0.0, unit="s")
    off = numbers("offsets", list(np.atleast_1d(offsets)), n=len(times), unit="m")
    rad = numbers("radii", list(np.atleast_1d(radii)), n=len(times), lo=0.0, strict=True, unit="m")
    pose = pose_at(schedule, leader0, times)
    nx, ny = -np.sin(pose[:, 2]), np.cos(pose[:, 2])
    return {"centers": np.stack([pose[:, 0] + np.asarray(off) * nx, pose[:, 1] + np.asarray(off) * ny], 1),
            "radii": np.asarray(rad)}
