"""Output files of one run: trajectory.npz, summary.json, scenario.toml (written atomically).

``summary`` names every number from ``ftibvs_jax.metrics`` (the vocabulary every table of
the project uses): ``min_margins`` keyed by ``metrics.MARGIN_NAMES``, ``integrals`` by
``metrics.INT_KEYS``.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from . import metrics
from .scenarios import dump
from .sim import STATUS_NAMES
from .study.files import atomic_json, atomic_savez

TRAJECTORY_KEYS = ("t", "leader", "follower", "pixel", "error", "beta", "control", "h_hat",
                   "vartheta_hat", "f", "sel", "status")


def save_npz(path, arrays: dict) -> None:
    """``np.savez`` of ``arrays`` to ``path`` atomically."""
    atomic_savez(path, **arrays)


def save_json(path, obj) -> None:
    """JSON of ``obj`` (arrays as lists) to ``path`` atomically."""
    atomic_json(path, obj)


def json_number(x):
    """A float for JSON: None for inf / nan (JSON has neither)."""
    v = float(np.asarray(x))
    return v if math.isfinite(v) else None


def summary(res, cfg, meta=None, wall_time=None) -> dict:
    """A JSON-able summary of one Result: status, first event, metrics by name (units in
    ``metrics.UNITS``), the final instant (``sim.final_instant``: the state at t = duration,
    which the trajectory's rows t_k < duration do not hold)."""
    st = int(np.asarray(res.status))
    m = res.metrics
    v = metrics.named(m, cfg.control_period)    # JAX arrays: computed in the run's dtype
    n = json_number
    out = {
        "scenario": (meta or {}).get("name"),
        "status": STATUS_NAMES[st],
        "event": None if st == 0 else {"cause": STATUS_NAMES[st], "time": n(res.event_time)},
        "min_margins": {k: n(v[f"min_{k}"]) for k in metrics.MARGIN_NAMES},
        "integrals": {k: n(v[k]) for k in metrics.INT_KEYS},
        "final_error": [n(v["final_error_m"]), n(v["final_error_n"])],
        "rms_error": [n(v["rms_error_m"]), n(v["rms_error_n"])],
        "peak_v": n(v["peak_v"]), "peak_omega": n(v["peak_omega"]),
        "settling_time": [n(v["settle_m"]), n(v["settle_n"])],
        "ok_instants": int(np.asarray(m.n_ok)),
        "config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
    }
    fin = getattr(res, "final_instant", None)
    if fin is not None:   # the state at t = duration (or at the event): the record stops before it
        out["final_instant"] = {k: (int(v) if k == "status" else n(v) if np.ndim(v) == 0 else [n(x) for x in v])
                                for k, v in fin.items()}
    if wall_time is not None:
        out["wall_time_s"] = round(wall_time, 3)
    return out


def write_run(out_dir, res, sc, cfg, meta=None, wall_time=None) -> dict:
    """trajectory.npz + summary.json + scenario.toml in ``out_dir``; returns the summary."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if res.record is not None:
        save_npz(out / "trajectory.npz", {k: res.record[k] for k in TRAJECTORY_KEYS})
    s = summary(res, cfg, meta, wall_time)
    save_json(out / "summary.json", s)
    dump(out / "scenario.toml", sc, cfg.replace(progress=False), {k: v for k, v in (meta or {}).items()})
    return s
