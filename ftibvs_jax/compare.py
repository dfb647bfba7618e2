"""`ftibvs compare`: the FTIBVSC against the baselines on Case I and Case II
(Figs. 4, 5 and 7a style) and a table of metrics."""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

COLORS = ("tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:cyan", "tab:gray")  # red: leader
STYLES = ("-", "--", "-.", ":", (0, (6, 2, 1, 2, 1, 2)), (0, (1, 3)), (0, (8, 3)))   # coinciding runs stay visible


def run(cases=("case1", "case2"), names=None, duration=None) -> dict:
    """{case: {controller name: (Scenario, Result)}} for the shipped controllers."""
    import ftibvs_jax as fj
    from ftibvs_jax import baselines
    table = baselines.controllers()
    names = names or list(table)
    out = {}
    for case in cases:
        sc, cfg, _ = fj.load(case)
        if duration:
            cfg = cfg.replace(duration=duration)
        out[case] = {}
        for nm in names:
            print(f"{case} / {nm} ...", file=sys.stderr, flush=True)
            out[case][nm] = (sc, cfg, fj.simulate(sc, cfg, table[nm]))
    return out


def rows(results) -> list[dict]:
    from ftibvs_jax import io
    rs = []
    for case, by in results.items():
        for nm, (sc, cfg, res) in by.items():
            s = io.summary(res, cfg)
            rs.append({"case": case, "controller": nm, "status": s["status"],
                       "event_time": None if s["event"] is None else s["event"]["time"],
                       "ise_m": s["integrals"]["ise_m"], "ise_n": s["integrals"]["ise_n"],
                       "rms_m": s["rms_error"][0], "rms_n": s["rms_error"][1],
                       "final_m": s["final_error"][0], "final_n": s["final_error"][1],
                       "min_obstacle": s["min_margins"]["obstacle"], "min_leader": s["min_margins"]["leader"],
                       "peak_v": s["peak_v"]})
    return rs


def markdown(rs) -> str:
    f = lambda x, p=2: "-" if x is None else f"{x:.{p}f}"
    lines = ["| case | controller | status | event at (s) | RMS e_m (px) | RMS e_n (px) | final e_m, e_n (px) | "
             "min obstacle clearance (m) | min leader clearance (m) | peak v_f (m/s) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rs:
        lines.append(f"| {r['case']} | {r['controller']} | {r['status']} | {f(r['event_time'])} | {f(r['rms_m'])} | "
                     f"{f(r['rms_n'])} | {f(r['final_m'])}, {f(r['final_n'])} | {f(r['min_obstacle'])} | "
                     f"{f(r['min_leader'])} | {f(r['peak_v'])} |")
    return "\n".join(lines) + "\n"


def figures(results, out_dir) -> list[str]:
    from ftibvs_jax import plotting
    plt = plotting.pyplot()
    out = Path(out_dir)
    paths = []
    for case, by in results.items():
        ax = None
        fig_e, axes_e = plt.subplots(2, 1, figsize=(7.0, 5.6), sharex=True)
        for i, (nm, (sc, cfg, res)) in enumerate(by.items()):
            rec = res.record
            k = int(np.nonzero(rec["status"])[0][0]) + 1 if np.any(rec["status"]) else None
            rec = {kk: v[:k] for kk, v in rec.items()}
            col, ls = COLORS[i % len(COLORS)], STYLES[i % len(STYLES)]
            ax = plotting.phase_plane(rec, sc, marks=(), ax=ax, label=nm, color=col, show_leader=(i == 0),
                                      legend=None, ls=ls)
            if k is not None:
                ax.plot(*rec["follower"][-1, :2], "x", color=col, ms=9, label="x: first event")
            plotting.errors(rec, axes=axes_e, label=nm, color=col, bounds=(nm == "ftibvsc"), legend="outside",
                            ls=ls)
        ax.set_title(f"{case}: trajectories (x = first event)", fontsize=10)
        plotting.legend_outside(ax, fontsize=7)
        plotting.legend_outside(axes_e[0], fontsize=7)
        axes_e[0].set_title(f"{case}: errors (dashed black: the FTIBVSC's boundaries)", fontsize=10)
        for fig, stem in ((ax.figure, "trajectories"), (fig_e, "errors")):
            paths.append(plotting.save_figure(fig, out / f"{case}_{stem}.png"))
    return paths


def main(args) -> int:
    from ftibvs_jax import io
    from ftibvs_jax.study import atomic_write
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results = run()
    rs = rows(results)
    io.save_json(out / "compare.json", rs)
    md = markdown(rs)
    atomic_write(out / "compare.md", md)
    figures(results, out)
    print(md)
    print(f"wrote {out}/compare.md, compare.json and figures in {time.perf_counter() - t0:.0f} s")
    return 0
