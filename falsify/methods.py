"""More searches for rare failures (issue 20, part 2), beside ``search.gradient_search``
(issue 14) and ``search.random_search``; ``[search] method`` picks one (``run_method``).

All of them count rollouts the same way (``search.Trace``): a gradient evaluation costs
``ratio`` rollouts (the measured wall(gradient) / wall(exact forward)), an exact-law
rollout 1; a point that violates Assumptions 1-3 is never simulated and costs nothing.
Every evaluated point is re-simulated with the exact law (``search._exact``), and only the
exact law's failures count (``search.Found``); distinct failures are counted afterwards by
``search.distinct_failures``. Each method stops at the first batch that reaches ``budget``
rollouts (the last batch may overshoot by less than one batch; the trace holds the true count).

The gradient methods use the **training-mode** margin (``SimConfig.training``, design §8:
the unfrozen, total law; the search's surrogate of ``[surrogate]`` on top, at the last stage
of ``[continuation]``: these searches run for a budget, not a number of steps, so they do
not anneal; ``last_step``): J of
``search.smooth_margin`` (``objective`` "hard": the soft-min over the five normalised
margins of their minima over time, which in training mode run on past an event and go
negative, so J < 0 roughly where a margin event happened; "smooth": the soft-min of the
time-soft-minima -log(pen_k / T), which see every instant of the unfrozen run).

* ``descent``: many-start Adam on J in the box's logit coordinates z (x = low + (high -
  low) sigmoid(z)), backtracked into the valid set like ``gradient_search``. A start whose
  exact rollout failed restarts beside its failure (z + N(0, ``restart_jitter``^2), a fresh
  draw where that is invalid or ``restart_jitter`` = 0): the failure sets found here are
  thin sheets or slabs, and a jittered restart lands on another part of one within a step
  or two. A start restarts from a fresh uniform valid draw (its Adam moments reset in
  both cases) when it has *stalled*: its best J improved by less than ``min_improve``
  over the last ``patience`` steps (the margin floor of issue 14).
* ``mala``: Metropolis-adjusted Langevin chains on the tempered failure distribution

      pi(x) ~ p0(x) exp(-[m(x)]_+ / T),   p0 uniform on the valid box,

  in the logit coordinates z (log pi(z) = -[m]_+/T + sum_i log sigma(z_i)(1 - sigma(z_i)),
  the Jacobian of x(z); an invalid proposal has pi = 0 and is rejected unsimulated).
  m = J of the training-mode rollout, set to min(J, 0) where the exact law fails (so a
  confirmed failure has the top density; m is a deterministic function of z, and the
  Metropolis-Hastings correction makes the chain exact for pi whatever the drift). The
  proposal z' = z + eps grad log pi(z) + sqrt(2 eps) xi; eps (from ``step_size``) is
  adapted per chain toward an acceptance of ``MALA_ACCEPT`` (log eps += ``adapt`` (a -
  MALA_ACCEPT) each step, so the chain is adaptive: fine for a search, not for an
  estimate). The chains stop after ``MAX_IDLE`` steps in a row without a valid proposal. Each step costs one gradient (``ratio``) and
  one exact rollout per valid proposal. Inside the failure set pi is flat, so the chains
  wander through it and keep finding *distinct* failures.
* ``cem``: the cross-entropy method over the box, the gradient-free contender, with the
  CE machinery of ``estimate`` (the defensive Beta mixture ``estimate.Proposal``, the
  weighted Beta MLE ``estimate.ce_fit``): each iteration draws ``cem_batch`` points of
  the current proposal, scores them with the exact law (-(worst normalised exact margin),
  0 on a failure), takes gamma = min(0, the (1 - ``cem_rho``) quantile) and refits to the
  elites (score >= gamma) weighted by p0 / q. Once gamma = 0 the elites are the failures
  and the weighted fit tends to the uniform law on the failure set: the samples stay
  spread over it, so CEM also keeps finding distinct failures.
* ``random`` is ``search.random_search``; ``gradient`` is ``search.gradient_search``.

Several control periods: the rows (starts, chains) are split over them as in
``gradient_search``; CEM keeps one proposal per period and splits each batch.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

import ftibvs_jax as fj
from ftibvs_jax import metrics

from .config import FalsifyProblem
from .search import (Found, Trace, _base_jax, _exact, _programs, gradient_search, random_search, reset_rows,
                     search_config)
from .space import check, from_box, sample_valid, to_box

MALA_ACCEPT = 0.574      # the optimal MALA acceptance rate (Roberts & Rosenthal 1998)
MAX_IDLE = 50            # MALA stops after this many steps in a row with no valid proposal
EPS_RANGE = (1e-4, 4.0)  # the adapted MALA step is kept in this range (logit units squared)


def train_config(prob: FalsifyProblem, period: float, step: int = 0) -> fj.SimConfig:
    """The search's surrogate config at ``step`` (``search.search_config``) in training mode."""
    return search_config(prob, period, step).replace(training=True)


