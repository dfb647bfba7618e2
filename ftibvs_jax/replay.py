"""What a replay shows: a ``Run`` (record, scenario, title) loaded from a run folder, a
scenario file or name (simulated first) or arrays, and the frame plan (which record row
each video frame shows, the event frames held)."""
from __future__ import annotations

import dataclasses
import math
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from .sim import STATUS_NAMES

# Human-readable cause of each non-ok status (design §6).
EVENT_CAUSES = {
    "behind": "feature point behind the camera",
    "fov": "feature point left the FOV box (10)",
    "boundary": "pixel error left the boundaries (14)",
    "collision_leader": "collision with the leader (d_lf < r_l + r_f)",
    "collision_obstacle": "collision with an obstacle (r_jf < r_f)",
    "occlusion": "an obstacle occludes the leader (Line 0)",
    "nonfinite": "non-finite value",
    "control_range": "commanded control out of the physical range (|v_f|, |omega_f| > 1e3)",
}

REQUIRED_KEYS = ("t", "leader", "follower", "pixel", "beta", "status")
# the shape of one row of each key a replay draws (f, sel and error are optional)
ROW_SHAPES = {"t": (), "leader": (3,), "follower": (3,), "pixel": (2,), "beta": (4,), "status": (),
              "f": (2,), "sel": (2,), "error": (2,)}
SUFFIXES = (".gif", ".mp4")
DEFAULT_SIZE = (960, 400)      # px of a single replay
DEFAULT_CELL = (560, 240)      # px of one cell of a grid
DPI = 100

_C_LEADER, _C_FOLLOWER = "#1f77b4", "#ff7f0e"
_C_LEFT, _C_RIGHT, _C_LINE0, _C_EVENT = "#2ca02c", "#9467bd", "#d62728", "#d62728"


# --------------------------------------------------------------------------- sources

@dataclasses.dataclass
class Run:
    """One run to replay: scenario (unbatched Scenario), config (SimConfig or None),
    record (dict of NumPy arrays with a leading time axis, see ``rollout``), title."""
    scenario: Any
    config: Any
    record: dict
    title: str


def _check_record(rec: dict, where: str) -> dict:
    missing = [k for k in REQUIRED_KEYS if k not in rec]
    if missing:
        raise ValueError(f"{where}: trajectory lacks key(s) {missing}; need at least {list(REQUIRED_KEYS)}")
    out = {k: np.asarray(v) for k, v in rec.items()}
    if out["leader"].ndim != 2 or out["leader"].shape[-1] != 3:
        raise ValueError(f"{where}: leader must be [T, 3] (one scenario, not a batch), got shape "
                         f"{out['leader'].shape}; index a batched record first")
    T = out["t"].shape[0] if out["t"].ndim == 1 else 0
    if out["t"].ndim == 1 and T < 1:
        raise ValueError(f"{where}: empty trajectory")
    for k, row in ROW_SHAPES.items():       # every key drawn: its dtype and shape [T, ...]
        if k not in out:
            continue
        integer = k in ("status", "sel")
        a = out[k]
        if a.dtype.kind not in ("iu" if integer else "fiu") or a.shape != (T,) + row or not T:
            want = ", ".join(["T"] + [str(n) for n in row])
            raise ValueError(f"{where}: trajectory key {k!r} must be {'integer' if integer else 'numeric'} of shape "
                             f"[{want}], one row per record time (T = {T or '?'}), got dtype "
                             f"{a.dtype} shape {a.shape}")
    st = out["status"]
    bad = np.flatnonzero((st < 0) | (st >= len(STATUS_NAMES)))
    if bad.size:
        raise ValueError(f"{where}: trajectory key 'status' holds the unknown status code {int(st[bad[0]])} (row "
                         f"{int(bad[0])}); the codes are 0..{len(STATUS_NAMES) - 1} "
                         f"({', '.join(f'{i} {n}' for i, n in enumerate(STATUS_NAMES))})")
    # the rows shown: up to the first event (later rows are frozen copies); beta may be NaN
    # (controllers without boundaries), poses and pixels may not
    ev = _event_row(out["status"])
    shown = out["t"].shape[0] if ev is None else ev
    for k in ("t", "leader", "follower", "pixel"):
        bad = ~np.isfinite(np.asarray(out[k][:shown], np.float64))
        if bad.any():
            row = int(np.flatnonzero(bad.reshape(shown, -1).any(-1))[0])
            raise ValueError(f"{where}: trajectory key {k!r} holds NaN or inf (first at row {row}, before any "
                             f"event): not a trajectory ftibvs simulate writes; re-run the simulation")
    back = np.flatnonzero(np.diff(np.asarray(out["t"][: max(shown, 1)], np.float64)) < 0)
    if back.size:
        raise ValueError(f"{where}: trajectory key 't' must not decrease (s), but row {int(back[0]) + 1} is earlier "
                         f"than row {int(back[0])}")
    return out


