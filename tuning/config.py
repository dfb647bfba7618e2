"""Tuning configs: ``load_config(path_or_dict) -> TuneConfig`` reads and checks a tuning
TOML (every key is checked eagerly; bad input raises ValueError naming it)."""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
from pathlib import Path

import ftibvs_jax as fj
from ftibvs_jax import checks
from ftibvs_jax.checks import number as check_number
from ftibvs_jax.continuation import make_continuation
from ftibvs_jax.study import check_keys, read_config, resolve_path

from .estimators import ESTIMATORS, MIXES, ZO_LAWS, Estimator
from .objective import GRAD_MODES, WEIGHT_KEYS, make_weights
from .params import _NAME_RE, GAIN_SIZES, TRANSFORMS, make_spec

TOP_KEYS = {"name", "description", "params", "objective", "train", "heldout", "paper",
            "optimizer", "cmaes", "surrogate", "continuation", "gradient"}
PARAM_KEYS = {"tune", "transform", "bounds"}
OPT_KEYS = {"name", "lr", "schedule", "clip", "iters", "grad_mode", "checkpoint_every",
            "warmup", "decay", "weight_decay", "momentum", "progress", "cost_ratio"}
GRADIENT_KEYS = {"estimator", "clip_factor", "groups", "zo_directions", "zo_sigma", "zo_law", "mix", "bias_k",
                 "alpha", "fd_scenarios", "fd_step", "seed"}
OPTIMIZERS = ("adam", "adamw", "sgd", "rmsprop", "lion", "adabelief")
SCHEDULES = ("constant", "cosine", "warmup_cosine", "exponential")
CMA_KEYS = {"enabled", "sigma0", "popsize", "budget_factor", "seed", "max_generations"}
PAPER_KEYS = {"scenarios", "sim"}
SET_KEYS_FIXED = {"scenarios", "sim", "n", "seed", "assumption1"}


@dataclasses.dataclass
class TuneConfig:
    """A checked tuning config (plain data; ``raw`` is the parsed TOML)."""
    name: str
    raw: dict
    source: str | None = None

    def section(self, k) -> dict:
        return copy.deepcopy(self.raw.get(k, {}))

    @property
    def fingerprint(self) -> str:
        text = json.dumps({k: v for k, v in self.raw.items() if k != "description"}, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def optimizer(self) -> dict:
        d = {"name": "adam", "lr": 0.05, "schedule": "cosine", "clip": 1.0, "iters": 40,
             "grad_mode": "auto", "checkpoint_every": 1, "warmup": 0, "decay": 0.1,
             "weight_decay": 1e-4, "momentum": 0.9, "progress": True, "cost_ratio": 0.0}
        d.update(self.section("optimizer"))
        return d

    def gradient(self) -> dict:
        """The [gradient] table with its defaults (tuning.estimators.Estimator, plus seed:
        the seed of the zeroth-order directions)."""
        d = {f.name: f.default for f in dataclasses.fields(Estimator)} | {"seed": 0}
        d["estimator"] = d.pop("name")
        d.update(self.section("gradient"))
        return d

    def estimator(self) -> Estimator:
        d = self.gradient()
        d.pop("seed")
        return Estimator(name=d.pop("estimator"), **d)

    def continuation(self, exact=None):
        """The surrogate schedule of [surrogate] / [continuation] (ftibvs_jax.continuation)."""
        return make_continuation(self.raw.get("surrogate"), self.raw.get("continuation"), exact)

    def cmaes(self) -> dict:
        d = {"enabled": True, "sigma0": 0.3, "popsize": 0, "budget_factor": 5.0, "seed": 0,
             "max_generations": 100000}
        d.update(self.section("cmaes"))
        return d


def load_config(path_or_dict) -> TuneConfig:
    """Read and check a tuning config (a TOML path, the name of a shipped config in
    tuning/configs, or a parsed dict). Relative scenario paths inside it resolve against
    the config's folder (``ftibvs_jax.study.resolve_path``)."""
    if isinstance(path_or_dict, TuneConfig):
        return path_or_dict
    raw, path = read_config(path_or_dict, "tuning config", Path(__file__).parent / "configs")
    source = None if path is None else str(Path(path).resolve())
    try:
        return _check(raw, source)
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}" if source else str(exc)) from None


def check_iters(iters):
    """The ``--iters`` override (None = the config's optimizer.iters): an integer >= 1."""
    if iters is not None:
        check_number("--iters", iters, lo=1, integer=True)
    return iters


