"""Sampling: distributions over scenario leaves, their paths and random streams.

``sample_vary(base, vary, n, key)`` draws a batched Scenario from distributions over
dotted leaf paths (the ``[vary]`` table of a sweep spec, sweeps/spec.py; the sweep itself
is sampled by sweeps/build.py).

Paths
-----
``"table.leaf"`` names a whole leaf (``"robots.h"``, ``"gains.K1"``, ``"obstacles.centers"``,
``"camera_model.a_m"``; tables and leaves as in ``ftibvs_jax.SCENARIO_SHAPES``), and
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

Modes (optional key ``mode`` of a path's table)
-----------------------------------------------
- ``mode = "per_element"`` (default): the distribution gives the value of every element
  (independently for uniform / normal), as above.
- ``mode = "scale"``: ONE number x per scenario from the distribution (its parameters are
  scalars); the whole leaf (or element) becomes base * x, e.g. a leader speed schedule
  ``leader.v`` scaled as a whole keeps its shape.
- ``mode = "offset"``: ONE number x per scenario; the leaf becomes base + x.
- ``mode = "set"``: ONE number x per scenario; the whole leaf (or element) becomes x (an
  absolute value, e.g. every segment of ``leader.v`` at the same drawn speed).
The table's column is then the drawn x (named by the path): for ``set`` (and
``per_element``) that is the physical value itself, for ``scale`` / ``offset`` the factor
or the shift.

Coupled variables (a ``[vary.NAME]`` table with ``fields``; NAME is not a path)
-------------------------------------------------------------------------------
``[vary.shape] fields = ["leader.v", "leader.omega", "leader.t"], powers = [1, 1, -1],
dist = "uniform", low = 0.5, high = 2.0``: ONE factor x > 0 per scenario scales every field
f_k by x^powers[k] (``mode = "scale"``, the only mode of a coupled entry; powers default
to 1). Here the leader runs x times faster along the same path. The column is NAME (x).

Checks at load
--------------
The support of every draw (uniform: [low, high]; normal: mean +- NORMAL_SUPPORT std;
choice/grid: the values), applied to the base values, must keep a positive-only field
> 0 and a field of ``ftibvs_jax.config.PLAUSIBLE`` in its plausible range (unless named
in ``sim.implausible``): ``check_support`` refuses such a distribution at load, naming the
field, the distribution and the valid range, instead of redrawing its bad draws.

Randomness (STYLE 6): ``key`` is an int seed, a new-style ``jax.random.key`` or raw key
data (uint32[2]). Each path gets its own key ``fold_in(key, crc32(path))``, so adding or
removing one path leaves the draws of the others unchanged, and each scenario i its own
key ``fold_in(path key, i)`` (sampler version 2, ``SAMPLER_VERSION``): the values of
scenario i depend on the seed and i only, never on n or on which other scenarios are
drawn with it, so a sweep is sampled chunk by chunk in bounded memory, a larger n keeps
the first n scenarios, and drawing scenarios [a, b) alone equals drawing [0, n) and
slicing. Uniform bits come from ``jax.random.bits`` and are turned into float64 in NumPy,
so the sampled values are the same with and without ``jax_enable_x64``.
"""
from __future__ import annotations

import dataclasses
import functools
import re
import zlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import ftibvs_jax as fj
from ftibvs_jax import checks

SHAPES = fj.SCENARIO_SHAPES
DISTS = {"uniform": ("low", "high"), "normal": ("mean", "std"),
         "choice": ("values",), "grid": ("values",)}
_OPTIONAL = {"choice": ("weights",)}
MODES = ("per_element", "scale", "offset", "set")
NORMAL_SUPPORT = 5.0   # a normal's draws are checked at load over mean +- 5 std
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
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


SAMPLER_VERSION = 2      # 2: one key per scenario (fold_in(path key, i)); part of the sweep hash
MAX_ROWS = 2 ** 32       # scenario indices are folded in as uint32


