"""Paper-style figures (matplotlib is imported lazily, Agg backend).

- ``phase_plane``: Figs. 4, 7a, 9a: both trajectories, obstacles, safe circles at marked times.
- ``errors``: Figs. 5, 7c-d, 9b-c: e_m and e_n with their beta boundaries and centre line.
- ``velocities``: Figs. 6b, 7b, 11: v_f and omega_f.
- ``estimates``: Fig. 6a: h_hat against h and vartheta_hat against v_l / h.

Every figure of the package (``ftibvs``, ``ftibvs-sweep``, ``ftibvs-tune``, ``ftibvs-falsify``)
is written by ``save_figure`` in the format and resolution that ``add_figure_args`` adds to a
command line (``--format png|pdf|svg``, ``--dpi N``) and ``use_figure_args`` makes the
process-wide default (``figure_options`` sets it in a ``with`` block from Python).
"""
from __future__ import annotations

import argparse
import contextlib
from pathlib import Path

import numpy as np

FORMATS = ("png", "pdf", "svg")
DEFAULT_DPI = 110
DPI_RANGE = (20, 2400)             # dots per inch accepted by --dpi
_OPTIONS = {"format": "png", "dpi": None}   # process-wide: set by use_figure_args / figure_options


def plain(text) -> str:
    """User text (a scenario, sweep or config name, a gain-set label) as plain text in a
    title or label: every ``$`` escaped, so that matplotlib does not read "$x" as mathtext
    (an unbalanced ``$`` made every figure fail with a mathtext parse error)."""
    return str(text).replace("$", r"\$")


