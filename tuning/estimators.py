"""Gradient estimators of the tuning loss over one vmapped batch, and their health.

The batch loss is the mean of per-scenario costs c_i(theta). Its plain gradient, the mean of
the per-scenario gradients g_i, is dominated among obstacles by the few scenarios whose
gradient explodes (a selection flip, the stiff barrier (32) just before an event): measured
per-scenario norms span 1e-2 .. 1e5 on ``obstacles_soft`` (docs/tutorial-tuning.md §7). An ``Estimator``
(static, hashable: part of the compiled step's key) says how the g_i are combined:

  mean       (1/n) sum g_i                     (the plain batch gradient)
  clip       (1/n) sum g_i min(1, k med|g| / |g_i|)   (per-scenario clipping to k x the median norm)
  normalise  med|g| (1/n) sum g_i / |g_i|      (every scenario one vote of equal length)
  log        mean(c) (1/n) sum g_i / c_i       (the gradient of the mean log-cost, rescaled)
  median_of_means  coordinate-wise median of the means of ``groups`` groups

A scenario whose gradient or cost is not finite is masked out before the mean (n counts the
finite ones) and counted, so it can never poison the others.

Zeroth-order mixing (``zo_directions`` > 0): P antithetic Gaussian directions eps_j of std
``zo_sigma`` in z, the per-scenario costs of the EXACT law at z +- sigma eps_j (2 P B counted
rollouts), give per-scenario estimates z_i = (1/P) sum_j (c_i(+) - c_i(-)) / (2 sigma) eps_j of
the gradient of the Gaussian-smoothed exact loss. ``mix = "alpha"`` is the alpha-order
estimator of Suh, Simchowitz, Zhang and Tedrake (ICML 2022): alpha g_FO + (1 - alpha) g_ZO with
alpha = var_ZO / (var_FO + var_ZO) (the empirical variances of the two batch means), and
alpha = 0 when the two disagree by more than ``bias_k`` standard errors (the first-order
gradient is then biased: an event or a flip the surrogate smooths wrongly). ``mix = "zo"``
uses the zeroth-order estimate alone; ``mix = "fixed"`` is alpha g_FO + (1 - alpha) g_ZO with
a fixed ``alpha``, g_FO first scaled to the zeroth-order estimate's norm (the two then vote
with the weights given, whatever the first-order scale).

Health (always reported): per-scenario norms (median, max), ``dominance`` (the smallest
fraction of the batch whose norms make up half of the total), the masked count, and the
agreement of the estimate with a central directional finite difference of the same law on
``fd_scenarios`` scenarios (2 x that many counted rollouts): ``fd_rel`` = median over them of
|AD - FD| / max(|AD|, |FD|) along the step direction.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

import ftibvs_jax as fj

ESTIMATORS = ("mean", "clip", "normalise", "log", "median_of_means")
MIXES = ("alpha", "zo", "fixed")
ZO_LAWS = ("exact", "train")
HEALTH_KEYS = ("g_med", "g_max", "dominance", "n_masked", "fd_rel", "alpha", "g_zo_norm")


@dataclasses.dataclass(frozen=True)
class Estimator:
    """How a step's gradient is estimated from the batch (see module doc). Static."""
    name: str = "mean"
    clip_factor: float = 1.0
    groups: int = 4
    zo_directions: int = 0
    zo_sigma: float = 0.1
    zo_law: str = "exact"
    mix: str = "alpha"
    bias_k: float = 3.0
    alpha: float = 0.5
    fd_scenarios: int = 4
    fd_step: float = 1e-3

    def extra_rollouts(self, B: int) -> int:
        """Forward rollouts a step runs beyond its gradient pass: the zeroth-order pairs and
        the finite-difference check."""
        return 2 * self.zo_directions * B + 2 * min(self.fd_scenarios, B)

    def describe(self) -> str:
        s = self.name + (f" (k = {self.clip_factor:g})" if self.name == "clip" else "")
        if self.zo_directions:
            s += (f" + zeroth-order {self.mix} mixing ({self.zo_directions} antithetic pairs, "
                  f"sigma {self.zo_sigma:g}, {self.zo_law} law)")
        return s


def per_scenario(obj, mode: str = "reverse"):
    """f(theta, base_gains, batch, scales, keys, controller) -> (costs [B], info, G [B, D]):
    every scenario's cost and gradient from one vmapped pass (reverse: vmap of grad, the
    cost of one batched backward; forward: vmap of fj.forward_jacobian)."""

    def one(theta, base_gains, sc, scales, key, controller):
        f = lambda th: obj.scenario_cost(th, base_gains, sc, scales, key, controller)
        m = fj.autodiff.resolve_grad_mode(mode, theta.size)
        if m == "reverse":
            (c, info), g = jax.value_and_grad(f, has_aux=True)(theta)
        else:
            def with_aux(th):
                r = f(th)
                return r[0], r
            g, (c, info) = fj.forward_jacobian(with_aux, has_aux=True)(theta)
        return c, info, g

    def f(theta, base_gains, batch, scales, keys, controller):
        return jax.vmap(one, in_axes=(None, None, 0, None, 0, None))(theta, base_gains, batch, scales, keys,
                                                                     controller)
    return f