def _check(raw: dict, source) -> TuneConfig:
    checks.table("the tuning config", raw)
    check_keys("the tuning config", raw, TOP_KEYS)
    for k in ("params", "objective", "train", "optimizer"):
        if k not in raw:
            raise ValueError(f"the tuning config needs a [{k}] table")
    for k in ("name", "description"):
        if k in raw:
            checks.text(k, raw[k])
    for k in TOP_KEYS - {"name", "description"}:
        if k in raw:
            checks.table(k, raw[k])
    _resolve_scenarios(raw, source)
    cfg = TuneConfig(name=str(raw.get("name", Path(source).stem if source else "tune")), raw=raw, source=source)
    check_keys("[params]", raw["params"], PARAM_KEYS)
    _check_params(raw["params"])
    _check_optimizer(cfg)
    _check_cmaes(cfg)
    _check_paper(raw)
    cfg.continuation()                     # [surrogate] / [continuation] (ftibvs_jax.continuation)
    _check_objective(raw)
    for k in ("train", "heldout"):
        if k in raw and "scenarios" in raw[k]:
            check_keys(f"[{k}] (a fixed list)", raw[k], SET_KEYS_FIXED)
            if "assumption1" in raw[k]:
                from ftibvs_jax.assumption1 import check_mode
                check_mode(raw[k]["assumption1"], f"{k}.assumption1")
            for key in ("n", "seed"):
                if key in raw[k]:
                    checks.integer(f"{k}.{key}", raw[k][key], lo=0 if key == "seed" else 1,
                                   hi=checks.SEED_MAX if key == "seed" else 2 ** 32)
    _check_sets(raw)
    # the parameterisation against the base gains (names, bounds vs the initial value)
    sc, _ = _base_scenario(cfg)
    pr = raw["params"]
    make_spec(pr.get("tune"), sc.gains, pr.get("transform", "log"), pr.get("bounds"))
    return cfg


def _resolve_scenarios(raw: dict, source):
    """The [train]/[heldout]/[paper] tables checked and their scenario paths made relative to the config file."""
    for k in ("train", "heldout", "paper"):
        t = raw.get(k)
        if t is None:
            continue
        if "sim" in t:
            checks.table(f"{k}.sim", t["sim"])
        if "base" in t:
            t["base"] = resolve_path(t["base"], source, f"{k}.base")
        if "scenarios" in t:
            if not isinstance(t["scenarios"], list):
                raise ValueError(f"{k}.scenarios must be a list of scenario names or paths, got "
                                 f"{checks.short(t['scenarios'])}")
            t["scenarios"] = [resolve_path(s, source, f"{k}.scenarios[{i}]") for i, s in enumerate(t["scenarios"])]


def _check_optimizer(cfg):
    """[optimizer]: names, rates, counts and the gradient options."""
    o = cfg.optimizer()
    check_keys("[optimizer]", o, OPT_KEYS)
    if o["name"] not in OPTIMIZERS:
        raise ValueError(f"optimizer.name must be one of {OPTIMIZERS}, got {o['name']!r}")
    if o["schedule"] not in SCHEDULES:
        raise ValueError(f"optimizer.schedule must be one of {SCHEDULES}, got {o['schedule']!r}")
    if o["grad_mode"] not in GRAD_MODES:
        raise ValueError(f"optimizer.grad_mode must be one of {GRAD_MODES}, got {o['grad_mode']!r}")
    for k in ("lr", "clip", "decay"):
        check_number(f"optimizer.{k}", o[k], lo=0.0, strict=True)
    check_number("optimizer.weight_decay", o["weight_decay"], lo=0.0)
    check_number("optimizer.momentum", o["momentum"], lo=0.0, hi=1.0, strict_hi=True)
    check_number("optimizer.warmup", o["warmup"], lo=0, integer=True)
    for k in ("iters", "checkpoint_every"):
        check_number(f"optimizer.{k}", o[k], lo=1, hi=10 ** 9, integer=True, note=" (optimizer steps)")
    check_number("optimizer.cost_ratio", o["cost_ratio"], lo=0.0,
                 note=" (rollouts a gradient step is counted as; 0 = the measured wall-time ratio)")
    _check_gradient(cfg)
    if not isinstance(o["progress"], bool):
        raise ValueError(f"optimizer.progress must be true or false, got {o['progress']!r}")


def _check_cmaes(cfg):
    """[cmaes]: the baseline's switch, step size, budget, population, seed and generations."""
    c = cfg.cmaes()
    check_keys("[cmaes]", c, CMA_KEYS)
    if not isinstance(c["enabled"], bool):
        raise ValueError(f"cmaes.enabled must be true or false, got {c['enabled']!r}")
    for k in ("sigma0", "budget_factor"):
        check_number(f"cmaes.{k}", c[k], lo=0.0, strict=True)
    check_number("cmaes.popsize", c["popsize"], lo=0, hi=10 ** 5, integer=True, note=" (0 = pycma's default 4 + 3 ln D)")
    if c["popsize"] == 1:
        raise ValueError("cmaes.popsize must be 0 (pycma's default 4 + 3 ln D) or >= 2, got 1")
    checks.seed("cmaes.seed", c["seed"])
    check_number("cmaes.max_generations", c["max_generations"], lo=1, integer=True)


