"""``ftibvs-tune CONFIG --out DIR``: gradient tuning, the CMA-ES baseline, evaluation.

Writes into DIR: run.json (the config), checkpoint.npz and log.csv (resumable
gradient run), tuned.json (best gains), cmaes_log.csv, results.json and results.md
(tables: paper vs tuned gains on held-out, training and paper scenarios; cost against
rollouts for gradient vs CMA-ES), loss.png, trajectories_<paper>.png, errors_<paper>.png.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def compare(grad_hist: dict, cma: dict | None, rtol: float = 1e-3) -> dict:
    """Rollouts each method needs to reach the other's final (best) training loss, exactly
    and within a relative tolerance ``rtol`` (both reported)."""
    if cma is None:
        return {}
    hist = cma["history"] if "history" in cma else cma
    gl, gr = np.asarray(grad_hist["loss"]), np.asarray(grad_hist["rollouts"])
    cb, cr = np.asarray(hist["best"]), np.asarray(hist["rollouts"])
    g_best = np.minimum.accumulate(gl)
    cma_final, g_final = float(cb[-1]), float(g_best[-1])

    def first(r, v, target):
        i = np.flatnonzero(v <= target)
        return float(r[i[0]]) if i.size else None
    g_at = first(gr, g_best, cma_final)
    g_tol = first(gr, g_best, cma_final * (1 + rtol))
    c_at = first(cr, cb, g_final)
    c_tol = first(cr, cb, cma_final * (1 + rtol))
    frac = lambda a, b: (a / b) if (a is not None and b) else None
    return {"rtol": rtol, "cma_final_loss": cma_final, "cma_rollouts": float(cr[-1]), "grad_final_loss": g_final,
            "grad_rollouts": float(gr[-1]), "grad_rollouts_to_cma_final": g_at,
            "grad_rollouts_to_cma_final_rtol": g_tol, "cma_rollouts_to_cma_final_rtol": c_tol,
            "fraction_of_cma_rollouts": frac(g_at, float(cr[-1])),
            "fraction_rtol": frac(g_tol, c_tol),
            "cma_rollouts_to_grad_final": c_at}


def format_compare(c: dict) -> str:
    if not c:
        return ""
    s = ["\n**cost against rollouts (training loss)**\n",
         "| method | final loss | rollouts used | rollouts to reach the other's final loss |",
         "|---|---|---|---|",
         f"| gradient (Adam) | {c['grad_final_loss']:.4g} | {c['grad_rollouts']:.0f} | "
         f"{'%.0f' % c['grad_rollouts_to_cma_final'] if c['grad_rollouts_to_cma_final'] is not None else 'not reached'}"
         f" (to CMA-ES's) |",
         f"| CMA-ES | {c['cma_final_loss']:.4g} | {c['cma_rollouts']:.0f} | "
         f"{'%.0f' % c['cma_rollouts_to_grad_final'] if c['cma_rollouts_to_grad_final'] is not None else 'not reached'}"
         f" (to the gradient's) |"]
    fmt = lambda v: "not reached" if v is None else f"{v:.0f}"
    s.append(f"\nWithin {c['rtol']:.1%} of CMA-ES's final loss: gradient after {fmt(c['grad_rollouts_to_cma_final_rtol'])} "
             f"rollouts, CMA-ES itself after {fmt(c['cma_rollouts_to_cma_final_rtol'])}"
             + (f" (ratio {c['fraction_rtol']:.2f})." if c['fraction_rtol'] is not None else "."))
    if c["fraction_of_cma_rollouts"] is not None:
        s.append(f"\nThe gradient method reached CMA-ES's final loss with "
                 f"{100 * c['fraction_of_cma_rollouts']:.1f}% of CMA-ES's rollouts.")
    return "\n".join(s) + "\n"


def run(config, out, iters=None, cmaes=None, progress=True, figures=True) -> dict:
    """The whole pipeline (Python API of the CLI); returns the results dict."""
    import jax
    jax.config.update("jax_enable_x64", True)
    from .cmaes import run_cmaes
    from .evaluate import evaluate, format_tables, write_figures
    from ftibvs_jax.study import atomic_write

    from .config import check_iters, load_config
    from .problem import build_problem
    from .train import prepare_out, train

    config = load_config(config)
    check_iters(iters)
    out = Path(out)
    prepare_out(out, config)  # fails early for a folder of another run
    prob = build_problem(config)
    res = train(config, out, problem=prob, max_iters=iters, progress=progress)
    c = config.cmaes()
    use_cma = c["enabled"] if cmaes is None else cmaes
    cma = None
    if use_cma:
        from .cmaes import load_cmaes
        budget = c["budget_factor"] * res["rollouts"]
        cma = load_cmaes(out)   # a finished CMA-ES run of this folder (same config) is reused
        if cma is not None and abs(cma["budget_rollouts"] - budget) > 1e-6 * budget:
            cma = None
        if cma is not None:
            cma["best_gains"] = prob.obj.spec.values(cma["best_theta"])
    if use_cma and cma is None:
        cma = run_cmaes(prob, budget, c["sigma0"], c["popsize"], c["seed"],
                        out, progress, c["max_generations"])
    thetas = {"paper": prob.theta0, "gradient": res["best_theta"]}
    if cma is not None:
        thetas["cma-es"] = cma["best_theta"]
    tables = evaluate(prob, thetas)
    cmp = compare(res["history"], cma)
    result = {"name": config.name, "tuned": {"gradient": res["best_gains"],
                                              **({"cma-es": cma["best_gains"]} if cma else {})},
              "paper_gains": res["initial_gains"], "grad_cost": res["cost"], "comparison": cmp,
              "tables": tables, "train_report": prob.train.report,
              "heldout_report": prob.heldout.report if prob.heldout else None,
              "cmaes_popsize": cma["popsize"] if cma else None}
    atomic_write(out / "results.json", json.dumps(result, indent=1, default=float))
    md = [f"# {config.name}\n", config.raw.get("description", ""), "\n**gains**\n",
          "| parameter | paper | gradient |" + (" CMA-ES |" if cma else ""),
          "|---|---|---|" + ("---|" if cma else "")]
    for n in prob.obj.spec.names:
        md.append(f"| {n} | {res['initial_gains'][n]:.4g} | {res['best_gains'][n]:.4g} |"
                  + (f" {cma['best_gains'][n]:.4g} |" if cma else ""))
    gc = res["cost"]
    md.append(f"\nA gradient step is counted as {gc['ratio']:.2f} rollouts per scenario "
              f"(measured wall time of a training step {gc['grad_s']:.3f} s / forward {gc['forward_s']:.3f} s "
              f"on B = {prob.train.n}).\n")
    md.append(format_compare(cmp))
    md.append(format_tables(tables))
    atomic_write(out / "results.md", "\n".join(md))
    if figures:
        write_figures(out, prob, thetas, res["history"], cma["history"] if cma else None)
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="ftibvs-tune", description="Tune the FTIBVSC gains by gradient descent "
                                 "through batched rollouts, with a CMA-ES baseline and an evaluation.")
    ap.add_argument("config", help="tuning config TOML (or a shipped name: case1_tracking, obstacles_safety)")
    ap.add_argument("--out", required=True, help="output folder (resumes a killed run of the same config)")
    ap.add_argument("--iters", type=int, default=None, help="override optimizer.iters")
    ap.add_argument("--no-cmaes", action="store_true", help="skip the CMA-ES baseline")
    ap.add_argument("--no-figures", action="store_true")
    ap.add_argument("--quiet", action="store_true", help="no progress display")
    a = ap.parse_args(argv)
    try:
        result = run(a.config, a.out, a.iters, False if a.no_cmaes else None, not a.quiet, not a.no_figures)
    except ValueError as exc:
        print(f"ftibvs-tune: error: {exc}", file=sys.stderr)
        return 2
    print((Path(a.out) / "results.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
