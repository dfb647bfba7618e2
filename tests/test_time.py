"""Time: durations are whole control periods (refused otherwise, nearest values named),
the final instant t = T is returned, and the continuous-time mode (DESIGN 5): it matches
an independent float64 NumPy RK4 of the closed loop, the sampled-data loop converges to
it at first order in T_c, events are checked at every RK4 step, gradients are finite.

Cheap by construction: Case I (no obstacles) over 2 s with dt = 5 ms; the continuous
runs share one compiled program (one SimConfig), the sampled ones one per T_c.
"""
import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ftibvs_jax as fj
from ftibvs_jax import cli, io
from ftibvs_jax.sim import controller_rates, final_instant
from tests.reference import ftibvs_ref as R

CASE1, CFG1, _ = fj.load("case1")
DT, T_END = 0.005, 2.0
CONT = CFG1.replace(dt=DT, control_period=DT, duration=T_END, continuous=True)
PERIODS = (0.02, 0.01, 0.005)      # sampled-data runs with the same RK4 step DT


# ----------------------------------------------------------------------------- durations
@pytest.mark.parametrize("duration,period,nearest", [
    (10.003, 0.01, "use 10 or 10.01 s"), (40.0, 0.03, "use 39.99 or 40.02 s"), (0.006, 0.01, "use 0.01 s")])
def test_duration_not_a_whole_number_of_periods_is_refused(duration, period, nearest):
    with pytest.raises(ValueError, match=rf"sim.duration = {duration!r} s is not a whole number of control "
                                         rf"periods .*{nearest}"):
        fj.SimConfig(duration=duration, dt=0.01, control_period=period)


@pytest.mark.parametrize("duration,period,K", [(7 * 0.05, 0.05, 7), (0.3, 0.1, 3), (100.0, 0.01, 10000),
                                               (39.99, 0.03, 1333)])
def test_whole_durations_with_rounding_noise_are_accepted(duration, period, K):
    assert fj.SimConfig(duration=duration, dt=0.01, control_period=period).n_control == K


def test_cli_duration_override_names_the_flag_and_the_nearest_values():
    args = argparse.Namespace(duration=10.003, dt=None, control_period=None, dtype=None)
    with pytest.raises(ValueError, match=r"case1 with --duration 10.003: sim.duration .* use 10 or 10.01 s"):
        cli._load("case1", args)


@pytest.mark.parametrize("kw,match", [
    (dict(continuous=True, dt=1e-3, control_period=1e-2), r"sim.continuous = true .* set sim.control_period = sim.dt"),
    (dict(continuous=True, delay=1), r"sim.delay is not available with sim.continuous = true"),
    (dict(continuous=True, noise=True), r"sim.noise is not available with sim.continuous = true"),
    (dict(control_period=0), r"sim.control_period must be > 0 .* set sim.continuous = true"),
    (dict(continuous=1), r"sim.continuous must be true or false"),
])
def test_continuous_config_is_checked(kw, match):
    with pytest.raises(ValueError, match=match):
        fj.SimConfig(**kw)


def test_final_instant_is_the_state_at_the_end(runs):
    """The record stops at t = T - T_c; the Result and summary.json carry the state at t = T
    (the reference's final state after K control periods)."""
    T = 0.01
    res, cfg = runs[T], CONT.replace(continuous=False, control_period=T)
    d = R.load("case1")
    ref = R.simulate(d, duration=T_END, dt=DT, control_period=T)
    fin = res.final_instant
    assert res.record["t"][-1] == pytest.approx(T_END - T) and fin["t"] == T_END
    for key in ("leader", "follower", "beta"):
        np.testing.assert_allclose(fin[key], ref["final_" + key], rtol=1e-10)
    assert fin["h_hat"] == pytest.approx(ref["final_h_hat"], rel=1e-10)
    m, n, _, _ = R.project(d, ref["final_leader"], ref["final_follower"])
    np.testing.assert_allclose(fin["pixel"], [m, n], rtol=1e-10)
    s = json.loads(json.dumps(io.summary(res, cfg)))
    assert s["final_instant"]["t"] == T_END and s["final_instant"]["follower"] == pytest.approx(list(fin["follower"]))
    # batched: leading axes kept
    two = jax.tree_util.tree_map(lambda x: np.stack([x, x]), res.final)
    b = final_instant(two, fj.stack([CASE1, CASE1]), cfg)
    assert b["follower"].shape == (2, 3) and b["beta"].shape == (2, 4) and b["t"].shape == (2,)
    np.testing.assert_allclose(b["follower"][1], fin["follower"], rtol=1e-15)


