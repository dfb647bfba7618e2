"""Gradient falsification against random sampling on one box, over seeds (printed tables).

    python benchmarks/falsify_margin.py falsify/configs/case2_rare.toml --rate 2048
    python benchmarks/falsify_margin.py falsify/configs/case2_rare.toml --seeds 5 [--json F]

``--rate N``: the failure rate of N uniform valid random samples of the box (exact law),
with its 95 % Wilson interval and causes: how rare failures are in this box.

``--seeds S``: for each seed, the gradient search (``falsify.search.gradient_search``, the
config's surrogate and continuation) and random sampling with the same number of counted
rollouts (a gradient step = the measured cost ratio, measured once and used for every
seed; its exact confirmation 1 more). Per seed and method: confirmed failures, distinct
failures (``falsify.search.distinct``: farther apart than 0.02 of the box in max norm),
distinct failures per rollout, and the measure that does not need a failure to be found:
the lowest exact normalised safety margin (``ftibvs_jax.metrics.worst_margin``; 0 = a
failure) reached within the budget. Every number is the exact law's.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def wilson(k: int, n: int, z: float = 1.96):
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


def failure_rate(prob, n: int, seed: int = 12345) -> dict:
    """Failure rate of n uniform valid samples of the box under the exact law (batches of 64)."""
    import ftibvs_jax as fj
    from ftibvs_jax import metrics
    from falsify.search import _exact
    from falsify.space import from_box, sample_valid
    rng = np.random.default_rng(seed)
    ctrl = fj.FTIBVSC()
    st_all, m_all = [], []
    per_period = {}
    done = 0
    while done < n:
        for p in prob.periods:
            Z = from_box(sample_valid(prob, 64, rng), prob.low, prob.high)
            _, st, _, run = _exact(prob, p, Z, ctrl)
            st_all.append(np.asarray(st))
            m_all.append(metrics.worst_margin(run, st))
            per_period.setdefault(p, []).append(np.asarray(st))
            done += 64
    st, m = np.concatenate(st_all), np.concatenate(m_all)
    k = int(np.sum(st != 0))
    causes = {fj.STATUS_NAMES[s]: int(np.sum(st == s)) for s in np.unique(st) if s != 0}
    lo, hi = wilson(k, st.size)
    return {"n": int(st.size), "failures": k, "rate": k / st.size, "ci95": [lo, hi], "causes": causes,
            "margin_quantiles": {q: float(np.quantile(m, q)) for q in (0.0, 0.01, 0.1, 0.5)}}


def at_budget(tr, budget: float) -> float:
    """The lowest exact margin a trace reached within ``budget`` rollouts."""
    r, w = np.asarray(tr.rollouts), np.asarray(tr.worst)
    i = np.flatnonzero(r <= budget * (1 + 1e-9))
    return float(w[i[-1]]) if i.size else float("inf")


def compare_seeds(path, seeds, log=lambda *a: None, starts=None, steps=None) -> dict:
    """Gradient vs random over ``seeds`` (see the module doc); returns rows and the ratio."""
    from falsify import load_config
    from falsify.search import distinct_failures, gradient_search, measure_ratio, random_search
    from falsify.space import from_box, sample_valid
    over = {k: v for k, v in (("search.starts", starts), ("search.steps", steps)) if v is not None}
    prob = load_config(path, over)
    z = from_box(sample_valid(prob, prob.starts // len(prob.periods), np.random.default_rng(prob.seed + 2)),
                 prob.low, prob.high)
    ratio, timing = (prob.ratio, None) if prob.ratio else measure_ratio(prob, z)
    rows = []
    for s in seeds:
        p = load_config(path, {**over, "seed": int(s)})
        t0 = time.perf_counter()
        g = gradient_search(p, ratio, log=log)
        tg = time.perf_counter() - t0
        budget = g.rollouts[-1]
        t0 = time.perf_counter()
        r = random_search(p, budget, log=log)
        tr = time.perf_counter() - t0
        for tr_, name, wall in ((g, "gradient", tg), (r, "random", tr)):
            nd = distinct_failures(tr_, p.low, p.high)
            rows.append({"seed": int(s), "method": name, "rollouts": float(tr_.rollouts[-1]),
                         "failures": len(tr_.found), "distinct": nd, "distinct_per_rollout": nd / tr_.rollouts[-1],
                         "lowest_margin": at_budget(tr_, budget),
                         "lowest_margin_half": at_budget(tr_, budget / 2),
                         "first_failure_rollouts": tr_.found[0].rollouts if tr_.found else None,
                         "wall_s": round(wall, 1)})
        log(f"seed {s}: gradient {rows[-2]['distinct']} distinct / {rows[-2]['failures']} failures, margin "
            f"{rows[-2]['lowest_margin']:.4f}; random {rows[-1]['distinct']} / {rows[-1]['failures']}, margin "
            f"{rows[-1]['lowest_margin']:.4f} ({budget:.0f} rollouts each)")
    return {"config": str(path), "ratio": ratio, "timing": timing, "starts": prob.starts, "steps": prob.steps,
            "continuation": prob.continuation.describe() if prob.continuation else f"smooth_sig {prob.smooth_sig}",
            "rows": rows}


def format_tables(res: dict) -> str:
    rows = res["rows"]
    out = [f"{res['config']}: {res['starts']} starts x {res['steps']} steps, a gradient step = "
           f"{res['ratio']:.2f} rollouts (+1 exact confirmation), surrogate: {res['continuation']}", "",
           "| seed | method | rollouts | confirmed failures | distinct | distinct / 1000 rollouts | "
           "lowest exact margin (budget / 2) | lowest exact margin (budget) |",
           "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['seed']} | {r['method']} | {r['rollouts']:.0f} | {r['failures']} | {r['distinct']} | "
                   f"{1000 * r['distinct_per_rollout']:.2f} | {r['lowest_margin_half']:.4f} | {r['lowest_margin']:.4f} |")
    out += ["", "| method | distinct / 1000 rollouts: total (per seed min-max) | lowest exact margin: median "
            "(min-max over seeds) | seeds with a failure |", "|---|---|---|---|"]
    for m in ("gradient", "random"):
        rs = [r for r in rows if r["method"] == m]
        d = np.array([r["distinct_per_rollout"] for r in rs]) * 1000
        tot = 1000 * sum(r["distinct"] for r in rs) / sum(r["rollouts"] for r in rs)
        lm = np.array([r["lowest_margin"] for r in rs])
        out.append(f"| {m} | {tot:.2f} ({d.min():.2f}-{d.max():.2f}) | {np.median(lm):.4f} "
                   f"({lm.min():.4f}-{lm.max():.4f}) | {sum(r['failures'] > 0 for r in rs)}/{len(rs)} |")
    g = sum(r["distinct"] for r in rows if r["method"] == "gradient")
    rd = sum(r["distinct"] for r in rows if r["method"] == "random")
    out.append(f"\ndistinct failures per rollout, gradient / random: "
               + (f"{g / rd:.1f}x" if rd else f"{g} against 0 (random found none)"))
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("config", nargs="?", default="falsify/configs/case2_rare.toml")
    ap.add_argument("--rate", type=int, default=0, help="print the failure rate of this many random samples")
    ap.add_argument("--seeds", type=int, default=0, help="gradient vs random over this many seeds (0..S-1)")
    ap.add_argument("--starts", type=int, help="override search.starts")
    ap.add_argument("--steps", type=int, help="override search.steps")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--verbose", action="store_true")
    a = ap.parse_args(argv)
    import jax
    jax.config.update("jax_enable_x64", True)
    from falsify import load_config
    res = {}
    if a.rate:
        t0 = time.perf_counter()
        fr = failure_rate(load_config(a.config), a.rate)
        res["rate"] = fr
        print(f"{a.config}: {fr['failures']} of {fr['n']} random samples fail under the exact law: "
              f"{100 * fr['rate']:.2f} % (95 % CI {100 * fr['ci95'][0]:.2f}-{100 * fr['ci95'][1]:.2f} %), "
              f"causes {fr['causes']}; margin quantiles {fr['margin_quantiles']} "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
    if a.seeds:
        cmp = compare_seeds(a.config, range(a.seeds), log=print if a.verbose else (lambda *x: None),
                            starts=a.starts, steps=a.steps)
        res["compare"] = cmp
        print(format_tables(cmp), flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
