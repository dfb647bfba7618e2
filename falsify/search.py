"""Gradient-based falsification of the FTIBVSC: find valid scenarios that break it.

A *falsification problem* (``load_config``) is a base scenario, a box per searched leaf
(``[bounds]``: initial follower pose, leader speed / turn-rate schedule, obstacle centres
and radii, h, ...) and a small set of control periods (static: one compiled program each).

Search (``gradient_search``): many starts at once (vmap), each a point z in R^D mapped into
the box by x = low + (high - low) * sigmoid(z). Optax Adam descends the smooth safety margin

    J = softmin_tau( s_boundary / 5 px, s_fov / 10 px, s_leader / 0.1 m, s_obstacle / 0.1 m,
                     s_occlusion / 0.1 m )          (softmin_tau(x) = -tau log sum exp(-x / tau)),

the margins normalised by their scales (ftibvs_jax.metrics.MARGIN_SCALES, the same as the
smooth penalties; occlusion as the obstacles) and soft-minned across with temperature ``tau``. ``objective`` picks s_k:
  "hard" (default): s_k = min over time of margin k (Running.mins; its gradient flows
      through the worst instant, a subgradient of the robustness of "always margin > 0");
  "smooth": s_k / scale_k = -log(pen_k / T_ok), the soft-min over time of the Running
      penalties pen_k = int exp(-margin_k / scale_k) dt over the T_ok s before any event
      (occlusion, which has no penalty, enters by its hard minimum). Measured on Case II:
      the time average is dominated by the persistent steady-state tube margin (beta_inf_n
      = 3 px = 0.6 scales, the same for every scenario), so its gradient barely moves the
      starts toward short dips; hence "hard" is the default.
  "windows": the time-local margins (issue 20): the rollout carries the margin minima
      over ``search.windows`` = W equal time windows (``SimConfig.margin_windows``,
      ``metrics.window_margins``); m_w = softmin_tau over the five margins of window w,
      and J = -tau_w log((1/W) sum_w exp(-m_w / tau_w)) (tau_w =
      ``search.window_temperature``), the soft mean of the windows' margins: between their
      minimum (tau_w -> 0, "hard") and their mean (tau_w -> inf), so a near-miss in one
      window (an obstacle passage, a turn) lowers J even when another window holds the
      global minimum.
A frozen (failed) rollout keeps a finite J and finite gradients (design §6, §8).
The search rollouts use the surrogate of the ``[surrogate]`` table (by default
``smooth_sig = 0.01``, design §8), annealed over the steps by ``[continuation]``
(ftibvs_jax.continuation: step k runs stage ``stage_of(k, steps)``); every iterate is then
re-simulated with the exact law (``SimConfig.exact_law()`` of the base scenario's config)
and only exact failures and exact margins count. A start
whose exact rollout failed is recorded and restarted from a fresh valid sample.

Assumptions (``check``): every iterate satisfies Assumption 3 at t = 0 (the core/sweeps
vectorised checks: FOV box, error inside beta0, no collision, no occlusion, both robots
outside every obstacle) and Assumption 1 along the leader's closed-form path (clearance of
the leader's disc to every obstacle edge >= ``clearance``, sampled every ``path_step`` s;
obstacle edges at least ``separation`` (default 2 r_f) apart, so R_f can pass wherever R_l
passes). They are kept by *rejection with backtracking*: an Adam step is tried at full,
1/2, 1/4, ... length and the longest valid one is taken (none valid: the start stays). The
feasible set (a path-clearance and a t = 0 FOV condition) is not convex and has no closed
projection; a penalty would let the optimiser trade violations for margin and "find"
failures that violate the assumptions (a follower started inside an obstacle fails
trivially). Rejection keeps every iterate exactly valid, so each candidate is checkable as is.

Baseline (``random_search``): uniform samples from the same box, rejection-sampled for the
same assumptions, simulated with the exact law, as many rollouts as the gradient search
used; a gradient step costs ``ratio`` = max(2, measured wall(grad) / wall(forward))
rollouts and its exact confirmation one more.
"""
from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

import ftibvs_jax as fj
from ftibvs_jax import metrics
from ftibvs_jax.sim import STATUS_NAMES
from ftibvs_jax.study import cost_ratio

from .config import FalsifyProblem, Layout
from .space import check, from_box, sample_valid, scenario_of, to_box

