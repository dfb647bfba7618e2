"""Animated replays of a run: the world (Fig. 1) beside the image plane (10), (14).

Left panel, the world (m): both robots (safe circles of radius r_l, r_f and a heading
arrow), the obstacles, Line 0 between the robots (the paper's infinite line faintly, the
leader-follower segment dashed), the left/right obstacles selected by the controller
(record ``sel``) highlighted while their activation ``f`` > 0, and the trails.
Right panel, the image plane (px, n increasing downward): the sensor frame
[0, 2 m0] x [0, 2 n0], the FOV box (10), the desired pixel (m_d, n_d), the beta tube (14)
[m_d + beta_mL, m_d + beta_mH] x [n_d + beta_nL, n_d + beta_nH] at that instant, and the
feature point. A time readout and the status name; the frame of the first event (first
row with status != 0) is held for ``hold`` seconds and labelled with its cause.

Output by suffix: ``.gif`` is written through Pillow, one frame at a time (each frame is
quantised to its own 256-colour table and only the part that changed is stored), so
memory stays bounded and no system tool is needed; ``.mp4`` goes through matplotlib's
``FFMpegWriter`` and needs ``ffmpeg`` on the PATH. Frames are decimated to one every
``speed / fps`` seconds of simulated time and drawn by blitting onto a static background.
matplotlib is imported only inside the functions (Agg canvas, no pyplot).
"""
from __future__ import annotations

import dataclasses
import math
import os
import shutil
import sys
import time as _time
from pathlib import Path
from typing import Any

import numpy as np

from .sim import STATUS_NAMES

__all__ = ["animate", "animate_grid", "frame_texts", "frame_plan", "load_run", "Run", "EVENT_CAUSES"]

# Human-readable cause of each non-ok status (DESIGN 4).
EVENT_CAUSES = {
    "behind": "feature point behind the camera",
    "fov": "feature point left the FOV box (10)",
    "boundary": "pixel error left the boundaries (14)",
    "collision_leader": "collision with the leader (d_lf < r_l + r_f)",
    "collision_obstacle": "collision with an obstacle (r_jf < r_f)",
    "occlusion": "an obstacle occludes the leader (Line 0)",
    "nonfinite": "non-finite value",
}

REQUIRED_KEYS = ("t", "leader", "follower", "pixel", "beta", "status")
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
    if out["t"].shape[0] < 1:
        raise ValueError(f"{where}: empty trajectory")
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
    with np.load(p, allow_pickle=False) as z:
        rec = {k: z[k] for k in z.files}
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

def _f(x) -> float:
    return float(np.asarray(x))


