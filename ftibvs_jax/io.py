"""Output files: trajectory.npz, summary.json, scenario.toml (written atomically)."""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from .scenarios import dump
from .sim import INT_KEYS, MIN_KEYS, STATUS_NAMES

TRAJECTORY_KEYS = ("t", "leader", "follower", "pixel", "error", "beta", "control", "h_hat",
                   "vartheta_hat", "f", "sel", "status")


def _atomic(path: Path, write):
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def save_npz(path, arrays: dict) -> None:
    path = Path(path)

    def w(tmp):
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
    _atomic(path, w)


def save_json(path, obj) -> None:
    path = Path(path)
    _atomic(path, lambda tmp: tmp.write_text(json.dumps(obj, indent=2, default=_jsonable) + "\n"))


def _jsonable(x):
    a = np.asarray(x)
    return a.tolist() if a.ndim else a.item()


def _num(x):
    v = float(np.asarray(x))
    return v if math.isfinite(v) else None  # JSON has no inf/nan


def summary(res, cfg, meta=None, wall_time=None) -> dict:
    """A JSON-able summary of one Result: status, first event, metrics by name."""
    st = int(np.asarray(res.status))
    m = res.metrics
    T = cfg.control_period
    n_ok = int(np.asarray(m.n_ok))
    rms = np.asarray(m.rms_error(T))
    out = {
        "scenario": (meta or {}).get("name"),
        "status": STATUS_NAMES[st],
        "event": None if st == 0 else {"cause": STATUS_NAMES[st], "time": _num(res.event_time)},
        "min_margins": {k: _num(np.asarray(m.mins)[i]) for i, k in enumerate(MIN_KEYS)},
        "integrals": {k: _num(np.asarray(m.ints)[i]) for i, k in enumerate(INT_KEYS)},
        "final_error": [_num(x) for x in np.asarray(m.final_error)],
        "rms_error": [_num(x) for x in rms],
        "peak_v": _num(np.asarray(m.peaks)[0]), "peak_omega": _num(np.asarray(m.peaks)[1]),
        "settling_time": [_num(x) for x in np.asarray(m.settle)],
        "ok_instants": n_ok,
        "config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
    }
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
