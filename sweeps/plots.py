"""Figures of a sweep (matplotlib imported lazily, Agg backend): metric histograms (titles and
x-labels with units), the failure rate against each swept parameter (binned, Wilson 95 %
bands, the number of scenarios n of each bin written above it) and, when two parameters are
swept, a 2-D map of the failure rate with each cell's n. Format and dpi: ``--format`` /
``--dpi`` of ``ftibvs-sweep`` (``ftibvs_jax.plotting.save_figure``; default png, 90 dpi)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ftibvs_jax import metrics
from ftibvs_jax import plotting

from .summary import wilson

HIST_COLUMNS = ("min_leader", "min_obstacle", "min_occlusion", "min_boundary", "rms_error_m", "rms_error_n",
                "settle_m", "settle_n", "peak_v", "peak_omega", "event_time")   # names of ftibvs_jax.metrics
# what each histogram shows (its title); the unit comes from ftibvs_jax.metrics.UNITS
HIST_TITLES = {"min_leader": "min leader clearance", "min_obstacle": "min obstacle clearance",
               "min_occlusion": "min occlusion margin", "min_boundary": "min boundary margin",
               "min_fov": "min FOV margin", "rms_error_m": "RMS $e_m$", "rms_error_n": "RMS $e_n$",
               "settle_m": "settling time of $e_m$", "settle_n": "settling time of $e_n$",
               "peak_v": r"peak $|v_f|$", "peak_omega": r"peak $|\omega_f|$", "event_time": "time of the first event"}
DPI = 90


def unit_of(column: str) -> str:
    """The unit of a table column: a metric's (``metrics.UNITS``), s for event_time,
    control_period and delay; "" for others (sampled parameters carry no unit in the table)."""
    if column in ("event_time", "control_period", "delay"):
        return "s"
    return metrics.UNITS.get(column, "")


def hist_label(column: str) -> str:
    """'what (unit)' of a histogram column, e.g. 'min leader clearance (m)'."""
    u = unit_of(column)
    return HIST_TITLES.get(column, plotting.plain(column)) + (f" ({u})" if u else "")


def swept_columns(table: dict) -> list[str]:
    """Parameter columns that actually vary (sampled paths and perturbation columns)."""
    out = []
    for c, v in table.items():
        if "." in c or c in ("control_period", "delay"):
            v = np.asarray(v, np.float64)
            if np.unique(v).size > 1:
                out.append(c)
    return out


def _bins(v: np.ndarray, k: int = 12):
    u = np.unique(v)
    if u.size <= k:
        return u, np.searchsorted(u, v)
    edges = np.quantile(v, np.linspace(0, 1, k + 1))
    edges = np.unique(edges)
    idx = np.clip(np.searchsorted(edges, v, side="right") - 1, 0, edges.size - 2)
    return 0.5 * (edges[:-1] + edges[1:]), idx


def _param_label(c: str) -> str:
    u = unit_of(c)
    return plotting.plain(c) + (f" ({u})" if u else "")


def histograms(table: dict, fail: np.ndarray):
    """The figure of every finite ``HIST_COLUMNS`` column (ok and failed stacked), or None."""
    plt = plotting.pyplot()
    cols = [c for c in HIST_COLUMNS if c in table and np.isfinite(np.asarray(table[c], float)).any()]
    if not cols:
        return None
    nc = 4
    nr = int(np.ceil(len(cols) / nc))
    fig, axes = plt.subplots(nr, nc, figsize=(3.4 * nc, 2.7 * nr), squeeze=False)
    for ax, c in zip(axes.flat, cols):
        v = np.asarray(table[c], float)
        ok = np.isfinite(v)
        ax.hist([v[ok & ~fail], v[ok & fail]], bins=30, stacked=True, label=["ok", "failed"],
                color=["tab:blue", "tab:red"])
        ax.set_title(hist_label(c), fontsize=8)
        u = unit_of(c)
        ax.set_xlabel(f"{c} ({u})" if u else c, fontsize=7)
        ax.set_ylabel("scenarios", fontsize=7)
        ax.tick_params(labelsize=7)
        if (~ok).any():   # inf margins (no obstacle) or never-reached times are not drawn: say how many
            ax.text(0.98, 0.95, f"{int((~ok).sum())} not finite", transform=ax.transAxes, ha="right", va="top",
                    fontsize=6, color="0.3")
    for ax in list(axes.flat)[len(cols):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    fig.suptitle(f"sweep metrics over {fail.size} scenarios ({int(fail.sum())} failed)", fontsize=9)
    return fig


def failure_rate(x, idx, fail, column: str):
    """Failure rate against one swept parameter: bin centres ``x`` [K], bin index per
    scenario ``idx`` [N], failed flags [N]; Wilson 95 % band; each bin's n above the axes."""
    plt = plotting.pyplot()
    from matplotlib.transforms import blended_transform_factory
    n = np.array([int((idx == i).sum()) for i in range(x.size)])
    rate = np.array([fail[idx == i].mean() if n[i] else np.nan for i in range(x.size)])
    ci = np.array([wilson(int(fail[idx == i].sum()), int(n[i])) for i in range(x.size)])
    fig, ax = plt.subplots(figsize=(5.0, 3.3))
    ax.plot(x, rate, "o-", label="failure rate")
    ax.fill_between(x, ci[:, 0], ci[:, 1], alpha=0.3, label="Wilson 95 % interval")
    tr = blended_transform_factory(ax.transData, ax.transAxes)
    for xi, ni in zip(x, n):
        ax.text(xi, 1.01, str(ni), transform=tr, ha="center", va="bottom", fontsize=6, rotation=90 if x.size > 16 else 0)
    ax.text(1.01, 1.01, "n per bin", transform=ax.transAxes, ha="left", va="bottom", fontsize=6)
    ax.set_xlabel(_param_label(column))
    ax.set_ylabel("failure rate")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 0.9), borderaxespad=0.0)
    ax.set_title(f"failure rate against {plotting.plain(column)} ({int(n.sum())} scenarios, {x.size} bins)", fontsize=8, pad=18)
    return fig


