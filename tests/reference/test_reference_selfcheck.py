"""Sanity checks of the NumPy reference alone (no ftibvs_jax import)."""

import copy
import math

import numpy as np
import pytest

from . import ftibvs_ref as R


def _load_with_sim(name, dt, control_period):
    """Load a shipped scenario and pin its step sizes, so these checks do not depend on the
    [sim] defaults in the TOML files (Sec. IV: T_c = dt; Sec. V: 20 Hz control)."""
    sc = R.load(name)
    sc["sim"]["dt"] = dt
    sc["sim"]["control_period"] = control_period
    return sc


@pytest.fixture(scope="module")
def case1():
    return _load_with_sim("case1", 1e-3, 1e-3)


@pytest.fixture(scope="module")
def case2():
    return _load_with_sim("case2", 1e-3, 1e-3)


@pytest.fixture(scope="module")
def experiment():
    return _load_with_sim("experiment", 5e-3, 5e-2)


# --- (31) -------------------------------------------------------------------------------------
def test_bounds31_sec4(case1):
    b = R.bounds31(case1)
    got = [b[k] for k in ("lower_mL", "upper_mL", "lower_mH", "upper_mH",
                          "lower_nL", "upper_nL", "lower_nH", "upper_nH")]
    assert got == [478, 128, 448, 158, 23, 32, 17, 38]


def test_bounds31_sec5(experiment):
    b = R.bounds31(experiment)
    got = [b[k] for k in ("lower_mL", "upper_mL", "lower_mH", "upper_mH",
                          "lower_nL", "upper_nL", "lower_nH", "upper_nH")]
    assert got == [137, 267, 107, 297, 37, 57, 17, 77]


def test_load_defaults(case1):
    assert case1["camera_model"] == case1["camera"]
    assert case1["sim"]["selection"] == "window" and case1["sim"]["line0"] == "line"
    assert R.load(R.SCENARIO_DIR / "case2.toml")["obstacles"]["radii"] == [1.0] * 4


# --- (27)-(28) --------------------------------------------------------------------------------
def test_g_and_f_values():
    assert R.g(0.0) == 0.0 and R.g(-1.0) == 0.0
    assert R.g(1.0) == pytest.approx(math.exp(-1.0), rel=1e-15)
    assert R.g(0.5) == pytest.approx(math.exp(-2.0), rel=1e-15)
    assert R.f(-0.3, 0.0, 1.0) == 0.0
    assert R.f(0.0, 0.0, 1.0) == 0.0
    assert R.f(1.0, 0.0, 1.0) == 1.0
    assert R.f(1.7, 0.0, 1.0) == 1.0
    assert R.f(0.5, 0.0, 1.0) == pytest.approx(0.5, abs=1e-15)
    assert R.f(2.5, 2.0, 1.0) == pytest.approx(0.5, abs=1e-15)
    e4, e43 = math.exp(-4.0), math.exp(-4.0 / 3.0)
    assert R.f(0.25, 0.0, 1.0) == pytest.approx(e4 / (e4 + e43), rel=1e-14)
    # the delta_d = 5 remark of design §7: f12 with a single active obstacle
    e1, e25 = math.exp(-1.0), math.exp(-0.25)
    assert R.f(1.0, 0.0, 5.0) + R.f(-1.0, 0.0, 5.0) == pytest.approx(e1 / (e1 + e25), rel=1e-14)


