"""Leader paths from waypoints or curvature and obstacles beside them (ftibvs_jax/paths.py),
checked by integrating the schedule independently (small Euler steps of the unicycle)."""
import math

import numpy as np
import pytest

import ftibvs_jax as fj


def _integrate(sched, pose0, T, dt=1e-4):
    """Positions [K, 2] and headings of the unicycle under the piecewise-constant schedule."""
    t, v, w = (np.asarray(sched[k]) for k in ("t", "v", "omega"))
    x, y, th = map(float, pose0)
    out = []
    for tau in np.arange(0.0, T, dt):
        k = int(np.searchsorted(t, tau, side="right") - 1)
        x, y, th = x + dt * v[k] * math.cos(th), y + dt * v[k] * math.sin(th), th + dt * w[k]
        out.append((x, y, th))
    return np.asarray(out)


def test_waypoints_path_rounds_each_corner_and_ends_at_the_last_point():
    W, R = [[0.0, 0.0], [20.0, 0.0], [20.0, 15.0], [5.0, 30.0]], 4.0
    sched, pose0 = fj.leader_from_waypoints(W, speed=2.0, turn_radius=R)
    np.testing.assert_allclose(pose0, [0.0, 0.0, 0.0])
    total = float(np.sum(np.diff(np.append(sched["t"], np.nan))[:-1])) if len(sched["t"]) > 1 else 0.0
    lens = [20.0, 15.0, math.hypot(15, 15)]
    turns = [math.pi / 2, math.pi / 4]
    length = sum(lens) - sum(2 * R * math.tan(a / 2) for a in turns) + sum(R * a for a in turns)
    path = _integrate(sched, pose0, length / 2.0)
    np.testing.assert_allclose(path[-1, :2], W[-1], atol=2e-3)
    for corner, a in zip(W[1:3], turns):          # passes each corner at R (1/cos(a/2) - 1)
        d = np.min(np.hypot(path[:, 0] - corner[0], path[:, 1] - corner[1]))
        assert d == pytest.approx(R * (1 / math.cos(a / 2) - 1), abs=2e-3)
    assert total < length / 2.0                   # the last piece runs on to the horizon
    np.testing.assert_allclose(np.abs(sched["omega"][sched["omega"] != 0]), 2.0 / R)


def test_curvature_profile_and_obstacles_beside_the_path():
    sched = fj.leader_from_curvature([10.0, 5 * math.pi, 10.0], [0.0, 0.2, 0.0], speed=1.0)
    np.testing.assert_allclose(sched["t"], [0.0, 10.0, 10.0 + 5 * math.pi])
    np.testing.assert_allclose(sched["omega"], [0.0, 0.2, 0.0])
    pose0 = [0.0, 0.0, 0.0]
    obs = fj.obstacles_along_path(sched, pose0, times=[5.0, 25.0], offsets=[1.5, -2.0], radii=[0.3, 0.4])
    path = _integrate(sched, pose0, 30.0)
    for c, off in zip(obs["centers"], (1.5, 2.0)):
        assert np.min(np.hypot(path[:, 0] - c[0], path[:, 1] - c[1])) == pytest.approx(off, abs=2e-3)
    np.testing.assert_allclose(obs["centers"][0], [5.0, 1.5], atol=1e-12)     # left of the first straight
    np.testing.assert_allclose(fj.paths.pose_at(sched, pose0, [10.0 + 5 * math.pi])[0],
                               [10.0, 10.0, math.pi], atol=1e-9)                 # the half circle of radius 5


def test_bad_paths_are_named():
    with pytest.raises(ValueError, match=r"waypoints\[1\]: the turn of 90.0 deg needs"):
        fj.leader_from_waypoints([[0, 0], [1, 0], [1, 10]], speed=1.0, turn_radius=4.0)
    with pytest.raises(ValueError, match=r"waypoints\[1\] repeats"):
        fj.leader_from_waypoints([[0, 0], [0, 0]], speed=1.0, turn_radius=1.0)
    with pytest.raises(ValueError, match="speed must be"):
        fj.leader_from_curvature([1.0], [0.0], speed=-1.0)
    with pytest.raises(ValueError, match="curvatures"):
        fj.leader_from_curvature([1.0, 2.0], [0.0], speed=1.0)
