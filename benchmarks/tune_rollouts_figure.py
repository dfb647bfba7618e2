"""Training loss and failure rate against counted rollouts, gradient vs CMA-ES, from
``ftibvs-tune`` run folders (log.csv, cmaes_log.csv, results.json).

    python benchmarks/tune_rollouts_figure.py runs/tune_obs_sur [runs/tune_obs_old ...] --out docs/tune_obstacles_rollouts.png

Per folder: the gradient's best-so-far exact training loss and the training failure rate
of that best iterate, CMA-ES's best-so-far loss and the failure rate of its best-so-far
candidate, each against the counted rollouts (a gradient step = its measured time ratio x
B, plus B for the exact re-simulation of a surrogate run); the held-out failure rates of
the final gains (results.json) are in the legend. Prints the same numbers as a table.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def best_so_far(loss, nfail):
    """(running minimum of loss, nfail of the running argmin)."""
    best, nf, out_l, out_f = np.inf, np.nan, [], []
    for l, f in zip(loss, nfail):
        if l < best:
            best, nf = l, f
        out_l.append(best)
        out_f.append(nf)
    return np.asarray(out_l), np.asarray(out_f)


def load_run(d: Path) -> dict:
    """A run folder: the gradient log (if any), the CMA-ES log (if any), results.json and B."""
    from tuning.train import read_log
    res = json.loads((d / "results.json").read_text()) if (d / "results.json").exists() else {}
    run = {"name": res.get("name", d.name), "res": res,
           "B": res["tables"]["train"]["paper"]["n"] if res else None}
    if (d / "log.csv").exists():
        run["grad"] = read_log(d / "log.csv")
    if (d / "cmaes_log.csv").exists():
        run["cma"] = read_log(d / "cmaes_log.csv")
    return run


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--out", required=True)
    ap.add_argument("--labels", nargs="*", help="one label per run folder")
    ap.add_argument("--cma", help="the folder whose CMA-ES run is drawn (default: the first that has one; "
                    "the same problem: same config apart from [surrogate] / [continuation])")
    a = ap.parse_args(argv)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
    colors = iter(["tab:red", "tab:orange", "tab:purple", "tab:green"])
    cma_drawn = False
    cma_run = load_run(Path(a.cma)) if a.cma else None
    for i, d in enumerate(a.runs):
        r = load_run(Path(d))
        if cma_run is not None:
            r = {**r, "cma": cma_run.get("cma")}
            held_c = cma_run["res"].get("tables", {}).get("heldout", {})
        lab = a.labels[i] if a.labels and i < len(a.labels) else r["name"]
        g, B = r["grad"], r["B"] or (cma_run or {}).get("B")
        held = dict(r["res"].get("tables", {}).get("heldout", {}))
        if cma_run is not None and "cma-es" in held_c:
            held["cma-es"] = held_c["cma-es"]
        gl, gf = best_so_far(g["loss"], g["n_fail"])
        c = next(colors)
        hg = f", held-out fail {100 * held['gradient']['fail_rate']:.1f} %" if "gradient" in held else ""
        ax[0].plot(g["rollouts"], gl, "-o", ms=3, color=c, label=f"gradient ({lab}){hg}")
        ax[1].plot(g["rollouts"], 100 * gf / B, "-o", ms=3, color=c, label=f"gradient ({lab})")
        print(f"{lab}: gradient final best loss {gl[-1]:.4g} after {g['rollouts'][-1]:.0f} rollouts, "
              f"train fail {100 * gf[-1] / B:.1f} %{hg}")
        if "cma" in r and not cma_drawn:
            h = r["cma"]
            cl, cf = best_so_far(h["best"], h["n_fail"])
            hc = f", held-out fail {100 * held['cma-es']['fail_rate']:.1f} %" if "cma-es" in held else ""
            ax[0].plot(h["rollouts"], cl, "-", color="tab:blue", label=f"CMA-ES (best so far){hc}")
            ax[1].plot(h["rollouts"], 100 * cf / B, "-", color="tab:blue", label="CMA-ES (best so far)")
            print(f"{lab}: CMA-ES final best loss {cl[-1]:.4g} after {h['rollouts'][-1]:.0f} rollouts, "
                  f"train fail {100 * cf[-1] / B:.1f} %{hc}")
            for frac in (1 / 3, 1.0):
                j = np.flatnonzero(h["rollouts"] <= frac * h["rollouts"][-1])
                if j.size:
                    print(f"   CMA-ES at {frac:.2f} of its rollouts ({h['rollouts'][j[-1]]:.0f}): best loss "
                          f"{cl[j[-1]]:.4g}, train fail {100 * cf[j[-1]] / B:.1f} %")
            cma_drawn = True
        if "paper" in held:
            ax[1].axhline(100 * held["paper"]["fail_rate"], color="gray", ls=":", lw=1)
    ax[0].set_ylabel("training loss (exact law), best so far")
    ax[1].set_ylabel("training failure rate of the best so far (%)")
    for x in ax:
        x.set_xscale("log")
        x.set_xlabel("counted rollouts (gradient step = measured time ratio x B)")
        x.grid(alpha=0.3)
        x.legend(fontsize=7)
    ax[1].text(0.02, 0.02, "dotted: paper gains, held-out", transform=ax[1].transAxes, fontsize=7, color="gray")
    fig.tight_layout()
    fig.savefig(a.out, dpi=110)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