# --- (17), (22) -------------------------------------------------------------------------------
def test_projection_equals_one_at_the_edges(case1, experiment):
    for sc in (case1, experiment):
        lower, upper = R._bounds_arrays(sc)
        eps = sc["boundary"]["epsilon"]
        for i in range(4):
            lo, up = lower[i], upper[i]
            for b in (up + eps, -lo - eps):
                p = (b - up) * (b + lo) / (eps ** 2 + eps * (up + lo))
                assert p == pytest.approx(1.0, rel=1e-14)
            # (17) at the upper edge: a rate pushing outwards is cut to 0 (b*mu > 0, b > 0)
            beta = np.zeros(4)
            beta[i] = up + eps
            mu_v = np.zeros(4)
            mu_v[i] = 7.0
            assert R.beta_dot(sc, beta, mu_v)[i] == pytest.approx(0.0, abs=1e-12)
            mu_v[i] = -7.0
            assert R.beta_dot(sc, beta, mu_v)[i] == -7.0
            # at the lower edge b < 0: b*mu <= 0 for mu >= 0 -> mu; mu < 0 -> (1-p) mu = 0
            beta[i] = -lo - eps
            mu_v[i] = 5.0
            assert R.beta_dot(sc, beta, mu_v)[i] == 5.0
            mu_v[i] = -5.0
            assert R.beta_dot(sc, beta, mu_v)[i] == pytest.approx(0.0, abs=1e-12)
            # strictly inside: p < 0 -> mu
            beta[i] = 0.5 * (up - lo)
            assert R.beta_dot(sc, beta, mu_v)[i] == -5.0
            # in the ramp (0 < p < 1) pushing outwards: (1 - p) mu
            beta[i] = up + 0.5 * eps
            mu_v[i] = 4.0
            p = (beta[i] - up) * (beta[i] + lo) / (eps ** 2 + eps * (up + lo))
            assert 0.0 < p < 1.0
            assert R.beta_dot(sc, beta, mu_v)[i] == pytest.approx((1.0 - p) * 4.0, rel=1e-14)


# --- camera -------------------------------------------------------------------------------------
def test_case1_initial_pixel_and_eta(case1):
    L0, F0 = case1["robots"]["leader0"], case1["robots"]["follower0"]
    m, n, x_pf, y_pf = R.project(case1, L0, F0)
    assert m == 320.0 and x_pf == 3.0 and y_pf == 0.0
    assert n == pytest.approx(240.0 - 376.1587 * 0.3 / 3.0, rel=1e-15)
    assert n == pytest.approx(202.38413, abs=1e-9)
    c = R.controller(case1, L0, F0, case1["boundary"]["beta0"], 0.2, 0.0)
    assert c["eta"][0] == 0.0
    assert c["m"] == m and c["n"] == n


def _arc(pose, v, w, t):
    """Exact unicycle motion with constant (v, w) for time t."""
    x, y, th = pose
    if abs(w) < 1e-14:
        return np.array([x + v * t * math.cos(th), y + v * t * math.sin(th), th])
    return np.array([x + v / w * (math.sin(th + w * t) - math.sin(th)),
                     y - v / w * (math.cos(th + w * t) - math.cos(th)), th + w * t])


def test_pixel_rate_matches_finite_differences(experiment):
    sc = experiment
    L0 = np.array([0.3, 0.2, 0.35])
    F0 = np.array([-1.6, -0.7, 0.2])
    v_l, w_l, v_f, w_f = 0.4, 0.12, 0.7, -0.25
    md, nd = R.pixel_rate(sc, L0, F0, v_f, w_f, v_l)
    hstep = 1e-5
    mp, np_, _, _ = R.project(sc, _arc(L0, v_l, w_l, hstep), _arc(F0, v_f, w_f, hstep))
    mm, nm, _, _ = R.project(sc, _arc(L0, v_l, w_l, -hstep), _arc(F0, v_f, w_f, -hstep))
    assert md == pytest.approx((mp - mm) / (2 * hstep), rel=1e-7)
    assert nd == pytest.approx((np_ - nm) / (2 * hstep), rel=1e-7)


# --- obstacles ----------------------------------------------------------------------------------
def _with_obstacles(sc, centers, radii, **sim):
    s = copy.deepcopy(sc)
    s["obstacles"] = {"centers": [list(map(float, c)) for c in centers], "radii": list(map(float, radii))}
    s["sim"].update(sim)
    return R.load(s)


