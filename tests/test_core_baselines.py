"""Controllers behind one interface: the FTIBVSC through a wrapper is bit-identical,
each baseline matches a hand-computed value and runs under jit/vmap/grad."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ftibvs_jax as fj
from ftibvs_jax import baselines, sim
from ftibvs_jax._types import pytree_dataclass
from ftibvs_jax.kinematics import pose_from_array
from tests.reference import ftibvs_ref as R

SC, CFG, _ = fj.load("case2")
CFG = CFG.replace(duration=5.0)


@pytree_dataclass
class Wrapped:
    """A user-defined controller delegating to the FTIBVSC (the plug-in path)."""
    inner: fj.FTIBVSC

    def init(self, sc):
        return self.inner.init(sc)

    def control(self, obs, st, sc, cfg):
        return self.inner.control(obs, st, sc, cfg)


def test_ftibvsc_through_a_user_controller_is_bit_identical():
    a = fj.simulate(SC, CFG)
    b = fj.simulate(SC, CFG, Wrapped(fj.FTIBVSC()))
    c = fj.simulate(SC, CFG, fj.FTIBVSC(freeze_h=False, no_observer=False, no_obstacles=False, linear=False))
    for k in a.record:
        np.testing.assert_array_equal(a.record[k], b.record[k])
        np.testing.assert_array_equal(a.record[k], c.record[k])


def _obs_at(L, F, sc=SC):
    st = sim.init_state(sc, CFG).replace(leader=pose_from_array(jnp.asarray(L)), follower=pose_from_array(jnp.asarray(F)))
    return sim._sense(st, sc, CFG, None)[0], st


def test_classical_ibvs_hand_computed():
    L, F = np.array([0.0, 0.0, 0.1]), np.array([-2.5, -0.4, 0.05])
    obs, _ = _obs_at(L, F)
    c = baselines.ibvs(lam=(0.7, 1.3), h_assumed=0.25)
    v, w, _, _ = c.control(obs, (), SC, CFG)
    # by hand: pixel from (7), Jacobian from (8) with v_l = 0, solve J u = -lam e
    dx, dy = L[0] - F[0], L[1] - F[1]
    x_pf = np.cos(F[2]) * dx + np.sin(F[2]) * dy
    y_pf = -np.sin(F[2]) * dx + np.cos(F[2]) * dy
    a, m0, n0 = 376.1587, 320.0, 240.0
    m, n = m0 - a * y_pf / x_pf, n0 - a * 0.3 / x_pf
    p, q = (m - m0) / a, (n - n0) / a
    J = np.array([[q / 0.25 * (m0 - m), a + (m - m0) * p], [q / 0.25 * (n0 - n), (n - n0) * p]])
    u = np.linalg.solve(J, -np.array([0.7, 1.3]) * np.array([m - 480.0, n - 200.0]))
    np.testing.assert_allclose([v, w], u, rtol=1e-12)


def test_linear_ablation_equals_ftibvsc_where_abs_eta_is_one():
    """sig(+-1)^a = +-1: at |eta_m| = |eta_n| = 1 the linear law and (36) coincide."""
    L, F = np.array([0.0, 0.0, 0.1]), np.array([-2.5, -0.4, 0.05])
    obs, st = _obs_at(L, F)
    e = np.array([float(obs.m) - 480.0, float(obs.n) - 200.0])
    r = np.e  # eta = ln((e - bL)/(bH - e)) = +1 with bH - e = 1, e - bL = e
    beta = np.array([e[0] - r, e[0] + 1.0, e[1] - 1.0, e[1] + r])  # eta_m = +1, eta_n = -1
    ctl = st.ctrl.with_beta(jnp.asarray(beta))
    v1, w1, n1, a1 = fj.FTIBVSC().control(obs, ctl, SC, CFG)
    v2, w2, n2, a2 = fj.FTIBVSC(linear=True).control(obs, ctl, SC, CFG)
    np.testing.assert_allclose(a1["eta"], [1.0, -1.0], rtol=1e-12)
    np.testing.assert_allclose([v1, w1], [v2, w2], rtol=1e-12)
    # and away from |eta| = 1 they differ
    ctl = st.ctrl.with_beta(jnp.asarray(beta + np.array([-5.0, 0, 0, 0])))
    assert abs(float(fj.FTIBVSC().control(obs, ctl, SC, CFG)[0]) - float(fj.FTIBVSC(linear=True).control(obs, ctl, SC, CFG)[0])) > 1e-6


def test_ablations_do_what_they_say():
    r = fj.simulate(SC, CFG, baselines.ABLATIONS["no_adaptation"]).record
    assert np.all(r["h_hat"] == float(SC.robots.h_hat0))
    r = fj.simulate(SC, CFG, baselines.ABLATIONS["no_observer"]).record
    assert np.all(r["vartheta_hat"] == 0.0)
    # no obstacle terms: beta follows the pure exponential decay of (18)-(21), by hand
    r = fj.simulate(SC, CFG, baselines.ABLATIONS["no_obstacles"]).record
    b0, T = np.asarray(SC.boundary.beta0), CFG.control_period
    km, binf = float(SC.gains.kappa_m), float(SC.boundary.beta_inf_m)
    expect = -binf + (b0[0] + binf) * (1 - km * T) ** np.arange(len(r["t"]))  # Euler of mu_mL = -km (b + binf)
    np.testing.assert_allclose(r["beta"][:, 0], expect, rtol=1e-12)
    # and with the paper's law the same beta differs once an obstacle is active
    r_full = fj.simulate(SC, CFG).record
    assert np.max(np.abs(r_full["beta"][:, 0] - expect)) > 1.0


def test_no_obstacles_ablation_matches_reference_with_k_zero():
    d = R.load("case2")
    d["gains"]["k1"], d["gains"]["k2"] = 0.0, 0.0
    ref = R.simulate(d, duration=5.0)
    r = fj.simulate(SC, CFG, baselines.ABLATIONS["no_obstacles"]).record
    np.testing.assert_allclose(r["error"], ref["error"], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("name", list(baselines.controllers()))
def test_every_controller_runs_under_jit_vmap_grad(name):
    # Case I: the same code paths as Case II's minus the obstacle terms, and a smaller
    # program to compile (the obstacle paths are exercised by the tests above)
    c = baselines.get(name)
    sc, cfg, _ = fj.load("case1")
    cfg = cfg.replace(duration=1.0, record_every=0)
    batch = fj.stack([sc, sc.replace(robots=sc.robots.replace(h=np.asarray(0.33)))])
    res = fj.simulate_batch(batch, cfg, c)
    assert res.status.shape == (2,)
    if name not in ("ibvs", "linear"):  # the other ablations share linear's code path; grad compiles are slow
        return

    # the checkpointed reverse pass (as tuning takes it): the same derivative rules, and about
    # half the plain pass's compile time
    gcfg = cfg.replace(checkpoint=True)

    def cost(scale):
        if isinstance(c, baselines.ClassicalIBVS):
            ctl, s = c.replace(lam=c.lam * scale), sc
        else:
            ctl, s = c, sc.replace(gains=sc.gains.replace(K1=sc.gains.K1 * scale))
        _, run, _ = fj.rollout(s, gcfg, ctl)
        return run.get("ise_m") + run.get("ise_n")

    g = jax.jit(jax.grad(cost))(1.0)
    assert np.isfinite(float(g)) and float(g) != 0.0


def test_unknown_controller_name():
    with pytest.raises(ValueError, match="unknown controller 'sngc'"):
        baselines.get("sngc")


def test_controller_parameters_follow_the_simulation_dtype():
    sc, cfg, _ = fj.load("case1")
    res = fj.simulate(sc, cfg.replace(dtype="float32", duration=1.0), baselines.ibvs())
    assert res.record["control"].dtype == np.float32 and res.record["follower"].dtype == np.float32
