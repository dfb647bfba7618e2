"""`ftibvs-falsify CONFIG --out DIR`: gradient falsification vs random sampling.

The search is ``[search] method`` (``falsify.config.METHODS``): "gradient" (default, the
issue-14 search), "descent", "mala", "cem" (``falsify.methods``) or "random"; the random
baseline gets the rollouts the search spent (none for "random" itself). summary.json holds
the search's record under its method's name and the baseline's under "random".

Writes into DIR:
  summary.json      the config, the measured cost ratio, per method: rollouts, confirmed
                    failures, failures by cause and kind, worst exact margin, wall time;
  history.csv       method, batch, rollouts (cumulative), failures (cumulative), worst
                    normalised exact margin so far (0 = a failure);
  comparison.png    failures and worst margin against rollouts, both methods;
  failures.csv      every confirmed failure: id, source, cause, time, period, rollouts, kind,
                    replay check (saved ones);
  failures/<id>/    scenario.toml (replay with `ftibvs simulate FILE --out D`), summary.json
                    (cause, time, kind, geometry, parameters) and the four figures;
  run.json          the command's marker with its provenance (``ftibvs_jax.study``);
  gallery.csv, gallery.json, gallery/<id>/   with ``--gallery`` (or ``[output] gallery``):
                    the failure modes (``falsify.gallery``), one replayable scenario each.

summary.json also holds the full config (after the command-line overrides), the seed and
the provenance record (package, jax/jaxlib versions, backend, git commit).
``--n`` is ``--starts`` (the number of search starts), for the same flag as the other
commands. A falsification does not resume: Ctrl-C prints the command that reruns it.

`ftibvs-falsify CONFIG --estimate --out DIR` instead estimates the failure probability of
the base scenario's gains (``--gain NAME=VALUE`` overrides one) over the valid box by
cross-entropy importance sampling (``falsify.estimate``; ``--n-final``, ``--n-level``,
``--levels``, ``--rho``, ``--proposal``), with ``--mc N`` plain Monte-Carlo samples beside it, and writes
DIR/estimate.json (and run.json, kind "falsify-estimate"); it prints one line: the
estimate, its 95 % interval and the rollouts spent.
"""
from __future__ import annotations

import argparse
import csv
import sys
import time
from collections import Counter
from pathlib import Path


def _setup():
    import jax
    jax.config.update("jax_enable_x64", True)      # the CLI switches x64, never the library


def _surrogate(prob) -> str:
    return prob.continuation.describe()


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