@functools.lru_cache(maxsize=None)
def _row_bits_fn(k: int):
    def one(kd, i):
        return jax.random.bits(jax.random.fold_in(jax.random.wrap_key_data(kd), i), (k,), jnp.uint32)
    return jax.jit(jax.vmap(one, in_axes=(None, 0)))


def row_bits(key, rows, k: int) -> np.ndarray:
    """uint32 [R, k]: k random words of each scenario index in ``rows`` [R], from the
    scenario's own key fold_in(key, i)."""
    rows = np.asarray(rows, np.int64).reshape(-1)
    if rows.size == 0:
        return np.zeros((0, k), np.uint32)
    kd = jax.random.key_data(as_key(key))
    # pad to a power of two (>= 64): one compile per bucket, not per batch size
    R = rows.size
    P = max(64, 1 << (R - 1).bit_length())
    padded = np.zeros(P, np.uint32)
    padded[:R] = rows
    return np.asarray(_row_bits_fn(int(k))(kd, jnp.asarray(padded)))[:R]


def _bits_to_unit(bits: np.ndarray, S: int) -> np.ndarray:
    b = bits.astype(np.uint64)
    hi, lo = b[:, :S] >> np.uint64(5), b[:, S:2 * S] >> np.uint64(6)  # 27 + 26 bits
    return (hi.astype(np.float64) * 67108864.0 + lo.astype(np.float64)) / 9007199254740992.0


def uniform01(key, rows, shape=()) -> np.ndarray:
    """float64 U[0, 1) [R, *shape] with 53 random bits per value (independent of
    jax_enable_x64) for the scenario indices ``rows`` [R] (or range(rows) for an int)."""
    rows = np.arange(rows) if np.ndim(rows) == 0 else np.asarray(rows)
    S = int(np.prod(shape, dtype=np.int64))
    return _bits_to_unit(row_bits(key, rows, 2 * S), S).reshape((rows.size,) + tuple(shape))


def normal01(key, rows, shape=()) -> np.ndarray:
    """float64 standard normals [R, *shape] (Box-Muller on two ``uniform01`` streams)."""
    rows = np.arange(rows) if np.ndim(rows) == 0 else np.asarray(rows)
    S = int(np.prod(shape, dtype=np.int64))
    bits = row_bits(key, rows, 4 * S)
    u1 = 1.0 - _bits_to_unit(bits[:, :2 * S], S)  # (0, 1]
    u2 = _bits_to_unit(bits[:, 2 * S:], S)
    return (np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)).reshape((rows.size,) + tuple(shape))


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


def parse_path(path: str, base: fj.Scenario, where: str = "vary") -> LeafPath:
    """Parse "table.leaf" or "table.leaf[i]" against ``base``; ValueError names the allowed
    values and the key as ``<where> key`` (the [vary] table of a spec, falsify's [bounds])."""
    if not isinstance(path, str):
        raise ValueError(f"{where} key {path!r} must be a string 'table.leaf'")
    m = _PATH_RE.match(path.strip())
    if not m:
        raise ValueError(f"{where} key {path!r}: expected 'table.leaf' or 'table.leaf[i]'; "
                         f"tables: {sorted(SHAPES)}")
    table, leaf, idx = m.group(1), m.group(2), m.group(3)
    if table not in SHAPES:
        raise ValueError(f"{where} key {path!r}: unknown table {table!r}; allowed: {sorted(SHAPES)}")
    if leaf not in SHAPES[table]:
        raise ValueError(f"{where} key {path!r}: unknown leaf {leaf!r} of [{table}]; "
                         f"allowed: {sorted(SHAPES[table])}")
    shape = tuple(np.shape(getattr(getattr(base, table), leaf)))
    if 0 in shape:
        what = "obstacles" if table == "obstacles" else f"elements in {table}.{leaf}"
        raise ValueError(f"{where} key {path!r}: the base scenario has no {what} ({table}.{leaf} has shape "
                         f"{shape}), so the path names nothing; give the base scenario "
                         + ("obstacles or use an [obstacle_field]" if table == "obstacles" else "such elements"))
    index = None
    if idx is not None:
        index = tuple(int(s) for s in idx.split(",") if s.strip())
        if len(index) != len(shape) or any(not 0 <= i < s for i, s in zip(index, shape)):
            raise ValueError(f"{where} key {path!r}: index {list(index)} out of range for "
                             f"{table}.{leaf} of shape {shape}")
    return LeafPath(path.strip(), table, leaf, index, shape)


