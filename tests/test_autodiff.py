"""fj.forward_jacobian (one JVP per input entry, in sequence) against jax.jacfwd, and the
"auto" gradient mode's choice. Pure functions: no rollout is compiled here (the tuning and
falsification tests take forward-mode gradients of rollouts through it)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ftibvs_jax as fj
from ftibvs_jax.autodiff import FORWARD_MAX_PARAMS, resolve_grad_mode


def _f(x):
    a, b = x["a"], x["b"]
    out = {"s": jnp.sum(a ** 2) * b[0, 1], "v": jnp.sin(a) * jnp.sum(b), "m": jnp.outer(a, b[1])}
    return out, {"aux": a * 2.0, "n": jnp.sum(b)}


def test_forward_jacobian_equals_jacfwd_on_pytrees_with_aux():
    x = {"a": jnp.asarray([0.5, -1.25, 2.0]), "b": jnp.asarray([[1.5, -0.5], [0.25, 3.0]])}
    J1, aux1 = jax.jacfwd(_f, has_aux=True)(x)
    J2, aux2 = jax.jit(fj.forward_jacobian(_f, has_aux=True))(x)
    assert jax.tree_util.tree_structure(J1) == jax.tree_util.tree_structure(J2)
    for p, q in zip(jax.tree_util.tree_leaves(J1), jax.tree_util.tree_leaves(J2)):
        assert p.shape == q.shape
        np.testing.assert_allclose(q, p, rtol=1e-12, atol=1e-12)
    for p, q in zip(jax.tree_util.tree_leaves(aux1), jax.tree_util.tree_leaves(aux2)):
        np.testing.assert_allclose(q, p, rtol=0, atol=0)
    # by hand: d/da_i sum(a^2) b01 = 2 a_i b01
    np.testing.assert_allclose(J2["s"]["a"], 2 * x["a"] * x["b"][0, 1], rtol=1e-12)


def test_forward_jacobian_of_a_vector_function_and_under_vmap():
    f = lambda th, c: jnp.stack([th[0] * th[1], c * jnp.exp(th[1])])    # c: held fixed
    th = jnp.asarray([[0.3, -0.7], [1.1, 0.2]])
    got = jax.vmap(fj.forward_jacobian(f), in_axes=(0, None))(th, 2.0)
    want = np.stack([[[t[1], t[0]], [0.0, 2.0 * np.exp(t[1])]] for t in np.asarray(th)])
    np.testing.assert_allclose(got, want, rtol=1e-12)


def test_forward_jacobian_refuses_what_has_no_direction():
    with pytest.raises(ValueError, match="at least one float"):
        fj.forward_jacobian(lambda x: x)(jnp.zeros(0))
    with pytest.raises(ValueError, match="dtype int"):
        fj.forward_jacobian(lambda x: x)(jnp.arange(3))


def test_auto_mode_takes_forward_up_to_the_crossover():
    assert resolve_grad_mode("auto", 1) == "forward"
    assert resolve_grad_mode("auto", FORWARD_MAX_PARAMS) == "forward"
    assert resolve_grad_mode("auto", FORWARD_MAX_PARAMS + 1) == "reverse"
    assert resolve_grad_mode("reverse", 1) == "reverse" and resolve_grad_mode("forward", 13) == "forward"
    with pytest.raises(ValueError, match="grad_mode must be one of"):
        resolve_grad_mode("backward", 2)
