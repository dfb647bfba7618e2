"""The figure of a replay: ``View`` (the artists of one run on a world / image-plane pair of
axes) and ``Movie`` (the figure, its views and the frame plan; ``render(j)`` blits frame j).
matplotlib is imported inside ``Movie`` (Agg canvas, no pyplot)."""
from __future__ import annotations

import math

import numpy as np

from .obstacles import lidar
from .params import Obstacles
from .sim import STATUS_NAMES
from .replay import (DEFAULT_CELL, DEFAULT_SIZE, DPI, EVENT_CAUSES, Run, _C_EVENT, _C_FOLLOWER,
                     _C_LEADER, _C_LEFT, _C_LINE0, _C_RIGHT, _event_row, frame_plan)

def _f(x) -> float:
    return float(np.asarray(x))


class View:
    """The artists of one run on a (world, image) pair of axes; ``update(k)`` shows row k."""

    def __init__(self, fig, axw, axi, run: Run, compact: bool):
        self.run, self.compact = run, compact
        sc, rec = run.scenario, run.record
        self.rec = rec
        self.ev = _event_row(rec["status"])
        self.end = len(rec["t"]) - 1 if self.ev is None else self.ev
        self.cause = None if self.ev is None else STATUS_NAMES[int(rec["status"][self.ev])]
        rb = sc.robots
        self.r_l, self.r_f = _f(rb.r_l), _f(rb.r_f)
        centers = np.asarray(sc.obstacles.centers, np.float64).reshape(-1, 2)
        radii = np.asarray(sc.obstacles.radii, np.float64).reshape(-1)
        self.centers, self.radii = centers, radii
        L, F = rec["leader"][: self.end + 1], rec["follower"][: self.end + 1]
        self.fs = 7 if compact else 8
        self.anim = []
        self._world(fig, axw, L, F)
        self._image(axi, sc)
        # subsample long trails so each frame draws at most ~600 points
        self.trail_step = max(1, (self.end + 1) // 600)

    def _world_limits(self, fig, axw, L, F):
        """(lo, hi) [2] of the world axes: fixed over the whole replay (needed for a static
        background), widened so the limits fill the axes box at equal aspect."""
        r_l, centers, radii = self.r_l, self.centers, self.radii
        pts = np.concatenate([L[:, :2], F[:, :2]])
        lo, hi = pts.min(0) - max(r_l, self.r_f), pts.max(0) + max(r_l, self.r_f)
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
        return lo, hi

    def _add(self, a):
        """An animated artist (blitted each frame, not drawn into the background)."""
        a.set_animated(True)
        self.anim.append(a)
        return a

    def _world(self, fig, axw, L, F):
        """The world panel: obstacles, trails, Line 0, selected obstacles, robots, arrows."""
        from matplotlib.lines import Line2D
        from matplotlib.patches import Circle, Polygon

        add, fs, run, compact = self._add, self.fs, self.run, self.compact
        centers, radii = self.centers, self.radii
        lo, hi = self._world_limits(fig, axw, L, F)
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
                Circle((0, 0), 1.0, fc="0.78", ec="0.35", lw=0.8, label="obstacle O_j"),
                Circle((0, 0), 1.0, fc="0.6", ec="0.4", alpha=0.25, lw=1, label="safe circles r_l, r_f"),
            ], loc="upper left", fontsize=fs - 2, framealpha=0.7)
            self.wtext = add(axw.text(0.99, 0.01, "", transform=axw.transAxes, ha="right", va="bottom",
                                      fontsize=fs - 1, family="monospace",
                                      bbox=dict(fc="white", ec="none", alpha=0.7)))


    def _image(self, axi, sc):
        """The image-plane panel (n downward): sensor frame, FOV box (10), beta tube (14), pixel."""
        from matplotlib.lines import Line2D
        from matplotlib.patches import Rectangle

        add, fs, compact = self._add, self.fs, self.compact
        cam, bd = sc.camera, sc.boundary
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
                # the core's Line 0 geometry: the obstacle hit (r_jf) or occluding (d_j)
                li = lidar(L[0], L[1], F[0], F[1], math.cos(L[2]), math.sin(L[2]),
                           Obstacles(np.asarray(self.centers), np.asarray(self.radii)))
                j = int(np.argmin(np.asarray(li.r_jf if cause == "collision_obstacle" else li.d)))
                self.hit.center, self.hit.radius = tuple(self.centers[j]), float(self.radii[j])
                self.hit.set_visible(True)
            if cause in ("collision_obstacle", "collision_leader", "nonfinite", "control_range"):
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

    def status_at(self, k: int) -> str:
        return STATUS_NAMES[int(self.rec["status"][k])]


def _cause_label(view: View) -> str:
    t = float(view.rec["t"][view.ev])
    return f"{view.cause} at t = {t:.2f} s: {EVENT_CAUSES.get(view.cause, view.cause)}"


class Movie:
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
            v = View(fig, fig.add_subplot(gs[0, 0]), fig.add_subplot(gs[0, 1]), runs[0], compact=False)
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
                v = View(fig, axw, axi, run, compact=True)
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
