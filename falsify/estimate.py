"""Rare-event estimation of the failure probability of given gains over a falsification box
(issue 20, part 3): cross-entropy importance sampling (CE-IS) against plain Monte Carlo.

The quantity: p = P(the exact law fails) for x uniform over the valid part of the box
(``[bounds]`` with Assumptions 1-3, the distribution the random baseline samples,
``space.sample_valid``), at the first control period of the config.

The core works in the unit cube u in (0, 1)^D (x = low + (high - low) u) on a vectorised
*score* function ``score_fn(U [N, D]) -> [N]``: failure iff score >= 0; ``-inf`` marks a
point outside the nominal support (here: violating Assumptions 1-3), which is not simulated
and costs no rollout. The nominal density p0 is uniform on the cube (p0 = 1).

Proposal: a *defensive* mixture of the uniform cube (weight alpha = ``defensive``, default
0.1, so p0 / q <= 1 / alpha) and a parametric part of ``family`` (``--proposal``): "beta",
"gauss" or "mix" (the default), refitted to each level's elites by weighted MLE; the
families, their fits and the measurements that chose them are in ``falsify.proposals``.

Multilevel CE (Rubinstein & Kroese): level 0 samples p0; each level draws ``n_level`` points
from the current q, takes gamma = min(0, the (1 - rho) quantile of the scores), and refits
the proposal to the elites (score >= gamma) weighted by p0 / q; it stops after the first level
with gamma = 0 or after ``levels`` levels. The final stage draws ``n_final`` fresh points
from the adapted q and returns

    p_hat = mean(1[score >= 0] p0 / q),  SE = std(1[score >= 0] p0 / q) / sqrt(n_final),

the 95 % interval p_hat +- 1.96 SE (lower end clipped at 0), and the rollouts of the
adaptation and the final stage (the final estimate uses the final stage only, so it is
unbiased given the adapted q). Plain Monte Carlo (``monte_carlo``) reports k / n with a
Wilson interval (``wilson``).

On a box (``estimate``, ``mc_estimate``): score = -(worst normalised exact margin)
(``metrics.worst_margin``: min over the five margins and time of margin / scale), 0 for a
failed rollout (status != 0), strictly negative otherwise; points violating Assumptions 1-3
score -inf. The IS estimate is of P_box(fail and valid); it is divided by the valid fraction
V of the box, measured by the (rollout-free) assumption check on ``n_valid`` uniform points,
and the SE carries V's binomial error (delta method). The rollouts are the exact-law
metrics-only ones of ``search._exact``, in fixed-size batches (one compiled program).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from .proposals import (AB_MAX, AB_MIN, FAMILIES, GAUSS_SD_MIN, U_EPS, GaussProposal, MixProposal,
                        Proposal, beta_density, ce_fit, digamma, gauss_density, gauss_fit, inside,
                        refit, trigamma)

Z95 = 1.959963984540054
MIN_FAILURES = 10      # fewer failures (or effective ones) in the final stage: the CI is flagged

__all__ = ["Z95", "MIN_FAILURES", "wilson", "monte_carlo", "is_stage", "ce_is", "with_gains", "box_score",
           "valid_fraction", "estimate", "mc_estimate",
           # the proposal families (falsify.proposals), re-exported
           "AB_MAX", "AB_MIN", "FAMILIES", "GAUSS_SD_MIN", "U_EPS", "GaussProposal", "MixProposal", "Proposal",
           "beta_density", "ce_fit", "digamma", "gauss_density", "gauss_fit", "inside", "refit", "trigamma"]


# --------------------------------------------------------------------------------------
# estimators on a score function (pure)
# --------------------------------------------------------------------------------------
def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k / n."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (0.0 if k == 0 else max(0.0, c - h)), (1.0 if k == n else min(1.0, c + h))


def _cost(scores) -> int:
    return int(np.sum(np.isfinite(scores)))


def monte_carlo(score_fn, n: int, dim: int, seed: int = 0) -> dict:
    """Plain MC under p0 (uniform cube): k / n with its Wilson 95 % interval and SE."""
    rng = np.random.default_rng(seed)
    U = np.clip(rng.random((n, dim)), U_EPS, 1 - U_EPS)
    s = np.asarray(score_fn(U), np.float64)
    k = int(np.sum(s >= 0))
    p = k / n
    return {"method": "mc", "p": p, "se": math.sqrt(p * (1 - p) / n), "ci": list(wilson(k, n)),
            "failures": k, "n": n, "rollouts": _cost(s)}


def is_stage(scores, w) -> dict:
    """The importance-sampling estimate of P_p0(score >= 0) from n samples of q with
    scores [n] and weights w = p0 / q [n]: p, se, ci (95 %, normal, clipped at 0) and ess
    (Kish effective sample size of the failures' weights)."""
    s, w = np.asarray(scores, np.float64), np.asarray(w, np.float64)
    n = len(s)
    f = s >= 0
    y = np.where(f, w, 0.0)
    p = float(np.mean(y))
    se = float(np.std(y, ddof=1) / math.sqrt(n)) if n > 1 else float("inf")
    wf = w[f]
    ess = float(wf.sum() ** 2 / np.sum(wf ** 2)) if wf.size else 0.0
    return {"p": p, "se": se, "ci": [max(0.0, p - Z95 * se), p + Z95 * se], "ess": ess}


def _scores(score_fn, U):
    """score_fn on the rows of U inside the cube; -inf (p0 = 0, no rollout) outside."""
    s = np.full(len(U), -np.inf)
    k = inside(U)
    if k.any():
        s[k] = np.asarray(score_fn(np.clip(U[k], U_EPS, 1 - U_EPS)), np.float64)
    return s


def ce_is(score_fn, dim: int, n_level: int = 1000, n_final: int = 2000, levels: int = 6, rho: float = 0.1,
          defensive: float = 0.1, smoothing: float = 1.0, seed: int = 0, log=None, family: str = "mix") -> dict:
    """Multilevel cross-entropy adaptation of a defensive Beta-mixture proposal, then the
    importance-sampling estimate of P_p0(score >= 0) (see the module docstring).

    Args:
      score_fn: U [N, dim] in (0, 1)^dim -> scores [N] (failure iff >= 0; -inf: outside
        the nominal support, not simulated, no rollout).
      n_level: samples per adaptation level; n_final: samples of the final stage.
      levels: at most this many adaptation levels (0: the final stage samples p0, plain MC).
      rho: elite fraction; defensive: the weight alpha of the uniform component;
      smoothing: CE parameter smoothing beta (new = beta fit + (1 - beta) old; 1 = none).
      family: the proposal's parametric part: "beta" (``Proposal``, the product of Betas,
        for failure sets at a face of the box) or "gauss" (``GaussProposal``, a
        full-covariance normal, for a thin sheet oblique to the axes).
    Returns a dict: p, se, ci (95 %, normal, clipped at 0), failures (in the final stage),
      n_final, rollouts (adaptation + final), rollouts_adapt, levels (gamma, elites, the
      proposal per level), proposal (the final one), ess (Kish effective sample size of
      the final weights on the failures), warning (None, or why the normal interval is
      not to be trusted: fewer than ``MIN_FAILURES`` failures or effective failures).
    """
    if not 0 < rho < 1:
        raise ValueError(f"rho must be in (0, 1), got {rho}")
    if not 0 < defensive <= 1:
        raise ValueError(f"defensive must be in (0, 1], got {defensive}")
    if family not in FAMILIES:
        raise ValueError(f"family must be one of {list(FAMILIES)}, got {family!r}")
    rng = np.random.default_rng(seed)
    q = Proposal(None, None, defensive)
    hist, cost_adapt = [], 0
    for lev in range(levels):
        U = q.sample(n_level, dim, rng)
        s = _scores(score_fn, U)
        cost_adapt += _cost(s)
        fin = s[np.isfinite(s)]
        if fin.size == 0:
            raise ValueError("no sample of an adaptation level is in the nominal support")
        gamma = min(0.0, float(np.quantile(fin, 1.0 - rho)))
        el = s >= gamma
        q = refit(family, U[el], q.weights(U[el]), q, smoothing, defensive)
        hist.append({"level": lev, "gamma": gamma, "elites": int(el.sum()), "failures": int(np.sum(s >= 0)),
                     "rollouts": _cost(s), "proposal": q.to_dict()})
        if log:
            log(f"  CE level {lev}: gamma {gamma:.4g}, {int(el.sum())} elites, {int(np.sum(s >= 0))} failures")
        if gamma >= 0.0:
            break
    U = q.sample(n_final, dim, rng)
    s = _scores(score_fn, U)
    st = is_stage(s, q.weights(U))
    f = s >= 0
    cost_final = _cost(s)
    warn = None
    if f.sum() < MIN_FAILURES or st["ess"] < MIN_FAILURES:
        warn = (f"{int(f.sum())} failures (effective {st['ess']:.1f}) in the final stage: the normal interval is "
                f"unreliable; raise n_final / n_level or levels")
    return {"method": "ce-is", **st, "failures": int(f.sum()), "warning": warn, "n_final": n_final,
            "rollouts": cost_adapt + cost_final,
            "rollouts_adapt": cost_adapt, "rollouts_final": cost_final, "levels": hist,
            "proposal": q.to_dict(), "rho": rho, "n_level": n_level, "defensive": defensive, "family": family}


# --------------------------------------------------------------------------------------
# on a falsification box (the exact law, search._exact)
# --------------------------------------------------------------------------------------
def with_gains(prob, gains: dict | None):
    """The problem with its base scenario's gains replaced by ``gains`` {name: value}."""
    if not gains:
        return prob
    g = prob.base.gains
    bad = set(gains) - set(g.__dataclass_fields__)
    if bad:
        raise ValueError(f"unknown gain(s) {sorted(bad)}; gains are {sorted(g.__dataclass_fields__)}")
    new = g.replace(**{k: np.broadcast_to(np.asarray(v, np.float64), np.shape(getattr(g, k))).copy()
                       for k, v in gains.items()})
    return dataclasses.replace(prob, base=prob.base.replace(gains=new))


def box_score(prob, ctrl=None, period: float | None = None, batch: int = 256):
    """score_fn(U) for the box of ``prob``: -(worst normalised exact margin), 0 on a failed
    rollout, -inf on a point violating Assumptions 1-3 (not simulated). The valid points
    are simulated in batches of ``batch`` (the last padded: one compiled shape)."""
    import ftibvs_jax as fj
    from ftibvs_jax import metrics

    from .search import _exact
    from .space import check
    ctrl = ctrl or fj.FTIBVSC()
    period = prob.periods[0] if period is None else period
    lo, hi = prob.low, prob.high

    def score(U):
        U = np.atleast_2d(U)
        X = lo + (hi - lo) * U
        out = np.full(len(U), -np.inf)
        ok = np.flatnonzero(check(prob, X) == "")
        Z = np.log(U[ok]) - np.log1p(-U[ok])          # to_box(Z) = X
        for i in range(0, len(ok), batch):
            rows = ok[i:i + batch]
            Zb = Z[i:i + batch]
            if len(Zb) < batch:
                Zb = np.concatenate([Zb, np.repeat(Zb[:1], batch - len(Zb), 0)])
            _, st, _, run = _exact(prob, period, Zb, ctrl)
            st = np.asarray(st)
            wm = np.asarray(metrics.worst_margin(run, st))[:len(rows)]
            st = st[:len(rows)]
            out[rows] = np.where(st != 0, 0.0, np.minimum(-wm, -1e-12))
        return out
    return score


def valid_fraction(prob, n: int, seed: int) -> tuple[float, float]:
    """(V, its binomial SE): the fraction of n uniform box points keeping Assumptions 1-3."""
    from .space import check
    rng = np.random.default_rng(seed)
    X = prob.low + (prob.high - prob.low) * rng.random((n, prob.layout.dim))
    v = float(np.mean(check(prob, X) == ""))
    if v == 0.0:
        raise ValueError(f"{prob.name}: no uniform box point keeps Assumptions 1-3")
    return v, math.sqrt(v * (1 - v) / n)


def _conditional(r: dict, v: float, se_v: float) -> dict:
    """r (an estimate of P(fail and valid)) divided by V, the SE by the delta method."""
    p = r["p"] / v
    se = math.sqrt((r["se"] / v) ** 2 + (r["p"] * se_v / v ** 2) ** 2)
    return {**r, "p_joint": r["p"], "se_joint": r["se"], "p": p, "se": se,
            "ci": [max(0.0, p - Z95 * se), p + Z95 * se], "valid_fraction": v, "valid_fraction_se": se_v}


def estimate(prob, gains: dict | None = None, n_final: int = 2000, levels: int = 6, rho: float = 0.1,
             n_level: int = 1000, defensive: float = 0.1, seed: int | None = None, n_valid: int = 4096,
             ctrl=None, batch: int = 256, log=None, family: str = "mix") -> dict:
    """CE-IS estimate of the failure probability of ``gains`` (None: the base scenario's)
    over the valid box of ``prob`` (a ``FalsifyProblem``) at its first control period.
    Returns ``ce_is``'s dict with p, se, ci conditional on validity (plus p_joint, se_joint,
    valid_fraction); ``seed`` None: the config's seed."""
    prob = with_gains(prob, gains)
    seed = prob.seed if seed is None else seed
    v, se_v = (1.0, 0.0) if n_valid == 0 else valid_fraction(prob, n_valid, seed + 104729)
    r = ce_is(box_score(prob, ctrl, batch=batch), prob.layout.dim, n_level=n_level, n_final=n_final, levels=levels,
              rho=rho, defensive=defensive, seed=seed, log=log, family=family)
    return _conditional(r, v, se_v)


def mc_estimate(prob, n: int, gains: dict | None = None, seed: int | None = None, ctrl=None,
                batch: int = 256) -> dict:
    """Plain MC on the valid box: n rollouts at uniform valid points (``space.sample_valid``,
    the random baseline's distribution), k / n with its Wilson 95 % interval."""
    from .space import sample_valid
    prob = with_gains(prob, gains)
    seed = prob.seed if seed is None else seed
    rng = np.random.default_rng(seed + 1)
    score = box_score(prob, ctrl, batch=batch)
    k = done = 0
    while done < n:
        m = min(batch, n - done)
        X = sample_valid(prob, m, rng)
        U = np.clip((X - prob.low) / (prob.high - prob.low), U_EPS, 1 - U_EPS)
        k += int(np.sum(score(U) >= 0))
        done += m
    p = k / n
    return {"method": "mc", "p": p, "se": math.sqrt(p * (1 - p) / n), "ci": list(wilson(k, n)),
            "failures": k, "n": n, "rollouts": n}
