"""The differentiable surrogate (DESIGN 8, issue 14): soft obstacle selection
(``sim.select_tau``), sig smoothing (``sim.smooth_sig``) and the soft barrier metric.

Cheap by construction: short horizons, one compiled program per static config, shared
through module-scoped fixtures.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ftibvs_jax as fj
from ftibvs_jax import metrics, obstacles

# A random 3-obstacle Case II field (the sweeps' obstacle_field generator, placement
# "path", seed 3, scenario 0; copied here so the test does not build a sweep).
FIELD_CENTERS = np.array([[6.28439681, -1.64148229], [6.92745957, 6.89976772], [12.99597152, 4.87248394]])
FIELD_RADII = np.array([0.99286714, 0.76529122, 0.95174708])
TUNED = ("K1", "K2", "kappa_m", "kappa_n", "kappa_p", "k1", "k2")


# ---------------------------------------------------------------------------------- config
def test_defaults_are_the_exact_law():
    cfg = fj.SimConfig()
    assert cfg.select_tau == 0.0 and cfg.smooth_sig == 0.0 and not cfg.is_surrogate
    sur = cfg.replace(select_tau=0.05, smooth_sig=0.01)
    assert sur.is_surrogate and sur.exact_law() == cfg
    assert cfg.replace(smooth_sig=0.01).is_surrogate and cfg.replace(select_tau=0.1).is_surrogate


@pytest.mark.parametrize("kw, msg", [
    (dict(select_tau=-0.1), r"sim.select_tau must be a finite number >= 0 \(m\), got -0.1"),
    (dict(select_tau=float("inf")), r"sim.select_tau must be a finite number >= 0"),
    (dict(select_tau=float("nan")), r"sim.select_tau must be a finite number >= 0"),
    (dict(select_tau=True), r"sim.select_tau must be a finite number"),
    (dict(select_tau="0.1"), r"sim.select_tau must be a finite number"),
    (dict(select_tau=0.1, selection="strict"), r'sim.select_tau = 0.1 m \(soft selection\) needs sim.selection = "window"'),
])
def test_select_tau_validation_names_the_field(kw, msg):
    with pytest.raises(ValueError, match=msg):
        fj.SimConfig(**kw)
    fj.SimConfig(select_tau=0.1)                  # and a valid value passes


def test_exact_law_traces_no_soft_selection():
    """With select_tau = 0 the controller's traced program has no sigmoid (the soft rule's
    primitive), with select_tau > 0 it has: the surrogate is a static switch."""
    sc, cfg, _ = fj.load("case2")

    def prims(c):
        def f(s):
            st, run, _ = fj.rollout(s, c.replace(duration=0.01, record_every=0))
            return run.ints
        return str(jax.make_jaxpr(f)(sc))
    assert "logistic" not in prims(cfg)
    assert "logistic" in prims(cfg.replace(select_tau=0.05))


# ------------------------------------------------------------------------- soft selection
def _lidar_at(L, F, obs):
    return obstacles.lidar(L[0], L[1], F[0], F[1], jnp.cos(L[2]), jnp.sin(L[2]), obs)


def test_soft_selection_tends_to_the_hard_choice_and_is_smooth():
    """At a Case II pose with a left and a right obstacle selected: tau -> 0 gives the hard
    activation; a finite tau gives a weighted average; an obstacle on the other side never
    takes a side's weight (the hard rule's "no candidate" is f = 0 for the soft rule too)."""
    sc, _, _ = fj.load("case2")
    bd, r_f, kp = sc.boundary, sc.robots.r_f, sc.gains.kappa_p
    # a pose of the exact Case II rollout at t = 10 s (O1 = obstacle 0, O2 = obstacle 3)
    L, F = np.array([8.4147, 4.597, 1.0]), np.array([5.9941, 2.7225, 0.4028])
    li = _lidar_at(L, F, sc.obstacles)
    hard = obstacles.activate(li, r_f, bd, kp)
    assert int(hard.idx1) >= 0 and int(hard.idx2) >= 0
    v = lambda a: np.array([a.f1, a.f2, a.T1, a.T2, a.rho1, a.rho2])
    for tau in (1e-6, 1e-9):
        np.testing.assert_allclose(v(obstacles.activate(li, r_f, bd, kp, tau=tau)), v(hard), rtol=1e-12, atol=1e-15)
    soft = obstacles.activate(li, r_f, bd, kp, tau=0.5)
    assert not np.allclose(v(soft), v(hard), rtol=1e-3)
    # all obstacles on one side: the other side is empty for both rules
    li_left = li.replace(left=jnp.ones_like(li.left), offset=jnp.abs(li.offset) + 1.0)
    for tau in (1e-6, 0.05):
        a = obstacles.activate(li_left, r_f, bd, kp, tau=tau)
        assert abs(float(a.f2)) < 1e-12 and abs(float(a.T2)) < 1e-12
    # smooth where the hard rule jumps: move obstacle 3 across the right window's end
    # (lam from inside to outside), f2 of the soft rule changes continuously
    def f2_of(shift, tau):
        l2 = li.replace(lam=li.lam.at[3].set(li.lam[3] + shift))
        return obstacles.activate(l2, r_f, bd, kp, tau=tau).f2
    shifts = jnp.linspace(-3.0, 1.0, 401)
    f2s = np.asarray(jax.vmap(lambda s: f2_of(s, 0.05))(shifts))
    assert np.max(np.abs(np.diff(f2s))) < 0.05
    grads = np.asarray(jax.vmap(jax.grad(lambda s: f2_of(s, 0.05)))(shifts))
    assert np.all(np.isfinite(grads))


# ------------------------------------------------------------- rollouts: tau, eps -> 0
@pytest.fixture(scope="module")
def case2_records():
    sc, cfg, _ = fj.load("case2")
    cfg = cfg.replace(duration=13.0, record_every=1)
    run = jax.jit(lambda s, c: fj.rollout(s, c), static_argnums=1)
    out = {}
    for key, c in {"exact": cfg, "tiny": cfg.replace(select_tau=1e-6, smooth_sig=1e-9),
                   "tau": cfg.replace(select_tau=1e-3), "eps": cfg.replace(smooth_sig=1e-4)}.items():
        st, r, rec = run(sc, c)
        out[key] = (int(st.status), jax.tree_util.tree_map(np.asarray, rec))
    return out


def _dev(a, b):
    """max |follower position difference| (m), max |e difference| (px)."""
    return (np.max(np.abs(a["follower"][:, :2] - b["follower"][:, :2])),
            np.max(np.abs(a["error"] - b["error"])))


def test_tau_and_eps_to_zero_recover_the_exact_trajectory(case2_records):
    """Case II over 13 s, in which both sides select obstacles: the surrogate with
    tau = 1e-6 m and eps = 1e-9 reproduces the exact law's trajectory to 1e-9 m and 1e-7
    px; tau = 1e-3 m alone and eps = 1e-4 alone stay within 1e-4 m and 1e-2 px."""
    st, ex = case2_records["exact"]
    assert st == 0
    sel = ex["sel"]
    assert (sel[:, 0] >= 0).sum() > 100 and (sel[:, 1] >= 0).sum() > 100   # obstacles selected
    assert len(np.unique(sel[:, 0][sel[:, 0] >= 0])) + len(np.unique(sel[:, 1][sel[:, 1] >= 0])) >= 2
    for key, tol_x, tol_e in (("tiny", 1e-9, 1e-7), ("tau", 1e-4, 1e-2), ("eps", 1e-4, 1e-2)):
        s2, rec = case2_records[key]
        assert s2 == 0
        dx, de = _dev(rec, ex)
        assert dx < tol_x and de < tol_e, (key, dx, de)
    assert _dev(case2_records["tiny"][1], ex)[0] < _dev(case2_records["tau"][1], ex)[0]


# ---------------------------------------------------------------------- AD vs differences
def _field_cost(cfg):
    sc, _, _ = fj.load("case2")
    sc = sc.replace(obstacles=fj.Obstacles(jnp.asarray(FIELD_CENTERS), jnp.asarray(FIELD_RADII)))
    g0 = sc.gains

    def J(x):
        out, i = {}, 0
        for k in TUNED:
            n = int(np.size(getattr(g0, k)))
            out[k] = getattr(g0, k) * jnp.exp(x[i:i + n].reshape(np.shape(getattr(g0, k))))
            i += n
        _, run, _ = fj.rollout(sc.replace(gains=g0.replace(**out)), cfg)
        return (run.get("ise_m") + run.get("ise_n")) / cfg.duration + run.get("pen_obstacle") + metrics.barrier(run)
    return J


def test_surrogate_ad_agrees_with_central_differences_on_an_obstacle_field():
    """3 random obstacles, 8 s, every tuned gain along one random direction (log gains):
    forward-mode AD of the surrogate (tau = 0.05 m, eps = 0.01) agrees with central
    differences at h = 1e-3, 1e-5 and 1e-6 to 1e-5 relative (one compiled program)."""
    _, cfg, _ = fj.load("case2")
    cfg = cfg.replace(duration=8.0, record_every=0, select_tau=0.05, smooth_sig=0.01)
    J = _field_cost(cfg)
    D = 9
    v = np.random.default_rng(0).normal(size=D)
    v /= np.linalg.norm(v)
    hs = np.array([1e-3, 1e-5, 1e-6])
    X = np.concatenate([hs[:, None] * v, -hs[:, None] * v, np.zeros((1, D))])
    vals, ds = jax.jit(jax.vmap(lambda x: jax.jvp(J, (x,), (jnp.asarray(v),))))(jnp.asarray(X))
    vals, ad = np.asarray(vals), float(ds[-1])
    fd = (vals[:3] - vals[3:6]) / (2 * hs)
    assert np.isfinite(ad) and abs(ad) > 0
    np.testing.assert_allclose(fd, ad, rtol=1e-5)


# ------------------------------------------------------------------------------- barrier
def test_barrier_grows_as_a_margin_nears_zero_and_is_largest_without_ok_instants():
    mins = np.array([[3.0, 20.0, 1.0, 1.0, 1.0], [3.0, 20.0, 1.0, 0.05, 1.0],
                     [3.0, 20.0, 1.0, 0.0, 1.0], [np.inf] * 5])
    n_ok = np.array([10, 10, 10, 0])
    run = fj.sim.Running(mins=mins, ints=np.zeros((4, len(metrics.INT_KEYS))), peaks=np.zeros((4, 2)),
                         settle=np.zeros((4, 2)), final_error=np.zeros((4, 2)), n_ok=n_ok)
    b = metrics.barrier(run)
    assert b[0] < b[1] < b[2] < b[3]
    phi = lambda x: -np.log(1 - np.exp(-(x + metrics.BARRIER_X0)))
    np.testing.assert_allclose(b[3], 5 * phi(0.0), rtol=1e-12)
    np.testing.assert_allclose(b[2] - b[0], phi(0.0) - phi(10.0), rtol=1e-12)
    assert metrics.named(run, 0.01)["barrier"].shape == (4,)
    # finite gradient everywhere, also at a zero margin and an absent one
    g = jax.grad(lambda m: metrics.barrier(run.replace(mins=m, n_ok=jnp.asarray(n_ok))).sum())(jnp.asarray(mins))
    assert np.all(np.isfinite(np.asarray(g)))