def broadcast_number(path, name, v, shape):
    """``v`` as float64 broadcast to ``shape``; ValueError naming ``path.name`` otherwise."""
    a = checks.array(f"vary.{path}.{name}", v)      # "0.26", false, [0, "5"], deep lists refused
    # inf is a value only of the actuator limits (no limit), never a distribution parameter
    inf_ok = name.startswith("values[") and path.split("[")[0].endswith(("v_max", "omega_max"))
    if np.any(np.isnan(a)) or not (inf_ok or np.all(np.isfinite(a))):
        raise ValueError(f"vary.{path}.{name} must be finite, got {checks.short(v)}")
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
    dist = checks.choice(f"vary.{path}.dist", table.get("dist"), sorted(DISTS))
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
        lo, hi = broadcast_number(path, "low", table["low"], shape), broadcast_number(path, "high", table["high"], shape)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError(f"vary.{path}: low and high must be finite")
        if np.any(hi <= lo):
            raise ValueError(f"vary.{path}: empty range, need high > low, got low = {np.asarray(table['low']).tolist()}, "
                             f"high = {np.asarray(table['high']).tolist()}")
        out.update(low=lo, high=hi)
    elif dist == "normal":
        mu, sd = broadcast_number(path, "mean", table["mean"], shape), broadcast_number(path, "std", table["std"], shape)
        if not (np.all(np.isfinite(mu)) and np.all(np.isfinite(sd))) or np.any(sd < 0):
            raise ValueError(f"vary.{path}: need finite mean and std >= 0, got mean = "
                             f"{np.asarray(table['mean']).tolist()}, std = {np.asarray(table['std']).tolist()}")
        out.update(mean=mu, std=sd)
    else:
        vals = table["values"]
        if not isinstance(vals, (list, tuple)) or len(vals) == 0:
            raise ValueError(f"vary.{path}.values must be a non-empty list, got {vals!r}")
        out["values"] = np.stack([broadcast_number(path, f"values[{i}]", v, shape) for i, v in enumerate(vals)])
        if dist == "choice" and "weights" in table:
            w = np.asarray(checks.numbers(f"vary.{path}.weights", table["weights"], n=len(vals), lo=0.0,
                                          unit="relative probabilities"), np.float64)
            if not np.sum(w) > 0 or not np.isfinite(np.sum(w)):
                raise ValueError(f"vary.{path}.weights must be {len(vals)} finite numbers >= 0 with a positive "
                                 f"sum, got {checks.short(table['weights'])}")
            out["weights"] = w / w.sum()
    return out


def draw(key, d: dict, rows, shape: tuple) -> np.ndarray:
    """Values [R, *shape] of the checked distribution ``d`` for the scenario indices
    ``rows`` [R] (an int n: range(n)); a choice picks one whole value per scenario."""
    rows = np.arange(rows) if np.ndim(rows) == 0 else np.asarray(rows)
    dist = d["dist"]
    if dist == "uniform":
        return d["low"] + (d["high"] - d["low"]) * uniform01(key, rows, shape)
    if dist == "normal":
        return d["mean"] + d["std"] * normal01(key, rows, shape)
    # choice
    u = uniform01(key, rows)
    w = d.get("weights")
    if w is None:
        idx = np.minimum((u * len(d["values"])).astype(np.int64), len(d["values"]) - 1)
    else:
        idx = np.minimum(np.searchsorted(np.cumsum(w), u, side="right"), len(w) - 1)
    return d["values"][idx]


def split_mode(path: str, table: Any) -> tuple[str, Any]:
    """(mode, the distribution table without ``mode``) of one ``[vary]`` entry."""
    if not isinstance(table, dict) or "mode" not in table:
        return "per_element", table
    mode = checks.choice(f"vary.{path}.mode", table["mode"], MODES)
    return mode, {k: v for k, v in table.items() if k != "mode"}


