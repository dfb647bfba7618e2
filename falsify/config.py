"""Falsification configs: ``load_config`` reads a TOML (or dict) into a ``FalsifyProblem``
(base scenario, searched box ``Layout``, control periods, search, assumption, baseline and
output settings); every key is checked eagerly (ValueError naming it)."""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import jax
import numpy as np

import ftibvs_jax as fj
from ftibvs_jax import checks
from ftibvs_jax.checks import number
from ftibvs_jax.continuation import make_continuation
from ftibvs_jax.study import check_keys, read_config, resolve_path
from sweeps.sampling import parse_path

from .space import feasibility

# Leaves the search may vary (traced scenario leaves the rollout is differentiable in;
# leader.t is allowed but its gradient is zero: the schedule is piecewise constant).
SEARCH_LEAVES = ("robots.follower0", "robots.leader0", "robots.h", "robots.h_hat0",
                 "robots.vartheta_hat0", "leader.v", "leader.omega", "leader.t",
                 "obstacles.centers", "obstacles.radii")

TOP_KEYS = {"name", "description", "base", "seed", "sim", "bounds", "assumptions", "search",
            "baseline", "output", "surrogate", "continuation"}
# the search's surrogate when a config has no [surrogate] / [continuation] table
DEFAULT_SURROGATE = {"smooth_sig": 0.01}
SEARCH_KEYS = {"starts": 16, "steps": 20, "lr": 0.1, "periods": None,
               "grad_mode": "auto", "objective": "hard", "temperature": 0.1, "backtrack": 4,
               "restart": True, "method": "gradient", "budget": 0,
               # descent (falsify.methods): restart a start whose best J improved < min_improve in patience steps
               # a failed start restarts at its failure + N(0, restart_jitter^2) in logit units (0: a fresh draw)
               "patience": 3, "min_improve": 0.01, "restart_jitter": 0.3,
               # mala: temperature T of exp(-[margin]_+ / T), the initial Langevin step (logit units^2)
               # and the rate of its per-chain adaptation toward an acceptance of 0.574
               "tempering": 0.1, "step_size": 0.05, "adapt": 1.0,
               # cem: samples per iteration, elite fraction, parameter smoothing, defensive weight
               "cem_batch": 128, "cem_rho": 0.1, "cem_smoothing": 1.0, "cem_defensive": 0.1,
               # objective "windows": the horizon's equal time windows (sim.margin_windows) and the
               # temperature of the soft mean over the windows' worst margins (search.smooth_margin)
               "windows": 8, "window_temperature": 1.0}
OBJECTIVES = ("hard", "smooth", "windows")
# [search] method: the issue-14 gradient search, the searches of falsify.methods, random sampling
METHODS = ("gradient", "descent", "mala", "cem", "random")
ASSUMPTION_KEYS = {"clearance": 0.0, "separation": None, "path_step": 0.05}
BASELINE_KEYS = {"enabled": True, "ratio": 0.0}
OUTPUT_KEYS = {"figures": True, "max_saved": 12, "gallery": False, "gallery_radius": 0.1}
GRAD_MODES = fj.autodiff.GRAD_MODES


# --------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Layout:
    """Where each element of the flat parameter vector x [D] goes (static, hashable).

    entries: ((table, leaf, leaf_shape, flat element indices, offset into x), ...);
    names: column name of every element of x; low, high: the box [D] (tuples).
    """
    entries: tuple
    names: tuple
    low: tuple
    high: tuple

    @property
    def dim(self) -> int:
        return len(self.names)


