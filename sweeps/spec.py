"""Sweep specifications: distributions over scenario leaves and perturbation models.

``sample_vary(base, vary, n, key)`` draws a batched Scenario from distributions over
dotted leaf paths; ``load_spec(path_or_dict)`` reads a full sweep spec (TOML) into a
``SweepSpec``; ``SweepSpec.scenarios()`` builds every scenario of the sweep with the
perturbation models applied (calibration error, sensor noise, random obstacle fields,
static control period / delay groups).

Paths
-----
``"table.leaf"`` names a whole leaf (``"robots.h"``, ``"gains.K1"``, ``"obstacles.centers"``,
``"camera_model.a_m"``; tables and leaves as in ``ftibvs_jax.params.SHAPES``), and
``"table.leaf[i]"`` / ``"table.leaf[i,j]"`` one element of a vector leaf
(``"leader.omega[1]"``, ``"robots.follower0[2]"``, ``"obstacles.centers[0,1]"``).

Distributions (one TOML table per path)
---------------------------------------
- ``{dist = "uniform", low, high}``: independent U[low, high) per element; high > low.
- ``{dist = "normal", mean, std}``: independent N(mean, std^2) per element; std >= 0.
- ``{dist = "choice", values = [...], weights = [...]?}``: one of the values per scenario
  (each value is a whole leaf value, broadcast to the leaf's shape).
- ``{dist = "grid", values = [...]}``: deterministic full factorial over all grid paths
  (first grid path varies slowest), tiled over the n scenarios: scenario i gets grid cell
  i mod P, P = product of the grid sizes. Make n a multiple of P for a balanced design.
low/high/mean/std broadcast with NumPy rules against the leaf's shape: a scalar applies to
every element, a list gives one value per element (for ``obstacles.centers`` [N, 2] a [2]
list applies per coordinate, an [N, 2] list per element).

Randomness (STYLE 6): ``key`` is an int seed, a new-style ``jax.random.key`` or raw key
data (uint32[2]). Each path gets its own key ``fold_in(key, crc32(path))``, so adding or
removing one path leaves the draws of the others unchanged. Uniform bits come from
``jax.random.bits`` and are turned into float64 in NumPy, so the sampled values are the
same with and without ``jax_enable_x64``.
"""
from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import re
import zlib
from pathlib import Path
from typing import Any

import jax
import numpy as np

import ftibvs_jax as fj
from ftibvs_jax.params import SHAPES, scenario_from_dict, scenario_to_dict

DISTS = {"uniform": ("low", "high"), "normal": ("mean", "std"),
         "choice": ("values",), "grid": ("values",)}
_OPTIONAL = {"choice": ("weights",)}
_PATH_RE = re.compile(r"^([a-z_]+)\.([A-Za-z0-9_]+)(?:\[([0-9, ]+)\])?$")


# --------------------------------------------------------------------------------------
# keys and random numbers
# --------------------------------------------------------------------------------------
def as_key(key) -> jax.Array:
    """An int seed, a typed key or raw key data (uint32[2]) -> a typed jax.random key."""
    if isinstance(key, (int, np.integer)):
        return jax.random.key(int(key))
    key = jax.numpy.asarray(key) if not isinstance(key, jax.Array) else key
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        return key
    return jax.random.wrap_key_data(jax.numpy.asarray(key, jax.numpy.uint32))


def path_key(key, name: str) -> jax.Array:
    """The key of one path (or named stream): fold_in(key, crc32(name))."""
    return jax.random.fold_in(as_key(key), zlib.crc32(name.encode()) & 0x7FFFFFFF)


def uniform01(key, shape) -> np.ndarray:
    """float64 U[0, 1) with 53 random bits, independent of jax_enable_x64."""
    bits = np.asarray(jax.random.bits(key, (2,) + tuple(shape), np.uint32)).astype(np.uint64)
    hi, lo = bits[0] >> np.uint64(5), bits[1] >> np.uint64(6)  # 27 + 26 bits
    return (hi.astype(np.float64) * 67108864.0 + lo.astype(np.float64)) / 9007199254740992.0


def normal01(key, shape) -> np.ndarray:
    """float64 standard normals (Box-Muller on ``uniform01``)."""
    k1, k2 = jax.random.split(key)
    u1 = 1.0 - uniform01(k1, shape)  # (0, 1]
    u2 = uniform01(k2, shape)
    return np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)


# --------------------------------------------------------------------------------------
# paths
# --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class LeafPath:
    """A parsed path: table, leaf, optional element index, and the leaf's concrete shape."""
    text: str
    table: str
    leaf: str
    index: tuple | None
    leaf_shape: tuple

    @property
    def shape(self) -> tuple:
        """Shape of what the path names (the leaf, or () for one element)."""
        return () if self.index is not None else self.leaf_shape

    def columns(self) -> list[str]:
        """Column names of the table: the path, or one per element of a vector leaf."""
        if not self.shape:
            return [self.text]
        return [f"{self.text}[{','.join(map(str, ix))}]" for ix in np.ndindex(*self.shape)]

    def elements(self) -> set:
        """The set of flat element indices of the leaf this path covers."""
        if self.index is not None:
            return {self.index}
        return set(np.ndindex(*self.leaf_shape)) if self.leaf_shape else {()}