def test_obstacle_geometry_by_hand(case1):
    sc = _with_obstacles(case1, [[-2.0, 1.5], [-2.0, -1.2], [2.0, 0.5]], [0.5, 0.2, 0.3])
    L, F = [0.0, 0.0, 0.0], [-4.0, 0.0, 0.0]
    ot = R.obstacle_terms(sc, L, F)
    np.testing.assert_allclose(ot["lam"], [0.5, 0.5, -0.5], rtol=1e-15)
    np.testing.assert_allclose(ot["d"], [1.0, 1.0, 0.2], rtol=1e-14)
    np.testing.assert_allclose(ot["r_jf"], [2.0, math.hypot(2.0, 1.2) - 0.2, math.hypot(6.0, 0.5) - 0.3], rtol=1e-14)
    np.testing.assert_allclose(ot["r"], ot["r_jf"] - 0.8, rtol=1e-14)
    assert list(ot["left"]) == [True, False, True]
    # window selection (delta11 = 1.8): obstacle 3 (lam = -0.5, d = 0.2) beats obstacle 1
    assert ot["idx1"] == 2 and ot["idx2"] == 1
    e13, e05 = math.exp(-1 / 1.3), math.exp(-2.0)
    assert ot["f1"] == pytest.approx(e13 / (e13 + e05), rel=1e-14)
    assert ot["f2"] == 1.0
    rho1 = (0.0 + 0.8) - (0.5 - 0.3)       # (C(P_f) + r_f) - (C(c) - r_O)
    rho2 = (-1.2 + 0.2) - (0.0 - 0.8)      # (C(c) + r_O) - (C(P_f) - r_f)
    assert ot["rho1"] == pytest.approx(rho1, rel=1e-14)
    assert ot["rho2"] == pytest.approx(rho2, rel=1e-14)
    kp = sc["gains"]["kappa_p"]
    assert ot["T1"] == pytest.approx(ot["f1"] * math.exp(kp * rho1) / (0.2 * ot["r"][2]), rel=1e-13)
    assert ot["T2"] == pytest.approx(math.exp(kp * rho2) / (1.0 * ot["r"][1]), rel=1e-13)
    # strict: only 0 < lam < 1
    ot_s = R.obstacle_terms(_with_obstacles(sc, sc["obstacles"]["centers"], sc["obstacles"]["radii"],
                                            selection="strict"), L, F)
    assert ot_s["idx1"] == 0 and ot_s["f1"] == 1.0 and ot_s["rho1"] == pytest.approx(0.8 - 1.0)
    # segment: the obstacle ahead of the leader measures its distance to P_l
    ot_g = R.obstacle_terms(_with_obstacles(sc, sc["obstacles"]["centers"], sc["obstacles"]["radii"],
                                            line0="segment"), L, F)
    assert ot_g["d"][2] == pytest.approx(math.hypot(2.0, 0.5) - 0.3, rel=1e-14)
    assert ot_g["lam"][2] == pytest.approx(-0.5)
    assert ot_g["idx1"] == 0


def test_no_obstacle_selected_gives_zero_terms(case1):
    sc = _with_obstacles(case1, [[10.0, 3.0]], [0.5])   # lam = -2.5, outside every window
    ot = R.obstacle_terms(sc, [0.0, 0.0, 0.0], [-4.0, 0.0, 0.0])
    assert ot["idx1"] == -1 and ot["idx2"] == -1
    assert ot["f1"] == 0.0 and ot["T1"] == 0.0 and ot["f12"] == 0.0
    mu_v = R.mu(sc, np.array(sc["boundary"]["beta0"]), ot)
    km, bim = sc["gains"]["kappa_m"], sc["boundary"]["beta_inf_m"]
    assert mu_v[0] == -km * (-480.0 + bim)


# --- controller: closed-loop identity of (33)-(36) ------------------------------------------------
def test_closed_loop_eta_dynamics_identity(case2):
    """With h_hat = h and vartheta_hat = v_l/h, (8) under (36) gives eta_dot = -K1 sig^1.5 - K2 sig^0.5."""
    sc = _with_obstacles(case2, [[-1.5, 1.7], [-1.2, -1.9]], [0.5, 0.4])
    L = np.array([0.1, 0.2, 0.3])
    F = np.array([-2.9, 0.1, 0.05])
    beta = np.array([-300.0, 100.0, -20.0, 30.0])
    h = sc["robots"]["h"]
    v_l = 1.0
    c = R.controller(sc, L, F, beta, h, v_l / h)
    assert c["ot"]["f1"] > 0 and c["ot"]["f2"] > 0
    md, nd = R.pixel_rate(sc, L, F, c["v_f"], c["w_f"], v_l)
    e, bd = c["e"], c["beta_dot"]
    eta_dot_m = (1 / (e[0] - beta[0]) + 1 / (beta[1] - e[0])) * md \
        - bd[0] / (e[0] - beta[0]) - bd[1] / (beta[1] - e[0])
    eta_dot_n = (1 / (e[1] - beta[2]) + 1 / (beta[3] - e[1])) * nd \
        - bd[2] / (e[1] - beta[2]) - bd[3] / (beta[3] - e[1])
    K1, K2, eta = sc["gains"]["K1"], sc["gains"]["K2"], c["eta"]
    want = [-K1[i] * np.sign(eta[i]) * abs(eta[i]) ** 1.5 - K2[i] * np.sign(eta[i]) * abs(eta[i]) ** 0.5
            for i in range(2)]
    np.testing.assert_allclose([eta_dot_m, eta_dot_n], want, rtol=1e-9, atol=1e-12)