def _check_paper(raw: dict):
    """[paper]: each scenario loads and takes [paper.sim] as evaluate._paper_sets reads them."""
    if "paper" not in raw:
        return
    check_keys("[paper]", raw["paper"], PAPER_KEYS)
    sim = raw["paper"].get("sim", {})
    for i, nm in enumerate(raw["paper"].get("scenarios", [])):    # as evaluate._paper_sets reads them
        _, scfg = _load_scenario(f"paper.scenarios[{i}]", nm)
        try:
            scfg.replace(**sim).replace(record_every=0, checkpoint=False)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"[paper.sim] (with paper.scenarios[{i}] = {nm!r}): {exc}") from None


def _check_objective(raw: dict):
    """[objective]: normalise and the term weights."""
    obj = dict(raw["objective"])
    normalise = checks.boolean("objective.normalise", obj.pop("normalise", True))
    check_keys("[objective]", obj, WEIGHT_KEYS)
    for k, v in obj.items():
        checks.number(f"objective.{k}", v, lo=0.0, hi=1e9, note=" (a weight of a normalised term)")
    make_weights(obj, normalise)


def _check_params(pr: dict):
    """[params]: tune (a list of gain names), transform, bounds {name: [low, high]} in gain units."""
    tune = pr.get("tune")
    if not isinstance(tune, list) or not tune:
        raise ValueError(f"params.tune must be a non-empty list of gain names (K1, K1[0], kappa_m, ...), "
                         f"got {checks.short(tune)}")
    for i, name in enumerate(tune):
        mt = _NAME_RE.match(checks.text(f"params.tune[{i}]", name))
        if not mt or mt.group(1) not in GAIN_SIZES:
            raise ValueError(f"params.tune[{i}]: unknown tunable parameter {name!r}; allowed: {sorted(GAIN_SIZES)} "
                             f"(K1[0], K1[1], K2[0], K2[1] for one diagonal entry)")
    checks.choice("params.transform", pr.get("transform", "log"), TRANSFORMS)
    for name, b in checks.table("params.bounds", pr.get("bounds", {})).items():
        checks.numbers(f"params.bounds.{name}", b, n=2, lo=0.0, unit="gain units: [low, high]")


def _check_sets(raw: dict):
    """[train] and [heldout] drawn from a sweep spec (train.base): every key checked now by
    ``sweeps.load_spec``, as ``problem.build_set`` will read them (nothing is sampled)."""
    from sweeps.spec import load_spec     # the sweeps' spec language, shared (docs/design.md §2)
    t = raw["train"]

    def check(k, d):
        if "scenarios" in d:
            return
        if "base" not in d:
            raise ValueError(f"[{k}] needs 'base' (a sweep-spec table) or 'scenarios' (a fixed list)")
        d = dict(d)
        d.setdefault("name", "tune")
        d["sim"] = {key: v for key, v in d.get("sim", {}).items() if key != "record_every"}
        try:
            load_spec(d)
        except ValueError as exc:
            raise ValueError(f"[{k}] (a sweep spec): {exc}") from None
    check("train", t)
    if "heldout" in raw or "scenarios" not in t:
        h = raw.get("heldout", {})
        if "scenarios" not in h:
            merged = {k: v for k, v in t.items() if k not in ("n", "seed", "scenarios")}
            merged.update(h)
            merged.setdefault("seed", int(t.get("seed", 0)) + 1000)    # as problem.build_problem
            check("heldout", merged)


def _check_gradient(cfg: TuneConfig):
    g = cfg.gradient()
    check_keys("[gradient]", g, GRADIENT_KEYS)
    for k, allowed in (("estimator", ESTIMATORS), ("mix", MIXES), ("zo_law", ZO_LAWS)):
        if g[k] not in allowed:
            raise ValueError(f"gradient.{k} must be one of {allowed}, got {g[k]!r}")
    for k in ("clip_factor", "zo_sigma", "bias_k", "fd_step"):
        check_number(f"gradient.{k}", g[k], lo=0.0, strict=True)
    check_number("gradient.groups", g["groups"], lo=1, hi=1024, integer=True)
    check_number("gradient.alpha", g["alpha"], lo=0.0, hi=1.0, note=" (mix = \"fixed\": the first-order weight)")
    check_number("gradient.zo_directions", g["zo_directions"], lo=0, hi=1024, integer=True,
                 note=" (antithetic pairs per step; 0 = first order only)")
    check_number("gradient.fd_scenarios", g["fd_scenarios"], lo=0, hi=1024, integer=True)
    check_number("gradient.seed", g["seed"], lo=0, hi=2**32 - 1, integer=True)


def _base_scenario(cfg: TuneConfig):
    t = cfg.raw["train"]
    if "scenarios" in t:
        if not t["scenarios"]:
            raise ValueError("train.scenarios must be a non-empty list of scenario names or paths")
        return _load_scenario("train.scenarios[0]", t["scenarios"][0])
    if "base" not in t:
        raise ValueError("[train] needs 'base' (a sweep-spec table) or 'scenarios' (a fixed list)")
    return _load_scenario("train.base", t["base"])


def _load_scenario(key, value):
    try:
        sc, scfg, _ = fj.load(value)
    except ValueError as exc:
        raise ValueError(f"{key} = {checks.short(value)}: {exc}") from None
    return sc, scfg