def parse_path(path: str, base: fj.Scenario) -> LeafPath:
    """Parse "table.leaf" or "table.leaf[i]" against ``base``; ValueError names the allowed values."""
    if not isinstance(path, str):
        raise ValueError(f"vary key {path!r} must be a string 'table.leaf'")
    m = _PATH_RE.match(path.strip())
    if not m:
        raise ValueError(f"vary key {path!r}: expected 'table.leaf' or 'table.leaf[i]'; "
                         f"tables: {sorted(SHAPES)}")
    table, leaf, idx = m.group(1), m.group(2), m.group(3)
    if table not in SHAPES:
        raise ValueError(f"vary key {path!r}: unknown table {table!r}; allowed: {sorted(SHAPES)}")
    if leaf not in SHAPES[table]:
        raise ValueError(f"vary key {path!r}: unknown leaf {leaf!r} of [{table}]; "
                         f"allowed: {sorted(SHAPES[table])}")
    shape = tuple(np.shape(getattr(getattr(base, table), leaf)))
    index = None
    if idx is not None:
        index = tuple(int(s) for s in idx.split(",") if s.strip())
        if len(index) != len(shape) or any(not 0 <= i < s for i, s in zip(index, shape)):
            raise ValueError(f"vary key {path!r}: index {list(index)} out of range for "
                             f"{table}.{leaf} of shape {shape}")
    return LeafPath(path.strip(), table, leaf, index, shape)


def _num(path, name, v, shape):
    try:
        a = np.asarray(v, np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"vary.{path}.{name} must be numeric, got {v!r}") from None
    try:
        return np.broadcast_to(a, shape)
    except ValueError:
        raise ValueError(f"vary.{path}.{name} has shape {a.shape}, which does not broadcast to the "
                         f"shape {shape} of {path}") from None


def check_dist(path: str, table: Any, shape: tuple = ()) -> dict:
    """Validate one distribution table; returns it with numeric fields as arrays."""
    if not isinstance(table, dict):
        raise ValueError(f"vary.{path} must be a table like {{dist = \"uniform\", low = .., high = ..}}, "
                         f"got {table!r}")
    dist = table.get("dist")
    if dist not in DISTS:
        raise ValueError(f"vary.{path}.dist must be one of {sorted(DISTS)}, got {dist!r}")
    allowed = set(DISTS[dist]) | set(_OPTIONAL.get(dist, ())) | {"dist"}
    bad = set(table) - allowed
    if bad:
        raise ValueError(f"vary.{path}: unknown key(s) {sorted(bad)} for dist = {dist!r}; "
                         f"allowed: {sorted(allowed)}")
    missing = set(DISTS[dist]) - set(table)
    if missing:
        raise ValueError(f"vary.{path}: dist = {dist!r} needs key(s) {sorted(missing)}")
    out = {"dist": dist}
    if dist == "uniform":
        lo, hi = _num(path, "low", table["low"], shape), _num(path, "high", table["high"], shape)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError(f"vary.{path}: low and high must be finite")
        if np.any(hi <= lo):
            raise ValueError(f"vary.{path}: empty range, need high > low, got low = {np.asarray(table['low']).tolist()}, "
                             f"high = {np.asarray(table['high']).tolist()}")
        out.update(low=lo, high=hi)
    elif dist == "normal":
        mu, sd = _num(path, "mean", table["mean"], shape), _num(path, "std", table["std"], shape)
        if not (np.all(np.isfinite(mu)) and np.all(np.isfinite(sd))) or np.any(sd < 0):
            raise ValueError(f"vary.{path}: need finite mean and std >= 0, got mean = "
                             f"{np.asarray(table['mean']).tolist()}, std = {np.asarray(table['std']).tolist()}")
        out.update(mean=mu, std=sd)
    else:
        vals = table["values"]
        if not isinstance(vals, (list, tuple)) or len(vals) == 0:
            raise ValueError(f"vary.{path}.values must be a non-empty list, got {vals!r}")
        out["values"] = np.stack([_num(path, f"values[{i}]", v, shape) for i, v in enumerate(vals)])
        if dist == "choice" and "weights" in table:
            w = np.asarray(table["weights"], np.float64)
            if w.shape != (len(vals),) or np.any(w < 0) or not np.sum(w) > 0:
                raise ValueError(f"vary.{path}.weights must be {len(vals)} numbers >= 0 with a positive sum, "
                                 f"got {table['weights']!r}")
            out["weights"] = w / w.sum()
    return out


def _draw(key, d: dict, n: int, shape: tuple) -> np.ndarray:
    dist = d["dist"]
    if dist == "uniform":
        return d["low"] + (d["high"] - d["low"]) * uniform01(key, (n,) + shape)
    if dist == "normal":
        return d["mean"] + d["std"] * normal01(key, (n,) + shape)
    # choice
    u = uniform01(key, (n,))
    w = d.get("weights")
    if w is None:
        idx = np.minimum((u * len(d["values"])).astype(np.int64), len(d["values"]) - 1)
    else:
        idx = np.minimum(np.searchsorted(np.cumsum(w), u, side="right"), len(w) - 1)
    return d["values"][idx]


