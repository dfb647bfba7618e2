"""The optax training loop of the gain tuning.

``train(config, out)`` runs the jitted optax loop with atomic checkpoints (a killed run
resumes where it stopped), a CSV log and a progress line; the config is read by
``tuning.config.load_config`` and the problem built by ``tuning.problem.build_problem``.
"""
from __future__ import annotations

import csv
import dataclasses
import functools
import io
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ftibvs_jax.study import Progress, atomic_write, claim_folder, cost_ratio

from .config import TuneConfig, load_config
from .estimators import HEALTH_KEYS, Estimator, step_gradient
from .objective import Objective, loss_fn
from .problem import Problem, build_problem

CKPT_FILE = "checkpoint.npz"
LOG_FILE = "log.csv"


# --------------------------------------------------------------------------------------
# optimiser and jitted step
# --------------------------------------------------------------------------------------
def make_optimizer(o: dict) -> optax.GradientTransformation:
    """optax chain: clip_by_global_norm(clip) then the optimiser with its schedule."""
    lr, n = float(o["lr"]), int(o["iters"])
    s = o["schedule"]
    if s == "constant":
        sched = optax.constant_schedule(lr)
    elif s == "cosine":
        sched = optax.cosine_decay_schedule(lr, n, alpha=float(o["decay"]))
    elif s == "warmup_cosine":
        sched = optax.warmup_cosine_decay_schedule(0.0, lr, max(int(o["warmup"]), 1), max(n, 2), lr * float(o["decay"]))
    else:
        sched = optax.exponential_decay(lr, n, float(o["decay"]))
    name = o["name"]
    if name == "adamw":
        opt = optax.adamw(sched, weight_decay=float(o["weight_decay"]))
    elif name == "sgd":
        opt = optax.sgd(sched, momentum=float(o["momentum"]))
    else:
        opt = getattr(optax, name)(sched)
    return optax.chain(optax.clip_by_global_norm(float(o["clip"])), opt), sched


def _opt_key(o: dict) -> tuple:
    return tuple(sorted((k, v) for k, v in o.items() if k not in ("progress", "checkpoint_every")))


@functools.lru_cache(maxsize=16)
def _step_fn(obj: Objective, okey: tuple, est: Estimator = Estimator(), obj_exact: Objective | None = None):
    """jit(step)(theta, opt_state, key, base_gains, batch, scales, keys, controller) ->
    (theta', opt_state', loss, |g|, finite, (n_fail, n_nonfinite), health): one optimiser
    step on the gradient estimate of ``est`` (tuning.estimators) of ``obj``'s law, with
    ``obj_exact`` the law of the zeroth-order term (default: ``obj``'s)."""
    o = dict(okey)
    tx, _ = make_optimizer(o)
    sg = step_gradient(obj, obj_exact or obj, est, o["grad_mode"])
    spec = obj.spec

    def step(theta, opt_state, key, base_gains, batch, scales, keys, controller):
        loss, info, g, health = sg(theta, key, base_gains, batch, scales, keys, controller)
        finite = jnp.all(jnp.isfinite(g))
        # a non-finite gradient is logged (column grad_finite) and that update skipped
        g = jnp.where(finite, g, 0.0)
        gnorm = jnp.sqrt(jnp.sum(g * g))
        upd, new_state = tx.update(g, opt_state, theta)
        new_theta = spec.project(optax.apply_updates(theta, upd))
        n_fail = jnp.sum(info["status"] != 0)
        return new_theta, new_state, loss, gnorm, finite, (n_fail, jnp.sum(~jnp.isfinite(info["cost"]))), health

    return jax.jit(step), tx