@dataclasses.dataclass(frozen=True)
class FalsifyProblem:
    """A loaded falsification config (see the module docstring and falsify/configs)."""
    name: str
    description: str
    base: Any                 # unbatched Scenario (NumPy float64 leaves)
    cfg: fj.SimConfig         # exact-law, metrics-only base config (control period = periods[0])
    meta: dict
    layout: Layout
    periods: tuple
    seed: int
    starts: int
    steps: int
    lr: float
    grad_mode: str
    objective: str
    temperature: float
    backtrack: int
    restart: bool
    clearance: float
    separation: float | None
    path_step: float
    baseline: bool
    ratio: float              # 0 = measure
    figures: bool
    max_saved: int
    continuation: Any = None  # ftibvs_jax.continuation.Continuation of [surrogate] / [continuation]
    method: str = "gradient"  # [search] method (METHODS)
    budget: float = 0.0       # rollouts of a method (0: starts x steps x (ratio + 1))
    patience: int = 3
    min_improve: float = 0.01
    restart_jitter: float = 0.3
    adapt: float = 1.0
    tempering: float = 0.1
    step_size: float = 0.05
    cem_batch: int = 128
    cem_rho: float = 0.1
    cem_smoothing: float = 1.0
    cem_defensive: float = 0.1
    gallery: bool = False     # [output] gallery: cluster the failures, one scenario per mode (falsify.gallery)
    gallery_radius: float = 0.1
    windows: int = 8          # [search] windows, window_temperature: objective "windows" (search.smooth_margin)
    window_temperature: float = 1.0

    def config_for(self, period: float, smooth: bool = False, record: bool = False) -> fj.SimConfig:
        """The SimConfig of one control period: search (smoothed, checkpointed), exact
        metrics-only (confirmation, baseline) or exact with a record (saved failures)."""
        c = self.cfg.replace(control_period=float(period), progress=False)      # exact (load_config)
        if record:
            return c.replace(record_every=1, checkpoint=False)
        if smooth:                                 # the stage-0 surrogate (search.search_config per stage)
            return self.continuation.config(c.replace(record_every=0, checkpoint=True), 0)
        return c.replace(record_every=0, checkpoint=False)

    @property
    def low(self):
        return np.asarray(self.layout.low)

    @property
    def high(self):
        return np.asarray(self.layout.high)


def _table(d, where, defaults):
    if d is None:
        d = {}
    checks.table(where, d, defaults)
    return {**defaults, **d}


def _number(where, v, lo=None, hi=None, integer=False, strict_lo=False, strict_hi=False, note="", unit=""):
    """``checks.number`` as an int (``integer``) or a float."""
    v = number(where, v, lo=lo, hi=hi, integer=integer, strict=strict_lo, strict_hi=strict_hi, note=note, unit=unit)
    return int(v) if integer else float(v)


def _bound(path, k, v, shape) -> np.ndarray:
    """bounds.<path>.<k> as a flat float64 array of the path's shape (numbers only, finite)."""
    a = checks.array(f"bounds.{path}.{k}", v)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"bounds.{path}.{k} must be finite, got {checks.short(v)}")
    try:
        return np.broadcast_to(a, shape).reshape(-1)
    except ValueError:
        raise ValueError(f"bounds.{path}.{k} has shape {a.shape}, which does not broadcast to the shape "
                         f"{shape} of {path}") from None


def make_layout(base, bounds: dict) -> Layout:
    """The flat parameter layout from ``[bounds]`` = {path: [low, high] | {low, high}}.

    Paths are "table.leaf" or "table.leaf[i]" of SEARCH_LEAVES; low/high broadcast to the
    shape of what the path names. ValueError for an unknown or unsearchable leaf, an
    element covered twice, leader.t[0], non-finite or empty (high <= low) ranges.
    """
    if not isinstance(bounds, dict) or not bounds:
        raise ValueError("[bounds] must be a non-empty table {\"table.leaf\" = {low = .., high = ..}}")
    entries, names, low, high = [], [], [], []
    covered = {}
    off = 0
    for path, b in bounds.items():
        lp = parse_path(path, base, "bounds")
        if f"{lp.table}.{lp.leaf}" not in SEARCH_LEAVES:
            raise ValueError(f"bounds.{path}: leaf {lp.table}.{lp.leaf} cannot be searched; "
                             f"allowed leaves: {list(SEARCH_LEAVES)}")
        if isinstance(b, (list, tuple)) and len(b) == 2:
            b = {"low": b[0], "high": b[1]}
        if not isinstance(b, dict) or set(b) != {"low", "high"}:
            raise ValueError(f"bounds.{path} must be [low, high] or {{low = .., high = ..}}, got {checks.short(b)}")
        lo, hi = (_bound(path, k, b[k], lp.shape) for k in ("low", "high"))
        if np.any(hi <= lo):
            raise ValueError(f"bounds.{path}: empty range, need high > low, got low = {lo.tolist()}, "
                             f"high = {hi.tolist()}")
        elems = [lp.index] if lp.index is not None else list(np.ndindex(*lp.leaf_shape)) or [()]
        for e in elems:
            other = covered.setdefault((lp.table, lp.leaf, e), path)
            if other != path:
                raise ValueError(f"bounds keys {other!r} and {path!r} both set element {list(e)} "
                                 f"of {lp.table}.{lp.leaf}")
        if (lp.table, lp.leaf) == ("leader", "t") and () not in elems and (0,) in elems:
            raise ValueError(f"bounds.{path}: leader.t[0] is 0 by definition; bound leader.t[i] for i >= 1")
        flat = tuple(int(np.ravel_multi_index(e, lp.leaf_shape)) if lp.leaf_shape else 0 for e in elems)
        entries.append((lp.table, lp.leaf, tuple(lp.leaf_shape), flat, off))
        names += lp.columns() if lp.index is None else [lp.text]
        low += lo.tolist()
        high += hi.tolist()
        off += len(flat)
    return Layout(tuple(entries), tuple(names), tuple(low), tuple(high))


