"""fj.grad_check: AD against central differences, per-scenario norms and dominance, and a
one-line verdict that says what to try (issue 23). The functions here have known answers."""
import jax.numpy as jnp
import numpy as np
import pytest

import ftibvs_jax as fj


def test_a_smooth_function_agrees():
    x = {"a": jnp.asarray([0.3, -1.2]), "b": jnp.asarray(2.0)}
    rep = fj.grad_check(lambda p: jnp.sum(p["a"] ** 2) * p["b"] + jnp.sin(p["b"]), x)
    assert rep["ok"] and rep["finite"] and rep["rel_max"] < 1e-7
    np.testing.assert_allclose(rep["grad"]["a"], 2 * np.array([0.3, -1.2]) * 2.0)
    np.testing.assert_allclose(rep["grad"]["b"], 0.09 + 1.44 + np.cos(2.0))
    assert rep["message"].startswith("gradient ok") and len(rep["rel"]) == 3


def test_a_gradient_that_does_not_predict_the_cost_is_flagged():
    # a kink the gradient cannot see at a finite step: AD says 1, differences across it ~0
    f = lambda x: jnp.sum(jnp.abs(x))
    rep = fj.grad_check(f, jnp.asarray([1e-9, -1e-9]), eps=1e-3, directions=0)
    assert not rep["ok"] and "disagree" in rep["message"] and "shorter horizon" in rep["message"]


def test_non_finite_and_dominating_scenarios_are_named():
    w = jnp.asarray([1.0, 1.0, 1e6, 1.0])
    rep = fj.grad_check(lambda x: w * jnp.sum(x ** 2), jnp.asarray([0.5, 0.5]))
    assert rep["dominance"] == pytest.approx(1e6) and not rep["ok"]
    assert "scenario 2" in rep["message"] and "estimator" in rep["message"]
    rep = fj.grad_check(lambda x: jnp.stack([jnp.sum(x), jnp.sqrt(x[0] - 1.0)]), jnp.asarray([0.5, 0.5]))
    assert rep["n_nonfinite"] >= 1 and not rep["finite"] and not rep["ok"]   # (0 * nan poisons the other row too)
    assert "non-finite gradient" in rep["message"]


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="directions must be an integer"):
        fj.grad_check(jnp.sum, jnp.ones(2), directions=-1)
    with pytest.raises(ValueError, match="pytree of float arrays"):
        fj.grad_check(jnp.sum, jnp.ones(2, jnp.int32))
    with pytest.raises(ValueError, match="a scalar or a vector"):
        fj.grad_check(lambda x: jnp.ones((2, 2)) * x[0], jnp.ones(2))
