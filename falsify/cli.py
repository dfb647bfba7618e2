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

from ftibvs_jax.autodiff import resolve_grad_mode

from .figures import plot_comparison, redraw  # noqa: F401 (falsify.cli.redraw: documented)


def _setup():
    import jax
    jax.config.update("jax_enable_x64", True)      # the CLI switches x64, never the library


def _surrogate(prob) -> str:
    return prob.continuation.describe()


def run(prob, out_dir, log=print, figures=None, baseline=None, config=None, gallery=None) -> dict:
    """Run the search of ``[search] method`` (default the gradient search), the random
    baseline with the same rollouts, save confirmed failures; returns the summary.
    ``config``: the parsed config (with overrides) recorded in summary.json and run.json;
    ``gallery`` (default ``[output] gallery``): also the gallery of failure modes
    (``falsify.gallery.write_gallery``: DIR/gallery.csv, gallery.json, gallery/<id>/)."""
    from ftibvs_jax.study import atomic_json, claim_folder
    out = Path(out_dir)
    claim_folder(out, "falsify", None, {"name": prob.name, "config": config, "seed": prob.seed})
    figures = prob.figures if figures is None else figures
    baseline = prob.baseline if baseline is None else baseline
    mode = resolve_grad_mode(prob.grad_mode, prob.layout.dim)
    log(f"{prob.name}: {prob.layout.dim} searched parameters, search {prob.method}, {prob.starts} starts x "
        f"{prob.steps} steps, periods {list(prob.periods)}, surrogate: {_surrogate(prob)}, {mode} gradients"
        + (" (auto)" if prob.grad_mode == "auto" else ""))
    t0 = time.perf_counter()
    ratio, timing = _cost_ratio(prob, log)
    traces, walls = _search_and_baseline(prob, ratio, baseline, log)
    rows, saved = _save_failures(prob, traces, out, figures)
    _write_tables(out, rows, traces)
    gallery = prob.gallery if gallery is None else gallery
    modes = None
    if gallery:
        from .gallery import write_gallery
        modes = write_gallery(prob, [f for tr in traces for f in tr.found], out, prob.gallery_radius,
                              figures=figures, log=log)
    title = (f"{prob.name}: gradient falsification vs random sampling" if prob.method == "gradient"
             else f"{prob.name}: {prob.method} search vs random sampling")
    fig = Path(plot_comparison(traces, out / "comparison.png", title))
    summ = _summary(prob, traces, walls, rows, saved, modes, ratio, timing, config, t0)
    atomic_json(out / "summary.json", summ)
    _log_result(summ, prob.method, log)
    log(f"wrote {out}/summary.json, history.csv, {fig.name}, failures.csv, failures/ ({len(saved)} saved)")
    return summ