def pyplot():
    """matplotlib.pyplot on the Agg backend (imported on first use, never at package import)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


_plt = pyplot   # the name ftibvs_jax.cli uses


def _np(x):
    return np.asarray(x, np.float64)


# --------------------------------------------------------------------------- output options

def check_figure_options(fmt=None, dpi=None):
    """Validated (format, dpi): ``fmt`` one of ``FORMATS`` (or None), ``dpi`` a number in
    ``DPI_RANGE`` (or None); anything else is a ValueError naming the option and the range."""
    if fmt is not None and fmt not in FORMATS:
        raise ValueError(f"figure format {fmt!r}: must be one of {', '.join(FORMATS)}")
    if dpi is not None:
        try:
            ok = DPI_RANGE[0] <= float(dpi) <= DPI_RANGE[1]
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise ValueError(f"figure dpi {dpi!r}: must be a number in [{DPI_RANGE[0]}, {DPI_RANGE[1]}] "
                             f"(dots per inch; the default is {DEFAULT_DPI})")
        dpi = float(dpi)
    return fmt, dpi


def _dpi_arg(s: str) -> float:
    try:
        return check_figure_options(None, s)[1]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).replace("figure dpi ", "")) from None


def add_figure_args(parser) -> None:
    """Add ``--format png|pdf|svg`` and ``--dpi N`` to an argparse parser (a bad value is an
    argparse error naming the allowed values); apply them with ``use_figure_args(args)``."""
    g = parser.add_argument_group("figures")
    g.add_argument("--format", dest="fig_format", choices=FORMATS, default="png",
                   help="file format of every figure (default png; pdf and svg are vector graphics)")
    g.add_argument("--dpi", dest="fig_dpi", type=_dpi_arg, default=None, metavar="N",
                   help=f"figure resolution, dots per inch, in [{DPI_RANGE[0]}, {DPI_RANGE[1]}] "
                        f"(default: each figure's own, {DEFAULT_DPI} for most)")


def use_figure_args(args) -> None:
    """Make the parsed ``--format`` / ``--dpi`` of ``add_figure_args`` the process-wide default
    of ``save_figure`` (missing attributes reset to png and each figure's own dpi)."""
    fmt, dpi = check_figure_options(getattr(args, "fig_format", None) or "png", getattr(args, "fig_dpi", None))
    _OPTIONS.update(format=fmt, dpi=dpi)


@contextlib.contextmanager
def figure_options(fmt: str | None = None, dpi: float | None = None):
    """``with figure_options("pdf", 300): ...``: the figures written inside the block use this
    format / dpi (None keeps the current one); restored on exit."""
    fmt, dpi = check_figure_options(fmt, dpi)
    old = dict(_OPTIONS)
    _OPTIONS.update(format=fmt or old["format"], dpi=old["dpi"] if dpi is None else dpi)
    try:
        yield
    finally:
        _OPTIONS.clear()
        _OPTIONS.update(old)


def figure_path(path, fmt: str | None = None) -> Path:
    """``path`` with the suffix of ``fmt`` (default: the current figure format)."""
    return Path(path).with_suffix("." + (check_figure_options(fmt)[0] or _OPTIONS["format"]))


def save_figure(fig, path, dpi: float | None = None, fmt: str | None = None) -> str:
    """Write ``fig`` to ``path`` (its suffix replaced by the format's) and close it; returns the path.

    Args:
      fig: a matplotlib Figure.
      path: the file path; ``figures.png`` becomes ``figures.pdf`` when the format is pdf.
      dpi: this figure's own resolution (dots per inch), used unless ``--dpi`` /
        ``figure_options`` set one; default ``DEFAULT_DPI``.
      fmt: "png", "pdf" or "svg"; default the current option (``--format``, png).
    The bounding box is tight, so legends placed outside the axes are kept in the file.
    """
    fmt, dpi = check_figure_options(fmt, dpi)
    fmt = fmt or _OPTIONS["format"]
    dpi = _OPTIONS["dpi"] or dpi or DEFAULT_DPI
    p = figure_path(path, fmt)
    if fig.get_layout_engine() is None:   # a constrained-layout figure lays itself out
        fig.tight_layout()
    fig.savefig(p, dpi=dpi, format=fmt, bbox_inches="tight", pad_inches=0.05)
    pyplot().close(fig)
    return str(p)


# --------------------------------------------------------------------------- legends

def _labels(ax) -> set:
    return set(ax.get_legend_handles_labels()[1])


OBSTACLE_LABEL = "obstacle $O_j$"
SAFE_LABEL = "safe circle ($r_l$, $r_f$)"


def draw_obstacles(ax, sc, color="0.3", alpha=0.6, label=OBSTACLE_LABEL, numbers=True):
    """The obstacles O_j of ``sc`` (centres [J, 2] m, radii [J] m) as filled discs, numbered j
    (the index in the scenario file) unless ``numbers`` is False; the first one carries the
    legend ``label``. Nothing is drawn when ``ax`` has that label already (several runs of one
    scenario on one axes)."""
    plt = pyplot()
    if label in _labels(ax):            # drawn by an earlier run on these axes
        return
    lab = label
    for j, (c, r) in enumerate(zip(_np(sc.obstacles.centers).reshape(-1, 2), _np(sc.obstacles.radii).ravel())):
        ax.add_patch(plt.Circle(c, r, color=color, alpha=alpha, label=lab))
        if numbers:
            ax.text(c[0], c[1], str(j), ha="center", va="center", fontsize=6, color="w")
        lab = None


def legend_outside(ax, handles=None, labels=None, fontsize=8, **kw):
    """A legend to the right of ``ax``, outside the axes (never on the curves); the saved
    file keeps it (``save_figure`` writes a tight bounding box)."""
    if handles is None:
        handles, labels = ax.get_legend_handles_labels()
        seen = {}
        for h, lab in zip(handles, labels):   # one entry per label (e.g. an event marker drawn per run)
            seen.setdefault(lab, h)
        handles, labels = list(seen.values()), list(seen)
    return ax.legend(handles, labels, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0,
                     fontsize=fontsize, **kw)


def _legend(ax, where, fontsize=8):
    if where == "outside":
        return legend_outside(ax, fontsize=fontsize)
    if where:
        return ax.legend(fontsize=fontsize, loc=where if isinstance(where, str) else "best")
    return None


# --------------------------------------------------------------------------- the paper's figures

def phase_plane(rec: dict, sc, marks=(), ax=None, label="FTIBVSC", color="tab:blue", show_leader=True,
                legend="best", ls="-"):
    """Trajectories in the plane (m), obstacles, and both safe circles at the ``marks`` times (s).

    Args:
      rec: a record ({"t" [T] s, "leader", "follower" [T, 3] (x m, y m, theta rad)}).
      sc: the Scenario (obstacles, robot radii r_l, r_f).
      marks: times (s) at which both safe circles and headings are drawn.
      ax: axes to draw on (several runs on one axes: obstacles are labelled once).
      legend: "best" (or another matplotlib loc), "outside" (right of the axes) or None.
    The legend has the trajectories, "obstacle O_j" and "safe circle (r_l, r_f)" entries.
    """
    plt = pyplot()
    if ax is None:
        _, ax = plt.subplots(figsize=(6.4, 5.2))
    L, F, t = _np(rec["leader"]), _np(rec["follower"]), _np(rec["t"])
    if show_leader:
        ax.plot(L[:, 0], L[:, 1], "r-", lw=1.5, label="leader $R_l$")
    ax.plot(F[:, 0], F[:, 1], ls=ls, color=color, lw=1.5, label=f"follower $R_f$ ({plain(label)})")
    draw_obstacles(ax, sc)
    rl, rf = float(sc.robots.r_l), float(sc.robots.r_f)
    safe = None if SAFE_LABEL in _labels(ax) else SAFE_LABEL
    for tm in marks:
        k = int(np.argmin(np.abs(t - tm)))
        if abs(t[k] - tm) > (t[1] - t[0] if len(t) > 1 else 1.0):
            continue
        for P, r, col in ((L[k], rl, "red"), (F[k], rf, color)):
            if col == "red" and not show_leader:
                continue
            ax.add_patch(plt.Circle(P[:2], r, fill=False, color="orange", lw=1.0, label=safe))
            safe = None
            ax.annotate("", xy=(P[0] + 0.8 * r * np.cos(P[2]), P[1] + 0.8 * r * np.sin(P[2])), xytext=P[:2],
                        arrowprops=dict(arrowstyle="->", color=col))
        # the time label beside the leader's circle, off its path, on the side away from the
        # follower (the left of the heading when the follower is straight behind)
        n = np.array([-np.sin(L[k, 2]), np.cos(L[k, 2])])
        lat = float(np.dot(F[k, :2] - L[k, :2], n))
        u = (-1.0 if lat > 0.2 * rl else 1.0) * n
        ax.annotate(f"{tm:g} s", L[k, :2] + rl * u, xytext=3 * u, textcoords="offset points", fontsize=7,
                    ha="left" if u[0] > 0.4 else "right" if u[0] < -0.4 else "center",
                    va="bottom" if u[1] > 0.4 else "top" if u[1] < -0.4 else "center")
    ax.set_aspect("equal", "datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    _legend(ax, legend)
    ax.grid(alpha=0.3)
    return ax


def errors(rec: dict, axes=None, label="FTIBVSC", color="tab:blue", bounds=True, legend="outside", ls="-"):
    """e_m, e_n (px) with beta_sL, beta_sH and the centre line (beta_sL + beta_sH)/2.

    ``legend``: a matplotlib loc for one legend per axes, "outside" for one legend right of
    the top axes (the curves then carry ``label`` alone: the same entries serve both axes), or None.
    """
    plt = pyplot()
    if axes is None:   # wider with the legend outside, so the axes keep the paper's proportions
        _, axes = plt.subplots(2, 1, figsize=(8.2 if legend == "outside" else 6.4, 5.2), sharex=True)
    t, e, b = _np(rec["t"]), _np(rec["error"]), _np(rec["beta"])
    shared = legend == "outside"
    for i, (ax, s) in enumerate(zip(axes, "mn")):
        ax.plot(t, e[:, i], ls=ls, color=color, lw=1.3, label=plain(label) if shared else f"$e_{s}$ ({plain(label)})")
        if bounds:
            ax.plot(t, b[:, 2 * i], "k--", lw=0.9,
                    label=r"boundaries $\beta_{sL}$, $\beta_{sH}$ ($s$ = m, n)" if shared else rf"$\beta_{{{s}L}}$, $\beta_{{{s}H}}$")
            ax.plot(t, b[:, 2 * i + 1], "k--", lw=0.9)
            ax.plot(t, 0.5 * (b[:, 2 * i] + b[:, 2 * i + 1]), ":", color="0.5", lw=0.9, label="centre line")
        ax.set_ylabel(f"$e_{s}$ (px)")
        ax.grid(alpha=0.3)
        if not shared:
            _legend(ax, legend)
    if shared:
        legend_outside(axes[0])
    axes[-1].set_xlabel("t (s)")
    return axes


def velocities(rec: dict, axes=None):
    """v_f (m/s) and omega_f (rad/s) against t (s)."""
    plt = pyplot()
    if axes is None:
        _, axes = plt.subplots(2, 1, figsize=(6.4, 4.4), sharex=True)
    t, u = _np(rec["t"]), _np(rec["control"])
    axes[0].plot(t, u[:, 0], lw=1.2)
    axes[0].set_ylabel("$v_f$ (m/s)")
    axes[1].plot(t, u[:, 1], lw=1.2)
    axes[1].set_ylabel(r"$\omega_f$ (rad/s)")
    axes[1].set_xlabel("t (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
    return axes


def estimates(rec: dict, sc, axes=None):
    """h_hat against h (m), and vartheta_hat against v_l(t) / h (1/s)."""
    plt = pyplot()
    if axes is None:
        _, axes = plt.subplots(2, 1, figsize=(6.4, 4.4), sharex=True)
    t = _np(rec["t"])
    h = float(sc.robots.h)
    idx = np.clip(np.searchsorted(_np(sc.leader.t), t, side="right") - 1, 0, None)
    vl = _np(sc.leader.v)[idx]
    axes[0].plot(t, _np(rec["h_hat"]), label=r"$\hat h$")
    axes[0].axhline(h, color="k", ls="--", lw=0.9, label="$h$")
    axes[0].set_ylabel(r"$\hat h$, $h$ (m)")
    axes[1].plot(t, _np(rec["vartheta_hat"]), label=r"$\hat\vartheta_l$")
    axes[1].plot(t, vl / h, "k--", lw=0.9, label=r"$v_l/h$")
    axes[1].set_ylabel(r"$\hat\vartheta_l$, $v_l/h$ (1/s)")
    axes[1].set_xlabel("t (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return axes


def save_all(rec: dict, sc, out_dir, prefix: str = "", marks=(), title: str = "") -> list[str]:
    """Write the four figures into ``out_dir`` (format and dpi: ``--format`` / ``--dpi``,
    default png); returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, draw in (("phase_plane", lambda: phase_plane(rec, sc, marks)), ("errors", lambda: errors(rec)),
                       ("velocities", lambda: velocities(rec)), ("estimates", lambda: estimates(rec, sc))):
        ax = draw()
        fig = (ax[0] if isinstance(ax, (list, np.ndarray)) else ax).figure
        if title:
            fig.suptitle(f"{plain(title)}: {name.replace('_', ' ')}", fontsize=10)
        paths.append(save_figure(fig, out / f"{prefix}{name}.png"))
    return paths