def test_rates_then_euler_is_control_exactly():
    """FTIBVSC.control is rates + one Euler step of T_c, bit for bit (the sampled program)."""
    sc, cfg = CASE1, CFG1
    from ftibvs_jax.sim import _sense, init_state
    ctl = fj.FTIBVSC()
    st = init_state(sc, cfg, ctl)
    st = st.replace(follower=st.follower.replace(x=st.follower.x + 0.3))   # a state where (17) and (37) act
    obs, _ = _sense(st, sc, cfg, None)
    v, w, new, _ = ctl.control(obs, st.ctrl, sc, cfg)
    v2, w2, rate, _ = ctl.rates(obs, st.ctrl, sc, cfg)
    assert v == v2 and w == w2
    T = cfg.control_period
    for a, z, r in zip(jax.tree_util.tree_leaves(new), jax.tree_util.tree_leaves(st.ctrl), jax.tree_util.tree_leaves(rate)):
        assert a == z + T * r
    assert any(float(r) != 0.0 for r in jax.tree_util.tree_leaves(rate))


def test_continuous_needs_rates_for_a_stateful_controller():
    class NoRates:
        def init(self, sc):
            return jnp.zeros(())

        def control(self, obs, st, sc, cfg):
            return 0.0, 0.0, st, {}
    with pytest.raises(ValueError, match=r"sim.continuous = true needs the controller's rates"):
        controller_rates(NoRates(), None, jnp.zeros(()), CASE1, CONT)


# ----------------------------------------------------------------------------- continuous time
@pytest.fixture(scope="module")
def runs():
    out = {"cont": fj.simulate(CASE1, CONT)}
    for T in PERIODS:
        out[T] = fj.simulate(CASE1, CONT.replace(continuous=False, control_period=T))
    return out