def _leaf_get(sc, table, leaf):
    return np.asarray(getattr(getattr(sc, table), leaf), np.float64)


def broadcast_scenario(base: fj.Scenario, n: int) -> dict:
    """{(table, leaf): float64 array [n, *leaf_shape]} copies of every leaf of ``base``."""
    return {(t, k): np.repeat(_leaf_get(base, t, k)[None], n, axis=0)
            for t in SHAPES for k in SHAPES[t]}


def build_scenario(leaves: dict) -> fj.Scenario:
    """Inverse of ``broadcast_scenario``: a batched Scenario from {(table, leaf): array}."""
    from ftibvs_jax.params import TABLES as _CLASSES
    parts = {t: cls(**{k: leaves[(t, k)] for k in SHAPES[t]}) for t, cls in _CLASSES.items()}
    return fj.Scenario(**parts)


def sample_columns(entries: list, n: int, key) -> dict:
    """Draw named columns: entries = [(name, shape, checked dist)] -> {name: [n, *shape]}.

    All "grid" entries form one full factorial (first varies slowest) tiled over the n
    scenarios; every random entry uses its own key ``path_key(key, name)``.
    """
    values = {}
    grids = [(name, d) for name, _, d in entries if d["dist"] == "grid"]
    if grids:
        sizes = [len(d["values"]) for _, d in grids]
        cell = np.arange(n) % int(np.prod(sizes))
        for (name, d), idx in zip(grids, np.unravel_index(cell, sizes)):
            values[name] = d["values"][idx]
    for name, shape, d in entries:
        if d["dist"] != "grid":
            values[name] = _draw(path_key(key, name), d, n, shape)
    return values


def columns_of(name: str, shape: tuple) -> list[str]:
    """Column names of a value of this shape: name, or name[i] / name[i,j] per element."""
    if not shape:
        return [name]
    return [f"{name}[{','.join(map(str, ix))}]" for ix in np.ndindex(*shape)]


def sample_vary(base: fj.Scenario, vary: dict, n: int, key) -> tuple[fj.Scenario, dict[str, np.ndarray]]:
    """Draw ``n`` scenarios from distributions over leaves of ``base``.

    Args:
      base: one unbatched Scenario (leaves without a batch axis).
      vary: {path: distribution table} (see the module docstring); may be empty.
      n: number of scenarios, >= 1.
      key: int seed, typed jax.random key or raw key data; per-path keys are folded in.

    Returns:
      (batched Scenario with float64 NumPy leaves of leading axis n,
       {column: float64 [n]} of the sampled values, one column per path or, for a
       vector leaf, per element "path[i]" / "path[i,j]").
    Raises ValueError naming the key for unknown paths, dists, keys, bad shapes,
    empty ranges, or two paths covering the same element.
    """
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be an integer >= 1, got {n!r}")
    n = int(n)
    if not isinstance(vary, dict):
        raise ValueError(f"vary must be a table {{path: distribution}}, got {type(vary).__name__}")
    leaves = broadcast_scenario(base, n)
    parsed = [(parse_path(p, base), t) for p, t in vary.items()]
    covered: dict = {}
    for lp, _ in parsed:
        for e in lp.elements():
            other = covered.setdefault((lp.table, lp.leaf, e), lp.text)
            if other != lp.text:
                raise ValueError(f"vary keys {other!r} and {lp.text!r} both set element {list(e)} "
                                 f"of {lp.table}.{lp.leaf}")
    dists = [(lp, check_dist(lp.text, t, lp.shape)) for lp, t in parsed]
    values = sample_columns([(lp.text, lp.shape, d) for lp, d in dists], n, key)
    table = {}
    for lp, _ in dists:
        v = values[lp.text]
        arr = leaves[(lp.table, lp.leaf)]
        if lp.index is None:
            arr[...] = v
        else:
            arr[(slice(None),) + lp.index] = v
        flat = v.reshape(n, -1)
        for j, col in enumerate(lp.columns()):
            table[col] = np.ascontiguousarray(flat[:, j])
    return build_scenario(leaves), table


# --------------------------------------------------------------------------------------
# validity checks: the core's vectorised fj.check_batch
# --------------------------------------------------------------------------------------
def check_batch(leaves: dict, rows: np.ndarray | None = None, cfg=None) -> np.ndarray:
    """Reason codes (object array of str, "" = valid) of every scenario of a batch given as
    ``leaves`` = {(table, leaf): [B, ...]} (or its ``rows``): ``fj.check_batch``, the
    core's own vectorised validation (the same checks as ``fj.validate_scenario``)."""
    L = {k: (v if rows is None else v[rows]) for k, v in leaves.items()}
    return fj.check_batch(build_scenario(L), cfg if cfg is not None else fj.SimConfig())