def _train_eval(prob, period, step, Z, ctrl):
    """(J [n], dJ/dz [n, D], training status [n]) of the training-mode rollouts at Z."""
    grad, _ = _programs(train_config(prob, period, step), prob.layout, prob.temperature, prob.grad_mode,
                        prob.objective, prob.window_temperature)
    g, (J, st, _, _) = jax.device_get(grad(jnp.asarray(Z), _base_jax(prob), ctrl))
    return np.asarray(J, np.float64), np.asarray(g, np.float64), np.asarray(st)


def measure_train_ratio(prob: FalsifyProblem, z: np.ndarray, ctrl=None, repeat: int = 5) -> tuple[float, dict]:
    """max(2, wall(training-mode gradient) / wall(exact forward)) for the batch z
    (``study.cost_ratio``, the best of ``repeat`` runs of each: the machine is shared)."""
    from ftibvs_jax.study import cost_ratio
    ctrl = ctrl or fj.FTIBVSC()
    grad, _ = _programs(train_config(prob, prob.periods[0], last_step(prob)), prob.layout, prob.temperature,
                        prob.grad_mode, prob.objective, prob.window_temperature)
    _, fwd = _programs(prob.config_for(prob.periods[0]), prob.layout, prob.temperature, prob.grad_mode,
                       prob.objective)
    b, zj = _base_jax(prob), jnp.asarray(z)
    t = cost_ratio(lambda: grad(zj, b, ctrl), lambda: fwd(zj, b, ctrl), repeat=repeat)
    return t["ratio"], t


class Rollouts:
    """What the searches evaluate (tests plant a toy in its place): ``train(period, step, Z)``
    -> (J [n], dJ/dz [n, D]) of the training-mode rollouts at the logit points Z [n, D];
    ``exact(period, Z)`` -> (status [n], event time [n], worst normalised exact margin [n])
    of the exact-law rollouts (``search._exact``). Z is always a full batch (one compiled
    shape per batch size); the searches count only the rows they use."""

    def __init__(self, prob: FalsifyProblem, ctrl=None):
        self.prob, self.ctrl = prob, ctrl or fj.FTIBVSC()

    def train(self, period, step, Z):
        J, g, _ = _train_eval(self.prob, period, step, Z, self.ctrl)
        return J, g

    def exact(self, period, Z):
        _, st, tev, run = _exact(self.prob, period, Z, self.ctrl)
        return np.asarray(st), np.asarray(tev), np.asarray(metrics.worst_margin(run, st))


def last_step(prob: FalsifyProblem) -> int:
    """The step whose continuation stage the open-ended searches use: the last one (the
    surrogate closest to the exact law; one compiled program)."""
    return max(prob.steps - 1, 0)


def _spent(tr: Trace) -> float:
    return tr.rollouts[-1] if tr.rollouts else 0.0