def failure_map(table: dict, fail: np.ndarray, a: str, b: str):
    """2-D map of the failure rate over two swept parameters; each cell shows its n."""
    plt = plotting.pyplot()
    xa, ia = _bins(np.asarray(table[a], float), 10)
    xb, ib = _bins(np.asarray(table[b], float), 10)
    grid = np.full((xb.size, xa.size), np.nan)
    count = np.zeros((xb.size, xa.size), int)
    for i in range(xa.size):
        for j in range(xb.size):
            sel = (ia == i) & (ib == j)
            count[j, i] = int(sel.sum())
            if sel.any():
                grid[j, i] = fail[sel].mean()
    fig, ax = plt.subplots(figsize=(5.4, 4.2))
    im = ax.imshow(grid, origin="lower", aspect="auto", vmin=0, vmax=1, cmap="viridis")
    for i in range(xa.size):
        for j in range(xb.size):
            ax.text(i, j, str(count[j, i]), ha="center", va="center", fontsize=5,
                    color="w" if not np.isfinite(grid[j, i]) or grid[j, i] < 0.6 else "k")
    ax.set_xticks(range(xa.size), [f"{x:.3g}" for x in xa], rotation=60, fontsize=7)
    ax.set_yticks(range(xb.size), [f"{x:.3g}" for x in xb], fontsize=7)
    ax.set_xlabel(_param_label(a))
    ax.set_ylabel(_param_label(b))
    ax.set_title(f"failure rate (cells: n scenarios, {int(count.sum())} in all)", fontsize=8)
    fig.colorbar(im, label="failure rate")
    return fig


def write_figures(table: dict, sweep, folder: Path) -> list[Path]:
    """histograms, failure_vs_<param> per swept parameter and failure_map (two swept) into
    ``folder``; returns the paths (suffix: the ``--format``)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    fail = np.asarray(table["status"]) != 0
    written = []
    fig = histograms(table, fail)
    if fig is not None:
        written.append(Path(plotting.save_figure(fig, folder / "histograms.png", dpi=DPI)))
    swept = swept_columns(table)
    for c in swept:
        x, idx = _bins(np.asarray(table[c], float))
        written.append(Path(plotting.save_figure(failure_rate(x, idx, fail, c), folder / f"failure_vs_{_safe(c)}.png",
                                        dpi=DPI)))
    if len(swept) == 2:
        written.append(Path(plotting.save_figure(failure_map(table, fail, *swept), folder / "failure_map.png", dpi=DPI)))
    return written


def _safe(c: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "._-" else "_" for ch in c)