def _check_scenario(sc, where: str):
    if np.ndim(sc.robots.h) != 0:
        raise ValueError(f"{where}: the scenario is batched (robots.h has shape {np.shape(sc.robots.h)}); "
                         "pass one scenario")
    return sc


def _simulate(sc, cfg, title):
    from .api import simulate
    if cfg.record_every == 0:
        cfg = cfg.replace(record_every=1) if hasattr(cfg, "replace") else dataclasses.replace(cfg, record_every=1)
    res = simulate(sc, cfg)
    return Run(sc, cfg, _check_record(res.record, title), title)


def load_run(source, title: str | None = None) -> Run:
    """Resolve a replay source into a Run.

    Args:
      source: one of
        - a ``trajectory.npz`` written by ``ftibvs simulate`` (or the folder holding it); its
          scenario is read from ``scenario.toml`` in the same folder (or from a string key
          ``scenario_toml`` inside the npz);
        - a shipped scenario name (``fj.NAMES``) or a scenario ``.toml`` path: simulated
          first with ``fj.simulate`` (a float64 scenario needs jax_enable_x64);
        - a tuple ``(Scenario, SimConfig or None, record)`` with record a dict of arrays
          (``Result.record``) or a ``Result``;
        - a Run (returned as is, retitled if ``title`` is given).
      title: label drawn above the replay (default: the scenario's name or the file stem).
    """
    if isinstance(source, Run):
        return dataclasses.replace(source, title=title) if title else source
    if isinstance(source, tuple):
        if len(source) != 3:
            raise ValueError("an in-memory source is a tuple (Scenario, SimConfig or None, record dict)")
        sc, cfg, rec = source
        if hasattr(rec, "record") and not isinstance(rec, dict):
            rec = rec.record
        if rec is None:
            raise ValueError("the run has no record (metrics-only rollout): simulate with record_every >= 1")
        t = title or "run"
        return Run(_check_scenario(sc, t), cfg, _check_record(rec, t), t)
    if not isinstance(source, (str, os.PathLike)):
        raise TypeError(f"cannot animate a {type(source).__name__}: give a trajectory.npz path, a "
                        "scenario name or .toml path, or a (Scenario, SimConfig, record) tuple")
    from .scenarios import NAMES, load, parse
    p = Path(source)
    if str(source) in NAMES or p.suffix == ".toml":
        sc, cfg, meta = load(source)
        return _simulate(sc, cfg, title or meta.get("name", p.stem))
    if p.is_dir():
        p = p / "trajectory.npz"
    if p.suffix != ".npz" or not p.exists():
        raise ValueError(f"no trajectory or scenario {str(source)!r}: give a trajectory.npz (or its folder), "
                         f"a shipped scenario name ({', '.join(NAMES)}) or a scenario .toml path")
    try:
        with np.load(p, allow_pickle=False) as z:
            if not hasattr(z, "files"):
                raise ValueError("a single array")
            rec = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        with open(p, "rb") as fh:
            is_zip = fh.read(4) == b"PK\x03\x04"
        why = "holds pickled objects" if is_zip and "pickle" in str(exc) else "not a NumPy .npz archive"
        raise ValueError(f"{p}: {why}: give the trajectory.npz that ftibvs simulate writes (or its folder)") from None
    toml_path = p.with_name("scenario.toml")
    meta: dict = {}
    if toml_path.exists():
        sc, cfg, meta = load(toml_path)
    elif "scenario_toml" in rec:
        import tomllib
        sc, cfg, meta = parse(tomllib.loads(str(rec["scenario_toml"])))
    else:
        raise ValueError(f"{p}: no scenario.toml next to it (needed for the obstacles, radii, camera and "
                         "FOV box); write it there or pass (Scenario, SimConfig, record) instead")
    rec.pop("scenario_toml", None)
    t = title or meta.get("name") or p.parent.name or p.stem
    return Run(_check_scenario(sc, str(p)), cfg, _check_record(rec, str(p)), t)