def run(prob, out_dir, log=print, figures=None, baseline=None, config=None, gallery=None) -> dict:
    """Run the search of ``[search] method`` (default the gradient search), the random
    baseline with the same rollouts, save confirmed failures; returns the summary.
    ``config``: the parsed config (with overrides) recorded in summary.json and run.json;
    ``gallery`` (default ``[output] gallery``): also the gallery of failure modes
    (``falsify.gallery.write_gallery``: DIR/gallery.csv, gallery.json, gallery/<id>/)."""
    import io

    import numpy as np

    from ftibvs_jax.study import atomic_json, atomic_write, claim_folder, provenance

    from .failures import save_failure
    from .methods import default_budget, measure_train_ratio, run_method
    from .search import cause_name, distinct_failures, measure_ratio, random_search
    from .space import feasibility, from_box, sample_valid
    out = Path(out_dir)
    claim_folder(out, "falsify", None, {"name": prob.name, "config": config, "seed": prob.seed})
    figures = prob.figures if figures is None else figures
    baseline = prob.baseline if baseline is None else baseline
    method = prob.method
    log(f"{prob.name}: {prob.layout.dim} searched parameters, search {method}, {prob.starts} starts x "
        f"{prob.steps} steps, periods {list(prob.periods)}, surrogate: {_surrogate(prob)}, {prob.grad_mode} gradients")
    t0 = time.perf_counter()
    rng = np.random.default_rng(prob.seed + 2)
    z = from_box(sample_valid(prob, prob.starts // len(prob.periods), rng), prob.low, prob.high)
    if method in ("cem", "random"):       # no gradient: nothing to measure
        ratio, timing = 0.0, None
    elif prob.ratio:                      # given: skip the measurement (and its extra compile)
        ratio, timing = prob.ratio, None
        log(f"  cost of a gradient step: {ratio:.2f} rollouts (baseline.ratio)")
    else:
        ratio, timing = (measure_ratio if method == "gradient" else measure_train_ratio)(prob, z)
        log(f"  cost of a gradient step: {ratio:.2f} rollouts (measured {timing['measured_ratio']:.2f}: "
            f"grad {timing['grad_s']:.2f} s, forward {timing['forward_s']:.2f} s for {len(z)} starts)")
    tg = time.perf_counter()
    grad_tr = run_method(prob, method, ratio, default_budget(prob, ratio), log=log)
    t_grad = time.perf_counter() - tg
    budget = grad_tr.rollouts[-1] if grad_tr.rollouts else 0.0
    traces = [grad_tr]
    t_rand = 0.0
    if baseline and budget > 0 and method != "random":
        tr0 = time.perf_counter()
        traces.append(random_search(prob, budget, log=log))
        t_rand = time.perf_counter() - tr0

    rows, saved = [], {}
    for tr in traces:
        for i, f in enumerate(tr.found):
            ident = f"{prob.name}_{tr.method}_{i:03d}"
            row = {"id": ident, "source": f.source, "cause": cause_name(f.status), "time": round(f.event_time, 4),
                   "period": f.period, "rollouts": round(f.rollouts, 1), "start": f.start, "step": f.step,
                   "kind": cause_name(f.status), "replay_matches": ""}
            if i < prob.max_saved:
                s = save_failure(prob, f, out / "failures" / ident, ident, figures=figures)
                row["kind"], row["replay_matches"] = s["kind"], s["replay_matches"]
                saved[ident] = s
            rows.append(row)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=["id", "source", "cause", "time", "period", "rollouts", "start", "step",
                                        "kind", "replay_matches"])
    w.writeheader()
    w.writerows(rows)
    atomic_write(out / "failures.csv", buf.getvalue())
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["method", "batch", "rollouts", "failures", "worst_margin"])
    for tr in traces:
        for b, (c, n, m) in enumerate(zip(tr.rollouts, tr.failures, tr.worst)):
            w.writerow([tr.method, b, round(c, 2), n, round(m, 6)])
    atomic_write(out / "history.csv", buf.getvalue())
    gallery = prob.gallery if gallery is None else gallery
    modes = None
    if gallery:
        from .gallery import write_gallery
        modes = write_gallery(prob, [f for tr in traces for f in tr.found], out, prob.gallery_radius,
                              figures=figures, log=log)
    title = (f"{prob.name}: gradient falsification vs random sampling" if method == "gradient"
             else f"{prob.name}: {method} search vs random sampling")
    fig = Path(plot_comparison(traces, out / "comparison.png", title))

    def per_method(tr, wall):
        rs = [r for r in rows if r["source"] == tr.method]
        return {"rollouts": tr.rollouts[-1] if tr.rollouts else 0, "failures": len(tr.found),
                "distinct_failures": distinct_failures(tr, prob.low, prob.high),
                "first_failure_after_rollouts": tr.found[0].rollouts if tr.found else None,
                "worst_margin": tr.worst[-1] if tr.worst else None,
                "by_cause": dict(Counter(r["cause"] for r in rs)),
                "by_kind_saved": dict(Counter(r["kind"] for r in rs if r["replay_matches"] != "")),
                "wall_s": round(wall, 2)}

    summ = {"name": prob.name, "description": prob.description, "parameters": list(prob.layout.names),
            "low": list(prob.layout.low), "high": list(prob.layout.high), "periods": list(prob.periods),
            "duration": prob.cfg.duration, "dt": prob.cfg.dt, "starts": prob.starts, "steps": prob.steps,
            "lr": prob.lr, "surrogate": _surrogate(prob), "grad_mode": prob.grad_mode,
            "cost_ratio": ratio, "timing": timing, "feasible_fraction": feasibility(prob),
            "method": method, "budget": budget,
            method: per_method(grad_tr, t_grad),
            **({} if method == "random" else
               {"random": per_method(traces[1], t_rand) if len(traces) > 1 else None}),
            "gallery": None if modes is None else [{k: m[k] for k in ("id", "cause", "size", "time", "source")}
                                                   for m in modes],
            "saved": sorted(saved), "all_replays_match": all(s["replay_matches"] for s in saved.values()),
            "wall_s": round(time.perf_counter() - t0, 2),
            "seed": prob.seed, "config": config,
            "provenance": provenance(config=config, seeds={"seed": prob.seed})}
    atomic_json(out / "summary.json", summ)
    g, r = summ[method], (summ["random"] if method != "random" else None)
    log(f"{method}: {g['failures']} failures in {g['rollouts']:.0f} rollouts {g['by_cause']}, worst margin "
        f"{g['worst_margin']:.4f}" + ("" if r is None else
                                      f"; random: {r['failures']} failures {r['by_cause']}, worst margin "
                                      f"{r['worst_margin']:.4f}"))
    log(f"wrote {out}/summary.json, history.csv, {fig.name}, failures.csv, failures/ ({len(saved)} saved)")
    return summ


