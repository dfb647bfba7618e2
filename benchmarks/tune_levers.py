"""The levers of gradient tuning among obstacles, measured alone and together on the same
seeds (issue 19; docs/tuning.md "Levers"). Prints a table by lever and seed.

    python benchmarks/tune_levers.py [--config obstacles_soft] [--seeds 0 1 2] [--levers NAME ...]
        [--budget ROLLOUTS] [--out DIR]

For each seed s the training set is drawn with train.seed = s and the held-out set with
heldout.seed = 1000 + s. CMA-ES (the config's [cmaes] settings) runs once per seed with
``--cma-factor`` x the gradient budget; each lever runs the gradient tuner with the budget in
counted rollouts (its iterations = budget / the rollouts a step is counted as). Every number
is the exact law's: best exact training loss, the held-out loss and failure rate of the best
gains, and CMA-ES's best-so-far at the gradient's budget. Results are appended to
DIR/levers.jsonl (one line per run; a rerun skips what is there).
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from tuning.cmaes import run_cmaes  # noqa: E402
from tuning.config import load_config  # noqa: E402
from tuning.problem import build_problem  # noqa: E402
from tuning.train import train  # noqa: E402

EXACT_SURROGATE = {}
SOFT = {"select_tau": {"start": 0.1, "end": 0.01}, "smooth_sig": {"start": 0.05, "end": 0.005}}
LEVERS = {
    # name: (surrogate table, gradient table, optimizer overrides)
    "baseline": (SOFT, {}, {}),
    "exact": (EXACT_SURROGATE, {}, {}),
    "train": ({"training": True}, {}, {}),
    "clip": (SOFT, {"estimator": "clip"}, {}),
    "normalise": (SOFT, {"estimator": "normalise"}, {}),
    "log": (SOFT, {"estimator": "log"}, {}),
    "mom": (SOFT, {"estimator": "median_of_means"}, {}),
    "st": ({**SOFT, "straight_through": True}, {}, {}),
    "train+clip": ({"training": True}, {"estimator": "clip"}, {}),
    "train+soft+clip": ({"training": True, **SOFT}, {"estimator": "clip"}, {}),
    "zo": (EXACT_SURROGATE, {"zo_directions": 4, "mix": "zo"}, {}),
    "alpha": ({"training": True}, {"estimator": "clip", "zo_directions": 4}, {}),
    "alpha-soft": (SOFT, {"estimator": "clip", "zo_directions": 4}, {}),
    "event": ({"event_time": True}, {}, {}),
    "event+clip": ({"event_time": True}, {"estimator": "clip"}, {}),
    "event+soft+clip": ({"event_time": True, **SOFT}, {"estimator": "clip"}, {}),
    "event+soft+alpha": ({"event_time": True, **SOFT}, {"estimator": "clip", "zo_directions": 4}, {}),
    "clip-lr0.3": (SOFT, {"estimator": "clip"}, {"lr": 0.3}),
    "zo-lr0.3": (EXACT_SURROGATE, {"zo_directions": 4, "mix": "zo"}, {"lr": 0.3}),
    "alpha-soft-lr0.3": (SOFT, {"estimator": "clip", "zo_directions": 4}, {"lr": 0.3}),
    "exact-clip-lr0.3": (EXACT_SURROGATE, {"estimator": "clip"}, {"lr": 0.3}),
    "baseline-lr0.3": (SOFT, {}, {"lr": 0.3}),
    "clip-lr0.5": (SOFT, {"estimator": "clip"}, {"lr": 0.5}),
    "st-clip-lr0.3": ({**SOFT, "straight_through": True}, {"estimator": "clip"}, {"lr": 0.3}),
    "train-clip-lr0.3": ({"training": True}, {"estimator": "clip"}, {"lr": 0.3}),
    "zo-lr0.5": (EXACT_SURROGATE, {"zo_directions": 4, "mix": "zo"}, {"lr": 0.5}),
    "zo8-lr0.3": (EXACT_SURROGATE, {"zo_directions": 8, "mix": "zo"}, {"lr": 0.3}),
    "zo-soft-lr0.3": (SOFT, {"zo_directions": 4, "mix": "zo", "zo_law": "exact"}, {"lr": 0.3}),
    "clip+zo-fixed-lr0.3": (SOFT, {"estimator": "clip", "zo_directions": 4, "mix": "fixed", "alpha": 0.5}, {"lr": 0.3}),
    "st+train+clip": ({"training": True, **SOFT, "straight_through": True}, {"estimator": "clip"}, {}),
}


def with_seed(raw: dict, seed: int) -> dict:
    raw = copy.deepcopy(raw)
    raw["train"]["seed"] = seed
    raw.setdefault("heldout", {})["seed"] = 1000 + seed
    return raw


def lever_config(raw: dict, lever: str, iters: int) -> dict:
    sur, grad, opt = LEVERS[lever]
    raw = copy.deepcopy(raw)
    raw.pop("surrogate", None)
    if sur:
        raw["surrogate"] = copy.deepcopy(sur)
    raw["gradient"] = {"fd_scenarios": 2, **grad}
    raw["optimizer"] = {**raw["optimizer"], **opt, "iters": iters, "progress": False}
    raw["name"] = f"{raw.get('name', 'tune')}-{lever}"
    return raw


def per_iter(raw: dict, B: int, ratio: float) -> float:
    """Counted rollouts of one step at a fixed ratio, as tuning.train counts them."""
    cfg = load_config(raw)
    return ratio * B + cfg.estimator().extra_rollouts(B) + (B if cfg.continuation().enabled else 0)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="obstacles_soft")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--levers", nargs="+", default=list(LEVERS))
    ap.add_argument("--budget", type=float, default=13440.0, help="gradient budget in counted rollouts")
    ap.add_argument("--cma-factor", type=float, default=3.0)
    ap.add_argument("--ratio", type=float, default=7.0, help="rollouts a gradient step is counted as, / B")
    ap.add_argument("--out", default="levers_out")
    ap.add_argument("--table", action="store_true", help="only print the table of DIR/levers.jsonl")
    a = ap.parse_args(argv)
    if a.table:
        return table(Path(a.out) / "levers.jsonl")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    log = out / "levers.jsonl"
    done = {(r["lever"], r["seed"]) for r in map(json.loads, log.read_text().splitlines())} if log.exists() else set()
    base = load_config(a.config)
    for seed in a.seeds:
        raw = with_seed(base.raw, seed)
        raw["optimizer"]["cost_ratio"] = a.ratio
        prob = build_problem(load_config(raw))
        B = prob.train.n
        if ("cma-es", seed) not in done:
            t = time.perf_counter()
            c = base.cmaes()
            cma = run_cmaes(prob, a.cma_factor * a.budget, c["sigma0"], c["popsize"], c["seed"], None, False,
                            c["max_generations"])
            lh, ih = prob.loss(cma["best_theta"], "heldout")
            h = cma["history"]
            at = np.asarray(h["best"])[np.asarray(h["rollouts"]) <= a.budget]
            rec = {"lever": "cma-es", "seed": seed, "train_best": float(cma["best_loss"]),
                   "best_at_grad_budget": float(at.min()) if at.size else None,
                   "rollouts": float(np.asarray(h["rollouts"])[-1]), "held_loss": float(lh),
                   "held_fail": float(ih["n_fail"]) / prob.heldout.n, "wall_s": time.perf_counter() - t,
                   "theta": np.asarray(cma["best_theta"]).tolist()}
            with open(log, "a") as fh:
                fh.write(json.dumps(rec) + "\n")
            print(rec, flush=True)
        l0, i0 = prob.loss(prob.theta0, "heldout")
        if ("initial", seed) not in done:
            lt, _ = prob.loss(prob.theta0, "train")
            rec = {"lever": "initial", "seed": seed, "train_best": float(lt), "held_loss": float(l0),
                   "held_fail": float(i0["n_fail"]) / prob.heldout.n, "rollouts": 0.0}
            with open(log, "a") as fh:
                fh.write(json.dumps(rec) + "\n")
        for lever in a.levers:
            if (lever, seed) in done:
                continue
            t = time.perf_counter()
            cfg = lever_config(raw, lever, 1)
            iters = max(1, int(a.budget // per_iter(cfg, B, a.ratio)))
            cfg = load_config(lever_config(raw, lever, iters))
            with tempfile.TemporaryDirectory() as d:
                res = train(cfg, Path(d) / "run", problem=None, progress=False)
            lh, ih = prob.loss(res["best_theta"], "heldout")
            hist = res["history"]
            rec = {"lever": lever, "seed": seed, "iters": iters, "train_best": float(res["best_loss"]),
                   "train_first": float(hist["loss"][0]), "rollouts": float(res["rollouts"]),
                   "held_loss": float(lh), "held_fail": float(ih["n_fail"]) / prob.heldout.n,
                   "measured_ratio": res["cost"]["measured_ratio"],
                   "fd_rel_median": float(np.nanmedian(hist["h:fd_rel"])),
                   "dominance_median": float(np.nanmedian(hist["h:dominance"])),
                   "gmax_over_gmed": float(np.nanmedian(hist["h:g_max"] / np.maximum(hist["h:g_med"], 1e-300))),
                   "alpha_mean": float(np.nanmean(hist["h:alpha"])),
                   "estimator": res["estimator"], "surrogate": res["surrogate"], "wall_s": time.perf_counter() - t,
                   "theta": np.asarray(res["best_theta"]).tolist(), "theta0": np.asarray(prob.theta0).tolist()}
            with open(log, "a") as fh:
                fh.write(json.dumps(rec) + "\n")
            print(rec, flush=True)
    table(log)


def table(log: Path):
    rows = [json.loads(x) for x in log.read_text().splitlines()]
    # CMA-ES's best-so-far at the gradient's budget, as a row of its own
    rows += [dict(r, lever="cma-es at the gradient's budget", train_best=r["best_at_grad_budget"])
             for r in rows if r["lever"] == "cma-es" and r.get("best_at_grad_budget") is not None]
    levers = list(dict.fromkeys(r["lever"] for r in rows))
    seeds = sorted({r["seed"] for r in rows})
    print("\n| lever | " + " | ".join(f"seed {s}: train best / held loss / held fail" for s in seeds) + " | mean held loss | mean held fail |")
    print("|---|" + "---|" * (len(seeds) + 2))
    for lv in levers:
        cells, hl, hf = [], [], []
        for s in seeds:
            r = [x for x in rows if x["lever"] == lv and x["seed"] == s]
            if not r:
                cells.append("-")
                continue
            r = r[-1]
            if r["lever"].startswith("cma-es at"):
                cells.append(f"{r['train_best']:.3f} / - / -")
                continue
            cells.append(f"{r['train_best']:.3f} / {r['held_loss']:.3f} / {100 * r['held_fail']:.1f}%")
            hl.append(r["held_loss"])
            hf.append(r["held_fail"])
        mean = (f"{np.mean(hl):.3f} | {100 * np.mean(hf):.1f}%" if hl else "- | -")
        print(f"| {lv} | " + " | ".join(cells) + f" | {mean} |")


if __name__ == "__main__":
    sys.exit(main())