# --- events and simulate -------------------------------------------------------------------------
def test_event_order(case1):
    L = [0.0, 0.0, 0.0]
    assert R.check_events(case1, L, [-3.0, 0.0, math.pi], case1["boundary"]["beta0"]) == R.BEHIND
    # too close: n leaves the box before the leader collision is tested
    assert R.check_events(case1, L, [-1.0, 0.0, 0.0], case1["boundary"]["beta0"]) == R.FOV
    wide = copy.deepcopy(case1)
    wide["boundary"]["n_min"] = 0.0
    beta_wide = [-480.0, 160.0, -150.0, 40.0]
    assert R.check_events(wide, L, [-1.0, 0.0, 0.0], beta_wide) == R.COLLISION_LEADER
    assert R.check_events(case1, L, [-3.0, 0.0, 0.0], [-480.0, 160.0, 10.0, 40.0]) == R.BOUNDARY
    occ = _with_obstacles(case1, [[-1.5, 0.05]], [0.3])
    assert R.check_events(occ, L, [-3.0, 0.0, 0.0], occ["boundary"]["beta0"]) == R.OCCLUSION
    hit = _with_obstacles(case1, [[-3.0, 1.0]], [0.3])
    assert R.check_events(hit, L, [-3.0, 0.0, 0.0], hit["boundary"]["beta0"]) == R.COLLISION_OBSTACLE


def test_simulate_freezes_on_event(case1):
    sc = _with_obstacles(case1, [[-3.0, 1.0]], [0.3])
    r = R.simulate(sc, duration=0.01)
    assert r["event_status"] == R.COLLISION_OBSTACLE and r["event_time"] == 0.0
    assert np.all(r["status"] == R.COLLISION_OBSTACLE) and np.all(r["control"] == 0.0)
    np.testing.assert_array_equal(r["follower"], np.tile(sc["robots"]["follower0"], (10, 1)))
    np.testing.assert_array_equal(r["final_beta"], sc["boundary"]["beta0"])


def test_simulate_short_runs_ok(case1, experiment):
    r = R.simulate(case1, duration=0.5)
    assert r["event_status"] == R.OK and r["t"].shape == (500,) and np.isnan(r["event_time"])
    assert r["t"][-1] == pytest.approx(0.499)
    r = R.simulate(experiment, duration=5.0)
    assert r["event_status"] == R.OK and r["K"] == 100 and r["S"] == 10


# --- BatchStepper == scalar simulate --------------------------------------------------------------
def _variant(sc, **changes):
    s = copy.deepcopy(sc)
    for path, value in changes.items():
        if "__" in path:
            sec, key = path.split("__")
            s.setdefault(sec, {})[key] = value
        else:
            s[path] = copy.deepcopy(value)
    return R.load(s)