class _View:
    """The artists of one run on a (world, image) pair of axes; ``update(k)`` shows row k."""

    def __init__(self, fig, axw, axi, run: Run, compact: bool):
        from matplotlib.lines import Line2D
        from matplotlib.patches import Circle, Polygon, Rectangle

        self.run, self.compact = run, compact
        sc, rec = run.scenario, run.record
        self.rec = rec
        self.ev = _event_row(rec["status"])
        self.end = len(rec["t"]) - 1 if self.ev is None else self.ev
        self.cause = None if self.ev is None else STATUS_NAMES[int(rec["status"][self.ev])]
        rb, cam, bd = sc.robots, sc.camera, sc.boundary
        self.r_l, self.r_f = _f(rb.r_l), _f(rb.r_f)
        centers = np.asarray(sc.obstacles.centers, np.float64).reshape(-1, 2)
        radii = np.asarray(sc.obstacles.radii, np.float64).reshape(-1)
        self.centers, self.radii = centers, radii
        L, F = rec["leader"][: self.end + 1], rec["follower"][: self.end + 1]
        fs = 7 if compact else 8
        anim = []

        def add(a):
            a.set_animated(True)
            anim.append(a)
            return a

        # ---- world: fixed limits over the whole replay (needed for a static background)
        pts = np.concatenate([L[:, :2], F[:, :2]])
        lo, hi = pts.min(0) - max(self.r_l, self.r_f), pts.max(0) + max(self.r_l, self.r_f)
        if len(radii):
            lo = np.minimum(lo, (centers - radii[:, None]).min(0))
            hi = np.maximum(hi, (centers + radii[:, None]).max(0))
        pad = 0.05 * max(hi - lo) + 0.5
        lo, hi = lo - pad, hi + pad
        # widen one range so the limits fill the axes box at equal aspect
        pos = axw.get_position()
        box = (pos.height * fig.get_figheight()) / (pos.width * fig.get_figwidth())
        mid, half = (lo + hi) / 2, (hi - lo) / 2
        if half[1] / half[0] < box:
            half[1] = half[0] * box
        else:
            half[0] = half[1] / box
        lo, hi = mid - half, mid + half
        axw.set_xlim(lo[0], hi[0])
        axw.set_ylim(lo[1], hi[1])
        axw.set_aspect("equal", adjustable="box")
        axw.tick_params(labelsize=fs - 1)
        if not compact:
            axw.set_xlabel("x (m)", fontsize=fs)
            axw.set_ylabel("y (m)", fontsize=fs)
        axw.grid(True, lw=0.3, alpha=0.5)
        for j, (c, r) in enumerate(zip(centers, radii)):
            axw.add_patch(Circle(c, r, fc="0.78", ec="0.35", lw=0.8, zorder=1))
            axw.text(c[0], c[1], str(j), ha="center", va="center", fontsize=fs - 2, color="0.2", zorder=2)
        self.span = float(max(hi - lo))
        self.tr_l = add(Line2D([], [], color=_C_LEADER, lw=0.8, alpha=0.7, zorder=2))
        self.tr_f = add(Line2D([], [], color=_C_FOLLOWER, lw=0.8, alpha=0.7, zorder=2))
        axw.add_line(self.tr_l), axw.add_line(self.tr_f)
        infinite = run.config is None or getattr(run.config, "line0", "line") == "line"
        self.line0_inf = add(Line2D([], [], color=_C_LINE0, lw=0.6, ls=":", alpha=0.45, zorder=2,
                                    visible=infinite))
        self.line0 = add(Line2D([], [], color=_C_LINE0, lw=1.2, ls="--", zorder=3))
        axw.add_line(self.line0_inf), axw.add_line(self.line0)
        self.hl = []
        for col in (_C_LEFT, _C_RIGHT):
            c = add(Circle((0, 0), 1.0, fc=col, ec=col, lw=2.0, alpha=0.5, zorder=2, visible=False))
            axw.add_patch(c)
            self.hl.append(c)
        self.hit = add(Circle((0, 0), 1.0, fc="none", ec=_C_EVENT, lw=2.5, zorder=6, visible=False))
        axw.add_patch(self.hit)
        self.safe_l = add(Circle((0, 0), self.r_l, fc=_C_LEADER, ec=_C_LEADER, alpha=0.25, lw=1, zorder=4))
        self.safe_f = add(Circle((0, 0), self.r_f, fc=_C_FOLLOWER, ec=_C_FOLLOWER, alpha=0.25, lw=1, zorder=4))
        axw.add_patch(self.safe_l), axw.add_patch(self.safe_f)
        # heading arrows: a shaft and a triangular head (much cheaper to blit than FancyArrowPatch)
        self.arrow_len = max(1.6 * max(self.r_l, self.r_f), 0.04 * self.span)
        self.arrows = []
        for col in (_C_LEADER, _C_FOLLOWER):
            shaft = add(Line2D([], [], color=col, lw=1.4, zorder=5, solid_capstyle="butt"))
            head = add(Polygon(np.zeros((3, 2)), closed=True, fc=col, ec=col, lw=0.5, zorder=5))
            axw.add_line(shaft), axw.add_patch(head)
            self.arrows.append((shaft, head))
        self.wtext = None
        if not compact:
            axw.legend(handles=[
                Line2D([], [], color=_C_LEADER, marker="o", lw=1, label="leader R_l"),
                Line2D([], [], color=_C_FOLLOWER, marker="o", lw=1, label="follower R_f"),
                Line2D([], [], color=_C_LINE0, ls="--", label="Line 0"),
                Line2D([], [], color=_C_LEFT, marker="o", ls="", alpha=0.6, label="left O1 (f1>0)"),
                Line2D([], [], color=_C_RIGHT, marker="o", ls="", alpha=0.6, label="right O2 (f2>0)"),
            ], loc="upper left", fontsize=fs - 2, framealpha=0.7)
            self.wtext = add(axw.text(0.99, 0.01, "", transform=axw.transAxes, ha="right", va="bottom",
                                      fontsize=fs - 1, family="monospace",
                                      bbox=dict(fc="white", ec="none", alpha=0.7)))

        # ---- image plane, n downward (image convention)
        W, H = 2 * _f(cam.m0), 2 * _f(cam.n0)
        self.m_d, self.n_d = _f(bd.m_d), _f(bd.n_d)
        axi.set_xlim(0, W)
        axi.set_ylim(H, 0)
        axi.set_aspect("equal", adjustable="box")
        axi.tick_params(labelsize=fs - 1)
        if not compact:
            axi.set_xlabel("m (px)", fontsize=fs)
            axi.set_ylabel("n (px)", fontsize=fs)
        axi.add_patch(Rectangle((0, 0), W, H, fc="0.96", ec="k", lw=1.0, zorder=0))
        m_min, m_max, n_min, n_max = (_f(bd.m_min), _f(bd.m_max), _f(bd.n_min), _f(bd.n_max))
        axi.add_patch(Rectangle((m_min, n_min), m_max - m_min, n_max - n_min, fc="none", ec="0.25",
                                lw=1.0, ls="--", zorder=1, label="FOV box (10)"))
        self.tube = add(Rectangle((0, 0), 1, 1, fc=(0.12, 0.47, 0.71, 0.18), ec=_C_LEADER, lw=1.2, zorder=2,
                                  label="beta tube (14)"))
        axi.add_patch(self.tube)
        axi.plot([self.m_d], [self.n_d], marker="+", ms=10 if not compact else 7, mew=1.5, color="k",
                 ls="", zorder=3, label="desired (m_d, n_d)")
        self.tr_p = add(Line2D([], [], color=_C_FOLLOWER, lw=0.6, alpha=0.6, zorder=3))
        self.pix = add(Line2D([], [], color=_C_FOLLOWER, marker="o", ms=6 if not compact else 4,
                              mec="k", mew=0.6, ls="", zorder=4, label="feature (m, n)"))
        axi.add_line(self.tr_p), axi.add_line(self.pix)
        self.itext = None
        if not compact:
            axi.legend(loc="lower left", fontsize=fs - 2, framealpha=0.7)
            self.itext = add(axi.text(0.99, 0.01, "", transform=axi.transAxes, ha="right", va="bottom",
                                      fontsize=fs - 1, family="monospace",
                                      bbox=dict(fc="white", ec="none", alpha=0.7)))
        # subsample long trails so each frame draws at most ~600 points
        self.trail_step = max(1, (self.end + 1) // 600)
        self.anim = anim

    def _trail(self, a, k):
        s = self.trail_step
        return np.concatenate([a[: k + 1: s], a[k: k + 1]])

    def update(self, k: int) -> None:
        rec = self.rec
        L, F = rec["leader"][k], rec["follower"][k]
        at_event = self.ev is not None and k >= self.ev
        tl, tf = self._trail(rec["leader"], k), self._trail(rec["follower"], k)
        self.tr_l.set_data(tl[:, 0], tl[:, 1])
        self.tr_f.set_data(tf[:, 0], tf[:, 1])
        self.safe_l.center, self.safe_f.center = (L[0], L[1]), (F[0], F[1])
        a = self.arrow_len
        for (shaft, head), P in zip(self.arrows, (L, F)):
            c, s_ = math.cos(P[2]), math.sin(P[2])
            tip = np.array([P[0] + a * c, P[1] + a * s_])
            u, n_ = np.array([c, s_]), np.array([-s_, c])
            base = tip - 0.35 * a * u
            shaft.set_data([P[0], base[0]], [P[1], base[1]])
            head.set_xy(np.array([tip, base + 0.18 * a * n_, base - 0.18 * a * n_]))
        self.line0.set_data([F[0], L[0]], [F[1], L[1]])
        d = np.array([L[0] - F[0], L[1] - F[1]])
        nd = float(np.hypot(*d))
        if nd > 0:
            u = d / nd * 4 * self.span
            self.line0_inf.set_data([F[0] - u[0], L[0] + u[0]], [F[1] - u[1], L[1] + u[1]])
        # From the event on, the record's controller outputs are those of the frozen state
        # (zeros); show the last ones computed from the scenario's own state instead.
        kc = k if self.ev is None or k < self.ev or self.ev == 0 else self.ev - 1
        f = rec["f"][kc] if "f" in rec else np.zeros(2)
        sel = rec["sel"][kc] if "sel" in rec else -np.ones(2, int)
        for side, c in enumerate(self.hl):
            j = int(sel[side])
            on = 0 <= j < len(self.radii) and float(f[side]) > 0
            c.set_visible(on)
            if on:
                c.center, c.radius = tuple(self.centers[j]), float(self.radii[j])
                c.set_alpha(0.25 + 0.6 * min(1.0, float(f[side])))
        # event cue: the obstacle / robot / pixel involved, in red
        self.hit.set_visible(False)
        self.safe_f.set_edgecolor(_C_FOLLOWER), self.safe_f.set_linewidth(1)
        self.safe_l.set_edgecolor(_C_LEADER), self.safe_l.set_linewidth(1)
        self.pix.set_markerfacecolor(_C_FOLLOWER), self.pix.set_markersize(4 if self.compact else 6)
        self.line0.set_linewidth(1.2)
        if at_event:
            cause = self.cause
            if cause in ("collision_obstacle", "occlusion") and len(self.radii):
                if cause == "collision_obstacle":
                    j = int(np.argmin(np.hypot(*(self.centers - F[:2]).T) - self.radii))
                else:
                    j = int(np.argmin(self._line_dist(L, F)))
                self.hit.center, self.hit.radius = tuple(self.centers[j]), float(self.radii[j])
                self.hit.set_visible(True)
            if cause in ("collision_obstacle", "collision_leader", "nonfinite"):
                self.safe_f.set_edgecolor(_C_EVENT), self.safe_f.set_linewidth(2.5)
            if cause == "collision_leader":
                self.safe_l.set_edgecolor(_C_EVENT), self.safe_l.set_linewidth(2.5)
            if cause == "occlusion":
                self.line0.set_linewidth(2.5)
            if cause in ("behind", "fov", "boundary"):
                self.pix.set_markerfacecolor(_C_EVENT), self.pix.set_markersize(6 if self.compact else 9)
        # image plane
        b = rec["beta"][k]
        self.tube.set_xy((self.m_d + b[0], self.n_d + b[2]))
        self.tube.set_width(b[1] - b[0])
        self.tube.set_height(b[3] - b[2])
        p = rec["pixel"][k]
        tp = self._trail(rec["pixel"], k)
        self.tr_p.set_data(tp[:, 0], tp[:, 1])
        self.pix.set_data([p[0]], [p[1]])
        if self.wtext is not None:
            # few glyphs: text is what costs most per blitted frame
            sel_s = ["-" if int(s) < 0 else str(int(s)) for s in sel]
            self.wtext.set_text(f"f1 {float(f[0]):.2f} ({sel_s[0]})  f2 {float(f[1]):.2f} ({sel_s[1]})")
        if self.itext is not None:
            e = rec["error"][k] if "error" in rec else (p[0] - self.m_d, p[1] - self.n_d)
            self.itext.set_text(f"e ({float(e[0]):+.1f}, {float(e[1]):+.1f}) px")

    def _line_dist(self, L, F):
        d = np.array([L[0] - F[0], L[1] - F[1]])
        n = np.hypot(*d) or 1.0
        rel = self.centers - F[:2]
        return np.abs(d[0] * rel[:, 1] - d[1] * rel[:, 0]) / n - self.radii

    def status_at(self, k: int) -> str:
        return STATUS_NAMES[int(self.rec["status"][k])]


def _cause_label(view: _View) -> str:
    t = float(view.rec["t"][view.ev])
    return f"{view.cause} at t = {t:.2f} s: {EVENT_CAUSES.get(view.cause, view.cause)}"


class _Movie:
    """A figure, its views and the frame plan; ``render(j)`` blits frame j onto the canvas."""

    def __init__(self, runs: list[Run], fps, speed, max_frames, size, ncols=None, hold=1.0, grid=False):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        self.runs, self.grid = runs, grid
        self.rows, self.event_frames, self.clock = frame_plan(
            [r.record["t"] for r in runs], [r.record["status"] for r in runs], fps, speed, max_frames, hold)
        n = len(runs)
        ncols = max(1, min(n, int(ncols) if ncols else math.ceil(math.sqrt(n)))) if grid else 1
        nrows = math.ceil(n / ncols)
        if size is None:
            size = DEFAULT_SIZE if not grid else (DEFAULT_CELL[0] * ncols, DEFAULT_CELL[1] * nrows + 30)
        w, h = (int(v) for v in size)
        if w < 64 or h < 64:
            raise ValueError(f"size must be at least 64 x 64 px, got {size!r}")
        self.size = (w, h)
        # the layout is made for the default size at DPI; other sizes scale the dpi so
        # fonts, lines and markers keep their proportions (+1e-3 px: sizes are truncated)
        ref = DEFAULT_SIZE if not grid else (DEFAULT_CELL[0] * ncols, DEFAULT_CELL[1] * nrows + 30)
        dpi = DPI * min(3.0, max(0.4, min(w / ref[0], h / ref[1])))
        fig = Figure(figsize=((w + 1e-3) / dpi, (h + 1e-3) / dpi), dpi=dpi)
        FigureCanvasAgg(fig)
        self.fig = fig
        self.views, self.anim = [], []
        self.speed = speed
        if not grid:
            gs = fig.add_gridspec(1, 2, width_ratios=[1.15, 1], left=0.06, right=0.985, bottom=0.12,
                                  top=0.86, wspace=0.18)
            v = _View(fig, fig.add_subplot(gs[0, 0]), fig.add_subplot(gs[0, 1]), runs[0], compact=False)
            self.views.append(v)
            fig.text(0.01, 0.975, runs[0].title, ha="left", va="top", fontsize=11, weight="bold")
            fig.text(0.56, 0.975, f"x{speed:g}", ha="left", va="top", fontsize=9, color="0.4")
            self.t_text = fig.text(0.40, 0.975, "", ha="left", va="top", fontsize=11, animated=True)
            # status and event label change at most once: drawn into the background (redrawn
            # when they change) instead of being blitted every frame
            self.s_text = fig.text(0.985, 0.975, "", ha="right", va="top", fontsize=11, weight="bold")
            self.e_text = fig.text(0.5, 0.915, "", ha="center", va="top", fontsize=10, weight="bold",
                                   color=_C_EVENT)
            self.cell_texts = []
            self.anim += [self.t_text]
        else:
            px = dpi / DPI          # margins in px of the reference layout
            top = 1 - 30 * px / h
            gs = fig.add_gridspec(nrows, ncols, left=28 * px / w, right=1 - 6 * px / w, bottom=18 * px / h,
                                  top=top, hspace=0.3, wspace=0.12)
            self.t_text = fig.text(0.5, 1 - 4 * px / h, "", ha="center", va="top", fontsize=10, animated=True)
            self.s_text = self.e_text = None
            self.cell_texts = []
            self.anim.append(self.t_text)
            for i, run in enumerate(runs):
                sub = gs[i // ncols, i % ncols].subgridspec(1, 2, width_ratios=[1.15, 1], wspace=0.2)
                axw, axi = fig.add_subplot(sub[0, 0]), fig.add_subplot(sub[0, 1])
                v = _View(fig, axw, axi, run, compact=True)
                self.views.append(v)
                ct = axw.text(0.0, 1.02, "", transform=axw.transAxes, ha="left", va="bottom", fontsize=7,
                              weight="bold", clip_on=False)
                self.cell_texts.append(ct)
        for v in self.views:
            self.anim = v.anim + self.anim
        self._bg = None
        self._dirty = True

    def _set(self, text, s: str, color=None) -> None:
        """Set a background text; mark the background stale if it changed."""
        if text.get_text() != s or (color is not None and text.get_color() != color):
            text.set_text(s)
            if color is not None:
                text.set_color(color)
            self._dirty = True

    @property
    def n_frames(self) -> int:
        return len(self.rows)

    def background(self):
        """Draw the static artists once (animated ones are skipped) and keep the pixels."""
        self.fig.canvas.draw()
        self._bg = self.fig.canvas.copy_from_bbox(self.fig.bbox)
        self._dirty = False

    def update(self, j: int) -> None:
        rows = self.rows[j]
        for v, k in zip(self.views, rows):
            v.update(int(k))
        if not self.grid:
            v, k = self.views[0], int(rows[0])
            self.t_text.set_text(f"t = {float(v.rec['t'][k]):.2f} s")
            st = v.status_at(k)
            self._set(self.s_text, f"status: {st}", "#2a7d2a" if st == "ok" else _C_EVENT)
            self._set(self.e_text, _cause_label(v) if v.ev is not None and k >= v.ev else "")
        else:
            self.t_text.set_text(f"t = {float(self.clock[j]):.2f} s   (x{self.speed:g})")
            for v, k, ct in zip(self.views, rows, self.cell_texts):
                k = int(k)
                st = v.status_at(k)
                if v.ev is not None and k >= v.ev:
                    self._set(ct, f"{v.run.title}: {st} at t = {float(v.rec['t'][v.ev]):.2f} s", _C_EVENT)
                else:
                    self._set(ct, f"{v.run.title}: {st}", "k")

    def render(self, j: int) -> None:
        self.update(j)
        if self._bg is None or self._dirty:
            self.background()
        canvas = self.fig.canvas
        canvas.restore_region(self._bg)
        for a in self.anim:
            if a.get_visible():
                self.fig.draw_artist(a)

    def texts(self) -> list[str]:
        from matplotlib.text import Text
        return [t.get_text() for t in self.fig.findobj(Text) if t.get_visible() and t.get_text()]


# --------------------------------------------------------------------------- writers

def _gif_writer_cls():
    from matplotlib.animation import AbstractMovieWriter

    class _GifStream(AbstractMovieWriter):
        """Streams an animated GIF through Pillow, one frame at a time.

        matplotlib's PillowWriter keeps every frame in memory until ``finish`` (2000
        frames of 960 x 400 RGB are 2.3 GB); this writer writes each grabbed frame at
        once: the rectangle that changed since the previous frame, quantised to its own
        colour table, with the unchanged pixels in it transparent (disposal 1: leave the
        previous frame in place). It grabs the canvas as drawn (by blitting), without
        redrawing the figure.
        """

        def setup(self, fig, outfile, dpi=None):
            super().setup(fig, outfile, dpi=dpi)
            w, h = fig.canvas.get_width_height()
            self._size = (w, h)
            self._fh = open(outfile, "wb")
            # GIF89a header, logical screen without global colour table, loop forever.
            self._fh.write(b"GIF89a" + _u16(w) + _u16(h) + b"\x00\x00\x00")
            self._fh.write(b"!\xff\x0bNETSCAPE2.0\x03\x01" + _u16(0) + b"\x00")
            self._prev = None
            self._n = 0

        def grab_frame(self, **savefig_kwargs):
            from PIL import GifImagePlugin, Image
            buf = np.asarray(self.fig.canvas.buffer_rgba())
            if (buf.shape[1], buf.shape[0]) != self._size:
                raise RuntimeError(f"frame size changed from {self._size} to {buf.shape[1::-1]}")
            # one uint32 per pixel (bytes R, G, B, A): compares and packs colours in one op
            cur = np.ascontiguousarray(buf).view("<u4")[..., 0] & 0xFFFFFF   # a copy: the canvas is reused
            changed = np.ones(cur.shape, bool) if self._prev is None else cur != self._prev
            self._prev = cur
            rows, cols = np.flatnonzero(changed.any(1)), np.flatnonzero(changed.any(0))
            if rows.size:
                y0, y1, x0, x1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
            else:
                y0, y1, x0, x1 = 0, 1, 0, 1
            # Only the changed pixels are coded; the others get a transparent index (disposal
            # 1 leaves the previous frame under them): long runs that LZW stores almost free.
            box = changed[y0:y1, x0:x1]
            uniq, inv, counts = np.unique(cur[y0:y1, x0:x1][box], return_inverse=True, return_counts=True)
            rgb = np.stack([uniq & 255, (uniq >> 8) & 255, (uniq >> 16) & 255], 1).astype(np.int32)
            if len(uniq) <= 255:          # exact colours (the usual case for plots)
                colors, codes = rgb, inv.ravel()
            else:                         # the 255 most frequent colours, exact; the rest to the nearest
                top = np.argsort(-counts, kind="stable")[:255]
                colors = rgb[top]
                a, c = rgb.astype(np.float32), colors.astype(np.float32)
                lut = np.argmin((c * c).sum(1)[None, :] - 2.0 * (a @ c.T), axis=1)   # nearest, |a|^2 dropped
                codes = lut[inv.ravel()]
            ncol = len(colors)
            clear = ncol
            table = 2 ** max(1, math.ceil(math.log2(ncol + 1)))
            pal = colors.ravel().tolist() + [0] * (3 * (table - ncol))
            idx = np.full(box.shape, clear, np.uint8)
            idx[box] = codes
            part = Image.frombytes("P", (int(x1 - x0), int(y1 - y0)), idx.tobytes())
            part.putpalette(pal)
            # GIF delays are whole 1/100 s: spread the rounding so the mean rate is fps.
            cs = round(100 * (self._n + 1) / self.fps) - round(100 * self._n / self.fps)
            self._n += 1
            for chunk in GifImagePlugin.getdata(part, offset=(int(x0), int(y0)), duration=10 * max(cs, 1),
                                                disposal=1, transparency=clear, include_color_table=True):
                self._fh.write(chunk)

        def finish(self):
            if getattr(self, "_fh", None) is not None:
                self._fh.write(b";")
                self._fh.close()
                self._fh = None
                self._prev = None

    return _GifStream


def _u16(v: int) -> bytes:
    return int(v).to_bytes(2, "little")


def _ffmpeg_writer_cls():
    from matplotlib.animation import FFMpegWriter

    class _FFMpegStream(FFMpegWriter):
        """matplotlib's FFMpegWriter fed the blitted canvas (no full redraw per frame)."""

        def grab_frame(self, **savefig_kwargs):
            self._proc.stdin.write(bytes(self.fig.canvas.buffer_rgba()))

    return _FFMpegStream


def _check_out(out) -> Path:
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in SUFFIXES:
        raise ValueError(f"--out must end in .gif or .mp4, got {str(out)!r}")
    if suffix == ".mp4":
        import matplotlib
        exe = matplotlib.rcParams["animation.ffmpeg_path"]
        if shutil.which(exe) is None:
            raise RuntimeError(f"writing {out.name} needs ffmpeg, which was not found on the PATH "
                               f"(animation.ffmpeg_path = {exe!r}); install ffmpeg or write a .gif instead "
                               "(GIFs need no system tool)")
    return out


def _write(movie: _Movie, out: Path, fps, progress: bool) -> int:
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".gif":
        if fps > 50:
            raise ValueError(f"GIF delays are whole 1/100 s and viewers slow down frames shorter than "
                             f"0.02 s: use fps <= 50 for a GIF (got {fps}); raise speed instead")
        writer = _gif_writer_cls()(fps=fps)
    else:
        writer = _ffmpeg_writer_cls()(fps=fps)
    tmp = out.with_name(out.stem + ".partial" + out.suffix)
    n = movie.n_frames
    t0 = _time.perf_counter()
    try:
        with writer.saving(movie.fig, str(tmp), movie.fig.dpi):
            # the background is drawn by the first render, after setup (the mp4 writer may
            # round the figure size to even pixels)
            for j in range(n):
                movie.render(j)
                writer.grab_frame()
                if progress and (j % 50 == 0 or j == n - 1):
                    el = _time.perf_counter() - t0
                    print(f"\r{out.name}: frame {j + 1}/{n} ({el:.1f} s)", end="", file=sys.stderr, flush=True)
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    if progress:
        print(file=sys.stderr)
    return n


# --------------------------------------------------------------------------- public API

def animate(source, out, fps: float = 20, speed: float = 1.0, max_frames: int | None = None,
            progress: bool = False, *, size: tuple[int, int] | None = None, hold: float = 1.0,
            title: str | None = None) -> dict:
    """Write an animated replay of one run (world | image plane) to a .gif or .mp4.

    Args:
      source: a trajectory.npz (scenario.toml beside it), a scenario name or .toml path
        (simulated first), or (Scenario, SimConfig or None, record): see ``load_run``.
      out: output path; .gif (Pillow, no system tool) or .mp4 (needs ffmpeg).
      fps: video frames per second; speed: simulated seconds per video second, so one frame
        every speed / fps s of the run; max_frames: cap on the number of frames (the run is
        then sampled evenly); progress: print frame counts to stderr.
      size: (width, height) of the video in px (default 960 x 400); hold: seconds the event
        frame is shown; title: label (default the scenario's name).
    Returns:
      {"frames": frames written, "path": str(out), "event_frame": index of the first frame at
      the event or None, "event": status name or None, "event_time": s or None,
      "size": (width, height) px, "seconds": render time}.
    """
    out = _check_out(out)
    run = load_run(source, title)
    movie = _Movie([run], fps, speed, max_frames, size, hold=hold)
    t0 = _time.perf_counter()
    n = _write(movie, out, fps, progress)
    v = movie.views[0]
    return {"frames": n, "path": str(out), "event_frame": movie.event_frames[0], "event": v.cause,
            "event_time": None if v.ev is None else float(v.rec["t"][v.ev]),
            "size": tuple(movie.fig.canvas.get_width_height()), "seconds": _time.perf_counter() - t0}


def _grid_runs(sources, titles) -> list[Run]:
    sources = list(sources)
    if not sources:
        raise ValueError("animate_grid needs at least one source")
    if titles is not None and len(titles) != len(sources):
        raise ValueError(f"got {len(titles)} titles for {len(sources)} sources")
    runs = []
    for i, s in enumerate(sources):
        r = load_run(s, None if titles is None else titles[i])
        if titles is None:
            r = dataclasses.replace(r, title=f"#{i} {r.title}")
        runs.append(r)
    return runs


def animate_grid(sources, out, fps: float = 20, speed: float = 1.0, ncols: int | None = None,
                 max_frames: int | None = None, progress: bool = False, *,
                 size: tuple[int, int] | None = None, hold: float = 1.0, titles=None) -> dict:
    """Small multiples: several runs (e.g. a sweep's failures) replayed side by side on one clock.

    Each cell shows a run's world and image plane and its status; a run freezes at its first
    event, labelled in red, while the others go on; the last frame is held ``hold`` s if any
    run failed.

    Args:
      sources: list of sources as for ``animate`` (paths, names, tuples or Runs).
      ncols: cells per row (default ceil(sqrt(n))); size: (width, height) px (default
        560 x 240 per cell plus a 30 px header); titles: one label per source (default
        "#i name").
    Returns:
      {"frames", "path", "event_frames": per run first frame at its event or None,
       "events": per run status name or None, "size", "seconds"}.
    """
    out = _check_out(out)
    runs = _grid_runs(sources, titles)
    movie = _Movie(runs, fps, speed, max_frames, size, ncols=ncols, hold=hold, grid=True)
    t0 = _time.perf_counter()
    n = _write(movie, out, fps, progress)
    return {"frames": n, "path": str(out), "event_frames": list(movie.event_frames),
            "events": [v.cause for v in movie.views], "size": tuple(movie.fig.canvas.get_width_height()),
            "seconds": _time.perf_counter() - t0}


def frame_texts(source, frame="event", fps: float = 20, speed: float = 1.0, max_frames: int | None = None,
                *, size: tuple[int, int] | None = None, hold: float = 1.0, grid: bool = False,
                ncols: int | None = None, titles=None) -> list[str]:
    """Draw one frame of the replay ``animate`` (or ``animate_grid`` with grid=True) would write
    with the same options, and return the strings of the visible Text artists of the figure
    (readouts, status, event label, titles, tick labels), for tests and debugging.

    Args:
      source: as for ``animate`` (or a list of sources with grid=True); titles: the title
        (or, with grid=True, the list of titles) as for ``animate``/``animate_grid``.
      frame: frame index (negative counts from the end), or "event" for the first frame
        at the (first) event; ValueError if there is none.
    """
    runs = _grid_runs(source, titles) if grid else [load_run(source, titles)]
    movie = _Movie(runs, fps, speed, max_frames, size, ncols=ncols, hold=hold, grid=grid)
    if frame == "event":
        evs = [e for e in movie.event_frames if e is not None]
        if not evs:
            raise ValueError("the run has no event (status stays ok)")
        frame = min(evs)
    j = int(frame)
    if not -movie.n_frames <= j < movie.n_frames:
        raise IndexError(f"frame {j} out of range for {movie.n_frames} frames")
    movie.render(j % movie.n_frames)
    return movie.texts()
