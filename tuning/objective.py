"""Differentiable tuning objective over a batch of closed-loop rollouts.

Per scenario i (metrics-only rollout, ``Running`` metrics of ftibvs_jax.sim):

    c_i = sum_k w_k * (K / n_ok_i) * M_ik / s_k  +  w_fail * (1 - n_ok_i / K)

M_ik are the time integrals INT_KEYS (ISE/IAE/ITAE of e_m, e_n in px^2 s, px s, px s^2;
control effort int(v_f^2 + omega_f^2); rate int |du/dt|^2; the smooth penalties
int exp(-margin/scale) of the boundary (14), FOV (10), leader and obstacle margins),
s_k their mean over the training batch at the initial gains (``normalise``; else 1),
K the number of control instants and n_ok_i those before scenario i's first event.
A failed scenario (status != 0) is frozen at its event, so its integrals stop; the
factor K / n_ok_i extrapolates its cost rates to the whole horizon (failing never
lowers the cost) and the failure term w_fail (1 - n_ok_i/K) penalises the unfinished
fraction. Neither factor carries a gradient (n_ok is an integer count): the gradient
of a failed scenario is that of its cost up to the event, and the smooth penalties are
what push the gains away from failures before they happen.
The loss is the batch mean of c_i.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

import ftibvs_jax as fj
from ftibvs_jax.metrics import INT_KEYS, PENALTY_NAMES, time_softmin_margins
from ftibvs_jax.sim import DEFAULT_CONTROLLER

from .params import ParamSpec

WEIGHT_KEYS = INT_KEYS + ("fail",)
GRAD_MODES = fj.autodiff.GRAD_MODES


@dataclasses.dataclass(frozen=True)
class Weights:
    """Objective weights (static): values [len(INT_KEYS)] for the integrals, fail, normalise."""
    values: tuple
    fail: float = 10.0
    normalise: bool = True

    def as_dict(self) -> dict:
        return dict(zip(INT_KEYS, self.values)) | {"fail": self.fail}


def make_weights(d: dict | None, normalise: bool = True) -> Weights:
    """Weights from {name: w >= 0} (names INT_KEYS and "fail"; missing = 0, fail default 10).

    Raises ValueError for an unknown name, a negative or non-finite weight, or when every
    weight of a differentiable term is zero (only the failure count would remain, whose
    gradient is zero).
    """
    d = dict(d or {})
    bad = set(d) - set(WEIGHT_KEYS)
    if bad:
        raise ValueError(f"unknown objective weight(s) {sorted(bad)}; allowed: {list(WEIGHT_KEYS)}")
    for k, v in d.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
            raise ValueError(f"objective.{k} must be a finite number >= 0, got {v!r}")
    vals = tuple(float(d.get(k, 0.0)) for k in INT_KEYS)
    if not any(v > 0 for v in vals):
        raise ValueError(f"objective weights are all zero: give at least one of {list(INT_KEYS)} a weight > 0")
    return Weights(vals, float(d.get("fail", 10.0)), bool(normalise))


# Training mode's failure term (design §8): a softplus hinge of the soft
# margin m (normalised units) below HINGE_M0, with width HINGE_T: ~0 for a safe run (m ~ 1),
# ~ -m for a failed one, so w_fail pays in proportion to how far the run went past its limits.
HINGE_M0, HINGE_T = 0.5, 0.25


def soft_margin(run, control_period):
    """[...] smooth minimum over the four penalised margins of their soft minima over time
    (``metrics.time_softmin_margins``): -log(sum_k pen_k / T_ok), pen_k = int exp(-margin_k /
    scale_k) dt. <= the worst margin + log 4; the unfrozen rollout's (training mode) sees
    every instant."""
    return -jax.nn.logsumexp(-time_softmin_margins(run, control_period)[..., :len(PENALTY_NAMES)], axis=-1)


def fail_hinge(m):
    """HINGE_T softplus((HINGE_M0 - m) / HINGE_T): the training mode's smooth failure term."""
    return HINGE_T * jax.nn.softplus((HINGE_M0 - m) / HINGE_T)

