"""The differentiable surrogate (design §8, issue 14): soft obstacle selection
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
def _act(li, tau, sc):
    a = obstacles.activate(li, sc.robots.r_f, sc.boundary, sc.gains.kappa_p, tau=tau)
    return jnp.stack([a.f1, a.f2, a.T1, a.T2, a.rho1, a.rho2, a.idx1, a.idx2])


def _probe(sc, L, F):
    """Every activation the selection test reads: one vmapped program per tau (0, 1e-6,
    0.05 m) over a stack of LiDAR readings [pose, all-left, far all-left, 301 scan]."""
    li = obstacles.lidar(L[0], L[1], F[0], F[1], jnp.cos(L[2]), jnp.sin(L[2]), sc.obstacles)
    li_left = li.replace(left=jnp.ones_like(li.left), offset=jnp.abs(li.offset) + 1.0)
    # every obstacle >= 20 m on the left: the right side's weights are ~1e-170, where the
    # gradient of a normalisation P / sum P overflows (1 / (sum P)^2)
    li_far = li_left.replace(offset=li_left.offset + 20.0)
    shifts = jnp.linspace(0.0, -0.9, 301)        # obstacle 3's lam from -0.38 to -1.28
    scan = jax.vmap(lambda x: li.replace(lam=li.lam.at[3].add(x)))(shifts)
    stack = jax.tree_util.tree_map(lambda *x: jnp.concatenate([jnp.stack(x[:3]), x[3]]), li, li_left, li_far, scan)

    def vg(tau, grad):
        one = lambda l: _act(l, tau, sc)
        if not grad:
            return jax.jit(jax.vmap(one))(stack), None
        return jax.jit(jax.vmap(lambda l: (one(l), jax.grad(lambda m: one(m)[:4].sum())(l))))(stack)
    return {tau: jax.tree_util.tree_map(np.asarray, vg(tau, tau == 0.05)) for tau in (0.0, 1e-6, 0.05)}


def test_soft_selection_tends_to_the_hard_choice_and_is_smooth():
    """At a Case II pose (t = 10 s of the exact rollout) where O1 = obstacle 0 and O2 =
    obstacle 3 are selected: tau -> 0 gives the hard activation; tau = 0.05 m a weighted
    average close to it; an obstacle on the other side never takes a side's weight (the hard rule's
    "no candidate" is f = 0 for the soft rule too), with finite gradients even 20 m away;
    and the soft f2 is continuous, with finite derivatives, where obstacle 3 leaves the
    window (the hard f2 jumps there)."""
    sc, _, _ = fj.load("case2")
    sc = jax.tree_util.tree_map(jnp.asarray, sc)
    L, F = np.array([8.4147, 4.597, 1.0]), np.array([5.9941, 2.7225, 0.4028])
    r = _probe(sc, L, F)
    (hard, _), (tiny, _), (soft, grad) = r[0.0], r[1e-6], r[0.05]
    assert tuple(hard[0, 6:]) == (0, 3)
    np.testing.assert_allclose(tiny[0], hard[0], rtol=1e-12, atol=1e-15)
    # all-left (rho2 of the empty side is not used: T2 = 0)
    np.testing.assert_allclose(tiny[1, :5], hard[1, :5], rtol=1e-12, atol=1e-15)
    rel = np.max(np.abs(soft[0, :6] - hard[0, :6]) / np.abs(hard[0, :6]))
    assert 1e-8 < rel < 1e-3               # tau = 0.05 m: a weighted average, near the hard one here
    assert np.all(np.abs(hard[1:3, [1, 3]]) < 1e-12) and np.all(np.abs(soft[1:3, [1, 3]]) < 1e-12)
    f2 = soft[3:, 1]
    assert f2[0] > 0.5 and f2[-1] < 1e-6 and hard[3, 1] > 0.5 and hard[-1, 1] == 0.0
    assert np.max(np.abs(np.diff(f2))) < 0.05
    leaves = jax.tree_util.tree_leaves(grad)
    assert all(np.all(np.isfinite(x)) for x in leaves)
    assert np.any(np.asarray(grad.offset)[2] != 0)                 # the far case has a gradient


# ------------------------------------------------------------- rollouts: tau, eps -> 0
@pytest.fixture(scope="module")
def case2_records():
    """Case II over 10.5 s (O1 = obstacle 0 from t = 0, O2 = obstacle 3 from 8.7 s):
    the exact law and the surrogate with tau = 1e-6 m, eps = 1e-9, every instant recorded."""
    sc, cfg, _ = fj.load("case2")
    cfg = cfg.replace(duration=10.5, record_every=1)
    run = jax.jit(lambda s, c: fj.rollout(s, c), static_argnums=1)
    out = {}
    for key, c in {"exact": cfg, "tiny": cfg.replace(select_tau=1e-6, smooth_sig=1e-9)}.items():
        st, r, rec = run(sc, c)
        out[key] = (int(st.status), jax.tree_util.tree_map(np.asarray, rec), r)
    return out


def test_tau_and_eps_to_zero_recover_the_exact_trajectory(case2_records):
    """Both sides select obstacles; the surrogate at tau = 1e-6 m, eps = 1e-9 follows the
    exact law's trajectory to 1e-9 m and its errors e to 1e-7 px at every instant, with the
    same selections, and its running metrics to 1e-9 relative. (Finite tau and eps are
    checked against the hard activation in the test above; the bias of tau = 0.01-0.1 m
    is measured by benchmarks/grad_quality.py.)"""
    st, ex, run_ex = case2_records["exact"]
    s2, rec, run = case2_records["tiny"]
    assert st == 0 and s2 == 0
    sel = ex["sel"]
    assert (sel[:, 0] == 0).sum() > 500 and (sel[:, 1] == 3).sum() > 100   # both sides selected
    assert np.max(np.abs(rec["follower"][:, :2] - ex["follower"][:, :2])) < 1e-9
    assert np.max(np.abs(rec["error"] - ex["error"])) < 1e-7
    assert np.mean(rec["sel"] == sel) > 0.99
    np.testing.assert_allclose(run.ints, run_ex.ints, rtol=1e-9)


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
    """3 random obstacles, 5 s, every tuned gain along one random direction (log gains):
    forward-mode AD of the surrogate (tau = 0.05 m, eps = 0.01) agrees with central
    differences at h = 1e-3, 1e-5 and 1e-6 to 1e-5 relative (one compiled program)."""
    _, cfg, _ = fj.load("case2")
    cfg = cfg.replace(duration=5.0, record_every=0, select_tau=0.05, smooth_sig=0.01)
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
