"""The ``comparison`` figure of ``ftibvs-falsify`` (``falsify.cli``): the failures found, the
failures by cause and the worst exact margin against rollouts, per method; ``redraw``
draws it again from a finished run's history.csv and failures.csv."""
from __future__ import annotations

import csv
from collections import Counter
from pathlib import Path


def plot_comparison(traces, path, title="", causes=None):
    """Failures found, failures by cause and the worst exact margin, against rollouts.

    Args:
      traces: the ``search.Trace`` of each method (cumulative rollouts, failures, worst
        normalised exact margin per batch; ``found`` gives the causes).
      path: the file (its suffix follows ``--format``).
      causes: {method: {cause: count}} (default: counted from each trace's ``found``).
    Left: confirmed failures (log: units and hundreds side by side). Middle: failures by
    cause per method. Right: the worst normalised exact margin so far (0 = a failure), drawn
    only when it is not 0 from every method's first batch (it would be a flat line).
    Returns the path written.
    """
    import numpy as np

    from ftibvs_jax import plotting
    from ftibvs_jax.plotting import pyplot, save_figure

    from .search import cause_name
    plt = pyplot()
    colors = {"gradient": "tab:red", "random": "tab:blue", "descent": "tab:orange", "mala": "tab:purple",
              "cem": "tab:green"}
    traces = [tr for tr in traces if tr.rollouts]
    if causes is None:
        causes = {tr.method: dict(Counter(cause_name(f.status) for f in tr.found)) for tr in traces}
    informative = any(w > 0 for tr in traces for w in tr.worst)
    n = 3 if informative else 2
    fig, ax = plt.subplots(1, n, figsize=(4.6 * n, 3.9), squeeze=False, constrained_layout=True)
    ax = ax[0]
    for k, tr in enumerate(traces):
        c = colors.get(tr.method, f"C{k}")
        first = next(((r, f) for r, f in zip(tr.rollouts, tr.failures) if f > 0), None)
        lab = f"{tr.method}: {tr.failures[-1]} in {tr.rollouts[-1]:.0f} rollouts"
        if tr.method == "random" and tr.rollouts[-1] > 0:   # one rollout per sample: the failure fraction
            lab += f" ({tr.failures[-1] / tr.rollouts[-1]:.0%} of samples)"
        ax[0].step(tr.rollouts, tr.failures, where="post", color=c, label=lab)
        if first is not None:
            ax[0].plot(*first, "o", color=c, ms=4)
        if informative:
            ax[2].step(tr.rollouts, tr.worst, where="post", color=c, label=tr.method)
    from matplotlib.ticker import StrMethodFormatter
    ax[0].set_yscale("symlog", linthresh=1)   # units and hundreds side by side, and 0 on the axis
    ax[0].set_ylim(0, max([1] + [tr.failures[-1] for tr in traces]) * 8)   # room for the legend
    ax[0].yaxis.set_major_formatter(StrMethodFormatter("{x:g}"))
    ax[0].set_xlabel("rollouts (gradient step = ratio x forward)")
    ax[0].set_ylabel("confirmed failures")
    ax[0].set_title("failures found (dot: the first)", fontsize=9)
    ax[0].legend(fontsize=7, loc="upper left")
    names = sorted({cn for m in causes.values() for cn in m}, key=lambda cn: -sum(m.get(cn, 0) for m in causes.values()))
    y = np.arange(len(names))
    h = 0.8 / max(len(causes), 1)
    for k, (method, m) in enumerate(causes.items()):
        v = [m.get(cn, 0) for cn in names]
        bars = ax[1].barh(y + (k - (len(causes) - 1) / 2) * h, v, height=h, color=colors.get(method, f"C{k}"),
                          label=method)
        ax[1].bar_label(bars, labels=[str(x) if x else "" for x in v], fontsize=7, padding=2)
    ax[1].set_yticks(y, names, fontsize=8)
    ax[1].invert_yaxis()
    ax[1].set_xlim(0, max([1] + [v for m in causes.values() for v in m.values()]) * 1.15)
    ax[1].set_xlabel("confirmed failures")
    ax[1].set_title("failures by cause", fontsize=9)
    ax[1].legend(fontsize=7, loc="lower right")
    if informative:
        ax[2].set_xlabel("rollouts")
        ax[2].set_ylabel("worst normalised exact margin")
        ax[2].set_title("worst margin so far (0 = a failure)", fontsize=9)
        ax[2].set_ylim(bottom=-0.02)
        ax[2].legend(fontsize=7)
    for a in ax:
        a.grid(alpha=0.3)
    if title:
        fig.suptitle(plotting.plain(title), fontsize=10)   # a config name may hold a $
    return save_figure(fig, path, dpi=110)


def redraw(folder, title=None):
    """Redraw ``comparison`` of a finished run from its history.csv and failures.csv (e.g.
    with another ``figure_options``); returns the path."""
    import json

    from .search import Trace
    folder = Path(folder)
    traces = {}
    with open(folder / "history.csv", newline="") as fh:
        for row in csv.DictReader(fh):
            tr = traces.setdefault(row["method"], Trace(row["method"]))
            tr.rollouts.append(float(row["rollouts"]))
            tr.failures.append(int(row["failures"]))
            tr.worst.append(float(row["worst_margin"]))
    causes = {m: {} for m in traces}
    with open(folder / "failures.csv", newline="") as fh:
        for row in csv.DictReader(fh):
            causes.setdefault(row["source"], {})
            causes[row["source"]][row["cause"]] = causes[row["source"]].get(row["cause"], 0) + 1
    if title is None:
        name = json.loads((folder / "summary.json").read_text())["name"]
        title = f"{name}: gradient falsification vs random sampling"
    return plot_comparison(list(traces.values()), folder / "comparison.png", title, causes)
