"""Blow-ups end as named events with finite values and gradients (issue 13).

A finite but absurd command (the law near det G = 0, or a huge gain) used to be integrated:
the plant state overflowed and the run was labelled by whatever check the inf/nan state
failed next (``boundary``, ``behind``), with NaN gradients. Now such a command is the
``control_range`` event at its own instant, and an integrated state that is still not
finite ends the run as ``nonfinite`` with the last finite state kept.
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ftibvs_jax as fj
from ftibvs_jax import baselines, sim
from ftibvs_jax import step as fj_step

# Case I: the range check and the freeze do not depend on the obstacle terms, and its
# program compiles faster than Case II's
SC, CFG, _ = fj.load("case1")
CFG = CFG.replace(duration=0.5, record_every=1)


@jax.jit
def _cost(lam):
    st, run, _ = fj.rollout(SC, CFG, baselines.ClassicalIBVS(lam=lam, h_assumed=jnp.asarray(0.2)))
    return run.get("ise_m") + run.get("ise_n") + run.get("effort"), st


def test_huge_command_is_a_control_range_event_with_finite_gradient():
    lam = jnp.asarray([1e9, 1e9])
    (c, st) = _cost(lam)
    assert sim.STATUS_NAMES[int(st.status)] == "control_range"
    assert float(st.event_time) == 0.0
    assert np.isfinite(float(c))
    poses = jax.tree_util.tree_leaves((st.leader, st.follower, st.v_prev, st.w_prev))
    assert all(np.all(np.isfinite(np.asarray(x))) for x in poses)
    g = jax.jit(jax.grad(lambda l: _cost(l)[0]))(lam)
    assert np.all(np.isfinite(np.asarray(g)))


def test_moderate_gain_is_not_an_event():
    (c, st) = _cost(jnp.asarray([0.5, 0.5]))
    assert int(st.status) == sim.OK


@dataclasses.dataclass(frozen=True)
class _Spin:
    """A controller that commands omega = w: with the range check lifted, a huge omega
    overflows the RK4 rotation (cos_sin of omega dt / 2) and the state becomes nan."""
    w: float

    def init(self, sc):
        return ()

    def control(self, obs, st, sc, cfg):
        z = jnp.zeros((), obs.m.dtype)
        aux = {"beta": jnp.full((4,), jnp.nan, z.dtype), "mu": jnp.full((4,), jnp.nan, z.dtype),
               "eta": jnp.full((2,), jnp.nan, z.dtype), "f": jnp.zeros((2,), z.dtype),
               "sel": jnp.full((2,), -1, jnp.int32), "h_hat": z, "vartheta_hat": z}
        return z, z + self.w, (), aux


jax.tree_util.register_dataclass(_Spin, data_fields=[], meta_fields=["w"])


def test_overflowing_integration_ends_nonfinite_and_keeps_the_last_finite_state(monkeypatch):
    monkeypatch.setattr(fj_step, "CONTROL_RANGE", (np.inf, np.inf))   # read where the step uses it
    st, run, rec = jax.jit(lambda s: fj.rollout(s, CFG, _Spin(1e30)))(SC)
    assert sim.STATUS_NAMES[int(st.status)] == "nonfinite"
    assert float(st.event_time) == 0.0
    np.testing.assert_array_equal([float(st.follower.x), float(st.follower.y)], np.asarray(SC.robots.follower0)[:2])
    assert all(np.all(np.isfinite(np.asarray(v))) for k, v in rec.items() if k in ("leader", "follower", "t"))
