"""Sweep specifications: ``load_spec(path_or_dict)`` reads and checks a sweep spec (TOML)
into a ``SweepSpec``: a base scenario, distributions over its leaves (``[vary]``,
sweeps/sampling.py) and the perturbation models (calibration error, sensor noise,
actuator limits, static control period / delay groups, random obstacle fields);
``build.build_sweep(spec)`` samples every scenario (sweeps/build.py imports this module).
Every key is checked eagerly: ValueError naming the key and the allowed values.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path

import jax
import numpy as np

import ftibvs_jax as fj
from ftibvs_jax import checks
from ftibvs_jax.config import CONTROL_PERIOD_RANGE
from ftibvs_jax.study import check_keys, read_config, resolve_path
from ftibvs_jax.study.files import to_jsonable

from .sampling import SAMPLER_VERSION, check_dist, check_support, describe, support, vary_entries

TOP_KEYS = {
    "name": "sweep name (str)",
    "description": "free text",
    "base": "shipped scenario name (case1, case2, experiment) or a TOML path (relative to the spec)",
    "seed": "integer seed of every random draw",
    "n": "number of scenarios",
    "chunk_size": "scenarios per chunk file (default 1024)",
    "on_invalid": '"resample" (default), "keep" or "error" for sampled scenarios that break the checks',
    "max_attempts": "resampling rounds before giving up (default 100)",
    "assumption1": '"drop" (default), "flag" or "refuse" for scenarios whose leader path breaks Assumption 1 '
                   '(ftibvs_jax.assumption1)',
    "sim": "SimConfig overrides (record_every is forced to 0)",
    "controller": "name = a shipped controller (ftibvs_jax.baselines: ftibvsc, no_adaptation, no_observer, "
                  "no_obstacles, linear, ibvs), or FTIBVSC options (freeze_h, no_observer, no_obstacles, linear)",
    "controllers": "list of controller names compared by sweeps.compare_controllers (one sub-sweep each)",
    "vary": "{path: distribution (mode per_element, scale, offset or set)} over scenario leaves, or "
            "{NAME: {fields = [paths], powers = [...], distribution}} coupled scale factors (sweeps/sampling.py)",
    "calibration": "camera calibration error: focal, a_m, a_n (relative), m0, n0 (px), target",
    "noise": "sensor noise std devs: pixel (px), theta_lf (rad), lidar (m)",
    "control": "control period (s) and delay (whole periods): static, one compile per group",
    "actuator": "actuator limits v_max (m/s), omega_max (rad/s)",
    "obstacle_field": "random obstacle fields: count, radius, placement, clearance, ...",
    "recheck": "float32 verdicts near a margin (sweeps/recheck.py): float64 (re-run them in float64, default "
               "false), delta (normalised margin, default 0.2), failures (\"ambiguous\" or \"all\")",
}
RECHECK_KEYS = {"float64": "re-run the flagged float32 scenarios in float64 (bool, default false)",
                "delta": "near-margin threshold on margin / MARGIN_SCALES (number >= 0, default 0.2)",
                "failures": '"ambiguous" (default: failures with a second margin near, or no margin) or "all"'}
ON_INVALID = ("resample", "keep", "error")
CAL_KEYS = {"focal": "relative error of a_m and a_n (one draw)", "a_m": "relative error of a_m",
            "a_n": "relative error of a_n", "m0": "offset of m0 (px)", "n0": "offset of n0 (px)",
            "target": '"model" (default: the controller\'s nominal intrinsics are wrong) or "plant"'}
NOISE_KEYS = ("pixel", "theta_lf", "lidar")
CONTROL_KEYS = {"period": "control period T_c (s)", "delay": "control delay (whole periods)"}
ACT_KEYS = ("v_max", "omega_max")
FIELD_KEYS = {
    "count": "number of obstacles N (static)",
    "radius": "obstacle radius (m): number or distribution (default 1.0)",
    "placement": '"path" (default: beside the leader\'s path) or "box"',
    "region": "[xmin, xmax, ymin, ymax] (m) for placement = box",
    "along": "[t0, t1] (s): where along the leader's path (default [0, duration])",
    "offset": "[low, high] (m): lateral distance of a centre from the path (default clearance-based)",
    "clearance": "Assumption 1: min over the leader's path of |c - p| - r_O - r_l (m, default 0.2)",
    "separation": "min edge-to-edge distance between obstacles (m, default 2 r_f: R_f passes between)",
    "mode": '"replace" (default) the base obstacles, or "add" to them',
    "path_step": "sampling step of the leader's path (s, default 0.05)",
}
def check_count(where: str, v, lo: int = 1, hi: int = 2 ** 32) -> int:
    """``v`` if it is an integer in [lo, hi] (``n``, ``chunk_size``, ...; booleans and floats
    are not integers); else ValueError naming ``where`` and the range (``checks.integer``)."""
    return checks.integer(where, v, lo=lo, hi=hi)


# bounds of the integer keys: (lo, hi, what)
COUNTS = {"n": (1, 2 ** 32, "scenarios"), "chunk_size": (1, 2 ** 32, "scenarios per chunk file"),
          "max_attempts": (1, 10_000, "resampling rounds")}
CONTROLLER_OPTS = ("freeze_h", "no_observer", "no_obstacles", "linear")
MAX_FIELD_COUNT = 10_000   # obstacles of a random field (a sanity bound, not a memory estimate)


def draws_within(where: str, d: dict, lo=None, hi=None, unit: str = "", open_lo: bool = False, why: str = ""):
    """Refuse at load a distribution ``d`` whose draws (``sampling.support``) leave
    [lo, hi] ((lo, hi] where ``open_lo``): ValueError naming ``where``, the distribution and
    the valid range (such draws are never redrawn quietly)."""
    a, b = support(d)
    mn, mx = float(np.min(a)), float(np.max(b))
    if (lo is not None and (mn <= lo if open_lo else mn < lo)) or (hi is not None and mx > hi):
        if hi is None:
            rng = f"{'>' if open_lo else '>='} {lo:g}"
        else:
            rng = f"in {'(' if open_lo else '['}{lo:g}, {hi:g}]"
        raise ValueError(f"{where} must be {rng} {unit}{f' ({why})' if why else ''}, but {describe(d)} would draw "
                         f"values in [{mn:g}, {mx:g}] {unit}; refused at load (narrow the distribution)")
    return d


def as_dist(where: str, v, shape=(), list_is="grid") -> dict:
    """A checked distribution from a number (fixed), a list (grid/choice of values) or a table."""
    if isinstance(v, dict):
        return check_dist(where, v, shape)
    if isinstance(v, (list, tuple)):
        return check_dist(where, {"dist": list_is, "values": list(v)}, shape)
    return check_dist(where, {"dist": "choice", "values": [v]}, shape)


@dataclasses.dataclass
class SweepSpec:
    """A parsed sweep spec (see ``TOP_KEYS`` for every key and sweeps/specs/*.toml)."""
    name: str
    base: str
    seed: int = 0
    n: int = 100
    description: str = ""
    chunk_size: int = 1024
    on_invalid: str = "resample"
    max_attempts: int = 100
    sim: dict = dataclasses.field(default_factory=dict)
    controller: dict = dataclasses.field(default_factory=dict)
    controllers: list = dataclasses.field(default_factory=list)
    vary: dict = dataclasses.field(default_factory=dict)
    calibration: dict | None = None
    noise: dict | None = None
    control: dict | None = None
    actuator: dict | None = None
    obstacle_field: dict | None = None
    recheck: dict | None = None
    assumption1: str | None = None   # None: "drop" (sweeps.runner); not in the hash (the chunks hold the codes)
    source: str | None = None  # the spec file (base paths resolve relative to it)

    # -- derived --------------------------------------------------------------------
    def base_path(self) -> str:
        """The base scenario: a shipped name, or a path relative to the spec file."""
        return resolve_path(self.base, self.source)

    def load_base(self):
        """(base Scenario, SimConfig with the [sim] overrides and record_every = 0, meta)."""
        try:
            sc, cfg, meta = fj.load(self.base_path())
        except ValueError as exc:
            raise ValueError(f"base = {checks.short(self.base)}: {exc}") from None
        sim = dict(self.sim)
        sim["record_every"] = 0
        try:
            cfg = cfg.replace(**sim)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"[sim]: {exc}") from None
        if self.noise:
            cfg = cfg.replace(noise=True)
        return sc, cfg, meta

    def make_controller(self):
        from ftibvs_jax import baselines
        opts = dict(checks.table("controller", self.controller, ("name",) + CONTROLLER_OPTS))
        if "name" in opts:
            name = checks.choice("controller.name", opts.pop("name"), tuple(baselines.controllers()))
            if opts:
                raise ValueError(f"[controller]: give either name or FTIBVSC options, not both ({sorted(opts)})")
            return baselines.get(name)
        return fj.FTIBVSC(**{k: checks.boolean(f"controller.{k}", v) for k, v in opts.items()})

    def canonical(self) -> dict:
        """Everything that determines the results of scenario i (not n: a larger n keeps the
        first n scenarios; not chunk_size, not the file name)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for k in ("chunk_size", "source", "description", "n", "assumption1"):   # n may grow (prefix-stable sampling)
            d.pop(k)
        sc, cfg, _ = self.load_base()
        d["base"] = fj.dumps(sc, cfg)
        d["jax"] = jax.__version__
        d["sampler"] = SAMPLER_VERSION
        return d

    def hash(self) -> str:
        """sha256 of ``canonical()`` (identifies the sweep in its output folder)."""
        text = json.dumps(self.canonical(), sort_keys=True, default=to_jsonable)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return {k: v for k, v in d.items() if v is not None and k != "source"}


def load_spec(path_or_dict, overrides: dict | None = None) -> SweepSpec:
    """Read and check a sweep spec: a TOML path, the name of a shipped spec
    (sweeps/specs/NAME.toml) or an already-parsed dict.

    ``overrides`` = {key or "table.key": value} replaces values of the file before the
    checks (e.g. {"seed": 4, "sim.duration": 10.0}; the CLI's --seed, --duration).
    Every key is checked eagerly; an unknown key, a bad distribution, an empty range or an
    unknown path raises ValueError naming the key and the allowed values.
    """
    if isinstance(path_or_dict, SweepSpec):
        if not overrides:
            return path_or_dict
        path_or_dict, src = path_or_dict.to_dict(), path_or_dict.source
    else:
        src = None
    d, path = read_config(path_or_dict, "sweep spec", Path(__file__).parent / "specs")
    for k, v in (overrides or {}).items():
        table, _, key = k.rpartition(".")
        if table:
            checks.table(table, d.setdefault(table, {}))
            d[table][key] = v
        else:
            d[key] = v
    source = str(path) if path is not None else src
    try:
        return _parse_spec(d, source)
    except ValueError as exc:
        if source:
            raise ValueError(f"{source}: {exc}") from None
        raise


def _parse_spec(d: dict, source) -> SweepSpec:
    spec = SweepSpec(source=source, **_top_keys(d, source))
    # eager checks of everything against the base scenario
    sc, cfg, _ = spec.load_base()
    spec.make_controller()
    if "record_every" in spec.sim and spec.sim["record_every"] != 0:
        raise ValueError("[sim].record_every: sweeps run metrics-only (record_every = 0)")
    check_support(vary_entries(spec.vary, sc), sc, cfg)   # bad draws refused here, not redrawn
    _check_perturbations(spec, cfg)
    if spec.obstacle_field is not None:
        _check_field(spec.obstacle_field, cfg)
    if spec.recheck is not None:
        r = spec.recheck
        check_keys("[recheck]", r, RECHECK_KEYS)
        checks.boolean("recheck.float64", r.get("float64", False))
        checks.number("recheck.delta", r.get("delta", 0.2), lo=0, unit="normalised margin")
        checks.choice("recheck.failures", r.get("failures", "ambiguous"), ("ambiguous", "all"))
    return spec


def _top_keys(d: dict, source) -> dict:
    """The spec's top-level keys, checked (types, counts, seed, modes, the controllers) before
    anything is loaded; ``name`` defaults to the spec file's stem."""
    checks.table("the sweep spec", d)
    check_keys("the sweep spec", d, TOP_KEYS)
    if "base" not in d:
        raise ValueError(f"the sweep spec needs 'base' (a shipped scenario {list(fj.NAMES)} or a TOML path)")
    kw = {k: d[k] for k in d}
    kw.setdefault("name", Path(source).stem if source else "sweep")
    for k in ("name", "description"):
        if k in kw:
            checks.text(k, kw[k])
    for k, (lo, hi, what) in COUNTS.items():
        if k in kw:
            checks.integer(k, kw[k], lo=lo, hi=hi, what=what)
    if "seed" in kw:
        checks.seed("seed", kw["seed"])
    checks.choice("on_invalid", kw.get("on_invalid", "resample"), ON_INVALID)
    if kw.get("assumption1") is not None:
        from ftibvs_jax.assumption1 import check_mode
        check_mode(kw["assumption1"])
    for k in ("sim", "controller", "vary", "calibration", "noise", "control", "actuator", "obstacle_field", "recheck"):
        if k in kw:
            checks.table(k, kw[k])
    from ftibvs_jax import baselines
    names = tuple(baselines.controllers())
    if not isinstance(kw.get("controllers", []), list):
        raise ValueError(f"controllers must be a list of controller names ({', '.join(names)}), "
                         f"got {checks.short(kw['controllers'])}")
    for i, c in enumerate(kw.get("controllers", [])):
        try:
            baselines.get(checks.text(f"controllers[{i}]", c))
        except ValueError as exc:
            raise ValueError(f"controllers[{i}]: {exc}") from None
    return kw


def _check_perturbations(spec: SweepSpec, cfg) -> None:
    """The ``[calibration]``, ``[noise]``, ``[actuator]`` and ``[control]`` tables against the
    base scenario's config: keys, distributions and the range of every draw."""
    if spec.calibration is not None:
        check_keys("[calibration]", spec.calibration, CAL_KEYS)
        checks.choice("calibration.target", spec.calibration.get("target", "model"), ("model", "plant"))
        for k, v in spec.calibration.items():
            if k != "target":
                dd = as_dist(f"calibration.{k}", v, list_is="choice")
                if k in ("focal", "a_m", "a_n"):
                    draws_within(f"calibration.{k}", dd, -1.0, None, "relative error", open_lo=True,
                                 why="a_m, a_n become a * (1 + error), which must stay > 0")
    if spec.noise is not None:
        check_keys("[noise]", spec.noise, NOISE_KEYS)
        for k, v in spec.noise.items():
            dd = as_dist(f"noise.{k}", v, list_is="choice")
            draws_within(f"noise.{k}", dd, 0.0, None, {"pixel": "px", "theta_lf": "rad", "lidar": "m"}[k],
                         why="a standard deviation")
    if spec.actuator is not None:
        check_keys("[actuator]", spec.actuator, ACT_KEYS)
        for k, v in spec.actuator.items():
            draws_within(f"actuator.{k}", as_dist(f"actuator.{k}", v, list_is="choice"), 0.0, None,
                         {"v_max": "m/s", "omega_max": "rad/s"}[k], open_lo=True, why="an actuator limit")
    if spec.control is not None:
        check_keys("[control]", spec.control, CONTROL_KEYS)
        for k, v in spec.control.items():
            dd = as_dist(f"control.{k}", v)
            if dd["dist"] not in ("choice", "grid"):
                raise ValueError(f"control.{k} is static (one compile per value): use a list of values, "
                                 f"{{dist = 'grid'|'choice', values = [...]}}, got dist = {dd['dist']!r}")
            vals = dd["values"]
            lo, hi = CONTROL_PERIOD_RANGE
            if k == "period" and not np.all((vals >= lo) & (vals <= hi)):
                raise ValueError(f"control.period values must lie in [{lo:g}, {hi:g}] s (sim.control_period), "
                                 f"got {vals.tolist()}")
            if k == "delay" and not (np.all(vals >= 0) and np.all(vals == np.round(vals))):
                raise ValueError(f"control.delay values must be whole numbers >= 0 (periods), got {vals.tolist()}")
        control_configs(spec, cfg)            # every group's SimConfig: ValueError for a bad one


def _check_field(f: dict, cfg):
    check_keys("[obstacle_field]", f, FIELD_KEYS)
    if "count" not in f:
        raise ValueError("[obstacle_field] needs count (the number of obstacles, an integer >= 1)")
    if checks.integer("obstacle_field.count", f["count"], lo=1, what="obstacles") > MAX_FIELD_COUNT:
        raise ValueError(f"obstacle_field.count = {checks.short(f['count'])} obstacles: at most {MAX_FIELD_COUNT} "
                         f"(each one is checked at every step of every scenario)")
    from ftibvs_jax.config import PLAUSIBLE, override_hint
    lo, hi = PLAUSIBLE["obstacles.radii"][:2]
    if "obstacles.radii" in cfg.implausible:
        lo, hi = 0.0, None
    draws_within("obstacle_field.radius", as_dist("obstacle_field.radius", f.get("radius", 1.0), list_is="choice"),
                 lo, hi, "m", open_lo=lo == 0.0, why=f"the plausible range of obstacles.radii; {override_hint('obstacles.radii')}")
    checks.choice("obstacle_field.placement", f.get("placement", "path"), ("path", "box"))
    checks.choice("obstacle_field.mode", f.get("mode", "replace"), ("replace", "add"))
    if f.get("placement", "path") == "box":
        r = checks.numbers("obstacle_field.region", f.get("region"), n=4, unit="m: xmin, xmax, ymin, ymax")
        if not (r[1] > r[0] and r[3] > r[2]):
            raise ValueError(f"obstacle_field.region must be [xmin, xmax, ymin, ymax] (m) with xmax > xmin and "
                             f"ymax > ymin (placement = 'box'), got {r!r}")
    for k, unit in (("along", "s"), ("offset", "m")):
        if k in f:
            r = checks.numbers(f"obstacle_field.{k}", f[k], n=2, lo=0.0, unit=unit)
            if not r[1] > r[0]:
                raise ValueError(f"obstacle_field.{k} must be [low, high] ({unit}) with high > low >= 0, got {r!r}")
    for k in ("clearance", "separation"):
        if k in f:
            checks.number(f"obstacle_field.{k}", f[k], lo=0.0, unit="m")
    if "path_step" in f:
        checks.number("obstacle_field.path_step", f["path_step"], lo=0.0, strict=True, unit="s")
    if "along" in f and f["along"][0] >= cfg.duration:
        raise ValueError(f"obstacle_field.along starts at {f['along'][0]} s, after the end of the run (sim.duration = {cfg.duration} s)")


def control_values(spec: SweepSpec, cfg) -> list:
    """(name, values) of the static control columns."""
    ctl = spec.control or {}
    out = []
    for k in ("period", "delay"):
        if k in ctl:
            out.append((k, as_dist(f"control.{k}", ctl[k])))
    return out


def config_for(cfg, period: float, delay: int):
    """The SimConfig of one control group: T_c = period, dt = the largest divisor of the
    period not above the base dt, delay whole periods."""
    sub = max(1, math.ceil(period / cfg.dt - 1e-9))
    try:
        return cfg.replace(control_period=float(period), dt=float(period) / sub, delay=int(delay))
    except ValueError as exc:
        raise ValueError(f"[control]: period {period} s, delay {delay}: {exc}") from None


def control_configs(spec: SweepSpec, cfg) -> list:
    ctl = dict(control_values(spec, cfg))
    periods = ctl["period"]["values"] if "period" in ctl else [cfg.control_period]
    delays = ctl["delay"]["values"] if "delay" in ctl else [cfg.delay]
    return [config_for(cfg, p, d) for p in periods for d in delays]
