"""``fj.grad_check``: is a gradient a user is about to rely on worth trusting? (issue 23)

A gradient of a long closed-loop rollout can be finite and still meaningless: past an
event, or over a chaotic horizon, it grows by tens of orders of magnitude and no longer
predicts how the cost changes (Metz et al. 2021, "Gradients are not all you need"). This
compares reverse-mode AD with central finite differences of the same function along the
gradient and a few random unit directions, and, for a function that returns one cost per
scenario, reports the per-scenario gradient norms and how much of the batch's gradient one
scenario carries. Pure JAX; any ``f`` of a pytree of float arrays.

    cost = lambda K1: fj.rollout(sc.replace(gains=sc.gains.replace(K1=K1)), cfg)[1].get("ise_m")
    rep = fj.grad_check(cost, sc.gains.K1)
    print(rep["message"])        # one line: agreement, or what to try
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

# |AD - FD| / max(|AD|, |FD|) above this along any direction: the gradient is not trusted
TOL = 1e-3
# a scenario whose gradient norm exceeds this multiple of the median dominates the batch
DOMINANCE = 100.0
ADVICE = ("try a shorter horizon (sim.duration, or truncated windows), the differentiable surrogate "
          "(SimConfig select_tau / smooth_sig, [surrogate]), forward mode (jax.jacfwd), or the training "
          "mode (SimConfig.training: no frozen rollouts); a robust batch estimator ([gradient] estimator = "
          "\"clip\") if one scenario dominates")


def _flat(x):
    leaves, tree = jax.tree_util.tree_flatten(x)
    for lf in leaves:
        if not jnp.issubdtype(jnp.asarray(lf).dtype, jnp.inexact):
            raise ValueError(f"grad_check: x must be a pytree of float arrays, got a leaf of dtype "
                             f"{jnp.asarray(lf).dtype}")
    shapes = [jnp.shape(lf) for lf in leaves]
    vec = jnp.concatenate([jnp.ravel(jnp.asarray(lf)) for lf in leaves]) if leaves else jnp.zeros(0)

    def unflat(v):
        out, i = [], 0
        for lf, s in zip(leaves, shapes):
            n = int(np.prod(s))
            out.append(jnp.reshape(v[i:i + n], s).astype(jnp.asarray(lf).dtype))
            i += n
        return jax.tree_util.tree_unflatten(tree, out)
    return vec, unflat


def grad_check(f, x, *, directions: int = 2, eps: float | None = None, seed: int = 0, tol: float = TOL) -> dict:
    """Check ``jax.grad`` of ``f`` at ``x`` against central finite differences.

    f: x -> a scalar, or a vector [B] of per-scenario costs (the check is then on their
    mean, and the per-scenario gradients are reported); x: a pytree of float arrays (use
    float64, ``jax_enable_x64``, for a meaningful finite difference). directions: random
    unit directions besides the gradient's own; eps: the difference step (default
    sqrt(float eps) x max(1, |x|)).

    Returns a dict: value, grad (like x), norm, finite, rel (per direction, |AD - FD| /
    max(|AD|, |FD|)), rel_max, and with a vector f: norms [B], g_med, g_max, dominance
    (max norm / median), n_nonfinite; ok (finite, rel_max <= tol, no dominance above
    DOMINANCE) and message (one line: the agreement, or what looks wrong and what to try).
    """
    if isinstance(directions, bool) or not isinstance(directions, int) or not 0 <= directions <= 100:
        raise ValueError(f"grad_check: directions must be an integer in [0, 100], got {directions!r}")
    vec, unflat = _flat(x)
    if vec.size == 0:
        raise ValueError("grad_check: x has no float entries to differentiate")
    shape = jax.eval_shape(f, x).shape          # traced only: nothing is computed twice
    per = len(shape) == 1
    if len(shape) > 1:
        raise ValueError(f"grad_check: f must return a scalar or a vector [B] of costs, got shape {shape}")
    fv = (lambda v: jnp.mean(f(unflat(v)))) if per else (lambda v: f(unflat(v)))
    if per:     # one reverse pass gives the per-scenario gradients and (their mean) the batch's
        costs, G = jax.jit(lambda v: (f(unflat(v)), jax.jacrev(lambda u: f(unflat(u)))(v)))(vec)
        G = np.asarray(G, np.float64)
        value, g = jnp.mean(costs), G.mean(axis=0)
    else:
        value, g = jax.value_and_grad(fv)(vec)
        g = np.asarray(g, np.float64)
    norm = float(np.sqrt(np.sum(g * g)))
    finite = bool(np.all(np.isfinite(g)) and np.isfinite(float(value)))
    if eps is None:
        eps = math.sqrt(float(jnp.finfo(vec.dtype).eps)) * max(1.0, float(jnp.max(jnp.abs(vec))))
    rng = np.random.default_rng(seed)
    dirs = [g / norm] if finite and norm > 0 else []
    dirs += [d / np.linalg.norm(d) for d in rng.standard_normal((directions, vec.size))]
    rel = []
    for d in dirs:
        du = jnp.asarray(d, vec.dtype)
        fd = (float(fv(vec + eps * du)) - float(fv(vec - eps * du))) / (2.0 * eps)
        ad = float(g @ d)
        r = abs(ad - fd) / max(abs(ad), abs(fd), 1e-12)
        rel.append(r if math.isfinite(r) else math.inf)
    rep = {"value": float(value), "grad": unflat(jnp.asarray(g)), "norm": norm, "finite": finite,
           "rel": rel, "rel_max": max(rel) if rel else math.nan, "eps": eps}
    why = []
    if per:
        norms = np.sqrt(np.sum(G * G, axis=1))
        ok_rows = np.isfinite(norms)
        med = float(np.median(norms[ok_rows])) if ok_rows.any() else math.nan
        gmax = float(np.max(norms[ok_rows])) if ok_rows.any() else math.nan
        dom = gmax / med if med > 0 else (math.inf if gmax > 0 else 1.0)
        rep.update(norms=norms, g_med=med, g_max=gmax, dominance=dom, n_nonfinite=int((~ok_rows).sum()))
        if rep["n_nonfinite"]:
            why.append(f"{rep['n_nonfinite']} of {norms.size} scenarios have a non-finite gradient")
        if dom > DOMINANCE:
            why.append(f"one scenario's gradient is {dom:.3g}x the median (scenario {int(np.nanargmax(norms))})")
    if not finite:
        why.append("the gradient is not finite")
    elif rep["rel_max"] > tol:
        why.append(f"AD and central differences (step {eps:.2g}) disagree by up to {rep['rel_max']:.2g} "
                   f"(|g| = {norm:.3g})")
    rep["ok"] = not why
    rep["message"] = (f"gradient ok: |g| = {norm:.3g}, AD and central differences agree to {rep['rel_max']:.2g} "
                      f"along {len(rel)} directions" if not why else
                      "gradient not to be trusted: " + "; ".join(why) + "; " + ADVICE)
    return rep
