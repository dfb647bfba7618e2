"""The searches for rare failures against random sampling, over seeds, on one box (issue 20).

    python benchmarks/falsify_search.py falsify/configs/case2_rare.toml --seeds 3 --budget 3000
    python benchmarks/falsify_search.py falsify/configs/case2_edge.toml --seeds 3 --budget 3000 --json F
    python benchmarks/falsify_search.py --combine F1 F2      # the tables of two runs (seeds split)

Every method (``--methods``, default descent, mala, cem, random; ``falsify.methods.run_method``)
gets the same budget of counted rollouts per seed: a training-mode gradient of a batch of
starts or chains counts ``ratio`` rollouts per row (measured once per run by
``falsify.methods.measure_train_ratio`` at the config's ``search.starts``, or ``--ratio``),
its exact-law confirmation 1 more; CEM and random sampling count 1 per exact rollout. A
method stops at the first batch that reaches the budget (the table shows what each spent).
Per seed and method: confirmed failures (the exact law), distinct failures
(``falsify.search.distinct``: farther apart than 0.02 of the box in max norm), distinct
failures per 1,000 rollouts, the lowest exact normalised margin reached, wall time. The
summary gives each method's distinct failures per 1,000 rollouts over all seeds and the
ratio to random sampling's. ``--rate N`` first prints the box's random failure rate (N
uniform valid samples, exact law; ``benchmarks/falsify_margin.py``'s ``failure_rate``).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

METHODS = ("descent", "mala", "cem", "random")


def compare(path, seeds, budget, methods=METHODS, ratio=None, over=None, log=lambda *a: None) -> dict:
    from falsify import load_config
    from falsify.methods import measure_train_ratio, run_method
    from falsify.search import distinct_failures
    from falsify.space import from_box, sample_valid
    over = dict(over or {})
    prob = load_config(path, over)
    timing = None
    if ratio is None:
        if prob.ratio:
            ratio = prob.ratio
        elif any(m in ("descent", "mala", "gradient") for m in methods):
            z = from_box(sample_valid(prob, prob.starts, np.random.default_rng(prob.seed + 2)), prob.low, prob.high)
            ratio, timing = measure_train_ratio(prob, z)
        else:
            ratio = 2.0
    rows = []
    for s in seeds:
        p = load_config(path, {**over, "seed": int(s)})
        for m in methods:
            t0 = time.perf_counter()
            tr = run_method(p, m, ratio, budget, log=log)
            wall = time.perf_counter() - t0
            nd = distinct_failures(tr, p.low, p.high)
            spent = float(tr.rollouts[-1]) if tr.rollouts else 0.0
            rows.append({"seed": int(s), "method": m, "rollouts": spent, "failures": len(tr.found), "distinct": nd,
                         "distinct_per_1000": 1000 * nd / max(spent, 1e-9),
                         "lowest_margin": float(tr.worst[-1]) if tr.worst else float("inf"),
                         "first_failure_rollouts": tr.found[0].rollouts if tr.found else None,
                         "causes": sorted({int(f.status) for f in tr.found}), "wall_s": round(wall, 1)})
            print(f"seed {s} {m}: {nd} distinct / {len(tr.found)} failures in {spent:.0f} rollouts, lowest margin "
                  f"{rows[-1]['lowest_margin']:.4f} ({wall:.0f} s)", flush=True)
    return {"config": str(path), "budget": budget, "ratio": ratio, "timing": timing, "starts": prob.starts,
            "surrogate": prob.continuation.describe(), "objective": prob.objective, "tempering": prob.tempering,
            "cem_batch": prob.cem_batch, "methods": list(methods), "seeds": [int(s) for s in seeds], "rows": rows}


def format_tables(res: dict) -> str:
    rows = res["rows"]
    ratio = " / ".join(f"{r:.2f}" for r in res.get("ratio_per_part", [res["ratio"]]))
    out = [f"{res['config']}: budget {res['budget']:.0f} rollouts per method and seed, seeds {res['seeds']}; "
           f"a training-mode gradient = {ratio} rollouts per row (+1 exact confirmation), "
           f"{res['starts']} starts / chains, surrogate {res['surrogate']}, objective {res['objective']}, "
           f"MALA T = {res['tempering']}, CEM batch {res['cem_batch']}", "",
           "| method | rollouts (all seeds) | confirmed failures | distinct | distinct / 1000 rollouts "
           "(per seed min-max) | lowest exact margin (median over seeds) | ratio to random |",
           "|---|---|---|---|---|---|---|"]
    tot = {}
    for m in res["methods"]:
        rs = [r for r in rows if r["method"] == m]
        tot[m] = 1000 * sum(r["distinct"] for r in rs) / max(sum(r["rollouts"] for r in rs), 1e-9)
    for m in res["methods"]:
        rs = [r for r in rows if r["method"] == m]
        d = np.array([r["distinct_per_1000"] for r in rs])
        rr = tot.get("random", 0.0)
        ratio = (f"{tot[m] / rr:.1f}x" if rr else "random found none") if m != "random" else "1"
        out.append(f"| {m} | {sum(r['rollouts'] for r in rs):.0f} | {sum(r['failures'] for r in rs)} | "
                   f"{sum(r['distinct'] for r in rs)} | {tot[m]:.2f} ({d.min():.2f}-{d.max():.2f}) | "
                   f"{np.median([r['lowest_margin'] for r in rs]):.4f} | {ratio} |")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("config", nargs="?")
    ap.add_argument("--seeds", type=int, default=3, help="seeds FIRST..FIRST+S-1")
    ap.add_argument("--first-seed", type=int, default=0, help="the first seed (split a long run in two)")
    ap.add_argument("--combine", nargs="+", metavar="JSON",
                    help="print the tables of these --json files together (the same config and budget), run nothing")
    ap.add_argument("--budget", type=float, default=3000.0, help="counted rollouts per method and seed")
    ap.add_argument("--methods", default=",".join(METHODS), help="comma-separated (falsify.config.METHODS)")
    ap.add_argument("--ratio", type=float, help="the cost of a gradient row in rollouts (default: measured)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="config override, e.g. search.starts=32 (a number or a string)")
    ap.add_argument("--rate", type=int, default=0, help="first print the random failure rate of N samples")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--verbose", action="store_true")
    a = ap.parse_args(argv)
    if a.combine:
        a.config = a.config or ""
    import jax
    jax.config.update("jax_enable_x64", True)
    over = {}
    for it in a.set:
        k, _, v = it.partition("=")
        try:
            v = int(v)
        except ValueError:
            try:
                v = float(v)
            except ValueError:
                pass
        over[k] = v
    if a.combine:
        parts = [json.loads(Path(f).read_text())["compare"] for f in a.combine]
        res = {**parts[0], "rows": [r for p in parts for r in p["rows"]], "seeds": [s for p in parts for s in p["seeds"]],
               "ratio_per_part": [p["ratio"] for p in parts]}
        print(format_tables(res))
        return 0
    res = {}
    if a.rate:
        from falsify import load_config
        from falsify_margin import failure_rate
        t0 = time.perf_counter()
        fr = failure_rate(load_config(a.config, over), a.rate)
        res["rate"] = fr
        print(f"{a.config}: {fr['failures']} of {fr['n']} random samples fail under the exact law: "
              f"{100 * fr['rate']:.2f} % (95 % CI {100 * fr['ci95'][0]:.2f}-{100 * fr['ci95'][1]:.2f} %), "
              f"causes {fr['causes']} ({time.perf_counter() - t0:.0f} s)", flush=True)
    t0 = time.perf_counter()
    res["compare"] = compare(a.config, range(a.first_seed, a.first_seed + a.seeds), a.budget, tuple(a.methods.split(",")), a.ratio, over,
                             log=print if a.verbose else (lambda *x: None))
    res["wall_s"] = round(time.perf_counter() - t0, 1)
    print(format_tables(res["compare"]), f"\n({res['wall_s']:.0f} s)", flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