def gradient_warning(health: dict, gnorm: float, robust: bool = False) -> str | None:
    """One line saying what is wrong with a step's gradient and what to try, or None.

    Exploding: the largest per-scenario norm is > 1e3 x the median (not flagged when the
    estimator is ``robust``, clip or normalise, which bounds each scenario's share), or the
    estimate is > 1e6; inconsistent: the directional finite difference disagrees (fd_rel >
    0.5); masked: some scenarios' gradients were not finite."""
    msgs = []
    g_med, g_max, fd = health["g_med"], health["g_max"], health["fd_rel"]
    if (not robust and g_med > 0 and g_max > 1e3 * g_med) or gnorm > 1e6 or not math.isfinite(gnorm):
        msgs.append(f"exploding gradient (|g_i| max {g_max:.3g} vs median {g_med:.3g}, |g| {gnorm:.3g})")
    if math.isfinite(fd) and fd > 0.5:
        msgs.append(f"gradient disagrees with a finite difference (rel. {fd:.2f})")
    if health["n_masked"] > 0:
        msgs.append(f"{int(health['n_masked'])} scenario gradient(s) not finite, masked")
    if not msgs:
        return None
    return ("warning: " + "; ".join(msgs) + ": try [gradient] estimator = \"clip\", a shorter horizon "
            "(--duration), the training mode ([surrogate] training = true) or optimizer.grad_mode = \"forward\"")


def grad_cost_ratio(prob: Problem, step, theta, opt_state, repeat: int = 5, fixed: float = 0.0) -> dict:
    """How many rollouts one training step (forward + backward + update, and the estimator's
    extra forwards) is counted as: ``ftibvs_jax.study.cost_ratio`` of the step against one
    exact-law forward on the training batch (the best of ``repeat`` timings of each: the
    machine is shared). ``fixed`` > 0 (optimizer.cost_ratio) is counted instead, so that the
    same config and seeds give the same CMA-ES budget; the measured ratio is still reported."""
    th = jnp.asarray(theta)
    args = prob.args("train")
    f = loss_fn(prob.obj)
    key = jax.random.key_data(jax.random.PRNGKey(0))
    c = cost_ratio(lambda: step(th, opt_state, key, *args), lambda: f(th, *args), repeat)
    if fixed > 0:
        c["ratio"] = float(fixed)
    return c


# --------------------------------------------------------------------------------------
# run folder, checkpoints, log
# --------------------------------------------------------------------------------------
def prepare_out(out: Path, config: TuneConfig) -> bool:
    """Create or reopen the run folder (``ftibvs_jax.study.claim_folder``, kind "tune", the
    config's fingerprint); True when it holds a checkpoint of this run.

    Raises ValueError when ``out`` holds another run (a different config) or files
    that are not a tuning run's."""
    old = claim_folder(out, "tune", config.fingerprint, {"name": config.name, "source": config.source,
                                                       "config": config.raw, "jax": jax.__version__})
    return old is not None and (Path(out) / CKPT_FILE).exists()


def save_checkpoint(path: Path, **arrays):
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    atomic_write(path, buf.getvalue())


CKPT_KEYS = ("iteration", "theta", "rollouts", "best_loss", "best_theta", "scales", "ratio", "measured_ratio",
             "forward_s", "grad_s", "wall_s")     # what a resumed run reads (and opt_0, opt_1, ...)


def load_checkpoint(path: Path, keys=("iteration",)) -> dict:
    """The arrays of a checkpoint written by ``save_checkpoint``. A file that is not a
    NumPy .npz archive (or holds pickled objects, or lacks one of ``keys``) is a
    ValueError naming it; nothing is unpickled."""
    import zipfile
    try:
        with np.load(path, allow_pickle=False) as z:
            ck = {k: z[k] for k in z.files} if hasattr(z, "files") else {}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile):
        ck = None
    missing = None if ck is None else [k for k in keys if k not in ck]
    if ck is None or missing:
        why = "not a NumPy .npz archive" if ck is None else f"lacks {missing}"
        raise ValueError(f"{path}: not a checkpoint of ftibvs-tune ({why}); delete it to restart the run from "
                         f"iteration 0, or choose another --out") from None
    return ck


def _log_header(names, cont=None):
    extra = [] if cont is None or not cont.enabled else \
        ["loss_surrogate", "stage"] + [f"s:{k}" for k, _, _ in cont.anneal]
    return ["iter", "loss", "grad_norm", "grad_finite", "n_fail", "fail_rate", "n_nonfinite_metrics", "lr",
            "rollouts", "wall_s"] + \
        [f"p:{n}" for n in names] + extra + [f"h:{k}" for k in HEALTH_KEYS] + ["grad_warning"]