def _starts(prob: FalsifyProblem, ctrl, rollouts):
    """What the many-start searches begin with: the rollout counter, the seeded generator,
    each start's control period (equal shares, in order) and the starts themselves (valid
    points of the box, in its logit coordinates)."""
    ev = rollouts or Rollouts(prob, ctrl)
    rng = np.random.default_rng(prob.seed)
    n = prob.starts
    period_of = np.repeat(np.arange(len(prob.periods)), n // len(prob.periods))
    return ev, rng, period_of, from_box(sample_valid(prob, n, rng), prob.low, prob.high)


# --------------------------------------------------------------------------------------
# many-start descent with restarts
# --------------------------------------------------------------------------------------
def descent_search(prob: FalsifyProblem, ratio: float, budget: float, ctrl=None, log=print,
                   rollouts: Rollouts | None = None) -> Trace:
    """Many-start Adam on the training-mode J with restarts (module docstring)."""
    import optax
    ev, rng, period_of, Z = _starts(prob, ctrl, rollouts)
    lo, hi, n = prob.low, prob.high, prob.starts
    opt = optax.adam(prob.lr)
    ostate = opt.init(jnp.asarray(Z))
    best = np.full(n, np.inf)
    hist = [[] for _ in range(n)]           # best J per step since the start's (re)start
    tr = Trace("descent")
    n_restart = 0
    k = 0
    while _spent(tr) < budget:
        G = np.zeros_like(Z)
        Js = np.zeros(n)
        n_fail, worst, cost, restart = 0, np.inf, 0.0, []
        for p_i, period in enumerate(prob.periods):
            rows = np.flatnonzero(period_of == p_i)
            J, g = ev.train(period, last_step(prob), Z[rows])
            G[rows], Js[rows] = g, J
            cost += ratio * rows.size
            st, tev, wm = ev.exact(period, Z[rows])
            cost += rows.size
            worst = min(worst, float(wm.min()))
            for j, r in enumerate(rows):
                if st[j] != 0:
                    n_fail += 1
                    tr.found.append(Found(to_box(Z[r], lo, hi), float(period), int(st[j]), float(tev[j]), "descent",
                                          _spent(tr) + cost, int(r), k, float(J[j])))
                    restart.append(r)
        tr.add(cost, n_fail, worst)
        failed = list(restart)
        Zf = Z[failed].copy()
        for r in range(n):                  # stalled: best J improved < min_improve in patience steps
            best[r] = min(best[r], Js[r])
            hist[r].append(best[r])
            h = hist[r]
            if r not in restart and len(h) > prob.patience and h[-1 - prob.patience] - h[-1] < prob.min_improve:
                restart.append(r)
        G = np.where(np.isfinite(G), G, 0.0)
        upd, ostate = opt.update(jnp.asarray(G), ostate, jnp.asarray(Z))
        Zn = np.asarray(optax.apply_updates(jnp.asarray(Z), upd))
        Z = _backtrack(prob, Z, Zn)
        if restart:
            Z[restart] = from_box(sample_valid(prob, len(restart), rng), lo, hi)
            if prob.restart_jitter > 0 and failed:   # a failed start: restart beside its failure
                J_ = Zf + prob.restart_jitter * rng.standard_normal(Zf.shape)
                okj = check(prob, to_box(J_, lo, hi)) == ""
                Z[np.asarray(failed)[okj]] = J_[okj]
            ostate = reset_rows(ostate, opt.init(jnp.asarray(Z)), restart, Z.shape)
            for r in restart:
                best[r], hist[r] = np.inf, []
            n_restart += len(restart)
        k += 1
        log(f"  descent step {k}: J min {Js.min():.3f} mean {Js.mean():.3f}, worst exact margin {worst:.3f}, "
            f"failures {tr.failures[-1]}, restarts {n_restart}, rollouts {_spent(tr):.0f}")
    return tr


def _backtrack(prob, Z, Zn):
    from .search import _backtrack as bt
    return bt(prob, Z, Zn)


# --------------------------------------------------------------------------------------
# MALA on the tempered failure distribution
# --------------------------------------------------------------------------------------
def _log_jac(Z):
    """sum_i log sigma(z_i)(1 - sigma(z_i)) [n] and its gradient [n, D]."""
    s = 1.0 / (1.0 + np.exp(-Z))
    lj = np.sum(-np.logaddexp(0, -Z) - np.logaddexp(0, Z), axis=1)
    return lj, 1.0 - 2.0 * s


def _mala_evaluate(prob, ev, ratio, period_of, Zc, ok):
    """MALA's log pi, grad log pi, exact status / event time / margin and the train objective at
    Zc [starts, D] (rows ``ok`` valid, start i at period ``prob.periods[period_of[i]]``), and
    the rollouts they cost."""
    T = prob.tempering
    n, D = prob.starts, prob.layout.dim
    lp = np.full(n, -np.inf)
    g = np.zeros((n, D))
    st = np.zeros(n, int)
    tev = np.full(n, np.nan)
    wm = np.full(n, np.inf)
    J = np.full(n, np.nan)
    cost = 0.0
    for p_i, period in enumerate(prob.periods):
        rows = np.flatnonzero(period_of == p_i)
        v = ok[rows]
        if not v.any():
            continue
        Zr = np.where(v[:, None], Zc[rows], Zc[rows][v][:1])      # invalid rows: a valid stand-in
        Jr, gr = ev.train(period, last_step(prob), Zr)
        s, t, w = ev.exact(period, Zr)
        cost += (ratio + 1.0) * int(v.sum())
        m = np.where(s != 0, np.minimum(Jr, 0.0), Jr)
        lj, glj = _log_jac(Zr)
        pos = m > 0
        lp_r = -np.maximum(m, 0.0) / T + lj
        g_r = np.where(pos[:, None] & (s == 0)[:, None], -gr / T, 0.0) + glj
        g_r = np.where(np.isfinite(g_r), g_r, 0.0)
        r_ok = rows[v]
        lp[r_ok], g[r_ok], st[r_ok], tev[r_ok], wm[r_ok], J[r_ok] = (
            lp_r[v], g_r[v], s[v], t[v], w[v], Jr[v])
    return lp, g, st, tev, wm, J, cost


def mala_search(prob: FalsifyProblem, ratio: float, budget: float, ctrl=None, log=print,
                rollouts: Rollouts | None = None) -> Trace:
    """MALA chains on p0(x) exp(-[m]_+ / T) (module docstring)."""
    ev, rng, period_of, Z = _starts(prob, ctrl, rollouts)
    lo, hi, n = prob.low, prob.high, prob.starts
    tr = Trace("mala")

    def record(Zc, ok, st, tev, J, k, cost_before):
        nf = 0
        for r in np.flatnonzero(ok & (st != 0)):
            nf += 1
            tr.found.append(Found(to_box(Zc[r], lo, hi), float(prob.periods[period_of[r]]), int(st[r]),
                                  float(tev[r]), "mala", cost_before, int(r), k, float(J[r])))
        return nf

    ok = np.ones(n, bool)
    lp, g, st, tev, wm, J, cost = _mala_evaluate(prob, ev, ratio, period_of, Z, ok)
    nf = record(Z, ok, st, tev, J, 0, cost)
    tr.add(cost, nf, float(wm.min()))
    eps = np.full(n, prob.step_size)
    acc_total, prop_total, k, idle = 0, 0, 0, 0
    while _spent(tr) < budget and idle < MAX_IDLE:
        k += 1
        xi = rng.standard_normal(Z.shape)
        mean_f = Z + eps[:, None] * g
        Zp = mean_f + np.sqrt(2 * eps)[:, None] * xi
        okp = check(prob, to_box(Zp, lo, hi)) == ""
        idle = 0 if okp.any() else idle + 1
        lpp, gp, stp, tevp, wmp, Jp, cost = _mala_evaluate(prob, ev, ratio, period_of, Zp, okp)
        nf = record(Zp, okp, stp, tevp, Jp, k, _spent(tr) + cost)
        mean_b = Zp + eps[:, None] * gp
        log_q_f = -np.sum((Zp - mean_f) ** 2, axis=1) / (4 * eps)
        log_q_b = -np.sum((Z - mean_b) ** 2, axis=1) / (4 * eps)
        with np.errstate(invalid="ignore"):
            log_a = np.where(okp, lpp - lp + log_q_b - log_q_f, -np.inf)
        a = np.exp(np.minimum(log_a, 0.0))
        acc = rng.random(n) < a
        Z[acc], lp[acc], g[acc] = Zp[acc], lpp[acc], gp[acc]
        eps = np.clip(eps * np.exp(prob.adapt * (a - MALA_ACCEPT)), *EPS_RANGE)
        acc_total += int(acc.sum())
        prop_total += n
        tr.add(cost, nf, float(np.min(wmp[okp])) if okp.any() else np.inf)
        log(f"  mala step {k}: accepted {acc.mean():.2f}, eps median {np.median(eps):.3g}, "
            f"failures {tr.failures[-1]}, rollouts {_spent(tr):.0f}")
    tr.acceptance = acc_total / max(prop_total, 1)
    return tr


# --------------------------------------------------------------------------------------
# cross-entropy method
# --------------------------------------------------------------------------------------
def cem_search(prob: FalsifyProblem, budget: float, ctrl=None, log=print, rollouts: Rollouts | None = None) -> Trace:
    """The cross-entropy method over the box (module docstring)."""
    from .estimate import U_EPS, Proposal, ce_fit
    ev = rollouts or Rollouts(prob, ctrl)
    rng = np.random.default_rng(prob.seed)
    lo, hi = prob.low, prob.high
    D = prob.layout.dim
    nP = len(prob.periods)
    per = max(prob.cem_batch // nP, 2)
    qs = [Proposal(None, None, prob.cem_defensive) for _ in prob.periods]
    tr = Trace("cem")
    it = 0
    while _spent(tr) < budget:
        n_fail, worst, cost = 0, np.inf, 0.0
        gammas = []
        for p_i, period in enumerate(prob.periods):
            q = qs[p_i]
            U = q.sample(per, D, rng)
            X = lo + (hi - lo) * U
            ok = check(prob, X) == ""
            rows = np.flatnonzero(ok)
            score = np.full(per, -np.inf)
            if rows.size:
                Zs = np.log(U) - np.log1p(-U)
                Zb = np.where(ok[:, None], Zs, Zs[rows[0]])             # one compiled shape
                st, tev, wm = (a[rows] for a in ev.exact(period, Zb))
                cost += rows.size
                score[rows] = np.where(st != 0, 0.0, np.minimum(-wm, -1e-12))
                worst = min(worst, float(wm.min()))
                for j, r in enumerate(rows):
                    if st[j] != 0:
                        n_fail += 1
                        tr.found.append(Found(X[r], float(period), int(st[j]), float(tev[j]), "cem",
                                              _spent(tr) + cost, int(r), it))
                fin = score[rows]
                gamma = min(0.0, float(np.quantile(fin, 1.0 - prob.cem_rho)))
                el = score >= gamma
                if el.sum() >= 2:
                    a, b = ce_fit(np.clip(U[el], U_EPS, 1 - U_EPS), q.weights(U[el]))
                    if q.a is not None and prob.cem_smoothing < 1:
                        a = prob.cem_smoothing * a + (1 - prob.cem_smoothing) * q.a
                        b = prob.cem_smoothing * b + (1 - prob.cem_smoothing) * q.b
                    qs[p_i] = Proposal(a, b, prob.cem_defensive)
                gammas.append(gamma)
        tr.add(cost, n_fail, worst)
        it += 1
        log(f"  cem iteration {it}: gamma {gammas}, failures {tr.failures[-1]}, rollouts {_spent(tr):.0f}")
        if cost == 0:
            raise ValueError(f"{prob.name}: no CEM sample keeps Assumptions 1-3; widen the bounds")
    return tr


# --------------------------------------------------------------------------------------
# dispatch
# --------------------------------------------------------------------------------------
def default_budget(prob: FalsifyProblem, ratio: float) -> float:
    """``search.budget``, or (0) the gradient search's: starts x steps x (ratio + 1)."""
    return float(prob.budget) if prob.budget else float(prob.starts * prob.steps * (ratio + 1.0))


def run_method(prob: FalsifyProblem, method: str, ratio: float, budget: float | None = None, ctrl=None,
               log=print) -> Trace:
    """The trace of ``method`` (``config.METHODS``) with ``budget`` rollouts (None: ``default_budget``;
    ``gradient`` runs its ``steps`` and ignores it)."""
    budget = default_budget(prob, ratio) if budget is None else float(budget)
    if method == "gradient":
        return gradient_search(prob, ratio, ctrl, log=log)
    if method == "descent":
        return descent_search(prob, ratio, budget, ctrl, log=log)
    if method == "mala":
        return mala_search(prob, ratio, budget, ctrl, log=log)
    if method == "cem":
        return cem_search(prob, budget, ctrl, log=log)
    if method == "random":
        return random_search(prob, budget, ctrl, log=log)
    raise ValueError(f"search.method must be one of {METHODS_ALL}, got {method!r}")


METHODS_ALL = ("gradient", "descent", "mala", "cem", "random")
