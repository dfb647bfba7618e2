"""``fj.forward_jacobian``: forward-mode derivatives that keep the step's layout (issue 22).

``jax.jacfwd`` pushes all D input directions through a function at once (a vmap over the
basis). Through a batched rollout that adds a short axis of D beside the scenario axis, and
XLA:CPU compiles the step's kernels for it far worse: a Case II batch (B = 256, float64,
2,000 instants) costs 36.8x its forward for D = 4 with ``jax.jacfwd`` and 7.1x with one JVP
per direction in sequence (``benchmarks/bench_grad_memory.py``, variants ``jacfwd4`` and
``jvp4``; without obstacles the two are close, 5.8x and 5.2x). This module does the latter:
a ``lax.map`` over the basis, each step one ``jax.jvp`` (the primal recomputed with it,
1.3-1.7x a forward evaluation), so the cost is ~D forward evaluations and the memory that
of one, whatever the horizon. Reverse mode with the
checkpointed scan costs ~5 forward evaluations whatever D (design §8): forward mode is the
cheaper gradient for up to about 3 parameters.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree


def forward_jacobian(f, has_aux: bool = False):
    """The Jacobian of ``f`` in its first argument as ``jax.jacfwd(f, has_aux=has_aux)(x,
    *args)`` returns it (for every output leaf, a pytree like ``x`` of shape out.shape +
    leaf.shape), by one forward-mode JVP per entry of ``x`` run in sequence (``lax.map``).

    ``x``: a pytree of float arrays; further arguments are held fixed. With ``has_aux``,
    ``f`` returns (output, aux) and the result is (jacobian, aux).
    """
    def jac(x, *args):
        flat, unravel = ravel_pytree(x)
        if flat.size == 0 or not jnp.issubdtype(flat.dtype, jnp.inexact):
            raise ValueError(f"forward_jacobian: x must hold at least one float, got {flat.size} "
                             f"entries of dtype {flat.dtype}")
        D = flat.size
        g = lambda xf: f(unravel(xf), *args)

        def one(v):
            if has_aux:
                return jax.jvp(g, (flat,), (v,), has_aux=True)[1:]
            return jax.jvp(g, (flat,), (v,))[1], None

        tangents, aux = jax.lax.map(one, jnp.eye(D, dtype=flat.dtype))

        def to_x(t):                                   # [D, *out] -> x-like, leaves [*out, *leaf]
            t = jnp.moveaxis(t, 0, -1)
            out = t.shape[:-1]
            parts = jax.vmap(unravel)(t.reshape(-1, D))
            return jax.tree_util.tree_map(lambda p: p.reshape(out + p.shape[1:]), parts)

        J = jax.tree_util.tree_map(to_x, tangents)
        if has_aux:
            return J, jax.tree_util.tree_map(lambda a: a[0], aux)
        return J
    return jac


# "auto" takes forward mode up to this many parameters. Measured (bench_grad_memory.py,
# T = 2,000, B = 256, float64): one JVP costs 1.3 (Case I) - 1.7 (Case II) forward
# evaluations, the checkpointed reverse pass 4.0 - 5.0, so they cross between 2 and 3
# parameters; at 3 forward mode is about as fast and compiles in half the time.
FORWARD_MAX_PARAMS = 3
GRAD_MODES = ("auto", "reverse", "forward")


def resolve_grad_mode(mode: str, n_params: int) -> str:
    """"reverse" or "forward": ``mode`` itself, or for "auto" forward up to
    FORWARD_MAX_PARAMS parameters and reverse above."""
    if mode not in GRAD_MODES:
        raise ValueError(f"grad_mode must be one of {GRAD_MODES}, got {mode!r}")
    if mode == "auto":
        return "forward" if n_params <= FORWARD_MAX_PARAMS else "reverse"
    return mode
