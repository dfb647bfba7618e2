"""``ftibvs-tune CONFIG --out DIR``: gradient tuning, the CMA-ES baseline, evaluation.

Writes into DIR: run.json (the config and its provenance), checkpoint.npz and log.csv
(resumable gradient run), tuned.json (best gains), tuned_scenario.toml (the training base
scenario with the tuned gains: ``ftibvs simulate DIR/tuned_scenario.toml``; one
``tuned_scenario_<name>.toml`` per scenario when [train] lists several),
tuned_cmaes.json (CMA-ES's best gains, same format as tuned.json), cmaes_log.csv,
results.json and results.md (tables: initial vs tuned gains on held-out, training and
paper scenarios; cost against rollouts for gradient vs CMA-ES), loss.png,
trajectories_<paper>.png, errors_<paper>.png.

The gain sets are labelled ``initial`` (the gains of the training base scenario: for a
shipped scenario, the paper's), ``gradient`` and ``cma-es``.
``--duration``, ``--n`` and ``--seed`` override the training set's horizon, size and
sampling seed (a new run: another fingerprint, so another --out folder). Ctrl-C stops
the run with one line giving the command that resumes it.
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
from pathlib import Path

import numpy as np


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


def with_overrides(config, duration=None, n=None, seed=None):
    """The TuneConfig of ``config`` with the command-line overrides applied (checked again):
    ``duration`` (s) -> train.sim.duration (and heldout.sim.duration where [heldout] has
    its own [sim]); ``n`` -> train.n; ``seed`` -> train.seed and, for a sampled held-out
    set, heldout.seed = seed + 1000. ``n`` and ``seed`` need a sampled training set
    (train.base), not a fixed list (train.scenarios): ValueError naming the flag."""
    from .config import load_config
    cfg = load_config(config)
    if duration is None and n is None and seed is None:
        return cfg
    raw = copy.deepcopy(cfg.raw)
    t, h = raw["train"], raw.get("heldout")
    if duration is not None:
        t.setdefault("sim", {})["duration"] = duration
        if h is not None and "sim" in h:
            h["sim"]["duration"] = duration
    for flag, key, v in (("--n", "n", n), ("--seed", "seed", seed)):
        if v is None:
            continue
        if "scenarios" in t:
            raise ValueError(f"{flag}: the training set of {cfg.name!r} is a fixed list (train.scenarios); "
                             f"{flag} sets train.{key} of a sampled set (train.base): edit the list instead")
        if isinstance(v, bool) or not isinstance(v, int) or v < (1 if key == "n" else 0):
            raise ValueError(f"{flag} must be an integer >= {1 if key == 'n' else 0}, got {v!r}")
        t[key] = v
    if seed is not None and h is not None and "scenarios" not in h:
        h["seed"] = seed + 1000
    raw.setdefault("name", cfg.name)
    try:
        new = load_config(raw)
    except ValueError as exc:
        raise ValueError(f"{cfg.source or cfg.name} with the overrides: {exc}") from None
    new.source = cfg.source
    return new


def _resume_note(out: Path, config, iters) -> str | None:
    """'resuming OUT at iteration k of N' when ``out`` holds a checkpoint of this run."""
    from ftibvs_jax.study import resume_line

    from .train import CKPT_FILE, load_checkpoint
    ck = Path(out) / CKPT_FILE
    if not ck.exists():
        return None
    k = int(load_checkpoint(ck)["iteration"])
    total = int(iters if iters is not None else config.optimizer()["iters"])
    if k >= total:
        return f"ftibvs-tune: {out} holds the finished gradient run ({k} iterations): evaluating it again"
    return resume_line("ftibvs-tune", out, k, total, "iteration", CKPT_FILE)


def seeds_of(config) -> dict:
    """The seeds of a tuning run: the training and held-out samplers and CMA-ES."""
    t, h = config.raw["train"], config.raw.get("heldout")
    train_seed = None if "scenarios" in t else int(t.get("seed", 0))
    held = None
    if h is not None and "scenarios" not in h:
        held = int(h.get("seed", (train_seed or 0) + 1000))
    elif h is None and "scenarios" not in t:
        held = (train_seed or 0) + 1000
    return {"train": train_seed, "heldout": held, "cmaes": int(config.cmaes()["seed"])}


def run(config, out, iters=None, cmaes=None, progress=True, figures=True, log=None) -> dict:
    """The whole pipeline (Python API of the CLI); returns the results dict.
    ``log``: where the one-line notes go (resumed run, reused CMA-ES run); default stderr."""
    import jax
    jax.config.update("jax_enable_x64", True)
    from .evaluate import compare, evaluate, format_tables, write_figures, write_tuned_scenarios
    from ftibvs_jax.study import atomic_write, provenance

    from .config import check_iters, load_config
    from .problem import build_problem
    from .train import prepare_out, train

    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    config = load_config(config)
    check_iters(iters)
    out = Path(out)
    if prepare_out(out, config):  # fails early for a folder of another run
        note = _resume_note(out, config, iters)
        if note:
            log(note)
    prob = build_problem(config)
    res = train(config, out, problem=prob, max_iters=iters, progress=progress)
    use_cma = config.cmaes()["enabled"] if cmaes is None else cmaes
    cma = _cmaes_baseline(config, out, prob, res, progress, log) if use_cma else None
    # "initial": the gains of the training base scenario (the paper's for a shipped one)
    thetas = {"initial": prob.theta0, "gradient": res["best_theta"]}
    if cma is not None:
        thetas["cma-es"] = cma["best_theta"]
    scen = write_tuned_scenarios(out, config, res["best_gains"], "gradient", res["best_loss"])
    tables = evaluate(prob, thetas)
    cmp = compare(res["history"], cma)
    result = {"name": config.name, "tuned": {"gradient": res["best_gains"],
                                              **({"cma-es": cma["best_gains"]} if cma else {})},
              "initial_gains": res["initial_gains"], "tuned_scenarios": [p.name for p in scen],
              "grad_cost": res["cost"], "comparison": cmp,
              "tables": tables, "train_report": prob.train.report,
              "heldout_report": prob.heldout.report if prob.heldout else None,
              "cmaes_popsize": cma["popsize"] if cma else None,
              "provenance": provenance(config=config.raw, seeds=seeds_of(config))}
    atomic_write(out / "results.json", json.dumps(result, indent=1, default=float))
    md = _results_md(config, prob, res, cma, scen) + [format_compare(cmp), format_tables(tables)]
    atomic_write(out / "results.md", "\n".join(md))
    if figures:
        write_figures(out, prob, thetas, res["history"], cma["history"] if cma else None)
    return result


def _cmaes_baseline(config, out: Path, prob, res: dict, progress, log) -> dict:
    """The CMA-ES baseline at ``budget_factor`` x the gradient's rollouts: a finished run of
    this folder with the same budget is reused, else it runs; writes tuned_cmaes.json."""
    from ftibvs_jax.study import atomic_write

    from .cmaes import load_cmaes, run_cmaes
    c = config.cmaes()
    budget = c["budget_factor"] * res["rollouts"]
    cma = load_cmaes(out)   # a finished CMA-ES run of this folder (same config) is reused
    if cma is not None and abs(cma["budget_rollouts"] - budget) > 1e-6 * budget:
        cma = None
    if cma is not None:
        cma["best_gains"] = prob.obj.spec.values(cma["best_theta"])
        log(f"ftibvs-tune: reusing the finished CMA-ES run in {out} ({float(cma.get('rollouts', 0.0)):.0f} rollouts)")
    else:
        cma = run_cmaes(prob, budget, c["sigma0"], c["popsize"], c["seed"], out, progress, c["max_generations"])
    atomic_write(out / "tuned_cmaes.json", json.dumps({
        "name": config.name, "method": "cma-es", "best_loss": cma.get("best_loss"), "gains": cma["best_gains"],
        "initial_gains": res["initial_gains"], "theta": np.asarray(cma["best_theta"]).tolist(),
        "rollouts": cma.get("rollouts")}, indent=1, default=float))
    return cma


def _results_md(config, prob, res: dict, cma, scen) -> list:
    """results.md's head: the gains table, what "initial" is, the cost of a gradient step
    and how the gradient gains were found."""
    md = [f"# {config.name}\n", config.raw.get("description", ""), "\n**gains**\n",
          "| parameter | initial | gradient |" + (" CMA-ES |" if cma else ""),
          "|---|---|---|" + ("---|" if cma else "")]
    for n in prob.obj.spec.names:
        md.append(f"| {n} | {res['initial_gains'][n]:.4g} | {res['best_gains'][n]:.4g} |"
                  + (f" {cma['best_gains'][n]:.4g} |" if cma else ""))
    md.append(f"\n*initial*: the gains of the training base scenario ({_bases_text(config)}; for a shipped "
              f"scenario these are the paper's). The tuned gains as a scenario: "
              f"{', '.join('`' + p.name + '`' for p in scen)} (`ftibvs simulate {scen[0].name} --out DIR`, or "
              f"`ftibvs compare SCENARIO --gains tuned.json --out DIR`).\n")
    gc = res["cost"]
    fixed = float(config.optimizer()["cost_ratio"])
    md.append(f"\nA gradient step is counted as {gc['ratio']:.2f} rollouts per scenario "
              + (f"(fixed by optimizer.cost_ratio; measured here: " if fixed > 0 else "(measured: ")
              + f"wall time of a training step {gc['grad_s']:.3f} s / forward {gc['forward_s']:.3f} s "
              f"= {gc['measured_ratio']:.2f} on B = {prob.train.n}).\n")
    md.append(f"\n**How the gradient gains were found.** Estimator: {res['estimator']}. Law of the gradient's "
              f"rollouts: {res['surrogate']}"
              + (" (training mode: unfrozen rollouts, total law, smooth failure term)"
                 if res["training_mode"] else "")
              + ". Every reported loss, failure and the best iterate are the exact law's.\n")
    return md


def _bases_text(config) -> str:
    from .evaluate import train_bases
    return ", ".join(str(b) for b in train_bases(config))


def main(argv=None) -> int:
    from ftibvs_jax.study import add_version, run_main, shipped_names
    from ftibvs_jax.plotting import add_figure_args, use_figure_args  # --format, --dpi
    ap = argparse.ArgumentParser(prog="ftibvs-tune", description="Tune the FTIBVSC gains by gradient descent "
                                 "through batched rollouts, with a CMA-ES baseline and an evaluation.")
    add_version(ap)
    ap.add_argument("config", help="tuning config TOML, or a shipped name: "
                    + shipped_names(Path(__file__).parent / "configs"))
    ap.add_argument("--out", required=True, help="output folder (resumes a killed run of the same config)")
    ap.add_argument("--iters", type=int, default=None, help="override optimizer.iters")
    ap.add_argument("--duration", type=float, default=None, help="override the training (and held-out) horizon "
                    "train.sim.duration (s)")
    ap.add_argument("--n", type=int, default=None, help="override train.n, the number of training scenarios")
    ap.add_argument("--seed", type=int, default=None, help="override train.seed (a sampled held-out set gets "
                    "seed + 1000)")
    ap.add_argument("--no-cmaes", action="store_true", help="skip the CMA-ES baseline")
    ap.add_argument("--no-figures", action="store_true")
    add_figure_args(ap)
    ap.add_argument("--quiet", action="store_true", help="no progress display")
    a = ap.parse_args(argv)

    use_figure_args(a)

    def body():
        from ftibvs_jax.study.files import folder_lock, out_path
        out_path(a.out)
        config = with_overrides(a.config, a.duration, a.n, a.seed)
        with folder_lock(a.out):     # a second run into the same folder stops at once
            run(config, a.out, a.iters, False if a.no_cmaes else None, not a.quiet, not a.no_figures)
        print((Path(a.out) / "results.md").read_text())
        return 0
    # an OSError while writing (a read-only folder, a full disk) is one line too
    return run_main("ftibvs-tune", body, argv, resumable=True, errors=(ValueError, OSError))


if __name__ == "__main__":
    sys.exit(main())