def check_vary(lp: "LeafPath", table: Any) -> tuple[str, dict, tuple]:
    """(mode, checked distribution, shape of one draw) of the ``[vary]`` entry of ``lp``:
    per_element draws the shape of what the path names, scale / offset one number."""
    mode, t = split_mode(lp.text, table)
    shape = lp.shape if mode == "per_element" else ()
    return mode, check_dist(lp.text, t, shape), shape


def support(d: dict) -> tuple[np.ndarray, np.ndarray]:
    """(lowest, highest) draw of the checked distribution ``d`` (a normal: mean -+ 5 std)."""
    if d["dist"] == "uniform":
        return d["low"], d["high"]
    if d["dist"] == "normal":
        return d["mean"] - NORMAL_SUPPORT * d["std"], d["mean"] + NORMAL_SUPPORT * d["std"]
    return d["values"].min(axis=0), d["values"].max(axis=0)


def describe(d: dict, mode: str | None = None) -> str:
    """The distribution as the spec wrote it: "dist = 'uniform', mode = 'scale', low = 0.5, ..."."""
    kv = {k: (np.asarray(v).tolist() if np.size(v) > 1 else float(np.asarray(v).ravel()[0]))
          for k, v in d.items() if k != "dist"}
    return f"dist = {d['dist']!r}, " + (f"mode = {mode!r}, " if mode else "") + ", ".join(f"{k} = {checks.short(v, 40)}" for k, v in kv.items())


@dataclasses.dataclass(frozen=True)
class VaryEntry:
    """One ``[vary]`` entry: its column ``name`` (the path, or a coupled entry's NAME), the
    leaves it writes ((LeafPath, power), ...), its mode, checked distribution and draw shape."""
    name: str
    targets: tuple
    mode: str
    dist: dict
    shape: tuple

    def apply(self, leaves: dict, v: np.ndarray) -> None:
        """Write the draws ``v`` [R, *shape] into ``leaves`` {(table, leaf): [R, ...]} in place."""
        for lp, p in self.targets:
            apply_vary(leaves[(lp.table, lp.leaf)], lp, self.mode, v if p == 1 else v ** p)


def _coupled(name: str, t: dict, base) -> VaryEntry:
    if not _NAME_RE.match(name):
        raise ValueError(f"vary key {name!r}: a coupled entry (a table with 'fields') is named by a plain "
                         f"identifier (letters, digits, _), not a path; e.g. [vary.shape]")
    fields = t["fields"]
    if not isinstance(fields, list) or not fields or not all(isinstance(x, str) for x in fields):
        raise ValueError(f"vary.{name}.fields must be a non-empty list of paths 'table.leaf' or "
                         f"'table.leaf[i]', got {checks.short(fields)}")
    lps = [parse_path(x, base, where=f"vary.{name}.fields") for x in fields]
    if len({lp.text for lp in lps}) != len(lps):
        raise ValueError(f"vary.{name}.fields names a path twice: {fields}")
    powers = checks.numbers(f"vary.{name}.powers", t.get("powers", [1.0] * len(fields)), n=len(fields),
                            unit="exponent of the factor per field")
    mode = checks.choice(f"vary.{name}.mode", t.get("mode", "scale"), ("scale",))
    d = check_dist(name, {k: v for k, v in t.items() if k not in ("fields", "powers", "mode")}, ())
    lo, hi = support(d)
    if not np.all(lo > 0):
        raise ValueError(f"vary.{name}: a coupled factor x scales fields by x^power and must be > 0 "
                         f"(allowed range (0, inf)); {describe(d, mode)} draws down to {float(np.min(lo)):g}")
    return VaryEntry(name, tuple(zip(lps, powers)), mode, d, ())