def _truncate_log(path: Path, upto: int, header):
    rows = []
    if path.exists():
        with open(path, newline="") as fh:
            r = csv.reader(fh)
            next(r, None)
            rows = [row for row in r if row and int(row[0]) < upto]
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(header)
    w.writerows(rows)
    atomic_write(path, buf.getvalue())


def _float(x: str) -> float:
    try:
        return float(x)
    except ValueError:    # a text column (grad_warning): nan
        return math.nan


def read_log(path) -> dict:
    """The CSV log as {column: float64 array} (a text column, grad_warning, reads as nan;
    ``csv`` gives its text)."""
    with open(path, newline="") as fh:
        r = csv.reader(fh)
        header = next(r)
        rows = [list(map(_float, row)) for row in r if row]
    a = np.array(rows, np.float64).reshape(-1, len(header))
    return {h: a[:, j] for j, h in enumerate(header)}


def train(config, out, problem: Problem | None = None, max_iters: int | None = None,
          progress: bool | None = None, stop_after: int | None = None) -> dict:
    """Run (or resume) the gradient tuning of ``config`` into folder ``out``.

    Writes out/run.json (the config), out/checkpoint.npz (atomically, every
    optimizer.checkpoint_every iterations and at the end), out/log.csv (one row per
    iteration: loss at the iterate, gradient norm, failures, learning rate, counted
    rollouts, wall time, gain values) and returns a dict with the best z, its gains, the
    history and the rollout accounting. ``max_iters`` overrides optimizer.iters;
    ``stop_after`` stops (as if killed) after that many iterations of this call.

    With a surrogate (``[surrogate]`` / ``[continuation]``, ftibvs_jax.continuation) the
    gradient step runs the surrogate of the iteration's stage and every iterate is
    re-simulated with the exact law on the training batch (B more counted rollouts per
    iteration): the logged ``loss``, ``n_fail`` and the best iterate are the exact law's
    (``loss_surrogate`` is the surrogate's). The schedule runs over the run's own number
    of iterations, kept in the checkpoint, so a resumed run continues on it.
    """
    config = load_config(config)
    out = Path(out)
    resume = prepare_out(out, config)
    o = config.optimizer()
    if max_iters is not None:
        o["iters"] = int(max_iters)
    show = o["progress"] if progress is None else progress
    prob = problem or build_problem(config)
    obj = prob.obj
    cont, est, okey = config.continuation(obj.cfg), config.estimator(), _opt_key(o)
    # the step of a stage: its surrogate's gradient, the exact law's zeroth-order term
    stage_step = lambda s: _step_fn(dataclasses.replace(obj, cfg=cont.config(obj.cfg, s)) if cont.enabled else obj,
                                    okey, est, obj)
    step, tx = stage_step(0)
    dtype = jnp.dtype(obj.cfg.dtype)
    st = _State(theta=jnp.asarray(prob.theta0, dtype), best_theta=np.asarray(prob.theta0), n_sched=o["iters"])
    st.opt_state = tx.init(st.theta)
    if resume:
        prob, cost = _resume(st, out / CKPT_FILE, prob, dtype)
    else:
        cost = grad_cost_ratio(prob, step, st.theta, st.opt_state, fixed=float(o["cost_ratio"]))
    _truncate_log(out / LOG_FILE, st.start, _log_header(obj.spec.names, cont))
    B = prob.train.n
    # + the exact re-simulation; with a fixed ratio (which counts the gradient pass alone)
    # + the estimator's zeroth-order and finite-difference forwards (a measured ratio timed them)
    fixed = float(o["cost_ratio"]) > 0
    per_iter = cost["ratio"] * B + (B if cont.enabled else 0) + (est.extra_rollouts(B) if fixed else 0)
    zo_key = jax.random.PRNGKey(int(config.gradient()["seed"]))
    it = _iterate(out, o, st, prob, cost, stage_step, step, cont, est, zo_key, per_iter, show, stop_after)
    return _result(out, config, prob, st, it + 1 >= o["iters"], per_iter, cost, cont, est)


