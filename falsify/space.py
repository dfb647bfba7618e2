"""The search space of a falsification problem: the box <-> unconstrained z, points ->
scenarios, and the exact Assumptions 1-3 every candidate keeps (vectorised NumPy).
``prob`` is a ``config.FalsifyProblem`` and ``layout`` its ``config.Layout`` (config imports
this module, not the other way round)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import ftibvs_jax as fj
from ftibvs_jax.assumption1 import check_leaves
from sweeps.sampling import broadcast_scenario, build_scenario


# --------------------------------------------------------------------------------------
# parameters <-> scenarios
# --------------------------------------------------------------------------------------
def to_box(z, low, high):
    """x = low + (high - low) sigmoid(z) (works on NumPy and JAX arrays)."""
    sig = jax.nn.sigmoid(z) if isinstance(z, jax.Array) else 1.0 / (1.0 + np.exp(-z))
    return low + (high - low) * sig


def from_box(x, low, high):
    u = np.clip((np.asarray(x) - low) / (high - low), 1e-4, 1 - 1e-4)
    return np.log(u) - np.log1p(-u)


def scenario_of(x, base, layout):
    """ONE Scenario with the searched elements set from x [D] (traceable; vmap outside)."""
    tables = {}
    for table, leaf, shape, flat, off in layout.entries:
        obj = tables.get(table, getattr(base, table))
        v = jnp.asarray(getattr(obj, leaf))
        vals = x[off:off + len(flat)].astype(v.dtype)
        v = v.reshape(-1).at[jnp.asarray(flat)].set(vals).reshape(shape)
        tables[table] = obj.replace(**{leaf: v})
    return base.replace(**tables)


def leaves_of(X: np.ndarray, base, layout) -> dict:
    """NumPy {(table, leaf): [B, ...]} of B scenarios with the elements from X [B, D]."""
    B = X.shape[0]
    L = broadcast_scenario(base, B)
    for table, leaf, shape, flat, off in layout.entries:
        a = L[(table, leaf)].reshape(B, -1)
        a[:, list(flat)] = X[:, off:off + len(flat)]
        L[(table, leaf)] = a.reshape((B,) + shape)
    return L


def unbatched_scenario(x: np.ndarray, base, layout):
    L = leaves_of(np.asarray(x, np.float64)[None], base, layout)
    sc = build_scenario(L)
    return jax.tree_util.tree_map(lambda v: np.asarray(v)[0], sc)


# --------------------------------------------------------------------------------------
# Assumptions 1-3 (exact, vectorised NumPy)
# --------------------------------------------------------------------------------------
def check(prob, X: np.ndarray) -> np.ndarray:
    """Reason strings [B] ("" = valid) for the points X [B, D]: the core's Assumption-3 and
    parameter checks at t = 0 (``fj.check_batch``), then Assumption 1 along the leader's
    path (``ftibvs_jax.assumption1``, the sweeps' check and reason codes)."""
    X = np.atleast_2d(np.asarray(X, np.float64))
    L = leaves_of(X, prob.base, prob.layout)
    # pad to a bucket size: the core check runs eager vmapped JAX, compiled per shape
    B = X.shape[0]
    P = max(64, 1 << (B - 1).bit_length())
    Lp = {k: np.concatenate([v, np.repeat(v[:1], P - B, 0)]) if P > B else v for k, v in L.items()}
    why = np.asarray(fj.check_batch(build_scenario(Lp), prob.cfg), dtype=object)[:B]
    if L[("obstacles", "radii")].shape[1] == 0:
        return why
    # the exact path (as fj.simulate checks it, so a found failure replays), every pair
    a1 = check_leaves(L, prob.cfg.duration, clearance=prob.clearance, separation=prob.separation, pairs="all").reason
    return np.where(why == "", a1, why)


def sample_valid(prob, n: int, rng: np.random.Generator, max_rounds: int = 50) -> np.ndarray:
    """n points uniform in the box that satisfy Assumptions 1-3 (rejection sampling)."""
    lo, hi = prob.low, prob.high
    out, tried, reasons = [], 0, {}
    while sum(len(o) for o in out) < n:
        m = max(64, 4 * n)
        # inside the sigmoid's range used by from_box, so to_box(from_box(X)) == X
        X = lo + (hi - lo) * (1e-4 + (1 - 2e-4) * rng.random((m, lo.size)))
        why = check(prob, X)
        out.append(X[why == ""])
        tried += m
        for r in why[why != ""]:
            reasons[r] = reasons.get(r, 0) + 1
        if sum(len(o) for o in out) == 0 and tried >= max_rounds * m // 10:
            _infeasible(prob, tried, reasons)
        if tried > max_rounds * m:
            raise ValueError(f"only {sum(len(o) for o in out)} of {tried} points sampled from the bounds satisfy "
                             f"Assumptions 1-3 (need {n}); widen or move the bounds. Rejections: {_top(reasons)}")
    return np.concatenate(out)[:n]


def _top(reasons: dict) -> str:
    return ", ".join(f"{k} ({v})" for k, v in sorted(reasons.items(), key=lambda kv: -kv[1])[:4])


def _infeasible(prob, tried, reasons):
    raise ValueError(f"{prob.name}: none of {tried} points sampled uniformly from the bounds satisfies "
                     f"Assumptions 1-3 at t = 0 and along the leader path; the bounds make the assumptions "
                     f"impossible. Rejections: {_top(reasons)}")


def feasibility(prob, n: int = 512) -> float:
    """Fraction of n uniform box samples satisfying Assumptions 1-3; ValueError if none."""
    rng = np.random.default_rng(prob.seed + 7919)
    X = prob.low + (prob.high - prob.low) * rng.random((n, prob.layout.dim))
    why = check(prob, X)
    ok = float(np.mean(why == ""))
    if ok == 0.0:
        reasons = {}
        for r in why:
            reasons[r] = reasons.get(r, 0) + 1
        _infeasible(prob, n, reasons)
    return ok