DISTINCT_RADIUS = 0.02   # box units (max norm): failures closer than this are one failure

# --------------------------------------------------------------------------------------
# objective and compiled programs
# --------------------------------------------------------------------------------------
def smooth_margin(run, period: float, tau: float, objective: str = "hard", window_tau: float = 1.0):
    """J (see the module docstring) of ONE rollout's Running metrics; finite always:
    the soft-min (``metrics.softmin``) of the normalised margins (``"hard"``:
    ``metrics.normalised_margins``; ``"smooth"``: ``metrics.time_softmin_margins``;
    ``"windows"``: the soft mean with temperature ``window_tau`` over the windows of the
    soft-min of ``metrics.window_margins``; needs ``run.windows``)."""
    if objective == "windows":
        m = metrics.softmin(metrics.window_margins(run), tau)          # [W]
        return metrics.softmin(m, window_tau) + window_tau * math.log(m.shape[-1])
    if objective == "hard":
        return metrics.softmin(metrics.normalised_margins(run), tau)
    return metrics.softmin(metrics.time_softmin_margins(run, period), tau)


@functools.lru_cache(maxsize=None)
def _programs(cfg: fj.SimConfig, layout: Layout, tau: float, mode: str, objective: str = "hard",
              window_tau: float = 1.0):
    """jitted (grad, forward) over a batch of starts for one static config. A config
    without ``margin_windows`` (the exact law's confirmations) has J of "hard" for the
    objective "windows" (its J is a record there, not the search signal)."""
    if objective == "windows" and not cfg.margin_windows:
        objective = "hard"
    low, high = jnp.asarray(layout.low), jnp.asarray(layout.high)

    def one(z, base, ctrl):
        sc = scenario_of(to_box(z, low, high), base, layout)
        st, run, _ = fj.rollout(sc, cfg, ctrl)
        J = smooth_margin(run, cfg.control_period, tau, objective, window_tau)
        return J, (J, st.status, st.event_time, run)

    if fj.autodiff.resolve_grad_mode(mode, len(layout.low)) == "reverse":
        vg = jax.grad(one, has_aux=True)
    else:
        vg = fj.forward_jacobian(one, has_aux=True)
    grad = jax.jit(jax.vmap(vg, in_axes=(0, None, None)))
    fwd = jax.jit(jax.vmap(lambda z, b, c: one(z, b, c)[1], in_axes=(0, None, None)))
    return grad, fwd


def _base_jax(prob):
    return jax.tree_util.tree_map(jnp.asarray, prob.base)


# --------------------------------------------------------------------------------------
# search and baseline
# --------------------------------------------------------------------------------------
@dataclasses.dataclass
class Found:
    """A confirmed failure (exact law): point x [D], period, status, event time, source."""
    x: np.ndarray
    period: float
    status: int
    event_time: float
    source: str
    rollouts: float            # cost spent when it was found
    start: int = -1
    step: int = -1
    margin_smooth: float = float("nan")


@dataclasses.dataclass
class Trace:
    """History of one method: per evaluation batch, cumulative rollouts, failures and worst margin."""
    method: str
    rollouts: list = dataclasses.field(default_factory=list)
    failures: list = dataclasses.field(default_factory=list)
    worst: list = dataclasses.field(default_factory=list)
    found: list = dataclasses.field(default_factory=list)

    def add(self, cost, n_fail, worst):
        prev_c = self.rollouts[-1] if self.rollouts else 0.0
        prev_f = self.failures[-1] if self.failures else 0
        prev_w = self.worst[-1] if self.worst else float("inf")
        self.rollouts.append(prev_c + cost)
        self.failures.append(prev_f + n_fail)
        self.worst.append(min(prev_w, worst))


def search_config(prob: FalsifyProblem, period: float, step: int = 0) -> fj.SimConfig:
    """The SimConfig of the search rollouts at ``step``: the surrogate of the continuation's
    stage of that step (``[surrogate]``, by default ``config.DEFAULT_SURROGATE``)."""
    c = prob.continuation
    cfg = c.config(prob.config_for(period).replace(checkpoint=True), c.stage_of(step, prob.steps))
    return cfg.replace(margin_windows=prob.windows) if prob.objective == "windows" else cfg


def surrogate_is_exact(prob: FalsifyProblem) -> bool:
    """True when the search rollouts are the exact law's (no confirmation run needed)."""
    return prob.continuation.is_exact(prob.cfg)