def run_estimate(prob, out_dir, n_final=2048, n_level=1024, levels=6, rho=0.1, mc=0, gains=None,
                 defensive=0.1, log=print, config=None, family="mix") -> dict:
    """CE-IS estimate (``falsify.estimate.estimate``) and, with ``mc`` > 0, plain MC
    (``mc_estimate``) of the failure probability; writes DIR/estimate.json atomically into
    its own claimed folder (kind "falsify-estimate"); returns the record."""
    from ftibvs_jax.study import atomic_json, claim_folder, provenance

    from .estimate import estimate, mc_estimate
    out = Path(out_dir)
    claim_folder(out, "falsify-estimate", None, {"name": prob.name, "config": config, "seed": prob.seed})
    t0 = time.perf_counter()
    r = estimate(prob, gains, n_final=n_final, levels=levels, rho=rho, n_level=n_level, defensive=defensive,
                 log=log, family=family)
    r["wall_s"] = round(time.perf_counter() - t0, 2)
    rec = {"name": prob.name, "parameters": list(prob.layout.names), "low": list(prob.layout.low),
           "high": list(prob.layout.high), "period": prob.periods[0], "duration": prob.cfg.duration,
           "gains": gains or {}, "ce_is": r, "mc": None}
    line = (f"{prob.name}: CE-IS p = {r['p']:.4g} (95% CI {r['ci'][0]:.4g} to {r['ci'][1]:.4g}), "
            f"{r['rollouts']} rollouts" + (f" [CE-IS warning: {r['warning']}]" if r["warning"] else ""))
    if mc:
        t1 = time.perf_counter()
        m = mc_estimate(prob, mc, gains)
        m["wall_s"] = round(time.perf_counter() - t1, 2)
        rec["mc"] = m
        line += f"; MC p = {m['p']:.4g} (95% CI {m['ci'][0]:.4g} to {m['ci'][1]:.4g}), {m['rollouts']} rollouts"
    rec.update(seed=prob.seed, config=config, provenance=provenance(config=config, seeds={"seed": prob.seed}))
    atomic_json(out / "estimate.json", rec)
    log(line)
    return rec


def _gains(items) -> dict:
    """{name: float or [floats]} of --gain NAME=VALUE (VALUE: a number or comma-separated numbers)."""
    out = {}
    for it in items or []:
        name, eq, val = it.partition("=")
        try:
            if not eq:
                raise ValueError
            v = [float(x) for x in val.split(",")]
        except ValueError:
            raise ValueError(f"--gain wants NAME=VALUE (VALUE a number or numbers, comma-separated), got {it!r}") from None
        out[name.strip()] = v[0] if len(v) == 1 else v
    return out


def config_dict(source, overrides: dict) -> dict:
    """The parsed config (a dict; shipped name, path or dict) with ``overrides``
    {section.key: value} applied, as ``load_config`` reads it (for the records)."""
    from ftibvs_jax.study import read_config
    d, _ = read_config(source, "falsification config", Path(__file__).parent / "configs")
    for k, v in overrides.items():
        sec, _, key = k.partition(".")
        if key:
            if not isinstance(d.get(sec, {}), dict):
                continue                 # load_config reports the bad table
            d.setdefault(sec, {})[key] = v
        else:
            d[sec] = v
    return d