# --------------------------------------------------------------------------------------
# the leader's path (closed-form arcs of the piecewise-constant schedule)
# --------------------------------------------------------------------------------------
def leader_path(leader0, t, v, omega, duration: float, step: float = 0.05):
    """Leader poses sampled every ``step`` s on [0, duration].

    Args: leader0 [B, 3]; t, v, omega [B, S] (the schedule); duration (s).
    Returns (times [M], x [B, M], y [B, M], theta [B, M]), exact arcs between samples
    (the segment active at the start of a sample interval holds over it, so a switch
    inside an interval is off by at most v * step).
    """
    times = np.arange(0.0, duration + 0.5 * step, step)
    B = leader0.shape[0]
    seg = np.sum(times[None, :, None] >= t[:, None, :], axis=2) - 1          # [B, M]
    seg = np.clip(seg, 0, t.shape[1] - 1)
    vv = np.take_along_axis(v, seg, 1)[:, :-1]
    ww = np.take_along_axis(omega, seg, 1)[:, :-1]
    th0 = leader0[:, 2:3] + np.concatenate([np.zeros((B, 1)), np.cumsum(ww * step, 1)], 1)
    a, b = th0[:, :-1], th0[:, 1:]
    small = np.abs(ww) < 1e-9
    wsafe = np.where(small, 1.0, ww)
    dxs = np.where(small, vv * step * np.cos(a), vv / wsafe * (np.sin(b) - np.sin(a)))
    dys = np.where(small, vv * step * np.sin(a), -vv / wsafe * (np.cos(b) - np.cos(a)))
    x = leader0[:, 0:1] + np.concatenate([np.zeros((B, 1)), np.cumsum(dxs, 1)], 1)
    y = leader0[:, 1:2] + np.concatenate([np.zeros((B, 1)), np.cumsum(dys, 1)], 1)
    return times, x, y, th0


# --------------------------------------------------------------------------------------
# the sweep spec
# --------------------------------------------------------------------------------------
TOP_KEYS = {
    "name": "sweep name (str)",
    "description": "free text",
    "base": "shipped scenario name (case1, case2, experiment) or a TOML path (relative to the spec)",
    "seed": "integer seed of every random draw",
    "n": "number of scenarios",
    "chunk_size": "scenarios per chunk file (default 1024)",
    "on_invalid": '"resample" (default), "keep" or "error" for sampled scenarios that break the checks',
    "max_attempts": "resampling rounds before giving up (default 100)",
    "sim": "SimConfig overrides (record_every is forced to 0)",
    "controller": "name = a shipped controller (ftibvs_jax.baselines: ftibvsc, no_adaptation, no_observer, "
                  "no_obstacles, linear, ibvs), or FTIBVSC options (freeze_h, no_observer, no_obstacles, linear)",
    "controllers": "list of controller names compared by sweeps.compare_controllers (one sub-sweep each)",
    "vary": "{path: distribution} over scenario leaves",
    "calibration": "camera calibration error: focal, a_m, a_n (relative), m0, n0 (px), target",
    "noise": "sensor noise std devs: pixel (px), theta_lf (rad), lidar (m)",
    "control": "control period (s) and delay (whole periods): static, one compile per group",
    "actuator": "actuator limits v_max (m/s), omega_max (rad/s)",
    "obstacle_field": "random obstacle fields: count, radius, placement, clearance, ...",
}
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
_FIELD_DEFAULTS = {"radius": 1.0, "placement": "path", "clearance": 0.2, "mode": "replace",
                   "path_step": 0.05}


def _unknown(where: str, got, allowed):
    bad = set(got) - set(allowed)
    if bad:
        raise ValueError(f"unknown key(s) {sorted(bad)} in {where}; allowed: {sorted(allowed)}")


