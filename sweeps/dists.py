"""Distributions over scenario leaves: the table of one ``[vary]`` path, checked
(``check_dist``), drawn (``draw``), bounded (``support``) and written back (``describe``).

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

The draws of each path come from its own random stream (``sweeps.streams``);
``sweeps.sampling`` re-exports these names.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from ftibvs_jax import checks

from .streams import normal01, uniform01

DISTS = {"uniform": ("low", "high"), "normal": ("mean", "std"),
         "choice": ("values",), "grid": ("values",)}
_OPTIONAL = {"choice": ("weights",)}
NORMAL_SUPPORT = 5.0   # a normal's draws are checked at load over mean +- 5 std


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
