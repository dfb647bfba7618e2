"""`ftibvs compare`: the FTIBVSC against the baselines on Case I and Case II
(Figs. 4, 5 and 7a style) and a table of metrics; or, with ``--gains``, gain sets of the
FTIBVSC on one scenario (e.g. the initial gains against ``tuned.json`` of ``ftibvs-tune``).

``ftibvs compare SCENARIO --gains A.json --gains B.json --out DIR`` simulates SCENARIO with
its own gains (``initial``) and with each gain set (labelled by ``--label`` or by the
file), and writes the same table (a ``gains`` column instead of ``controller``) and
figures as the controller comparison."""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

COLORS = ("tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:cyan", "tab:gray")  # red: leader
STYLES = ("-", "--", "-.", ":", (0, (6, 2, 1, 2, 1, 2)), (0, (1, 3)), (0, (8, 3)))   # coinciding runs stay visible


def _case_name(case, meta) -> str:
    # the file's stem, not meta["name"]: it names the figure files, so it must be a safe file name
    return Path(str(case)).stem


def run(cases=("case1", "case2"), names=None, duration=None) -> dict:
    """{case: {controller name: (Scenario, SimConfig, Result)}} for the shipped controllers."""
    import ftibvs_jax as fj
    from ftibvs_jax import baselines
    table = baselines.controllers()
    names = names or list(table)
    out = {}
    for case in cases:
        sc, cfg, meta = fj.load(case)
        if duration:
            cfg = cfg.replace(duration=duration)
        name = _case_name(case, meta)
        out[name] = {}
        for nm in names:
            print(f"{name} / {nm} ...", file=sys.stderr, flush=True)
            out[name][nm] = (sc, cfg, fj.simulate(sc, cfg, table[nm]))
    return out


def gain_labels(sources, labels=None) -> list[str]:
    """Labels of gain sets: ``labels`` when given (one per set, distinct, not "initial"),
    else each file's stem ("tuned"; for ``RUN/tuned.json`` the folder: "RUN"), made
    distinct with a suffix "-2", "-3"."""
    if labels:
        if len(labels) != len(sources):
            raise ValueError(f"--label: give one label per --gains ({len(sources)}), got {len(labels)}")
        if len(set(labels)) != len(labels) or "initial" in labels:
            raise ValueError(f"--label: labels must be distinct and not 'initial', got {labels}")
        return list(labels)
    out = []
    for src in sources:
        p = Path(str(src))
        lab = p.name if p.is_dir() else (p.parent.name if p.stem == "tuned" and p.parent.name else p.stem)
        base, k = lab or "gains", 2
        while lab in out or lab == "initial" or not lab:
            lab, k = f"{base}-{k}", k + 1
        out.append(lab)
    return out


def run_gains(scenario, sources, labels=None, duration=None) -> dict:
    """{scenario name: {label: (Scenario, SimConfig, Result)}}: the FTIBVSC on ``scenario``
    with its own gains ("initial") and with each gain set of ``sources`` (``fj.with_gains``:
    tuned.json, a JSON {name: value}, a scenario / [gains] TOML, or a dict)."""
    import ftibvs_jax as fj
    sc, cfg, meta = fj.load(scenario)
    if duration:
        cfg = cfg.replace(duration=duration)
    labs = gain_labels(sources, labels)
    sets = [("initial", sc)] + [(lab, fj.with_gains(sc, src)) for lab, src in zip(labs, sources)]
    name = _case_name(scenario, meta)
    out = {name: {}}
    for lab, s in sets:                       # every gain set is checked before anything runs
        fj.validate_scenario(s, cfg)
    for lab, s in sets:
        print(f"{name} / {lab} ...", file=sys.stderr, flush=True)
        out[name][lab] = (s, cfg, fj.simulate(s, cfg))
    return out


def rows(results, label: str = "controller") -> list[dict]:
    """One row per (case, controller or gain set); ``label`` names the second column."""
    from ftibvs_jax import io
    rs = []
    for case, by in results.items():
        for nm, (sc, cfg, res) in by.items():
            s = io.summary(res, cfg)
            rs.append({"case": case, label: nm, "status": s["status"],
                       "event_time": None if s["event"] is None else s["event"]["time"],
                       "ise_m": s["integrals"]["ise_m"], "ise_n": s["integrals"]["ise_n"],
                       "rms_m": s["rms_error"][0], "rms_n": s["rms_error"][1],
                       "final_m": s["final_error"][0], "final_n": s["final_error"][1],
                       "min_obstacle": s["min_margins"]["obstacle"], "min_leader": s["min_margins"]["leader"],
                       "peak_v": s["peak_v"]})
    return rs


def markdown(rs, label: str = "controller") -> str:
    f = lambda x, p=2: "-" if x is None else f"{x:.{p}f}"
    lines = [f"| case | {label} | status | event at (s) | RMS e_m (px) | RMS e_n (px) | final e_m, e_n (px) | "
             "min obstacle clearance (m) | min leader clearance (m) | peak v_f (m/s) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rs:
        lines.append(f"| {r['case']} | {r[label]} | {r['status']} | {f(r['event_time'])} | {f(r['rms_m'])} | "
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
            plotting.errors(rec, axes=axes_e, label=nm, color=col, bounds=(i == 0), legend="outside",
                            ls=ls)  # the boundaries of the first run only (the FTIBVSC, or the initial gains)
        ax.set_title(f"{plotting.plain(case)}: trajectories (x = first event)", fontsize=10)
        plotting.legend_outside(ax, fontsize=7)
        plotting.legend_outside(axes_e[0], fontsize=7)
        axes_e[0].set_title(f"{plotting.plain(case)}: errors (dashed black: the first run's boundaries)", fontsize=10)
        for fig, stem in ((ax.figure, "trajectories"), (fig_e, "errors")):
            paths.append(plotting.save_figure(fig, out / f"{case}_{stem}.png"))
    return paths


def main(args) -> int:
    from ftibvs_jax import io
    from ftibvs_jax.study import atomic_write, claim_folder, provenance
    out = Path(args.out)
    t0 = time.perf_counter()
    gains = getattr(args, "gains", None)
    cases = list(getattr(args, "scenarios", None) or [])
    duration = getattr(args, "duration", None)
    if getattr(args, "label", None) and not gains:
        raise ValueError("--label names the --gains sets: give --gains too")
    if gains and len(cases) != 1:
        raise ValueError(f"--gains compares gain sets on ONE scenario: give exactly one SCENARIO, got {len(cases)}")
    # a folder of its own (run.json kind "compare"): never a user's folder nor another command's
    claim_folder(out, "compare", None, {"name": "compare", "scenarios": cases, "gains": gains})
    if gains:
        results, label = run_gains(cases[0], gains, args.label, duration), "gains"
    else:
        results, label = run(tuple(cases) or ("case1", "case2"), duration=duration), "controller"
    rs = rows(results, label)
    io.save_json(out / "compare.json", rs)
    io.save_json(out / "provenance.json", provenance(
        config={"scenarios": cases or ["case1", "case2"], "gains": gains, "labels": getattr(args, "label", None),
                "duration": duration}))
    md = markdown(rs, label)
    atomic_write(out / "compare.md", md)
    figures(results, out)
    print(md)
    print(f"wrote {out}/compare.md, compare.json and figures in {time.perf_counter() - t0:.0f} s")
    return 0
