"""`ftibvs-falsify CONFIG --out DIR`: gradient falsification vs random sampling.

Writes into DIR:
  summary.json      the config, the measured cost ratio, per method: rollouts, confirmed
                    failures, failures by cause and kind, worst exact margin, wall time;
  history.csv       method, batch, rollouts (cumulative), failures (cumulative), worst
                    normalised exact margin so far (0 = a failure);
  comparison.png    failures and worst margin against rollouts, both methods;
  failures.csv      every confirmed failure: id, source, cause, time, period, rollouts, kind,
                    replay check (saved ones);
  failures/<id>/    scenario.toml (replay with `ftibvs simulate FILE --out D`), summary.json
                    (cause, time, kind, geometry, parameters) and the four figures.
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
    c = prob.continuation
    return c.describe() if c is not None else f"smooth_sig {prob.smooth_sig}"


def plot_comparison(traces, path, title=""):
    """failures found and worst exact margin against rollouts (one line per method)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    for tr, c in zip(traces, ("tab:red", "tab:blue")):
        if not tr.rollouts:
            continue
        ax[0].step(tr.rollouts, tr.failures, where="post", color=c, label=tr.method)
        ax[1].step(tr.rollouts, tr.worst, where="post", color=c, label=tr.method)
    ax[0].set_xlabel("rollouts (gradient step = ratio x forward)")
    ax[0].set_ylabel("confirmed failures")
    ax[1].set_xlabel("rollouts")
    ax[1].set_ylabel("worst normalised exact margin so far (0 = failure)")
    ax[1].set_ylim(bottom=-0.02)
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(prob, out_dir, log=print, figures=None, baseline=None) -> dict:
    """Run the gradient search, the random baseline, save confirmed failures; returns the summary."""
    import io

    import numpy as np

    from ftibvs_jax.study import atomic_json, atomic_write, claim_folder

    from .failures import save_failure
    from .search import cause_name, distinct_failures, gradient_search, measure_ratio, random_search
    from .space import feasibility, from_box, sample_valid
    out = Path(out_dir)
    claim_folder(out, "falsify", None, {"name": prob.name})
    figures = prob.figures if figures is None else figures
    baseline = prob.baseline if baseline is None else baseline
    log(f"{prob.name}: {prob.layout.dim} searched parameters, {prob.starts} starts x {prob.steps} steps, "
        f"periods {list(prob.periods)}, surrogate: {_surrogate(prob)}, {prob.grad_mode} gradients")
    t0 = time.perf_counter()
    rng = np.random.default_rng(prob.seed + 2)
    z = from_box(sample_valid(prob, prob.starts // len(prob.periods), rng), prob.low, prob.high)
    if prob.ratio:                        # given: skip the measurement (and its extra compile)
        ratio, timing = prob.ratio, None
        log(f"  cost of a gradient step: {ratio:.2f} rollouts (baseline.ratio)")
    else:
        ratio, timing = measure_ratio(prob, z)
        log(f"  cost of a gradient step: {ratio:.2f} rollouts (measured {timing['measured_ratio']:.2f}: "
            f"grad {timing['grad_s']:.2f} s, forward {timing['forward_s']:.2f} s for {len(z)} starts)")
    tg = time.perf_counter()
    grad_tr = gradient_search(prob, ratio, log=log)
    t_grad = time.perf_counter() - tg
    budget = grad_tr.rollouts[-1] if grad_tr.rollouts else 0.0
    traces = [grad_tr]
    t_rand = 0.0
    if baseline and budget > 0:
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
    plot_comparison(traces, out / "comparison.png", f"{prob.name}: gradient falsification vs random sampling")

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
            "lr": prob.lr, "smooth_sig": prob.smooth_sig, "surrogate": _surrogate(prob), "grad_mode": prob.grad_mode,
            "cost_ratio": ratio, "timing": timing, "feasible_fraction": feasibility(prob),
            "gradient": per_method(grad_tr, t_grad),
            "random": per_method(traces[1], t_rand) if len(traces) > 1 else None,
            "saved": sorted(saved), "all_replays_match": all(s["replay_matches"] for s in saved.values()),
            "wall_s": round(time.perf_counter() - t0, 2)}
    atomic_json(out / "summary.json", summ)
    g, r = summ["gradient"], summ["random"]
    log(f"gradient: {g['failures']} failures in {g['rollouts']:.0f} rollouts {g['by_cause']}, worst margin "
        f"{g['worst_margin']:.4f}" + ("" if r is None else
                                      f"; random: {r['failures']} failures {r['by_cause']}, worst margin "
                                      f"{r['worst_margin']:.4f}"))
    log(f"wrote {out}/summary.json, history.csv, comparison.png, failures.csv, failures/ ({len(saved)} saved)")
    return summ


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="ftibvs-falsify", description=__doc__.split("\n")[0])
    ap.add_argument("config", help="falsification config (TOML), e.g. falsify/configs/case2.toml")
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--starts", type=int, help="override search.starts")
    ap.add_argument("--steps", type=int, help="override search.steps")
    ap.add_argument("--seed", type=int, help="override seed")
    ap.add_argument("--duration", type=float, help="override sim.duration (s)")
    ap.add_argument("--no-baseline", action="store_true", help="skip the random-sampling baseline")
    ap.add_argument("--no-figures", action="store_true", help="save failures without figures")
    args = ap.parse_args(argv)
    _setup()
    from .config import load_config
    over = {}
    for k, v in (("search.starts", args.starts), ("search.steps", args.steps), ("seed", args.seed),
                 ("sim.duration", args.duration)):
        if v is not None:
            over[k] = v
    try:
        prob = load_config(args.config, over)
    except ValueError as exc:
        print(f"ftibvs-falsify: {exc}", file=sys.stderr)
        return 2
    run(prob, args.out, figures=False if args.no_figures else None, baseline=False if args.no_baseline else None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