def _as_dist(where: str, v, shape=(), list_is="grid") -> dict:
    """A number (fixed), a list (grid/choice of values) or a distribution table."""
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
    source: str | None = None  # the spec file (base paths resolve relative to it)

    # -- derived --------------------------------------------------------------------
    def base_path(self) -> str:
        if self.base in fj.NAMES:
            return self.base
        p = Path(self.base)
        if not p.is_absolute() and self.source is not None:
            p = Path(self.source).parent / p
        return str(p)

    def load_base(self):
        """(base Scenario, SimConfig with the [sim] overrides and record_every = 0, meta)."""
        sc, cfg, meta = fj.load(self.base_path())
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
        opts = dict(self.controller)
        if "name" in opts:
            name = opts.pop("name")
            if opts:
                raise ValueError(f"[controller]: give either name or FTIBVSC options, not both ({sorted(opts)})")
            return baselines.get(name)
        try:
            return fj.FTIBVSC(**opts)
        except TypeError as exc:
            raise ValueError(f"[controller]: {exc}; allowed: name, freeze_h, no_observer, no_obstacles, linear") from None

    def canonical(self) -> dict:
        """Everything that determines the results (not chunk_size, not the file name)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for k in ("chunk_size", "source", "description"):
            d.pop(k)
        sc, cfg, _ = self.load_base()
        d["base"] = fj.dumps(sc, cfg)
        d["jax"] = jax.__version__
        return d

    def hash(self) -> str:
        """sha256 of ``canonical()`` (identifies the sweep in its output folder)."""
        text = json.dumps(self.canonical(), sort_keys=True, default=_json_default)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return {k: v for k, v in d.items() if v is not None and k != "source"}

    def build(self, n: int | None = None) -> "Sweep":
        """Sample every scenario of the sweep (see ``build_sweep``)."""
        return build_sweep(self, n)


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    return str(o)


def load_spec(path_or_dict) -> SweepSpec:
    """Read and check a sweep spec: a TOML path or an already-parsed dict.

    Every key is checked eagerly; an unknown key, a bad distribution, an empty range or an
    unknown path raises ValueError naming the key and the allowed values.
    """
    source = None
    if isinstance(path_or_dict, SweepSpec):
        return path_or_dict
    if isinstance(path_or_dict, dict):
        d = dict(path_or_dict)
    else:
        source = str(path_or_dict)
        p = Path(source)
        if not p.exists():
            shipped = Path(__file__).parent / "specs" / f"{source}.toml"
            if shipped.exists():
                p, source = shipped, str(shipped)
            else:
                raise ValueError(f"no sweep spec {source!r} (not a file nor a shipped spec in sweeps/specs)")
        d = fj.scenarios.read_toml(p)
    try:
        return _parse_spec(d, source)
    except ValueError as exc:
        if source:
            raise ValueError(f"{source}: {exc}") from None
        raise


def _parse_spec(d: dict, source) -> SweepSpec:
    _unknown("the sweep spec", d, TOP_KEYS)
    if "base" not in d:
        raise ValueError(f"the sweep spec needs 'base' (a shipped scenario {list(fj.NAMES)} or a TOML path)")
    kw = {k: d[k] for k in d}
    kw.setdefault("name", Path(source).stem if source else "sweep")
    for k in ("n", "seed", "chunk_size", "max_attempts"):
        if k in kw and (not isinstance(kw[k], int) or isinstance(kw[k], bool) or kw[k] < (0 if k == "seed" else 1)):
            raise ValueError(f"{k} must be an integer >= {0 if k == 'seed' else 1}, got {kw[k]!r}")
    if kw.get("on_invalid", "resample") not in ON_INVALID:
        raise ValueError(f"on_invalid must be one of {ON_INVALID}, got {kw['on_invalid']!r}")
    for k in ("sim", "controller", "vary", "calibration", "noise", "control", "actuator", "obstacle_field"):
        if k in kw and not isinstance(kw[k], dict):
            raise ValueError(f"[{k}] must be a table, got {kw[k]!r}")
    if not isinstance(kw.get("controllers", []), list):
        raise ValueError(f"controllers must be a list of controller names, got {kw['controllers']!r}")
    spec = SweepSpec(source=source, **kw)
    # eager checks of everything against the base scenario
    sc, cfg, _ = spec.load_base()
    spec.make_controller()
    from ftibvs_jax import baselines
    for name in spec.controllers:
        baselines.get(name)
    if "record_every" in spec.sim and spec.sim["record_every"] != 0:
        raise ValueError("[sim].record_every: sweeps run metrics-only (record_every = 0)")
    for p, t in spec.vary.items():
        lp = parse_path(p, sc)
        check_dist(lp.text, t, lp.shape)
    seen = {}
    for p in spec.vary:
        for e in parse_path(p, sc).elements():
            lp = parse_path(p, sc)
            if seen.setdefault((lp.table, lp.leaf, e), p) != p:
                raise ValueError(f"vary keys {seen[(lp.table, lp.leaf, e)]!r} and {p!r} both set element "
                                 f"{list(e)} of {lp.table}.{lp.leaf}")
    if spec.calibration is not None:
        _unknown("[calibration]", spec.calibration, CAL_KEYS)
        if spec.calibration.get("target", "model") not in ("model", "plant"):
            raise ValueError(f"[calibration].target must be 'model' or 'plant', got {spec.calibration['target']!r}")
        for k, v in spec.calibration.items():
            if k != "target":
                _as_dist(f"calibration.{k}", v, list_is="choice")
    if spec.noise is not None:
        _unknown("[noise]", spec.noise, NOISE_KEYS)
        for k, v in spec.noise.items():
            dd = _as_dist(f"noise.{k}", v, list_is="choice")
            lo = dd.get("low", dd.get("mean", dd.get("values")))
            if dd["dist"] in ("choice", "grid") and np.any(dd["values"] < 0):
                raise ValueError(f"noise.{k} must be >= 0 (a standard deviation), got {v!r}")
    if spec.actuator is not None:
        _unknown("[actuator]", spec.actuator, ACT_KEYS)
        for k, v in spec.actuator.items():
            _as_dist(f"actuator.{k}", v, list_is="choice")
    if spec.control is not None:
        _unknown("[control]", spec.control, CONTROL_KEYS)
        for k, v in spec.control.items():
            dd = _as_dist(f"control.{k}", v)
            if dd["dist"] not in ("choice", "grid"):
                raise ValueError(f"control.{k} is static (one compile per value): use a list of values, "
                                 f"{{dist = 'grid'|'choice', values = [...]}}, got dist = {dd['dist']!r}")
            vals = dd["values"]
            if k == "period" and not np.all(vals > 0):
                raise ValueError(f"control.period values must be > 0 (s), got {vals.tolist()}")
            if k == "delay" and not (np.all(vals >= 0) and np.all(vals == np.round(vals))):
                raise ValueError(f"control.delay values must be whole numbers >= 0 (periods), got {vals.tolist()}")
        for cfg_i in control_configs(spec, cfg):
            pass
    if spec.obstacle_field is not None:
        _check_field(spec.obstacle_field, cfg)
    return spec


def _check_field(f: dict, cfg):
    _unknown("[obstacle_field]", f, FIELD_KEYS)
    c = f.get("count")
    if not isinstance(c, int) or isinstance(c, bool) or c < 1:
        raise ValueError(f"obstacle_field.count must be an integer >= 1, got {c!r}")
    _as_dist("obstacle_field.radius", f.get("radius", 1.0), list_is="choice")
    if f.get("placement", "path") not in ("path", "box"):
        raise ValueError(f"obstacle_field.placement must be 'path' or 'box', got {f['placement']!r}")
    if f.get("mode", "replace") not in ("replace", "add"):
        raise ValueError(f"obstacle_field.mode must be 'replace' or 'add', got {f['mode']!r}")
    if f.get("placement", "path") == "box":
        r = f.get("region")
        if not (isinstance(r, list) and len(r) == 4 and r[1] > r[0] and r[3] > r[2]):
            raise ValueError(f"obstacle_field.region must be [xmin, xmax, ymin, ymax] with xmax > xmin and "
                             f"ymax > ymin (placement = 'box'), got {r!r}")
    for k in ("along", "offset"):
        if k in f:
            r = f[k]
            if not (isinstance(r, list) and len(r) == 2 and r[1] > r[0] and r[0] >= 0):
                raise ValueError(f"obstacle_field.{k} must be [low, high] with high > low >= 0, got {r!r}")
    for k in ("clearance", "separation", "path_step"):
        if k in f and not (isinstance(f[k], (int, float)) and not isinstance(f[k], bool)
                           and (f[k] > 0 if k == "path_step" else True)):
            raise ValueError(f"obstacle_field.{k} must be a number{' > 0' if k == 'path_step' else ''}, got {f[k]!r}")
    if "along" in f and f["along"][0] >= cfg.duration:
        raise ValueError(f"obstacle_field.along starts at {f['along'][0]} s, after the end of the run ({cfg.duration} s)")


def _control_values(spec: SweepSpec, cfg) -> list:
    """(name, values) of the static control columns."""
    ctl = spec.control or {}
    out = []
    for k in ("period", "delay"):
        if k in ctl:
            out.append((k, _as_dist(f"control.{k}", ctl[k])))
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
    ctl = dict(_control_values(spec, cfg))
    periods = ctl["period"]["values"] if "period" in ctl else [cfg.control_period]
    delays = ctl["delay"]["values"] if "delay" in ctl else [cfg.delay]
    return [config_for(cfg, p, d) for p in periods for d in delays]


@dataclasses.dataclass
class Sweep:
    """All scenarios of a sweep, sampled (NumPy, float64).

    scenarios: batched Scenario [n]; params: {column: [n]} of every sampled value;
    configs: the distinct static SimConfigs; group: [n] index into configs; keys: [n, 2]
    uint32 per-scenario noise keys (fold_in of the "noise" stream with the scenario index,
    so chunking and sharding never change them); report: what the sampler rejected.
    """
    spec: SweepSpec
    scenarios: Any
    params: dict
    configs: list
    group: np.ndarray
    keys: np.ndarray
    report: dict
    controller: Any

    @property
    def n(self) -> int:
        return int(self.group.shape[0])


def _perturbation_entries(spec: SweepSpec, sc) -> list:
    """(column name, shape, dist) of the perturbation models' random columns."""
    ent = []
    for k, v in (spec.calibration or {}).items():
        if k != "target":
            ent.append((f"calibration.{k}", (), _as_dist(f"calibration.{k}", v, list_is="choice")))
    for k, v in (spec.noise or {}).items():
        ent.append((f"noise.{k}", (), _as_dist(f"noise.{k}", v, list_is="choice")))
    for k, v in (spec.actuator or {}).items():
        ent.append((f"actuator.{k}", (), _as_dist(f"actuator.{k}", v, list_is="choice")))
    for k, d in _control_values(spec, None):
        ent.append((f"control.{k}", (), d))
    return ent