def vary_entries(vary: Any, base) -> list[VaryEntry]:
    """The checked ``[vary]`` entries of a spec against ``base`` (paths and coupled entries);
    ValueError naming the key for a bad one or two entries covering the same element."""
    if not isinstance(vary, dict):
        raise ValueError(f"vary must be a table {{path: distribution}}, got {type(vary).__name__}")
    out = []
    for p, t in vary.items():
        if isinstance(t, dict) and "fields" in t:
            out.append(_coupled(p, t, base))
        else:
            lp = parse_path(p, base)
            mode, d, shape = check_vary(lp, t)
            out.append(VaryEntry(lp.text, ((lp, 1.0),), mode, d, shape))
    covered: dict = {}
    for e in out:
        for lp, _ in e.targets:
            for el in lp.elements():
                other = covered.setdefault((lp.table, lp.leaf, el), e.name)
                if other != e.name:
                    raise ValueError(f"vary keys {other!r} and {e.name!r} both set element {list(el)} "
                                     f"of {lp.table}.{lp.leaf}")
    return out


def check_support(entries: list, base, cfg) -> None:
    """Refuse, at load, a ``[vary]`` entry whose draws (``support``) would put a positive-only
    field at <= 0 or a ``PLAUSIBLE`` field outside its range (not in ``cfg.implausible``)."""
    from ftibvs_jax.config import PLAUSIBLE, override_hint, plausible_range
    from ftibvs_jax.validation import _POSITIVE
    for e in entries:
        lo, hi = support(e.dist)
        for lp, p in e.targets:
            sel = lp.index if lp.index is not None else ()
            b = _leaf_get(base, lp.table, lp.leaf)[sel]
            if e.mode == "scale":
                c = [b * np.power(lo, p), b * np.power(hi, p)]
            elif e.mode == "offset":
                c = [b + lo, b + hi]
            else:
                c = [np.broadcast_to(lo, np.shape(b)), np.broadcast_to(hi, np.shape(b))]
            mn, mx = float(np.min(np.minimum(*c))), float(np.max(np.maximum(*c)))
            field = f"{lp.table}.{lp.leaf}"
            where = f"vary.{e.name}" + (f" (field {lp.text})" if e.name != lp.text else "")
            if (lp.table, lp.leaf) in _POSITIVE and not mn > 0:
                raise ValueError(f"{where}: {describe(e.dist, e.mode)} would draw {field} down to {mn:g}, but "
                                 f"{field} must be > 0 (allowed range (0, inf)): such draws are invalid scenarios; "
                                 f"refused at load (narrow the distribution)")
            if field in PLAUSIBLE and field not in cfg.implausible:
                flo, fhi, unit, hint = plausible_range(field, cfg.duration)
                if mn < flo or mx > fhi:
                    raise ValueError(f"{where}: {describe(e.dist, e.mode)} would draw {field} in [{mn:g}, {mx:g}] "
                                     f"{unit}, outside its plausible range [{flo:g}, {fhi:g}] {unit} ({hint}); "
                                     f"narrow the distribution, or {override_hint(field)}")


def apply_vary(arr: np.ndarray, lp: "LeafPath", mode: str, v: np.ndarray) -> None:
    """Write the draws ``v`` [R, *shape] of ``lp`` into the leaf ``arr`` [R, *leaf_shape]
    in place (set, scale or offset the base values)."""
    sel = (slice(None),) + (lp.index if lp.index is not None else ())
    if mode != "per_element":
        v = v.reshape(v.shape[:1] + (1,) * (arr[sel].ndim - 1))
    if mode == "scale":
        arr[sel] = arr[sel] * v
    elif mode == "offset":
        arr[sel] = arr[sel] + v
    else:
        arr[sel] = v


def _leaf_get(sc, table, leaf):
    return np.asarray(getattr(getattr(sc, table), leaf), np.float64)


def broadcast_scenario(base: fj.Scenario, n: int) -> dict:
    """{(table, leaf): float64 array [n, *leaf_shape]} copies of every leaf of ``base``."""
    return {(t, k): np.repeat(_leaf_get(base, t, k)[None], n, axis=0)
            for t in SHAPES for k in SHAPES[t]}