def measure_ratio(prob: FalsifyProblem, z: np.ndarray, ctrl=None) -> tuple[float, dict]:
    """max(2, wall(grad step) / wall(forward)) for a batch of starts (``ftibvs_jax.study.cost_ratio``):
    the search's (surrogate) gradient against one exact-law forward rollout."""
    ctrl = ctrl or fj.FTIBVSC()
    grad, _ = _programs(search_config(prob, prob.periods[0], 0), prob.layout, prob.temperature, prob.grad_mode,
                        prob.objective, prob.window_temperature)
    _, fwd = _programs(prob.config_for(prob.periods[0]), prob.layout, prob.temperature, prob.grad_mode, prob.objective)
    b, zj = _base_jax(prob), jnp.asarray(z)
    t = cost_ratio(lambda: grad(zj, b, ctrl), lambda: fwd(zj, b, ctrl))
    return t["ratio"], t


def _exact(prob, period, Z, ctrl):
    """Exact-law metrics-only rollouts of the points Z [B, D] (unconstrained)."""
    _, fwd = _programs(prob.config_for(period), prob.layout, prob.temperature, prob.grad_mode, prob.objective)
    J, status, t_ev, run = jax.device_get(fwd(jnp.asarray(Z), _base_jax(prob), ctrl))
    return np.asarray(J), np.asarray(status), np.asarray(t_ev), run


def gradient_search(prob: FalsifyProblem, ratio: float, ctrl=None, log=print) -> Trace:
    """Adam from ``starts`` valid starts (split over the periods) for ``steps`` steps.

    Each step: smoothed value-and-gradient of J at every start (cost ``ratio`` rollouts
    each), exact re-simulation of every iterate (1 rollout each; skipped when
    smooth_sig = 0, where the search rollout is already exact), confirmed failures
    recorded and their starts restarted (``restart``), then the Adam update with
    backtracking into the valid set.
    """
    import optax
    ctrl = ctrl or fj.FTIBVSC()
    rng = np.random.default_rng(prob.seed)
    lo, hi = prob.low, prob.high
    nP = len(prob.periods)
    per = prob.starts // nP
    Z = from_box(sample_valid(prob, prob.starts, rng), lo, hi)
    period_of = np.repeat(np.arange(nP), per)
    opt = optax.adam(prob.lr)
    ostate = opt.init(jnp.asarray(Z))
    tr = Trace("gradient")
    exact_needed = not surrogate_is_exact(prob)
    b = _base_jax(prob)
    for k in range(prob.steps):
        G = np.zeros_like(Z)
        Js = np.zeros(len(Z))
        n_fail, worst, restart = 0, np.inf, []
        cost = 0.0
        for p_i, period in enumerate(prob.periods):
            rows = np.flatnonzero(period_of == p_i)
            grad, _ = _programs(search_config(prob, period, k), prob.layout, prob.temperature, prob.grad_mode,
                                prob.objective, prob.window_temperature)
            g, (J, st, tev, run) = jax.device_get(grad(jnp.asarray(Z[rows]), b, ctrl))
            G[rows], Js[rows] = np.asarray(g), np.asarray(J)
            cost += ratio * rows.size
            if exact_needed:
                _, st, tev, run = _exact(prob, period, Z[rows], ctrl)
                cost += rows.size
            st, tev = np.asarray(st), np.asarray(tev)
            hm = metrics.worst_margin(run, st)
            worst = min(worst, float(hm.min()))
            for j, r in enumerate(rows):
                if st[j] != 0:
                    n_fail += 1
                    tr.found.append(Found(to_box(Z[r], lo, hi), float(period), int(st[j]), float(tev[j]),
                                          "gradient", (tr.rollouts[-1] if tr.rollouts else 0.0) + cost,
                                          int(r), k, float(Js[r])))
                    restart.append(r)
        tr.add(cost, n_fail, worst)
        log(f"  step {k + 1}/{prob.steps}: J min {Js.min():.3f} mean {Js.mean():.3f}, worst exact margin "
            f"{worst:.3f}, failures {tr.failures[-1]}, rollouts {tr.rollouts[-1]:.0f}")
        upd, ostate = opt.update(jnp.asarray(G), ostate, jnp.asarray(Z))
        Zn = np.asarray(optax.apply_updates(jnp.asarray(Z), upd))
        Z = _backtrack(prob, Z, Zn)
        if restart:
            if prob.restart:
                Z[restart] = from_box(sample_valid(prob, len(restart), rng), lo, hi)
            else:
                period_of[restart] = -1       # retired
            ostate = reset_rows(ostate, opt.init(jnp.asarray(Z)), restart, Z.shape)
    return tr