@dataclasses.dataclass
class _State:
    """What a run carries from one iteration to the next (what its checkpoint keeps)."""
    theta: Any
    best_theta: np.ndarray
    n_sched: int                  # the iterations the surrogate schedule runs over (the run's own)
    opt_state: Any = None
    start: int = 0
    rollouts: float = 0.0
    best_loss: float = math.inf
    wall0: float = 0.0


def _resume(st: _State, path: Path, prob: Problem, dtype) -> tuple[Problem, dict]:
    """Load the checkpoint at ``path`` into ``st``; returns (the problem with the run's own
    normalisers, the run's rollout cost)."""
    ck = load_checkpoint(path, CKPT_KEYS)
    st.start = int(ck["iteration"])
    st.theta = jnp.asarray(ck["theta"], dtype)
    leaves, treedef = jax.tree_util.tree_flatten(st.opt_state)
    st.opt_state = jax.tree_util.tree_unflatten(
        treedef, [jnp.asarray(ck[f"opt_{j}"], dtype=x.dtype) for j, x in enumerate(leaves)])
    st.rollouts, st.best_loss, st.best_theta = float(ck["rollouts"]), float(ck["best_loss"]), ck["best_theta"]
    cost = {"ratio": float(ck["ratio"]), "measured_ratio": float(ck["measured_ratio"]),
            "forward_s": float(ck["forward_s"]), "grad_s": float(ck["grad_s"])}
    st.wall0 = float(ck["wall_s"])
    st.n_sched = int(ck["cont_iters"]) if "cont_iters" in ck else st.n_sched
    return dataclasses.replace(prob, scales=ck["scales"]), cost


def _iterate(out: Path, o: dict, st: _State, prob: Problem, cost: dict, stage_step, step, cont, est, zo_key,
             per_iter: float, show: bool, stop_after: int | None) -> int:
    """The iterations from ``st.start``: the optimiser step, its log row, the progress line
    and the checkpoints (every optimizer.checkpoint_every, at the end and at ``stop_after``);
    returns the last iteration run."""
    spec, B = prob.obj.spec, prob.train.n
    _, sched = make_optimizer(o)
    exact_f = loss_fn(prob.obj)
    args = prob.args("train")
    bar = Progress(o["iters"], "ftibvs-tune grad", "iterations", done=st.start, enabled=show)
    t_start = time.perf_counter()
    it = st.start
    with open(out / LOG_FILE, "a", newline="") as fh:
        w = csv.writer(fh)
        done_here = 0
        for it in range(st.start, o["iters"]):
            stage = cont.stage_of(it, st.n_sched)
            if cont.enabled:
                step, _ = stage_step(stage)                              # one compile per stage
            key = jax.random.key_data(jax.random.fold_in(zo_key, it))    # a pure function of it: resumable
            r = _step_once(step, st, key, args, cont, stage, exact_f, est)
            st.rollouts += per_iter
            if r["loss"] < st.best_loss:
                st.best_loss, st.best_theta = r["loss"], np.asarray(st.theta)
            wall = st.wall0 + time.perf_counter() - t_start
            w.writerow(_log_row(it, r, st, spec, sched(it), B, wall))
            fh.flush()
            st.theta = r["theta"]
            bar.update(1, f"loss {r['loss']:.5g} best {st.best_loss:.5g} |g| {r['gnorm']:.3g} fail {r['nfail']}/{B}"
                       + (" [gradient warning: see log.csv]" if r["warn"] else ""))
            if r["warn"] and show:
                print(f"ftibvs-tune: iteration {it}: {r['warn']}", file=sys.stderr, flush=True)
            done_here += 1
            stop = bool(stop_after and done_here >= stop_after)
            if (it + 1) % o["checkpoint_every"] == 0 or it + 1 == o["iters"] or stop:
                _save_state(out / CKPT_FILE, it + 1, st, prob.scales, cost, wall)
            if stop:
                break
    return it