def _compare_batch(scs, K):
    bs = R.BatchStepper(scs)
    rec = bs.run(K, record=True)
    for b, sc in enumerate(scs):
        r = R.simulate(sc, duration=K * sc["sim"]["control_period"])
        np.testing.assert_array_equal(rec["status"][:, b], r["status"])
        tol = dict(rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(rec["leader"][:, b], r["leader"], **tol)
        np.testing.assert_allclose(rec["follower"][:, b], r["follower"], **tol)
        np.testing.assert_allclose(rec["beta"][:, b], r["beta"], **tol)
        np.testing.assert_allclose(rec["control"][:, b], r["control"], **tol)
        np.testing.assert_allclose(rec["h_hat"][:, b], r["h_hat"], **tol)
        np.testing.assert_allclose(rec["vartheta_hat"][:, b], r["vartheta_hat"], **tol)
        np.testing.assert_allclose(bs.follower[b], r["final_follower"], **tol)
        np.testing.assert_allclose(bs.leader[b], r["final_leader"], **tol)
        np.testing.assert_allclose(bs.beta[b], r["final_beta"], **tol)
        assert bs.h_hat[b] == pytest.approx(r["final_h_hat"], rel=1e-9, abs=1e-9)
        assert bs.vartheta_hat[b] == pytest.approx(r["final_vartheta_hat"], rel=1e-9, abs=1e-9)
        assert bs.status[b] == r["event_status"]
        if np.isnan(r["event_time"]):
            assert np.isnan(bs.event_time[b])
        else:
            assert bs.event_time[b] == r["event_time"]
    return bs


def test_batch_equals_scalar_no_obstacles(case1):
    scs = [
        case1,
        _variant(case1, robots__follower0=[-2.8, 0.3, 0.1], robots__h_hat0=0.35,
                 robots__vartheta_hat0=1.0, camera_model={"a_m": 360.0, "a_n": 390.0, "m0": 318.0, "n0": 243.0},
                 leader__t=[0.0, 0.2], leader__v=[1.0, 0.6], leader__omega=[0.1, -0.3]),
    ]
    _compare_batch(scs, 400)


def test_batch_equals_scalar_with_obstacles_and_events(case2):
    obst = [[-1.5, 1.8], [-1.4, -2.0], [3.0, 0.9], [-11.0, 22.5]]
    radii = [0.5, 0.4, 0.3, 1.0]
    scs = [
        case2,
        _variant(case2, obstacles__centers=obst, obstacles__radii=radii),
        _variant(case2, obstacles__centers=obst, obstacles__radii=radii, sim__selection="strict",
                 sim__line0="segment", robots__follower0=[-3.0, 0.2, 0.05]),
        # the follower starts on an obstacle: collision at t = 0, frozen from k = 0
        _variant(case2, obstacles__centers=[[-3.0, 1.0]] + obst[1:], obstacles__radii=[0.3] + radii[1:]),
        # the leader drives into the camera's way of an obstacle just ahead: an event mid-run
        _variant(case2, obstacles__centers=[[0.6, 0.1]] + obst[1:], obstacles__radii=[0.1] + radii[1:]),
    ]
    bs = _compare_batch(scs, 800)
    assert bs.status[3] == R.COLLISION_OBSTACLE
    assert bs.status[4] != R.OK and bs.event_time[4] > 0.0


def test_batch_equals_scalar_experiment(experiment):
    scs = [
        experiment,
        _variant(experiment, camera_model={"a_m": 390.0, "a_n": 365.0, "m0": 322.0, "n0": 236.0},
                 leader__t=[0.0, 1.0, 3.0], leader__v=[0.2, 0.3, 0.25], leader__omega=[0.0, 0.1, -0.05],
                 sim__line0="segment"),
    ]
    _compare_batch(scs, 120)


def test_nonfinite_event_scalar_and_batch(case1):
    bad = _variant(case1, robots__h_hat0=float("nan"))
    r = R.simulate(bad, duration=0.005)
    assert r["event_status"] == R.NONFINITE and r["event_time"] == 0.0
    assert np.all(r["control"] == 0.0)
    np.testing.assert_array_equal(r["final_follower"], bad["robots"]["follower0"])
    bs = R.BatchStepper([case1, bad])
    bs.run(5)
    assert list(bs.status) == [R.OK, R.NONFINITE]
    assert bs.event_time[1] == 0.0 and np.isnan(bs.event_time[0])
    np.testing.assert_array_equal(bs.follower[1], bad["robots"]["follower0"])


def test_leader_schedule_segments(case2):
    t1 = case2["leader"]["t"][1]
    assert R.leader_inputs(case2, 0.0) == (1.0, 0.1)
    assert R.leader_inputs(case2, np.nextafter(t1, 0.0)) == (1.0, 0.1)
    assert R.leader_inputs(case2, t1) == (1.0, 0.0)
    assert R.leader_inputs(case2, 1e6) == (1.0, 0.0)
    # RK4 with held inputs reproduces the exact arc to O(dt^5)
    pose = np.array([0.3, -0.2, 0.4])
    got = R.rk4_unicycle_step(pose, 1.3, 0.7, 1e-2)
    np.testing.assert_allclose(got, _arc(pose, 1.3, 0.7, 1e-2), atol=1e-12)