def _numpy_rk4(d, dt, K):
    """Independent float64 RK4 of the continuous closed loop from tests/reference: the state
    (leader, follower, beta, h_hat, vartheta_hat) as one vector, the law at every stage."""
    def f(t, x):
        L, F, beta, h, vth = x[0:3], x[3:6], x[6:10], x[10], x[11]
        c = R.controller(d, L, F, beta, h, vth)
        vl, wl = R.leader_inputs(d, t)
        return np.concatenate([[vl * np.cos(L[2]), vl * np.sin(L[2]), wl],
                               [c["v_f"] * np.cos(F[2]), c["v_f"] * np.sin(F[2]), c["w_f"]],
                               c["beta_dot"], [c["h_hat_dot"], c["vartheta_hat_dot"]]])
    r = d["robots"]
    x = np.concatenate([r["leader0"], r["follower0"], d["boundary"]["beta0"], [r["h_hat0"], r["vartheta_hat0"]]])
    xs = [x]
    for k in range(K):
        t = k * dt
        k1 = f(t, x)
        k2 = f(t + dt / 2, x + dt / 2 * k1)
        k3 = f(t + dt / 2, x + dt / 2 * k2)
        k4 = f(t + dt, x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        xs.append(x)
    return np.array(xs)


def test_continuous_matches_an_independent_numpy_rk4(runs):
    res = runs["cont"]
    K = CONT.n_control
    xs = _numpy_rk4(R.load("case1"), DT, K)
    rec = res.record
    assert res.status_name == "ok" and rec["t"].shape == (K,)
    np.testing.assert_allclose(rec["t"], DT * np.arange(K), rtol=0, atol=1e-12)   # every RK4 step recorded
    for key, sl in (("leader", slice(0, 3)), ("follower", slice(3, 6)), ("beta", slice(6, 10))):
        np.testing.assert_allclose(rec[key], xs[:K, sl], rtol=1e-10, atol=1e-10 * np.abs(xs[:K, sl]).max())
        np.testing.assert_allclose(res.final_instant[key], xs[K, sl], rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(rec["h_hat"], xs[:K, 10], rtol=1e-10)
    np.testing.assert_allclose(rec["vartheta_hat"], xs[:K, 11], rtol=1e-10, atol=1e-12)
    # and it is not the sampled-data loop at the same step (the held inputs differ at O(dt))
    assert np.max(np.abs(runs[DT].record["error"] - rec["error"])) > 1e-4


def _gap(samp, cont):
    """max |e_m| difference (px) and max follower position difference (m) at samp's instants."""
    k = np.rint(samp.record["t"] / DT).astype(int)
    de = np.max(np.abs(samp.record["error"][:, 0] - cont.record["error"][k, 0]))
    dp = np.max(np.hypot(*(samp.record["follower"][:, :2] - cont.record["follower"][k, :2]).T))
    return de, dp


def test_sampled_converges_to_continuous_at_first_order(runs):
    gaps = np.array([_gap(runs[T], runs["cont"]) for T in PERIODS])     # rows: T_c; cols: e_m, position
    p = np.polyfit(np.log(PERIODS), np.log(gaps), 1)[0]               # order of each column
    assert np.all((0.85 < p) & (p < 1.25)), (gaps, p)
    assert np.all(gaps[-1] < gaps[0] / 3)


def test_continuous_events_are_checked_at_every_step(runs):
    """The leader drives off at 6 m/s, the follower is limited to 0.5 m/s: the pixel leaves
    the shrinking boundaries (14). The continuous run ends at an RK4 step, not at a control
    instant, with the state frozen there; the final instant is that state."""
    sc = CASE1.replace(robots=CASE1.robots.replace(v_max=np.asarray(0.5)), leader=CASE1.leader.replace(v=np.array([6.0])))
    res = fj.simulate(sc, CONT)
    assert res.status_name == "boundary"
    k = int(round(float(res.event_time) / DT))
    assert abs(res.event_time - k * DT) < 1e-12 and k % 4 != 0     # not a multiple of the sampled 0.02 s
    rec = res.record
    assert np.all(rec["status"][:k] == 0) and np.all(rec["status"][k:] == fj.STATUS_NAMES.index("boundary"))
    assert res.metrics.n_ok == k and np.all(np.isfinite(rec["follower"]))
    assert res.final_instant["t"] == res.event_time
    np.testing.assert_array_equal(res.final_instant["follower"], rec["follower"][k])
    assert runs["cont"].metrics.n_ok == CONT.n_control    # the ok run: every step counted


def test_continuous_gradients_are_finite():
    """Through the joint RK4 (the law at every stage): finite, and equal to central
    differences, w.r.t. the follower's initial pose (a generic one: at Case I's own,
    y = theta = 0, the law sits on a kink where differences are meaningless)."""
    cfg = CONT.replace(duration=10 * DT, record_every=0)

    def loss(f0):
        sc = CASE1.replace(robots=CASE1.robots.replace(follower0=f0))
        st, run, _ = fj.rollout(sc, cfg)
        return st.follower.th + run.get("ise_m") / 1e3 + st.ctrl.h_hat * 1e3
    vg = jax.jit(jax.value_and_grad(loss))
    f0 = jnp.asarray([-3.0, 0.1, 0.05], jnp.float64)
    _, g = vg(f0)
    assert np.all(np.isfinite(g)) and np.all(np.abs(g) > 0.1)
    h = 1e-5
    fd = [(vg(f0.at[i].add(h))[0] - vg(f0.at[i].add(-h))[0]) / (2 * h) for i in range(3)]
    np.testing.assert_allclose(g, fd, rtol=1e-6)
