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

Distributions (``{dist = "uniform", low, high}``, ``"normal"``, ``"choice"``, ``"grid"``;
one TOML table per path) are described, checked and drawn in ``sweeps.dists``; the random
streams (one key per path and per scenario, sampler version ``SAMPLER_VERSION``) are
``sweeps.streams``. Both are re-exported here.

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
"""
from __future__ import annotations

import dataclasses
import re
from typing import Any

import numpy as np

import ftibvs_jax as fj
from ftibvs_jax import checks

# re-exported: the distributions and random streams of the [vary] language
from .dists import DISTS, NORMAL_SUPPORT, broadcast_number, check_dist, describe, draw, support
from .streams import MAX_ROWS, SAMPLER_VERSION, as_key, normal01, path_key, row_bits, uniform01

SHAPES = fj.SCENARIO_SHAPES
MODES = ("per_element", "scale", "offset", "set")
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_PATH_RE = re.compile(r"^([a-z_]+)\.([A-Za-z0-9_]+)(?:\[([0-9, ]+)\])?$")
__all__ = ["SHAPES", "MODES", "LeafPath", "parse_path", "split_mode", "check_vary", "VaryEntry", "vary_entries",
           "check_support", "apply_vary", "broadcast_scenario", "build_scenario", "sample_columns", "columns_of",
           "sample_vary", "DISTS", "NORMAL_SUPPORT", "broadcast_number", "check_dist", "describe", "draw", "support",
           "MAX_ROWS", "SAMPLER_VERSION", "as_key", "normal01", "path_key", "row_bits", "uniform01"]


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


# --------------------------------------------------------------------------------------
# [vary] entries: modes, coupled factors, the checks at load
# --------------------------------------------------------------------------------------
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


# --------------------------------------------------------------------------------------
# scenarios: leaves broadcast, drawn and rebuilt
# --------------------------------------------------------------------------------------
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