def _step_once(step, st: _State, key, args, cont, stage: int, exact_f, est) -> dict:
    """One optimiser step at ``st.theta`` (``st.opt_state`` advanced): the next iterate and
    the loss, |g|, failures, gradient health and warning of this one. With a surrogate the
    exact law decides what counts: its loss and failures (the surrogate's loss and the
    stage's values in ``extra``, log columns)."""
    new_theta, st.opt_state, loss, gnorm, finite, nfail, health = step(st.theta, st.opt_state, key, *args)
    nfail, n_nonfinite = int(nfail[0]), int(nfail[1])
    loss, gnorm = float(loss), float(gnorm)
    health = {k: float(v) for k, v in health.items()}
    warn = gradient_warning(health, gnorm, robust=est.name in ("clip", "normalise"))
    extra = []
    if cont.enabled:
        le, info_e = exact_f(st.theta, *args)
        extra = [f"{loss:.10g}", stage] + [f"{cont.values(stage)[k]:.6g}" for k, _, _ in cont.anneal]
        loss, nfail = float(le), int(info_e["n_fail"])
        n_nonfinite = int(np.sum(np.asarray(info_e["nonfinite"])))
    return {"theta": new_theta, "loss": loss, "gnorm": gnorm, "finite": finite, "nfail": nfail,
            "n_nonfinite": n_nonfinite, "health": health, "warn": warn, "extra": extra}


def _log_row(it: int, r: dict, st: _State, spec, lr, B: int, wall: float) -> list:
    """The log.csv row of iteration ``it`` (``_log_header``'s columns): the step ``r`` of
    ``_step_once`` at the iterate ``st.theta``, the learning rate ``lr``, the counted rollouts."""
    vals = spec.values(st.theta)
    return ([it, f"{r['loss']:.10g}", f"{r['gnorm']:.6g}", int(bool(r["finite"])), r["nfail"], f"{r['nfail'] / B:.6g}",
             r["n_nonfinite"], f"{float(lr):.6g}", f"{st.rollouts:.1f}", f"{wall:.3f}"]
            + [f"{vals[n]:.10g}" for n in spec.names] + r["extra"]
            + [f"{r['health'][k]:.6g}" for k in HEALTH_KEYS] + [r["warn"] or ""])


def _save_state(path: Path, iteration: int, st: _State, scales, cost: dict, wall: float) -> None:
    """The checkpoint after ``iteration`` iterations (``CKPT_KEYS``, cont_iters, opt_0, ...)."""
    leaves = jax.tree_util.tree_leaves(st.opt_state)
    save_checkpoint(path, iteration=iteration, theta=np.asarray(st.theta), rollouts=st.rollouts,
                    best_loss=st.best_loss, best_theta=st.best_theta, scales=scales,
                    wall_s=wall, cont_iters=st.n_sched, **{k: cost[k] for k in ("ratio", "measured_ratio", "forward_s", "grad_s")},
                    **{f"opt_{j}": np.asarray(x) for j, x in enumerate(leaves)})


def _result(out: Path, config, prob: Problem, st: _State, finished: bool, per_iter: float, cost: dict, cont,
            est) -> dict:
    """``train``'s result; a finished run also recounts its last iterate's loss (one more
    counted forward) and writes tuned.json."""
    spec, B = prob.obj.spec, prob.train.n
    best_loss, best_theta = st.best_loss, st.best_theta
    if finished:
        lf, _ = prob.loss(st.theta)
        if float(lf) < best_loss:
            best_loss, best_theta = float(lf), np.asarray(st.theta)
    hist = read_log(out / LOG_FILE)
    res = {"finished": finished, "best_theta": np.asarray(best_theta), "best_loss": best_loss,
           "best_gains": spec.values(best_theta), "initial_gains": spec.values(prob.theta0),
           "rollouts": st.rollouts + (B if finished else 0), "rollouts_per_iter": per_iter, "cost": cost,
           "history": hist, "problem": prob, "surrogate": cont.describe(), "estimator": est.describe(),
           "training_mode": cont.config(prob.obj.cfg, 0).training}
    if finished:
        atomic_write(out / "tuned.json", json.dumps({
            "name": config.name, "best_loss": best_loss, "initial_loss": float(hist["loss"][0]) if len(hist["loss"]) else None,
            "gains": res["best_gains"], "initial_gains": res["initial_gains"], "theta": np.asarray(best_theta).tolist(),
            "rollouts": res["rollouts"], "grad_cost": cost, "surrogate": cont.describe(),
            "estimator": est.describe(), "scales": np.asarray(prob.scales).tolist()}, indent=1))
    return res