def load_config(path_or_dict, overrides: dict | None = None) -> FalsifyProblem:
    """Read a falsification config (TOML path or dict); ``overrides`` = {section.key: v}
    (e.g. {"search.starts": 4}). ValueError naming the key for every bad input, and for
    bounds where no sampled start satisfies Assumptions 1-3 (checked here, eagerly)."""
    d, path = read_config(path_or_dict, "falsification config", Path(__file__).parent / "configs")
    try:
        return _load(d, path, overrides)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}" if path is not None else str(exc)) from None


def _top_level(d: dict, overrides) -> None:
    """Apply ``overrides`` {section.key: value} to the config table ``d`` (in place) and check
    its top level: the known keys, ``base`` present, the texts and the tables."""
    checks.table("the falsification config", d)
    for k, v in (overrides or {}).items():
        sec, _, key = k.partition(".")
        if key:
            checks.table(sec, d.setdefault(sec, {}))[key] = v
        else:
            d[sec] = v
    check_keys("the falsification config", d, TOP_KEYS)
    if "base" not in d:
        raise ValueError(f"the falsification config needs base = one of {list(fj.NAMES)} or a scenario TOML path")
    for k in ("name", "description"):
        if k in d:
            checks.text(k, d[k])
    for k in TOP_KEYS - {"name", "description", "base", "seed"}:
        if d.get(k) is not None:
            checks.table(k, d[k])


def _periods(s: dict, cfg) -> tuple:
    """search.periods (default the base's control period): positive, distinct, each a valid
    control period of ``cfg`` (``SimConfig`` checks the range and the multiple of dt)."""
    periods = s["periods"] if s["periods"] is not None else [cfg.control_period]
    periods = tuple(checks.numbers("search.periods", periods, lo=0.0, strict=True, unit="s: control periods"))
    if len(set(periods)) != len(periods):
        raise ValueError(f"search.periods has duplicates: {list(periods)}")
    for i, p in enumerate(periods):
        try:
            cfg.replace(control_period=p)
        except ValueError as exc:
            raise ValueError(f"search.periods[{i}] = {p!r} s: {exc}") from None
    return periods