def _cost_ratio(prob, log) -> tuple[float, dict | None]:
    """(the cost of a gradient step in rollouts, its timing or None): none for a search
    without gradients, ``baseline.ratio`` when given, else measured on the starts."""
    import numpy as np

    from .methods import measure_train_ratio
    from .search import measure_ratio
    from .space import from_box, sample_valid
    rng = np.random.default_rng(prob.seed + 2)
    z = from_box(sample_valid(prob, prob.starts // len(prob.periods), rng), prob.low, prob.high)
    if prob.method in ("cem", "random"):  # no gradient: nothing to measure
        return 0.0, None
    if prob.ratio:                        # given: skip the measurement (and its extra compile)
        log(f"  cost of a gradient step: {prob.ratio:.2f} rollouts (baseline.ratio)")
        return prob.ratio, None
    ratio, timing = (measure_ratio if prob.method == "gradient" else measure_train_ratio)(prob, z)
    log(f"  cost of a gradient step: {ratio:.2f} rollouts (measured {timing['measured_ratio']:.2f}: "
        f"grad {timing['grad_s']:.2f} s, forward {timing['forward_s']:.2f} s for {len(z)} starts)")
    return ratio, timing


def _search_and_baseline(prob, ratio, baseline, log) -> tuple[list, list]:
    """([the search's trace, the random baseline's (when run)], their wall times in s): the
    baseline gets the rollouts the search spent."""
    from .methods import default_budget, run_method
    from .search import random_search
    tg = time.perf_counter()
    traces = [run_method(prob, prob.method, ratio, default_budget(prob, ratio), log=log)]
    walls = [time.perf_counter() - tg, 0.0]
    budget = traces[0].rollouts[-1] if traces[0].rollouts else 0.0
    if baseline and budget > 0 and prob.method != "random":
        tr0 = time.perf_counter()
        traces.append(random_search(prob, budget, log=log))
        walls[1] = time.perf_counter() - tr0
    return traces, walls


def _save_failures(prob, traces, out, figures) -> tuple[list, dict]:
    """(the rows of failures.csv, {id: save_failure's record}): every confirmed failure,
    the first ``max_saved`` of each method saved (replayable) under out/failures/<id>/."""
    from .failures import save_failure
    from .search import cause_name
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
    return rows, saved


def _write_tables(out, rows, traces):
    """out/failures.csv (``rows``) and out/history.csv (every trace, batch by batch), atomically."""
    import io

    from ftibvs_jax.study import atomic_write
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


def _per_method(prob, tr, wall, rows) -> dict:
    """summary.json's record of one method's trace."""
    from .search import distinct_failures
    rs = [r for r in rows if r["source"] == tr.method]
    return {"rollouts": tr.rollouts[-1] if tr.rollouts else 0, "failures": len(tr.found),
            "distinct_failures": distinct_failures(tr, prob.low, prob.high),
            "first_failure_after_rollouts": tr.found[0].rollouts if tr.found else None,
            "worst_margin": tr.worst[-1] if tr.worst else None,
            "by_cause": dict(Counter(r["cause"] for r in rs)),
            "by_kind_saved": dict(Counter(r["kind"] for r in rs if r["replay_matches"] != "")),
            "wall_s": round(wall, 2)}


def _summary(prob, traces, walls, rows, saved, modes, ratio, timing, config, t0) -> dict:
    """summary.json: the problem, the cost ratio, each method's record, the gallery, the saved
    failures, the config and the provenance."""
    from ftibvs_jax.study import provenance

    from .space import feasibility
    method = prob.method
    return {"name": prob.name, "description": prob.description, "parameters": list(prob.layout.names),
            "low": list(prob.layout.low), "high": list(prob.layout.high), "periods": list(prob.periods),
            "duration": prob.cfg.duration, "dt": prob.cfg.dt, "starts": prob.starts, "steps": prob.steps,
            "lr": prob.lr, "surrogate": _surrogate(prob), "grad_mode": resolve_grad_mode(prob.grad_mode, prob.layout.dim),
            "cost_ratio": ratio, "timing": timing, "feasible_fraction": feasibility(prob),
            "method": method, "budget": traces[0].rollouts[-1] if traces[0].rollouts else 0.0,
            method: _per_method(prob, traces[0], walls[0], rows),
            **({} if method == "random" else
               {"random": _per_method(prob, traces[1], walls[1], rows) if len(traces) > 1 else None}),
            "gallery": None if modes is None else [{k: m[k] for k in ("id", "cause", "size", "time", "source")}
                                                   for m in modes],
            "saved": sorted(saved), "all_replays_match": all(s["replay_matches"] for s in saved.values()),
            "wall_s": round(time.perf_counter() - t0, 2),
            "seed": prob.seed, "config": config,
            "provenance": provenance(config=config, seeds={"seed": prob.seed})}


def _log_result(summ, method, log):
    """The one line of the result: failures, rollouts, causes, worst margin (and the baseline's)."""
    g, r = summ[method], (summ["random"] if method != "random" else None)
    log(f"{method}: {g['failures']} failures in {g['rollouts']:.0f} rollouts {g['by_cause']}, worst margin "
        f"{g['worst_margin']:.4f}" + ("" if r is None else
                                      f"; random: {r['failures']} failures {r['by_cause']}, worst margin "
                                      f"{r['worst_margin']:.4f}"))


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