def batch_costs(obj):
    """f(thetas [P, D], base_gains, batch, scales, keys, controller) -> costs [P, B]."""
    def f(thetas, base_gains, batch, scales, keys, controller):
        one = lambda th, sc, k: obj.scenario_cost(th, base_gains, sc, scales, k, controller)[0]
        return jax.vmap(lambda th: jax.vmap(one, in_axes=(None, 0, 0))(th, batch, keys))(thetas)
    return f


def _masked_median(x, mask):
    """Median of x[mask] (x [B]); 0 when the mask is empty."""
    n = jnp.sum(mask)
    s = jnp.sort(jnp.where(mask, x, jnp.inf))
    i = jnp.maximum(n - 1, 0)
    med = 0.5 * (s[i // 2] + s[(i + 1) // 2])
    return jnp.where(n > 0, med, 0.0)


def dominance(norms, mask):
    """Smallest fraction of the (finite) scenarios whose gradient norms make up half of the
    total: ~0.5 for equal norms, 1/n when one scenario dominates."""
    x = jnp.sort(jnp.where(mask, norms, 0.0))[::-1]
    cum = jnp.cumsum(x)
    k = jnp.sum(cum < 0.5 * cum[-1]) + 1
    return k / jnp.maximum(jnp.sum(mask), 1)


def aggregate(G, costs, est: Estimator):
    """(g [D], per-scenario weights [B], health dict) of the first-order estimate."""
    norms = jnp.sqrt(jnp.sum(jnp.where(jnp.isfinite(G), G, 0.0) ** 2, axis=-1))
    mask = jnp.all(jnp.isfinite(G), axis=-1) & jnp.isfinite(costs)
    n = jnp.maximum(jnp.sum(mask), 1)
    G0 = jnp.where(mask[:, None], G, 0.0)
    med = _masked_median(norms, mask)
    tiny = jnp.finfo(G.dtype).tiny
    if est.name == "mean":
        w = mask.astype(G.dtype)
    elif est.name == "clip":
        w = jnp.where(mask, jnp.minimum(1.0, est.clip_factor * med / jnp.maximum(norms, tiny)), 0.0)
    elif est.name == "normalise":
        w = jnp.where(mask, med / jnp.maximum(norms, tiny), 0.0)
    elif est.name == "log":
        c = jnp.where(mask, costs, 0.0)
        cbar = jnp.sum(c) / n
        w = jnp.where(mask, cbar / jnp.maximum(c, 1e-6), 0.0)
    elif est.name == "median_of_means":
        B = G.shape[0]
        k = max(1, min(est.groups, B))
        m = B // k
        grp = jnp.where(mask[: k * m, None], G0[: k * m], 0.0).reshape(k, m, -1)
        cnt = jnp.maximum(jnp.sum(mask[: k * m].reshape(k, m), axis=1), 1)[:, None]
        g = jnp.median(jnp.sum(grp, axis=1) / cnt, axis=0)
        w = mask.astype(G.dtype)
        return g, w, _health(norms, mask, med)
    else:
        raise ValueError(f"gradient.estimator must be one of {ESTIMATORS}, got {est.name!r}")
    g = jnp.sum(G0 * w[:, None], axis=0) / n
    return g, w, _health(norms, mask, med)


def _health(norms, mask, med):
    return {"g_med": med, "g_max": jnp.max(jnp.where(mask, norms, 0.0)), "dominance": dominance(norms, mask),
            "n_masked": jnp.sum(~mask)}


def zeroth_order(cost_fn, theta, key, est: Estimator, args):
    """(g_ZO [D], per-scenario estimates Z [B, D], finite mask [B]) from ``est.zo_directions``
    antithetic pairs; ``cost_fn`` is ``batch_costs`` of the law the estimate is of."""
    P, s = est.zo_directions, est.zo_sigma
    eps = jax.random.normal(key, (P, theta.shape[0]), theta.dtype)
    C = cost_fn(jnp.concatenate([theta + s * eps, theta - s * eps]), *args)      # [2P, B]
    d = (C[:P] - C[P:]) / (2.0 * s)                                                # [P, B]
    Z = jnp.einsum("pb,pd->bd", d, eps) / P
    mask = jnp.all(jnp.isfinite(Z), axis=-1)
    n = jnp.maximum(jnp.sum(mask), 1)
    return jnp.sum(jnp.where(mask[:, None], Z, 0.0), axis=0) / n, Z, mask


def _var_of_mean(X, mask):
    """Trace of the covariance of the batch mean of X [B, D] over the masked rows."""
    n = jnp.maximum(jnp.sum(mask), 2)
    Xm = jnp.where(mask[:, None], X, 0.0)
    mu = jnp.sum(Xm, axis=0) / n
    dev = jnp.where(mask[:, None], X - mu, 0.0)
    return jnp.sum(dev ** 2) / (n - 1) / n


def mix(g_fo, G_used, mask_fo, g_zo, Z, mask_zo, est: Estimator):
    """(g, alpha): the alpha-order mix of the first-order and zeroth-order estimates."""
    if est.mix == "zo":
        return g_zo, jnp.zeros((), g_fo.dtype)
    if est.mix == "fixed":      # alpha g_FO + (1 - alpha) g_ZO, each scaled to the ZO estimate's norm
        n_fo = jnp.sqrt(jnp.sum(g_fo ** 2))
        n_zo = jnp.sqrt(jnp.sum(g_zo ** 2))
        g_fo_s = g_fo * n_zo / jnp.maximum(n_fo, jnp.finfo(g_fo.dtype).tiny)
        a = jnp.asarray(est.alpha, g_fo.dtype)
        return a * g_fo_s + (1.0 - a) * g_zo, a
    v_fo, v_zo = _var_of_mean(G_used, mask_fo), _var_of_mean(Z, mask_zo)
    alpha = v_zo / jnp.maximum(v_fo + v_zo, jnp.finfo(g_fo.dtype).tiny)
    biased = jnp.sqrt(jnp.sum((g_fo - g_zo) ** 2)) > est.bias_k * jnp.sqrt(v_fo + v_zo)
    alpha = jnp.where(biased, 0.0, alpha)
    return alpha * g_fo + (1.0 - alpha) * g_zo, alpha


def fd_agreement(cost_fn, theta, g_dir, G, est: Estimator, args):
    """Median over the first ``est.fd_scenarios`` scenarios of |AD - FD| / max(|AD|, |FD|)
    along the unit direction of ``g_dir`` (central difference of step ``est.fd_step``)."""
    k = est.fd_scenarios
    base_gains, batch, scales, keys, controller = args
    sub = jax.tree_util.tree_map(lambda x: x[:k], batch)
    u = g_dir / jnp.maximum(jnp.sqrt(jnp.sum(g_dir ** 2)), jnp.finfo(g_dir.dtype).tiny)
    h = est.fd_step
    C = cost_fn(jnp.stack([theta + h * u, theta - h * u]), base_gains, sub, scales, keys[:k], controller)
    fd = (C[0] - C[1]) / (2.0 * h)
    ad = G[:k] @ u
    rel = jnp.abs(ad - fd) / jnp.maximum(jnp.maximum(jnp.abs(ad), jnp.abs(fd)), 1e-12)
    rel = jnp.where(jnp.isfinite(rel), rel, 1.0)
    return jnp.median(rel)


def step_gradient(obj_train, obj_zo, est: Estimator, mode: str = "reverse"):
    """f(theta, key, base_gains, batch, scales, keys, controller) -> (loss, info, g, health):
    the training law's batch loss and per-scenario results, the step's gradient estimate and
    its health (``HEALTH_KEYS``). Pure: jit it."""
    ps = per_scenario(obj_train, mode)
    cost_train = batch_costs(obj_train)
    cost_zo = batch_costs(obj_zo if est.zo_law == "exact" else obj_train)

    def f(theta, key, *args):
        costs, info, G = ps(theta, *args)
        g, w, health = aggregate(G, costs, est)
        mask_fo = w > 0
        G_used = G * w[:, None] if est.name != "median_of_means" else G
        nan = jnp.asarray(jnp.nan, theta.dtype)
        health["alpha"], health["g_zo_norm"] = jnp.ones((), theta.dtype), nan
        if est.zo_directions:
            g_zo, Z, mask_zo = zeroth_order(cost_zo, theta, key, est, args)
            g, health["alpha"] = mix(g, jnp.where(mask_fo[:, None], G_used, 0.0), mask_fo, g_zo, Z, mask_zo, est)
            health["g_zo_norm"] = jnp.sqrt(jnp.sum(g_zo ** 2))
        health["fd_rel"] = fd_agreement(cost_train, theta, g, G, est, args) if est.fd_scenarios else nan
        fin = jnp.isfinite(costs)
        loss = jnp.sum(jnp.where(fin, costs, 0.0)) / jnp.maximum(jnp.sum(fin), 1)
        return loss, info, g, health
    return f