# --------------------------------------------------------------------------- frame plan

def _event_row(status) -> int | None:
    bad = np.flatnonzero(np.asarray(status) != 0)
    return int(bad[0]) if bad.size else None


def frame_plan(times, statuses, fps: float = 20, speed: float = 1.0, max_frames: int | None = None,
               hold: float = 1.0):
    """Which record row each video frame shows, on one clock shared by all runs.

    Frames are one every ``speed / fps`` s of simulated time from the earliest start to the
    latest end, where a run ends at its first event (status != 0) or its last row; each run
    shows its last row at or before the frame time (frozen after its end). If any run has an
    event, the last frame is repeated so that it shows for ``hold`` s more in total
    (round(fps * hold) frames at the end). ``max_frames`` caps the total: the motion frames
    are resampled evenly (keeping the first and the last) and the hold shortened to at most
    a fifth of the cap.

    Args:
      times: list of [R_i] record times (s); statuses: list of [R_i] status codes.
    Returns:
      rows int [F, n_runs], event_frames list (per run: first frame showing its event, or None),
      clock [F] frame times (s).
    """
    if not (fps > 0 and math.isfinite(fps)):
        raise ValueError(f"fps must be a finite number > 0, got {fps!r}")
    if not (speed > 0 and math.isfinite(speed)):
        raise ValueError(f"speed must be a finite number > 0, got {speed!r}")
    if max_frames is not None and (int(max_frames) != max_frames or max_frames < 1):
        raise ValueError(f"max_frames must be an integer >= 1 or None, got {max_frames!r}")
    times = [np.asarray(t, np.float64) for t in times]
    evs = [_event_row(s) for s in statuses]
    ends = [len(t) - 1 if e is None else e for t, e in zip(times, evs)]
    t0 = min(float(t[0]) for t in times)
    t_end = max(float(t[e]) for t, e in zip(times, ends))
    step = speed / fps
    n = int(math.floor((t_end - t0) / step + 1e-9)) + 1
    clock = t0 + step * np.arange(n)
    if clock[-1] < t_end - 1e-9 * step:
        clock = np.append(clock, t_end)
    extra = max(1, int(round(fps * hold))) - 1 if any(e is not None for e in evs) else 0
    if max_frames is not None:
        extra = min(extra, int(max_frames) // 5)
        m = int(max_frames) - extra
        if len(clock) > m:
            idx = [len(clock) - 1] if m == 1 else np.round(np.linspace(0, len(clock) - 1, m)).astype(int)
            clock = clock[idx]
    rows = np.stack([np.clip(np.searchsorted(t, clock + 1e-9 * step, side="right") - 1, 0, e)
                     for t, e in zip(times, ends)], axis=1)
    event_frames = [None if e is None else int(np.flatnonzero(rows[:, i] == e)[0]) for i, e in enumerate(evs)]
    if extra:
        rows = np.concatenate([rows, np.repeat(rows[-1:], extra, axis=0)])
        clock = np.concatenate([clock, np.repeat(clock[-1:], extra)])
    return rows, event_frames, clock


# --------------------------------------------------------------------------- drawing