def main(argv=None) -> int:
    from ftibvs_jax.study import add_version, run_main, shipped_names
    from ftibvs_jax.plotting import add_figure_args, use_figure_args  # --format, --dpi
    ap = argparse.ArgumentParser(prog="ftibvs-falsify", description=__doc__.split("\n")[0])
    add_version(ap)
    ap.add_argument("config", help="falsification config TOML, or a shipped name: "
                    + shipped_names(Path(__file__).parent / "configs"))
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--starts", "--n", dest="starts", type=int, help="override search.starts (the number of starts)")
    ap.add_argument("--steps", type=int, help="override search.steps")
    ap.add_argument("--seed", type=int, help="override seed")
    ap.add_argument("--method", help="override search.method (gradient, descent, mala, cem, random)")
    ap.add_argument("--budget", type=float, help="override search.budget (rollouts)")
    ap.add_argument("--duration", type=float, help="override sim.duration (s)")
    ap.add_argument("--no-baseline", action="store_true", help="skip the random-sampling baseline")
    ap.add_argument("--no-figures", action="store_true", help="save failures without figures")
    ap.add_argument("--gallery", action="store_true",
                    help="also cluster the confirmed failures into modes, one replayable scenario each (gallery/)")
    ap.add_argument("--estimate", action="store_true",
                    help="estimate the failure probability over the box (CE importance sampling) instead")
    ap.add_argument("--n-final", type=int, default=2048, help="--estimate: samples of the final IS stage")
    ap.add_argument("--n-level", type=int, default=1024, help="--estimate: samples per CE level")
    ap.add_argument("--levels", type=int, default=6, help="--estimate: at most this many CE levels")
    ap.add_argument("--rho", type=float, default=0.1, help="--estimate: CE elite fraction")
    ap.add_argument("--proposal", default="mix", metavar="FAMILY",
                    help="--estimate: the CE proposal: mix (default), beta or gauss (falsify.estimate.FAMILIES)")
    ap.add_argument("--mc", type=int, default=0, help="--estimate: also N plain Monte-Carlo samples")
    ap.add_argument("--gain", action="append", metavar="NAME=VALUE", help="--estimate: set a gain (repeatable)")
    add_figure_args(ap)
    args = ap.parse_args(argv)
    use_figure_args(args)
    _setup()
    from .config import load_config
    over = {}
    for k, v in (("search.starts", args.starts), ("search.steps", args.steps), ("seed", args.seed),
                 ("search.method", args.method), ("search.budget", args.budget),
                 ("sim.duration", args.duration)):
        if v is not None:
            over[k] = v
    try:
        prob = load_config(args.config, over)
        gains = _gains(args.gain)
        if args.estimate:
            from .estimate import with_gains
            with_gains(prob, gains)          # an unknown gain is a usage error
            for flag, v, lo in (("--n-final", args.n_final, 2), ("--n-level", args.n_level, 2),
                                ("--levels", args.levels, 0), ("--mc", args.mc, 0)):
                if v < lo:
                    raise ValueError(f"{flag} must be >= {lo}, got {v}")
            if not 0 < args.rho < 1:
                raise ValueError(f"--rho must be in (0, 1), got {args.rho}")
            from ftibvs_jax import checks

            from .estimate import FAMILIES
            checks.choice("--proposal", args.proposal, FAMILIES)
    except ValueError as exc:
        print(f"ftibvs-falsify: error: {exc}", file=sys.stderr)   # as run_main and the other commands
        return 2

    def body():
        from ftibvs_jax.study.files import folder_lock
        with folder_lock(args.out):     # refuses '' and an unwritable folder; a second run into it stops at once
            if args.estimate:
                run_estimate(prob, args.out, n_final=args.n_final, n_level=args.n_level, levels=args.levels,
                             rho=args.rho, mc=args.mc, gains=gains, config=config_dict(args.config, over),
                             family=args.proposal)
                return 0
            run(prob, args.out, figures=False if args.no_figures else None,
                baseline=False if args.no_baseline else None, config=config_dict(args.config, over),
                gallery=True if args.gallery else None)
        return 0
    # an OSError while writing (a read-only folder, a full disk) is one line too
    return run_main("ftibvs-falsify", body, argv, resumable=False, errors=(ValueError, OSError))


if __name__ == "__main__":
    sys.exit(main())
