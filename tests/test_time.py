"""Time: durations are whole control periods (refused otherwise, nearest values named),
the final instant t = T is returned, and the continuous-time mode (design §5): it matches
an independent float64 NumPy RK4 of the closed loop, the sampled-data loop converges to
it at first order in T_c, events are checked at every RK4 step, gradients are finite.

Cheap by construction: Case I (no obstacles, from a generic follower pose) over 2 s with
dt = 5 ms; every continuous run goes through ONE compiled program, which returns the
rollout and a gradient together (``_CONT``); the sampled runs compile one per T_c.
"""
import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ftibvs_jax as fj
from ftibvs_jax import api, cli, io
from ftibvs_jax.sim import controller_rates, final_instant
from tests.reference import ftibvs_ref as R

CASE1, CFG1, _ = fj.load("case1")
DT, T_END = 0.005, 2.0
CONT = CFG1.replace(dt=DT, control_period=DT, duration=T_END, continuous=True)
PERIODS = (0.02, 0.01)      # sampled-data runs with the same RK4 step DT
F0 = np.array([-3.0, 0.1, 0.05])     # generic: at Case I's own (y = theta = 0) the law sits on a kink
SC = CASE1.replace(robots=CASE1.robots.replace(follower0=F0))


def _ref_dict():
    d = R.load("case1")
    d["robots"]["follower0"] = list(F0)
    return d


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
    d = _ref_dict()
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
    b = final_instant(two, fj.stack([SC, SC]), cfg)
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


def test_a_stateless_controller_runs_continuous_without_rates():
    """The classical IBVS has no internal state: its control is its rate function (zero rate)."""
    from ftibvs_jax.baselines import ibvs
    from ftibvs_jax.sim import _sense, init_state
    ctl = ibvs()
    st = init_state(CASE1, CFG1, ctl)
    obs, _ = _sense(st, CASE1, CFG1, None)
    v, w, rate, _ = controller_rates(ctl, obs, st.ctrl, CASE1, CONT)
    v2, w2, _, _ = ctl.control(obs, st.ctrl, CASE1, CFG1)
    assert rate == () and v == v2 and w == w2 and float(v) != 0.0


def test_continuous_needs_rates_for_a_stateful_controller():
    class NoRates:
        def init(self, sc):
            return jnp.zeros(())

        def control(self, obs, st, sc, cfg):
            return 0.0, 0.0, st, {}
    with pytest.raises(ValueError, match=r"sim.continuous = true needs the controller's rates"):
        controller_rates(NoRates(), None, jnp.zeros(()), CASE1, CONT)


# ----------------------------------------------------------------------------- continuous time
def _cont_loss(f0, sc):
    """A loss of the first 10 steps of a continuous run from follower pose f0, with the
    whole rollout as aux (its gradient flows back through the joint RK4 of every step)."""
    out = fj.rollout(sc.replace(robots=sc.robots.replace(follower0=f0)), CONT)
    rec = out[2]
    return rec["follower"][10, 2] + rec["h_hat"][10] * 1e3 + rec["error"][10, 0] / 1e3, out


_CONT = jax.jit(jax.value_and_grad(_cont_loss, has_aux=True))


def _cont_run(sc, f0=F0):
    """(Result, loss, gradient w.r.t. f0) of the continuous run of sc from f0."""
    (loss, out), grad = _CONT(jnp.asarray(f0, jnp.float64), sc)
    res = api._with_final(api._to_result(out), sc.replace(robots=sc.robots.replace(follower0=f0)), CONT)
    return res, float(loss), np.asarray(grad)


@pytest.fixture(scope="module")
def runs():
    out = {"cont": _cont_run(SC)}
    for T in PERIODS:
        out[T] = fj.simulate(SC, CONT.replace(continuous=False, control_period=T))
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
    res = runs["cont"][0]
    K = CONT.n_control
    xs = _numpy_rk4(_ref_dict(), DT, K)
    rec = res.record
    assert res.status_name == "ok" and rec["t"].shape == (K,)
    np.testing.assert_allclose(rec["t"], DT * np.arange(K), rtol=0, atol=1e-12)   # every RK4 step recorded
    for key, sl in (("leader", slice(0, 3)), ("follower", slice(3, 6)), ("beta", slice(6, 10))):
        np.testing.assert_allclose(rec[key], xs[:K, sl], rtol=1e-10, atol=1e-10 * np.abs(xs[:K, sl]).max())
        np.testing.assert_allclose(res.final_instant[key], xs[K, sl], rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(rec["h_hat"], xs[:K, 10], rtol=1e-10)
    np.testing.assert_allclose(rec["vartheta_hat"], xs[:K, 11], rtol=1e-10, atol=1e-12)
    # the plain fj.simulate path gives the same run (its own compile is not needed here)
    assert res.metrics.n_ok == K
    # and it is not the sampled-data loop (the held inputs differ at O(T_c))
    k = np.rint(runs[0.01].record["t"] / DT).astype(int)
    assert np.max(np.abs(runs[0.01].record["error"] - rec["error"][k])) > 1e-3


def _gap(samp, cont):
    """max |e_m| difference (px) and max follower position difference (m) at samp's instants."""
    k = np.rint(samp.record["t"] / DT).astype(int)
    de = np.max(np.abs(samp.record["error"][:, 0] - cont.record["error"][k, 0]))
    dp = np.max(np.hypot(*(samp.record["follower"][:, :2] - cont.record["follower"][k, :2]).T))
    return de, dp


def test_sampled_converges_to_continuous_at_first_order(runs):
    gaps = np.array([_gap(runs[T], runs["cont"][0]) for T in PERIODS])     # rows: T_c; cols: e_m, position
    p = np.log(gaps[0] / gaps[1]) / np.log(PERIODS[0] / PERIODS[1])      # order of each column
    assert np.all((0.85 < p) & (p < 1.25)), (gaps, p)


def test_continuous_events_are_checked_at_every_step():
    """The leader drives off at 6 m/s, the follower is limited to 0.5 m/s: the pixel leaves
    the shrinking boundaries (14). The continuous run ends at an RK4 step, not at a control
    instant, with the state frozen there; the final instant is that state."""
    sc = SC.replace(robots=SC.robots.replace(v_max=np.asarray(0.5)), leader=SC.leader.replace(v=np.array([6.0])))
    res, _, grad = _cont_run(sc)
    assert res.status_name == "boundary" and np.all(np.isfinite(grad))
    k = int(round(float(res.event_time) / DT))
    assert abs(res.event_time - k * DT) < 1e-12 and k % 4 != 0     # not a multiple of the sampled 0.02 s
    rec = res.record
    assert np.all(rec["status"][:k] == 0) and np.all(rec["status"][k:] == fj.STATUS_NAMES.index("boundary"))
    assert res.metrics.n_ok == k and np.all(np.isfinite(rec["follower"]))
    assert res.final_instant["t"] == res.event_time
    np.testing.assert_array_equal(res.final_instant["follower"], rec["follower"][k])


def test_continuous_gradients_are_finite(runs):
    """Through the joint RK4 (the law at every stage): finite, and equal to central
    differences of the same compiled program."""
    _, _, g = runs["cont"]
    assert np.all(np.isfinite(g)) and np.all(np.abs(g) > 0.1)
    h = 1e-5
    fd = [(_cont_run(SC, F0 + h * e)[1] - _cont_run(SC, F0 - h * e)[1]) / (2 * h) for e in np.eye(3)]
    np.testing.assert_allclose(g, fd, rtol=1e-6)