@dataclasses.dataclass(frozen=True)
class Objective:
    """What the loss depends on statically: SimConfig, parameterisation, weights (hashable:
    the key of the compiled functions). The controller is an argument of every function,
    a pytree like the scenarios (its switches static, its parameters traced)."""
    cfg: fj.SimConfig
    spec: ParamSpec
    weights: Weights

    def __post_init__(self):
        if self.cfg.record_every != 0:
            raise ValueError("the tuning objective runs metrics-only rollouts: set sim.record_every = 0")

    # -- pure functions (jit/vmap/grad them) -----------------------------------------
    def rollout_one(self, theta, base_gains, sc, key, controller=DEFAULT_CONTROLLER):
        """(final SimState, Running) of ONE scenario ``sc`` with the gains of theta."""
        sc = sc.replace(gains=self.spec.gains_of(theta, base_gains))
        st, run, _ = fj.rollout(sc, self.cfg, controller, key if self.cfg.noise else None)
        return st, run

    def rollouts(self, theta, base_gains, batch, keys, controller=DEFAULT_CONTROLLER):
        """(final SimState, Running) of every scenario of ``batch`` [B] with the gains of theta."""
        return jax.vmap(lambda s, k: self.rollout_one(theta, base_gains, s, k, controller))(batch, keys)

    def costs(self, run, scales):
        """Per-scenario costs c_i [...] and their terms [..., len(INT_KEYS)] from the Running
        metrics (see module doc); in training mode (``SimConfig.training``) the failure term
        is ``fail_hinge`` of the soft margin instead of the unfinished fraction."""
        K = self.cfg.n_control
        n_ok = run.n_ok.astype(run.ints.dtype)
        extrap = jax.lax.stop_gradient(K / jnp.maximum(n_ok, 1.0))
        w = jnp.asarray(self.weights.values, run.ints.dtype)
        terms = w * run.ints * extrap[..., None] / scales
        if self.cfg.training:
            fail = fail_hinge(soft_margin(run, self.cfg.control_period))
        elif self.cfg.event_time:     # n_ok - 1 + frac: the event's time in control periods
            fail = 1.0 - jnp.where(n_ok < K, jnp.maximum(n_ok - 1.0 + run.event_frac, 0.0), n_ok) / K
        else:
            fail = 1.0 - n_ok / K
        return jnp.sum(terms, axis=-1) + self.weights.fail * fail, terms

    def scenario_cost(self, theta, base_gains, sc, scales, key, controller=DEFAULT_CONTROLLER):
        """(c_i, info_i) of ONE scenario ``sc`` (unbatched) with the gains of theta: the
        per-scenario form of ``loss`` (vmap it for per-scenario gradients)."""
        st, run = self.rollout_one(theta, base_gains, sc, key, controller)
        c, terms = self.costs(run, scales)
        return c, {"cost": c, "status": st.status, "n_ok": run.n_ok, "event_time": st.event_time,
                   "soft_margin": soft_margin(run, self.cfg.control_period)}

    def loss(self, theta, base_gains, batch, scales, keys, controller=DEFAULT_CONTROLLER):
        """(mean cost, info) with info = per-scenario cost, status, n_ok, ints, mins."""
        st, run = self.rollouts(theta, base_gains, batch, keys, controller)
        c, terms = self.costs(run, scales)
        info = {"cost": c, "status": st.status, "n_ok": run.n_ok, "ints": run.ints,
                "mins": run.mins, "terms": terms, "n_fail": jnp.sum(st.status != 0),
                "settle": run.settle, "final_error": run.final_error, "peaks": run.peaks,
                "event_time": st.event_time,
                "nonfinite": ~jnp.all(jnp.isfinite(run.ints), axis=-1)}
        return jnp.mean(c), info


@functools.lru_cache(maxsize=32)
def loss_fn(obj: Objective):
    """jit(loss) for this objective (one compile per objective and batch shape)."""
    return jax.jit(obj.loss)


@functools.lru_cache(maxsize=32)
def population_fn(obj: Objective):
    """jit of the loss of a population theta [P, D] -> (losses [P], n_fail [P])."""
    def f(thetas, base_gains, batch, scales, keys, controller=DEFAULT_CONTROLLER):
        def one(th):
            l, info = obj.loss(th, base_gains, batch, scales, keys, controller)
            return l, info["n_fail"]
        return jax.lax.map(one, thetas) if thetas.shape[0] > 64 else jax.vmap(one)(thetas)
    return jax.jit(f)


def value_and_grad(obj: Objective, mode: str = "reverse"):
    """f(theta, base_gains, batch, scales, keys[, controller]) -> ((loss, info), grad [D]).

    mode "reverse": reverse mode (cost independent of D, ~5 forward evaluations with the
    checkpointed scan, ``SimConfig.checkpoint``, memory bounded by it); "forward": forward
    mode (``fj.forward_jacobian``: one JVP per parameter, ~1.3-1.7 forward evaluations
    each, memory independent of the horizon; the cheaper one for D <= 3 on CPU, see
    benchmarks/bench_grad_memory.py); "auto": forward up to ``fj.autodiff.FORWARD_MAX_PARAMS``
    parameters, reverse above (decided when traced, from theta's size).
    """
    if mode == "auto":
        def f(theta, *a):
            return value_and_grad(obj, fj.autodiff.resolve_grad_mode(mode, theta.size))(theta, *a)
        return f
    if mode == "reverse":
        return jax.value_and_grad(obj.loss, has_aux=True)
    if mode == "forward":

        def f(theta, *a):
            def g(th):
                l, info = obj.loss(th, *a)
                return l, (l, info)
            jac, aux = fj.forward_jacobian(g, has_aux=True)(theta)
            return aux, jac
        return f
    raise ValueError(f"optimizer.grad_mode must be one of {GRAD_MODES}, got {mode!r}")


@functools.lru_cache(maxsize=32)
def grad_fn(obj: Objective, mode: str = "reverse"):
    """jit(value_and_grad(obj, mode)), cached per objective and mode."""
    return jax.jit(value_and_grad(obj, mode))


def compute_scales(obj: Objective, theta0, base_gains, batch, keys, controller=DEFAULT_CONTROLLER) -> np.ndarray:
    """Normalisers s_k [len(INT_KEYS)]: batch means of the integrals at theta0 (extrapolated
    like the cost), 1 where normalise is off or the mean is ~0 (a term absent there)."""
    n = len(INT_KEYS)
    if not obj.weights.normalise:
        return np.ones(n)
    _, info = loss_fn(obj)(jnp.asarray(theta0), base_gains, batch, jnp.ones(n), keys, controller)
    K = obj.cfg.n_control
    n_ok = np.maximum(np.asarray(info["n_ok"], np.float64), 1.0)
    v = np.asarray(info["ints"]) * (K / n_ok)[:, None]
    fin = np.isfinite(v)
    m = np.where(fin, v, 0.0).sum(axis=0) / np.maximum(fin.sum(axis=0), 1)   # finite entries only
    return np.where(m > 1e-12, m, 1.0)