def build_scenario(leaves: dict) -> fj.Scenario:
    """Inverse of ``broadcast_scenario``: a batched Scenario from {(table, leaf): array}."""
    parts = {t: cls(**{k: leaves[(t, k)] for k in SHAPES[t]}) for t, cls in fj.SCENARIO_TABLES.items()}
    return fj.Scenario(**parts)


def sample_columns(entries: list, rows, key, only=None) -> dict:
    """Draw named columns for the scenario indices ``rows`` [R] (an int n: range(n)):
    entries = [(name, shape, checked dist)] -> {name: [R, *shape]}.

    All "grid" entries form one full factorial (first varies slowest) tiled over the
    scenario indices: scenario i gets cell i mod P. Every random entry uses its own key
    ``path_key(key, name)`` and, per scenario, ``fold_in(that, i)``. ``only``: the names
    of the random entries to draw (default all; the grids are always computed).
    """
    rows = np.arange(rows) if np.ndim(rows) == 0 else np.asarray(rows, np.int64)
    values = {}
    grids = [(name, d) for name, _, d in entries if d["dist"] == "grid"]
    if grids:
        sizes = [len(d["values"]) for _, d in grids]
        cell = rows % int(np.prod(sizes))
        for (name, d), idx in zip(grids, np.unravel_index(cell, sizes)):
            values[name] = d["values"][idx]
    for name, shape, d in entries:
        if d["dist"] != "grid" and (only is None or name in only):
            values[name] = draw(path_key(key, name), d, rows, shape)
    return values


def columns_of(name: str, shape: tuple) -> list[str]:
    """Column names of a value of this shape: name, or name[i] / name[i,j] per element."""
    if not shape:
        return [name]
    return [f"{name}[{','.join(map(str, ix))}]" for ix in np.ndindex(*shape)]


def sample_vary(base: fj.Scenario, vary: dict, n, key) -> tuple[fj.Scenario, dict[str, np.ndarray]]:
    """Draw scenarios from distributions over leaves of ``base``.

    Args:
      base: one unbatched Scenario (leaves without a batch axis).
      vary: {path: distribution table (optional ``mode``)} (see the module docstring); may be empty.
      n: number of scenarios (>= 1), or an array of scenario indices [R] (the scenarios
        with those indices of the same draw: sample_vary(.., n, k) sliced at rows equals
        sample_vary(.., rows, k)).
      key: int seed, typed jax.random key or raw key data; per-path keys are folded in.

    Returns:
      (batched Scenario with float64 NumPy leaves of leading axis n (or R),
       {column: float64 [n]} of the sampled values, one column per path or, for a
       vector leaf drawn per element, per element "path[i]" / "path[i,j]").
    Raises ValueError naming the key for unknown paths, dists, keys, modes, bad shapes,
    empty ranges, or two paths covering the same element.
    """
    if np.ndim(n) == 0:
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n <= MAX_ROWS:
            raise ValueError(f"n must be an integer in [1, 2^32], got {n!r}")
        rows = np.arange(int(n))
    else:
        rows = np.asarray(n)
        if rows.dtype.kind not in "iu" or rows.ndim != 1 or rows.size == 0 or rows.min() < 0 \
                or rows.max() >= MAX_ROWS:
            raise ValueError(f"scenario indices must be a non-empty 1-D integer array in [0, 2^32), got "
                             f"dtype {rows.dtype}, shape {rows.shape}")
    R = rows.size
    if not isinstance(vary, dict):
        raise ValueError(f"vary must be a table {{path: distribution}}, got {type(vary).__name__}")
    leaves = broadcast_scenario(base, R)
    entries = vary_entries(vary, base)
    values = sample_columns([(e.name, e.shape, e.dist) for e in entries], rows, key)
    table = {}
    for e in entries:
        v = values[e.name]
        e.apply(leaves, v)
        flat = v.reshape(R, -1)
        for j, col in enumerate(columns_of(e.name, e.shape)):
            table[col] = np.ascontiguousarray(flat[:, j])
    return build_scenario(leaves), table
