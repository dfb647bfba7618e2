"""What happens between control instants (design §6): collisions at every integration
step, the leader's state checked for finiteness, and rotation factors accurate for any
angle a schedule can give (issue 24)."""
import jax.numpy as jnp
import numpy as np
import pytest

import ftibvs_jax as fj
from ftibvs_jax._math import cos_sin


@pytest.mark.parametrize("dtype,tol", [(jnp.float64, 1e-12), (jnp.float32, 2e-6)])
def test_cos_sin_is_accurate_for_any_angle(dtype, tol):
    a = np.concatenate([np.linspace(-4, 4, 81), [7.9, 8.5, 20.0, 100.0, -500.0, 2.0e3, -1.0e4]])
    c, s = cos_sin(jnp.asarray(a, dtype))
    # the old polynomial alone was exact only for |a| < 8: at 100 rad its error was 1e15
    np.testing.assert_allclose(np.asarray(c, np.float64), np.cos(a), atol=tol * max(1.0, 1e-4 * np.abs(a).max()))
    np.testing.assert_allclose(np.asarray(s, np.float64), np.sin(a), atol=tol * max(1.0, 1e-4 * np.abs(a).max()))
    small = np.linspace(-3.1, 3.1, 63)      # |a| < pi: the reduction leaves a exactly as it is
    c0, s0 = cos_sin(jnp.asarray(small, dtype))
    assert np.all(np.abs(np.asarray(c0) ** 2 + np.asarray(s0) ** 2 - 1) < 10 * tol)


def test_collision_between_instants_is_seen():
    # T_c = 0.5 s, dt = 0.01: the follower drives through the leader inside the first period.
    # Checked only at the instants, the run saw the follower past the leader ("behind") at 1 s.
    sc, cfg, _ = fj.load("case1")
    res = fj.simulate(sc, cfg.replace(control_period=0.5, dt=0.01, duration=2.0))
    assert fj.STATUS_NAMES[int(res.status)] == "collision_leader"
    assert float(res.event_time) == 0.5


def test_fast_leader_turn_keeps_the_leader_on_its_circle():
    # omega = 2e4 rad/s at dt = 0.01: a 100 rad rotation per step (the leader jumped 8e15 m)
    sc, cfg, _ = fj.load("case1")
    sc = sc.replace(leader=sc.leader.replace(omega=np.array([2.0e4])))
    res = fj.simulate(sc, cfg.replace(duration=0.2), validate=False)
    L = res.record["leader"]
    assert np.all(np.isfinite(L)) and np.abs(L[:, :2]).max() < 1.0      # radius v / omega = 5e-5 m


def test_non_finite_leader_is_a_nonfinite_event():
    sc, cfg, _ = fj.load("case1")
    sc = sc.replace(leader=sc.leader.replace(v=np.array([1.0e308])))
    res = fj.simulate(sc, cfg.replace(duration=0.2), validate=False)
    assert fj.STATUS_NAMES[int(res.status)] == "nonfinite"
    assert np.all(np.isfinite(res.final_instant["leader"]))