def _place_obstacles(f: dict, leaves: dict, rows: np.ndarray, key, cfg) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One placement attempt of the random obstacle field for ``rows``.

    Returns (centers [R, N, 2], radii [R, N], reason [R] "" or why rejected). The
    leader's path (closed form, every path_step s over the run) must keep
    ``clearance`` from every obstacle edge beyond r_l (Assumption 1), obstacles keep
    ``separation`` between their edges (R_f can pass between two of them).
    """
    N = int(f["count"])
    R = rows.size
    kr, kt, ks, ko, kb = (path_key(key, f"obstacle_field.{s}") for s in ("radius", "t", "side", "offset", "box"))
    rad_d = _as_dist("obstacle_field.radius", f.get("radius", 1.0), list_is="choice")
    # draws for every scenario index (so a row's draw does not depend on which rows are retried)
    n_all = leaves[("robots", "h")].shape[0]
    radii = _draw(kr, rad_d, n_all * N, ()).reshape(n_all, N)[rows] if rad_d["dist"] != "grid" else \
        np.broadcast_to(rad_d["values"][0], (R, N)).copy()
    l0 = leaves[("robots", "leader0")][rows]
    r_l = leaves[("robots", "r_l")][rows]
    r_f = leaves[("robots", "r_f")][rows]
    step = float(f.get("path_step", 0.05))
    times, px, py, pth = leader_path(l0, leaves[("leader", "t")][rows], leaves[("leader", "v")][rows],
                                     leaves[("leader", "omega")][rows], cfg.duration, step)
    clearance = float(f.get("clearance", 0.2))
    if f.get("placement", "path") == "box":
        x0, x1, y0, y1 = map(float, f["region"])
        u = uniform01(kb, (2, n_all, N))[:, rows]
        cx, cy = x0 + (x1 - x0) * u[0], y0 + (y1 - y0) * u[1]
    else:
        t0, t1 = f.get("along", [0.0, cfg.duration])
        t1 = min(float(t1), cfg.duration)
        tt = float(t0) + (t1 - float(t0)) * uniform01(kt, (n_all, N))[rows]
        j = np.clip(np.round(tt / step).astype(np.int64), 0, times.size - 1)
        bx, by = np.take_along_axis(px, j, 1), np.take_along_axis(py, j, 1)
        bth = np.take_along_axis(pth, j, 1)
        side = np.where(uniform01(ks, (n_all, N))[rows] < 0.5, -1.0, 1.0)
        if "offset" in f:
            lo, hi = map(float, f["offset"])
            lo, hi = np.full((R, N), lo), np.full((R, N), hi)
        else:
            lo = r_l[:, None] + radii + clearance
            hi = lo + 3.0
        off = lo + (hi - lo) * uniform01(ko, (n_all, N))[rows]
        cx, cy = bx - side * off * np.sin(bth), by + side * off * np.cos(bth)
    why = np.full(R, "", dtype=object)
    # Assumption 1: the leader's path keeps `clearance` from every obstacle
    dmin = np.full((R, N), np.inf)
    for a in range(0, times.size, 256):
        dx = cx[:, :, None] - px[:, None, a:a + 256]
        dy = cy[:, :, None] - py[:, None, a:a + 256]
        dmin = np.minimum(dmin, np.sqrt(dx * dx + dy * dy).min(axis=2))
    ok1 = (dmin - radii - r_l[:, None] >= clearance).all(axis=1)
    why[~ok1] = "assumption1_leader_clearance"
    sep = float(f["separation"]) if "separation" in f else None
    if N > 1:
        dd = np.hypot(cx[:, :, None] - cx[:, None, :], cy[:, :, None] - cy[:, None, :]) \
            - radii[:, :, None] - radii[:, None, :]
        dd[:, np.arange(N), np.arange(N)] = np.inf
        need = (2.0 * r_f) if sep is None else np.full(R, sep)
        ok2 = (dd.min(axis=(1, 2)) >= need)
        why[~ok2 & (why == "")] = "obstacle_separation"
    return np.stack([cx, cy], axis=-1), radii, why


def build_sweep(spec: SweepSpec, n: int | None = None) -> Sweep:
    """Sample all scenarios of ``spec`` (n overrides spec.n), apply the perturbation
    models, check every scenario (``check_batch`` and the obstacle field's own rules) and,
    with on_invalid = "resample", redraw the rejected ones (attempt a uses
    fold_in(key, a) for all random columns, so the result is reproducible).
    """
    n = int(spec.n if n is None else n)
    sc, cfg, _ = spec.load_base()
    root = jax.random.key(int(spec.seed))
    entries_v = []
    for p, t in spec.vary.items():
        lp = parse_path(p, sc)
        entries_v.append((lp, check_dist(lp.text, t, lp.shape)))
    entries = [(lp.text, lp.shape, d) for lp, d in entries_v] + _perturbation_entries(spec, sc)
    f = spec.obstacle_field
    leaves = broadcast_scenario(sc, n)
    if f is not None:
        N = int(f["count"])
        N0 = sc.n_obstacles if f.get("mode", "replace") == "add" else 0
        C = np.zeros((n, N0 + N, 2))
        Rr = np.ones((n, N0 + N))
        if N0:
            C[:, :N0], Rr[:, :N0] = leaves[("obstacles", "centers")], leaves[("obstacles", "radii")]
        leaves[("obstacles", "centers")], leaves[("obstacles", "radii")] = C, Rr
    params = {}
    pending = np.arange(n)
    rejected: dict[str, int] = {}
    attempts = 0
    cal_target = "camera_model" if (spec.calibration or {}).get("target", "model") == "model" else "camera"
    while pending.size and attempts < (spec.max_attempts if spec.on_invalid == "resample" else 1):
        key = jax.random.fold_in(root, attempts)
        attempts += 1
        vals = sample_columns(entries, n, key)
        rows = pending
        new = {k: v[rows].copy() for k, v in leaves.items()}
        for lp, _ in entries_v:
            v = vals[lp.text][rows]
            arr = new[(lp.table, lp.leaf)]
            if lp.index is None:
                arr[...] = v
            else:
                arr[(slice(None),) + lp.index] = v
        for k in ACT_KEYS:
            if f"actuator.{k}" in vals:
                new[("robots", k)][...] = vals[f"actuator.{k}"][rows]
        for k in NOISE_KEYS:
            if f"noise.{k}" in vals:
                new[("noise", k)][...] = vals[f"noise.{k}"][rows]
        # calibration: relative errors of the focal scalings, pixel offsets of the principal point
        nominal = {k: new[("camera_model", k)] for k in SHAPES["camera"]}
        for k in ("a_m", "a_n"):
            rel = np.ones(rows.size)
            if "calibration.focal" in vals:
                rel = rel * (1.0 + vals["calibration.focal"][rows])
            if f"calibration.{k}" in vals:
                rel = rel * (1.0 + vals[f"calibration.{k}"][rows])
            if spec.calibration:
                new[(cal_target, k)] = nominal[k] * rel
        for k in ("m0", "n0"):
            if f"calibration.{k}" in vals:
                new[(cal_target, k)] = nominal[k] + vals[f"calibration.{k}"][rows]
        why = np.full(rows.size, "", dtype=object)
        if f is not None:
            N = int(f["count"])
            C, Rr, why = _place_obstacles(f, {**leaves, **{k: _full(leaves[k], rows, v) for k, v in new.items()}},
                                          rows, key, cfg)
            new[("obstacles", "centers")][:, -N:] = C
            new[("obstacles", "radii")][:, -N:] = Rr
        why2 = check_batch(new, cfg=cfg)
        why = np.where(why == "", why2, why)
        good = why == ""
        if spec.on_invalid == "error" and not good.all():
            i = int(np.flatnonzero(~good)[0])
            raise ValueError(f"scenario {int(rows[i])} of the sweep is invalid: {why[i]} (on_invalid = 'error')")
        keep = good if spec.on_invalid == "resample" else np.ones_like(good)
        for r in why[~good]:
            rejected[r] = rejected.get(r, 0) + 1
        for k in leaves:
            leaves[k][rows[keep]] = new[k][keep]
        for name, v in vals.items():
            col = params.setdefault(name, np.zeros((n,) + v.shape[1:]))
            col[rows[keep]] = v[rows[keep]]
        if f is not None:
            params.setdefault("_centers", None)
        pending = rows[~keep]
    if pending.size:
        top = ", ".join(f"{k}: {v}" for k, v in sorted(rejected.items(), key=lambda kv: -kv[1]))
        what = "obstacle field" if f is not None else "scenario distribution"
        raise ValueError(f"impossible {what}: {pending.size} of {n} scenarios still invalid after "
                         f"{attempts} attempts (max_attempts); rejections by reason: {top}. "
                         + ("Relax obstacle_field.clearance/separation, widen offset/region or lower count."
                            if f is not None else "Narrow the distributions."))
    params.pop("_centers", None)
    table = {}
    for name, v in params.items():
        shape = v.shape[1:]
        flat = v.reshape(n, -1)
        for j, col in enumerate(columns_of(name, shape)):
            table[col] = np.ascontiguousarray(flat[:, j])
    if f is not None:
        C, Rr = leaves[("obstacles", "centers")], leaves[("obstacles", "radii")]
        for j in range(C.shape[1]):
            table[f"obstacles.centers[{j},0]"] = C[:, j, 0].copy()
            table[f"obstacles.centers[{j},1]"] = C[:, j, 1].copy()
            table[f"obstacles.radii[{j}]"] = Rr[:, j].copy()
    # static groups
    configs, group = [], np.zeros(n, np.int64)
    per = table.get("control.period", np.full(n, cfg.control_period))
    dly = table.get("control.delay", np.full(n, float(cfg.delay)))
    index = {}
    for i, (p, d) in enumerate(zip(per.tolist(), dly.tolist())):
        g = index.get((p, d))
        if g is None:
            g = index[(p, d)] = len(configs)
            configs.append(config_for(cfg, p, int(round(d))))
        group[i] = g
    nk = path_key(root, "noise")
    keys = np.asarray(jax.vmap(lambda i: jax.random.key_data(jax.random.fold_in(nk, i)))(np.arange(n, dtype=np.uint32)))
    report = {"n": n, "attempts": attempts, "rejected": rejected,
              "resampled": int(sum(rejected.values())) if spec.on_invalid == "resample" else 0,
              "invalid_kept": int(sum(rejected.values())) if spec.on_invalid == "keep" else 0}
    return Sweep(spec=spec, scenarios=build_scenario(leaves), params=table, configs=configs,
                 group=group, keys=keys.astype(np.uint32), report=report, controller=spec.make_controller())


def _full(full, rows, sub):
    out = full.copy()
    out[rows] = sub
    return out
