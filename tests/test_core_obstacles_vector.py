"""Fields of more than UNROLL_MAX obstacles take the vector form (obstacles.vectorised):
its rollout against the NumPy reference, and its selections (hard, soft, straight-through)
and their gradients against the unrolled form on the same readings."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ftibvs_jax as fj
from ftibvs_jax import obstacles as O
from tests._helpers import all_eqns, rel_err, to_jax, variant
from tests.reference import ftibvs_ref as R

FAR = [[60.0, -40.0], [-70.0, 90.0], [0.0, 150.0], [120.0, 10.0], [-90.0, -80.0], [40.0, 200.0],
       [-150.0, 30.0], [80.0, 120.0]]


def _case2_12():
    """Case II's four obstacles interleaved with eight far ones (N = 12 > UNROLL_MAX)."""
    c = R.load("case2")["obstacles"]["centers"]
    centers = [FAR[0], c[0], FAR[1], FAR[2], c[1], FAR[3], c[2], FAR[4], FAR[5], c[3], FAR[6], FAR[7]]
    return variant("case2", **{"obstacles.centers": centers, "obstacles.radii": [1.0] * 12})


def test_vector_form_is_taken_past_unroll_max():
    assert not O.vectorised(O.UNROLL_MAX) and O.vectorised(O.UNROLL_MAX + 1)


def test_twelve_obstacle_rollout_matches_reference():
    d = _case2_12()
    sc, cfg = to_jax(d)
    cfg = cfg.replace(duration=30.0)
    res = fj.simulate(sc, cfg)
    ref = R.simulate(d, duration=30.0)
    np.testing.assert_array_equal(res.record["status"], ref["status"])
    for k in ("follower", "pixel", "beta", "control", "h_hat", "vartheta_hat"):
        assert rel_err(res.record[k], ref[k]) <= 1e-9, k
    # the horizon covers the first encounter, on both sides, with a real obstacle (index 1)
    assert res.record["f"][:, 0].max() == 1.0 and res.record["f"][:, 1].max() == 1.0
    assert 1 in set(res.record["sel"][res.record["f"][:, 0] == 1.0, 0])


def _readings(n_fields=4, N=O.UNROLL_MAX + 1):
    """n_fields random fields of N obstacles around Line 0 (leader at 0, follower at (4, -1))."""
    rng = np.random.default_rng(0)
    c = jnp.asarray(rng.uniform(-6, 6, (n_fields, N, 2)))
    r = jnp.asarray(rng.uniform(0.3, 1.2, (n_fields, N)))
    return jax.vmap(lambda c_, r_: O.lidar(0.0, 0.0, 4.0, -1.0, 0.6, 0.8, fj.Obstacles(c_, r_), False))(c, r)


@pytest.mark.parametrize("tau,st", [(0.0, False), (0.05, False)])   # (straight-through composes these two)
def test_selection_vector_equals_unrolled(monkeypatch, tau, st):
    """Fields of 5 obstacles, the vector form forced (UNROLL_MAX = 4): its code does not
    depend on N, while the unrolled form's soft order is N x N pairs of unrolled code (at
    N = 9 its compile was most of this file's time)."""
    sc, _ = to_jax(R.load("case2"))
    bd, li = sc.boundary, _readings(8, 5)
    monkeypatch.setattr(O, "UNROLL_MAX", 4)

    def run():      # traced anew on each call: UNROLL_MAX is read at trace time
        def act(li_, k):
            a = O.activate(li_, sc.robots.r_f, bd, k, "window", tau, 0.0, st)
            return a.T1 + 2.0 * a.T2 + 3.0 * a.f12, a
        f = jax.vmap(jax.value_and_grad(act, argnums=(0, 1), has_aux=True), in_axes=(0, None))
        return jax.jit(f)(li, 0.7)

    (_, a_v), g_v = run()
    monkeypatch.setattr(O, "UNROLL_MAX", 64)
    (_, a_u), g_u = run()
    for f in ("f1", "f2", "f12", "T1", "T2", "rho1", "rho2"):
        np.testing.assert_allclose(getattr(a_v, f), getattr(a_u, f), rtol=1e-12, atol=1e-14, err_msg=f)
    np.testing.assert_array_equal(a_v.idx1, a_u.idx1)
    np.testing.assert_array_equal(a_v.idx2, a_u.idx2)
    assert (a_v.idx1 >= 0).any() and (a_v.idx2 >= 0).any() and (a_v.f1 > 0).any()
    for x, y in zip(jax.tree_util.tree_leaves(g_v), jax.tree_util.tree_leaves(g_u)):
        np.testing.assert_allclose(x, y, rtol=1e-10, atol=1e-12)


def test_hard_vector_selection_reduces_over_the_obstacles_three_times_a_side():
    """The guard of issue 22's obstacle cost: each side's hard selection is a min of d, a min
    of the index at it and an any (3 reductions over N); its readings are indexed at the
    selected obstacle, not summed one-hot over N (five reductions more a side, each
    recomputing every obstacle's readings: 1.5x slower at N = 32)."""
    sc, _ = to_jax(R.load("case2"))
    li = jax.tree_util.tree_map(lambda x: x[0], _readings(1, 32))
    jaxpr = jax.make_jaxpr(lambda li_: O.activate(li_, sc.robots.r_f, sc.boundary, 0.7))(li)
    reductions = [e.primitive.name for e in all_eqns(jaxpr.jaxpr) if e.primitive.name.startswith(("reduce_", "argm"))]
    assert sorted(reductions) == ["reduce_min"] * 4 + ["reduce_or"] * 2, reductions