def reset_rows(state, fresh, rows, shape):
    """The optimiser state with the rows ``rows`` of every per-parameter leaf (shape
    ``shape`` = [starts, D]) taken from ``fresh`` (a new ``init``): restarted starts lose
    their moments; shared leaves (Adam's step count) are kept. Optimiser-agnostic: no
    field of an optax state is named."""
    keep = np.ones(shape[0], bool)
    keep[list(rows)] = False
    k = jnp.asarray(keep)[:, None]
    return jax.tree_util.tree_map(
        lambda a, b: jnp.where(k, a, b) if jnp.shape(a) == tuple(shape) else a, state, fresh)


def _backtrack(prob, Z, Zn):
    """The longest step Z + a (Zn - Z), a in 1, 1/2, ..., 2^-backtrack, keeping Assumptions 1-3."""
    lo, hi = prob.low, prob.high
    out = Z.copy()
    todo = np.ones(len(Z), bool)
    for i in range(prob.backtrack + 1):
        a = 0.5 ** i
        C = Z + a * (Zn - Z)
        ok = todo & (check(prob, to_box(C, lo, hi)) == "")
        out[ok] = C[ok]
        todo &= ~ok
        if not todo.any():
            break
    return out


def random_search(prob: FalsifyProblem, budget: float, ctrl=None, log=print) -> Trace:
    """Uniform valid samples from the box, exact law, ceil(budget) rollouts in batches of
    ``starts`` (split over the periods like the gradient search)."""
    ctrl = ctrl or fj.FTIBVSC()
    rng = np.random.default_rng(prob.seed + 1)
    lo, hi = prob.low, prob.high
    n_total = int(math.ceil(budget))
    tr = Trace("random")
    nP = len(prob.periods)
    per = prob.starts // nP
    done = 0
    while done < n_total:
        n_fail, worst, cost = 0, np.inf, 0
        for p_i, period in enumerate(prob.periods):
            m = min(per, n_total - done - cost)
            if m <= 0:
                break
            Zr = from_box(sample_valid(prob, per, rng), lo, hi)    # full batch: one compiled shape
            X = to_box(Zr, lo, hi)
            _, st, tev, run = _exact(prob, period, Zr, ctrl)
            hm = metrics.worst_margin(run, st)[:m]
            st, tev = np.asarray(st)[:m], np.asarray(tev)[:m]
            worst = min(worst, float(hm.min()))
            cost += m
            for j in range(m):
                if st[j] != 0:
                    n_fail += 1
                    tr.found.append(Found(X[j], float(period), int(st[j]), float(tev[j]), "random",
                                          done + cost))
        done += cost
        tr.add(cost, n_fail, worst)
    log(f"  random: {done} rollouts, failures {tr.failures[-1] if tr.failures else 0}, "
        f"worst exact margin {tr.worst[-1] if tr.worst else float('nan'):.3f}")
    return tr


def distinct(X: np.ndarray, low, high, radius: float = DISTINCT_RADIUS) -> np.ndarray:
    """Indices of the distinct points of X [N, D] (in order): greedily, a point counts when
    it is farther than ``radius`` (max norm, in box units: (x - low) / (high - low)) from
    every point counted before it. Two failures closer than that are one failure."""
    X = np.asarray(X, np.float64).reshape(len(X), -1)
    if not len(X):
        return np.zeros(0, int)
    U = (X - np.asarray(low)) / (np.asarray(high) - np.asarray(low))
    keep = []
    for i in range(len(U)):
        if not keep or np.min(np.max(np.abs(U[keep] - U[i]), axis=1)) > radius:
            keep.append(i)
    return np.asarray(keep, int)


def distinct_failures(tr: "Trace", low, high, radius: float = DISTINCT_RADIUS) -> int:
    """Number of distinct confirmed failures of a trace (``distinct``, per control period)."""
    n = 0
    for p in sorted({f.period for f in tr.found}):
        X = np.array([f.x for f in tr.found if f.period == p])
        n += len(distinct(X, low, high, radius))
    return n


def cause_name(status: int) -> str:
    return STATUS_NAMES[int(status)]