def _load(d: dict, path, overrides) -> FalsifyProblem:
    _top_level(d, overrides)
    seed = checks.seed("seed", d.get("seed", 0))
    try:
        base, cfg, meta = fj.load(resolve_path(d["base"], path))
    except ValueError as exc:
        raise ValueError(f"base = {checks.short(d['base'])}: {exc}") from None
    base = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), base)
    sim = d.get("sim", {}) or {}
    check_keys("[sim]", sim, set(fj.SimConfig.__dataclass_fields__) - {"record_every", "checkpoint", "smooth_sig", "progress"})
    cfg = cfg.replace(**sim)
    if isinstance(d.get("search"), dict) and "smooth_sig" in d["search"]:
        raise ValueError(f"search.smooth_sig is no longer read: the search's smoothing is set in one place, "
                         f"surrogate.smooth_sig (a [surrogate] table: smooth_sig = {d['search']['smooth_sig']!r}, "
                         f"or {{ start = .., end = .. }} annealed by [continuation])")
    s = _table(d.get("search"), "search", SEARCH_KEYS)
    a = _table(d.get("assumptions"), "assumptions", ASSUMPTION_KEYS)
    bl = _table(d.get("baseline"), "baseline", BASELINE_KEYS)
    out = _table(d.get("output"), "output", OUTPUT_KEYS)
    periods = _periods(s, cfg)
    starts = _number("search.starts", s["starts"], 1, 2 ** 20, integer=True)
    if starts % len(periods):
        raise ValueError(f"search.starts ({starts}) must be a multiple of the number of periods ({len(periods)})")
    checks.choice("search.objective", s["objective"], OBJECTIVES)
    checks.choice("search.grad_mode", s["grad_mode"], GRAD_MODES)
    for where, v in (("search.restart", s["restart"]), ("baseline.enabled", bl["enabled"]),
                     ("output.figures", out["figures"])):
        checks.boolean(where, v)
    method = checks.choice("search.method", s["method"], METHODS)
    checks.boolean("output.gallery", out["gallery"])
    sep = a["separation"]
    # the search's surrogate: [surrogate] / [continuation] (ftibvs_jax.continuation), else DEFAULT_SURROGATE
    sur = d.get("surrogate", None if "continuation" in d else DEFAULT_SURROGATE)
    cont = make_continuation(sur, d.get("continuation"), cfg)
    prob = FalsifyProblem(
        name=str(d.get("name", meta.get("name", "falsify"))), description=str(d.get("description", "")),
        base=base, cfg=cfg.exact_law().replace(record_every=0, checkpoint=False, progress=False,
                                               control_period=periods[0]),
        meta=meta, layout=make_layout(base, d.get("bounds")), periods=periods,
        seed=seed, starts=starts,
        steps=_number("search.steps", s["steps"], 0, 10 ** 6, integer=True),
        lr=_number("search.lr", s["lr"], 0.0, strict_lo=True),
        grad_mode=s["grad_mode"], objective=s["objective"], temperature=_number("search.temperature", s["temperature"], 0.0, strict_lo=True),
        backtrack=_number("search.backtrack", s["backtrack"], 0, 64, integer=True), restart=s["restart"],
        clearance=_number("assumptions.clearance", a["clearance"], unit="m"),
        separation=None if sep is None else _number("assumptions.separation", sep, 0.0, unit="m"),
        path_step=_number("assumptions.path_step", a["path_step"], 0.0, strict_lo=True, unit="s"),
        baseline=bl["enabled"], ratio=_number("baseline.ratio", bl["ratio"], 0.0),
        figures=out["figures"], max_saved=_number("output.max_saved", out["max_saved"], 0, 10_000, integer=True),
        continuation=cont, method=method,
        budget=_number("search.budget", s["budget"], 0.0, 1e9, note=" rollouts (0: starts x steps x (ratio + 1))"),
        patience=_number("search.patience", s["patience"], 1, 10 ** 6, integer=True, note=" steps"),
        min_improve=_number("search.min_improve", s["min_improve"], 0.0, note=" (normalised margin)"),
        restart_jitter=_number("search.restart_jitter", s["restart_jitter"], 0.0, note=" (logit units)"),
        adapt=_number("search.adapt", s["adapt"], 0.0),
        tempering=_number("search.tempering", s["tempering"], 0.0, strict_lo=True, note=" (normalised margin)"),
        step_size=_number("search.step_size", s["step_size"], 0.0, strict_lo=True, note=" (logit units squared)"),
        cem_batch=_number("search.cem_batch", s["cem_batch"], 2, 2 ** 20, integer=True, note=" samples"),
        cem_rho=_number("search.cem_rho", s["cem_rho"], 0.0, strict_lo=True, hi=1.0, strict_hi=True),
        cem_smoothing=_number("search.cem_smoothing", s["cem_smoothing"], 0.0, strict_lo=True, hi=1.0),
        cem_defensive=_number("search.cem_defensive", s["cem_defensive"], 0.0, strict_lo=True, hi=1.0),
        gallery=out["gallery"],
        windows=_number("search.windows", s["windows"], 1, cfg.replace(control_period=periods[0]).n_control,
                        integer=True, note=" time windows of the horizon (at most its control instants)"),
        window_temperature=_number("search.window_temperature", s["window_temperature"], 0.0, strict_lo=True,
                                   note=" (normalised margin)"),
        gallery_radius=_number("output.gallery_radius", out["gallery_radius"], 0.0, strict_lo=True, hi=1.0,
                               note=" (box units, max norm)"))
    if prob.ratio and prob.ratio < 2:
        raise ValueError(f"baseline.ratio must be 0 (measure) or >= 2 (a gradient step costs at least a "
                         f"forward and a backward pass), got {prob.ratio}")
    feasibility(prob)
    return prob
