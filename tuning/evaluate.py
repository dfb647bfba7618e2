"""Evaluation of tuned gains against the initial ones: tables, figures, tuned scenarios.

``evaluate(prob, thetas)`` runs every labelled z (e.g. {"initial": theta0, "gradient": ...,
"cma-es": ...}) on the held-out set, the training set and the paper's scenarios (at
their own horizon) and returns {set: {label: row}} where a row holds the objective's
cost (same weights and normalisers as training), the failure rate and the sweeps'
metrics (means over scenarios; margins as minima over scenarios).
The label ``initial`` is used for the starting gains whatever the base scenario (a
user's own scenario or a shipped one, whose gains are the paper's).
``write_figures`` draws the loss curves (cost against counted rollouts) and the
before/after trajectories and errors of a paper scenario (matplotlib, Agg, imported
lazily). ``write_tuned_scenarios`` writes each training base scenario with the tuned
gains (``tuned_scenario.toml``), loadable by ``ftibvs_jax.load``.
"""
from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import ftibvs_jax as fj
from ftibvs_jax import metrics

from .objective import Objective, loss_fn

# Metric columns of a row, named by ftibvs_jax.metrics and reduced over the scenarios by
# metrics.aggregate (margins: minimum; peaks: maximum; final errors: mean |e|; others: mean).
METRIC_NAMES = ("rms_error_m", "rms_error_n", "itae_m", "itae_n", "settle_m", "settle_n", "final_error_m",
                "final_error_n", "effort", "peak_v", "peak_omega") + tuple(f"min_{k}" for k in metrics.MARGIN_NAMES)
COLUMNS = ("cost", "fail_rate", "n") + METRIC_NAMES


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


def summary_row(info, cfg: fj.SimConfig) -> dict:
    """One table row from a loss info dict (NumPy): cost, failure rate and causes, and the
    aggregated metrics ``METRIC_NAMES``."""
    st = np.asarray(info["status"])
    run = fj.Running(**{k: np.asarray(info[k]) for k in ("mins", "ints", "peaks", "settle", "final_error", "n_ok")})
    named = metrics.named(run, cfg.control_period)
    return {"cost": float(np.mean(np.asarray(info["cost"], np.float64))), "fail_rate": float(np.mean(st != 0)),
            "n": int(st.size), "failures": {fj.STATUS_NAMES[s]: int(np.sum(st == s)) for s in np.unique(st) if s != 0},
            **metrics.aggregate({k: named[k] for k in METRIC_NAMES})}


def _paper_sets(prob):
    names = prob.config.raw.get("paper", {}).get("scenarios", [])
    sim = dict(prob.config.raw.get("paper", {}).get("sim", {}))
    out = []
    for nm in names:
        sc, cfg, _ = fj.load(nm)
        cfg = cfg.replace(**sim).replace(record_every=0, checkpoint=False, smooth_sig=prob.obj.cfg.smooth_sig)
        out.append((Path(str(nm)).stem, sc, cfg))
    return out


def evaluate(prob, thetas: dict) -> dict:
    """{set name: {label: row}} for the held-out, training and paper scenario sets."""
    res = {}
    sets = [("heldout", "heldout")] if prob.heldout is not None else []
    sets.append(("train", "train"))
    for name, which in sets:
        res[name] = {}
        for label, th in thetas.items():
            _, info = prob.loss(th, which)
            res[name][label] = summary_row(jax.device_get(info), prob.obj.cfg)
    for nm, sc, cfg in _paper_sets(prob):
        obj = Objective(cfg, prob.obj.spec, prob.obj.weights)
        dtype = jnp.dtype(cfg.dtype)
        batch = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype)[None], sc)
        gains = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), sc.gains)
        res[f"paper:{nm}"] = {}
        for label, th in thetas.items():
            _, info = loss_fn(obj)(jnp.asarray(th, dtype), gains, batch, jnp.asarray(prob.scales, dtype),
                                   jnp.zeros((1, 2), jnp.uint32), prob.controller)
            res[f"paper:{nm}"][label] = summary_row(jax.device_get(info), cfg)
    return res


def train_bases(config) -> list[str]:
    """The training base scenarios of a tuning config: [train.base] or the distinct
    entries of train.scenarios (names or paths, in order)."""
    t = config.raw["train"]
    if "scenarios" in t:
        return list(dict.fromkeys(str(s) for s in t["scenarios"]))
    return [str(t["base"])]


def tuned_scenario_names(bases) -> list[str]:
    """File names of the tuned scenarios: ``tuned_scenario.toml`` for one base, else
    ``tuned_scenario_<stem>.toml`` per base (made distinct with _2, _3)."""
    if len(bases) == 1:
        return ["tuned_scenario.toml"]
    out = []
    for b in bases:
        stem, k = Path(b).stem, 2
        name = f"tuned_scenario_{stem}.toml"
        while name in out:
            name, k = f"tuned_scenario_{stem}_{k}.toml", k + 1
        out.append(name)
    return out


def write_tuned_scenarios(out, config, gains: dict, method: str = "gradient", loss=None) -> list[Path]:
    """Write each training base scenario with ``gains`` ({"K1[0]": ...}, tuned.json's
    names) into ``out`` (``tuned_scenario_names``): the base file's own [sim], tables and
    marks, the tuned entries replaced (``ftibvs_jax.with_gains``), a header comment with
    the config, method and provenance. Returns the paths."""
    from ftibvs_jax.study import atomic_write, git_info, package_version
    out = Path(out)
    paths = []
    g = git_info()
    for base, fname in zip(train_bases(config), tuned_scenario_names(train_bases(config))):
        sc, cfg, meta = fj.load(base)
        sc = fj.with_gains(sc, gains)
        name = meta.get("name") or Path(base).stem
        desc = (f"{name} with the gains tuned by ftibvs-tune {config.name!r} ({method}"
                + (f", best training loss {float(loss):.6g}" if loss is not None else "") + ")")
        meta = dict(meta, name=f"{name}_tuned", description=desc + (f"; {meta['description']}"
                                                                     if meta.get("description") else ""))
        head = [f"# {desc}.", f"# base scenario: {base}; tuned entries: {', '.join(gains)}",
                f"# ftibvs-jax {package_version()}" + ("" if g is None else f", git {g['commit']}"
                                                       + (" (dirty)" if g["dirty"] else "")),
                f"# run it: ftibvs simulate {out / fname} --out DIR"]
        atomic_write(out / fname, "\n".join(head) + "\n" + fj.dumps(sc, cfg, meta))
        paths.append(out / fname)
    return paths


def format_tables(res: dict) -> str:
    """Markdown tables (one per scenario set) of ``evaluate``'s result."""
    cols = ("cost", "fail_rate", "rms_error_m", "rms_error_n", "itae_m", "itae_n", "settle_m", "settle_n", "effort",
            "peak_v", "min_leader", "min_obstacle", "min_boundary")
    lines = []
    for name, rows in res.items():
        n = next(iter(rows.values()))["n"]
        lines.append(f"\n**{name}** ({n} scenario{'s' if n > 1 else ''})\n")
        lines.append("| gains | " + " | ".join(cols) + " | failures |")
        lines.append("|---" * (len(cols) + 2) + "|")
        for label, r in rows.items():
            cells = []
            for c in cols:
                v = r[c]
                cells.append("inf" if v == math.inf else f"{v:.4g}")
            fails = ", ".join(f"{k} {v}" for k, v in r["failures"].items()) or "-"
            lines.append(f"| {label} | " + " | ".join(cells) + f" | {fails} |")
    return "\n".join(lines) + "\n"


def plot_loss(grad_hist: dict | None, cma_hist: dict | None, path, rtol: float = 1e-3) -> str:
    """loss.<format>: training loss against counted rollouts, gradient (Adam) and CMA-ES.

    Left: the loss (log-log); the y axis spans the gradient's iterates and CMA-ES's best so
    far, and CMA-ES generation means above it (a diverged population spikes by orders of
    magnitude) are drawn as triangles on the top edge, the largest value written there.
    Right: the excess of each method's best-so-far loss over CMA-ES's final loss, relative,
    with the ``rtol`` line and the rollouts at which each method first comes within it (the
    numbers ``compare`` reports).
    Args: the histories of ``read_log`` (``rollouts``, ``loss`` / ``best``, ``mean`` [K]); path.
    """
    from ftibvs_jax.plotting import pyplot, save_figure
    plt = pyplot()
    g = grad_hist if grad_hist is not None and len(grad_hist["loss"]) else None
    c = cma_hist if cma_hist is not None and len(cma_hist["best"]) else None
    two = g is not None and c is not None
    fig, axes = plt.subplots(1, 2 if two else 1, figsize=(11.0 if two else 6.0, 4.0), squeeze=False)
    ax = axes[0, 0]
    core = []
    if g is not None:
        gr, gl = np.asarray(g["rollouts"]), np.asarray(g["loss"])
        ax.plot(gr, gl, "-o", ms=3, color="tab:blue", label="gradient (Adam): loss at iterate")
        core.append(gl)
    if c is not None:
        cr, cb, cm = np.asarray(c["rollouts"]), np.asarray(c["best"]), np.asarray(c["mean"])
        ax.plot(cr, cb, "-", color="tab:orange", label="CMA-ES: best so far")
        core.append(cb)
    vals = np.concatenate([v[np.isfinite(v) & (v > 0)] for v in core]) if core else np.ones(1)
    lo, hi = vals.min() / 1.15, vals.max() * 1.6
    if c is not None:
        ok = np.isfinite(cm) & (cm > 0)
        ax.plot(cr[ok], np.minimum(cm[ok], hi), ":", color="tab:green", alpha=0.8, label="CMA-ES: generation mean")
        off = ok & (cm > hi)
        if off.any():
            ax.plot(cr[off], np.full(off.sum(), hi), "^", color="tab:green", ms=5, clip_on=False,
                    label=f"generation mean off scale ({int(off.sum())}; max {cm[off].max():.3g})")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_ylim(lo, hi)
    from matplotlib.ticker import LogLocator, NullFormatter, ScalarFormatter
    ax.yaxis.set_major_locator(LogLocator(subs=(1.0, 1.5, 2.0, 3.0, 5.0, 7.0)))
    ax.yaxis.set_major_formatter(ScalarFormatter())
    ax.yaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("counted rollouts (a gradient step = its counted ratio x B)")
    ax.set_ylabel("training loss")
    ax.set_title("training loss", fontsize=10)
    below = dict(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2, fontsize=7)
    ax.legend(**below)
    ax.grid(alpha=0.3, which="both")
    if two:
        ax = axes[0, 1]
        cmp = compare(g, {"history": c}, rtol)
        target = cmp["cma_final_loss"]
        floor = rtol / 30
        for r, best, col, nm in ((gr, np.minimum.accumulate(gl), "tab:blue", "gradient (Adam)"),
                                 (cr, cb, "tab:orange", "CMA-ES")):
            ax.plot(r, np.maximum((best - target) / target, floor), "-", color=col, label=f"{nm}: best so far")
        ax.axhline(rtol, color="k", ls="--", lw=0.9, label=f"{rtol:.1%} of CMA-ES's final loss")
        for key, col, nm in (("grad_rollouts_to_cma_final_rtol", "tab:blue", "gradient"),
                             ("cma_rollouts_to_cma_final_rtol", "tab:orange", "CMA-ES")):
            if cmp[key] is not None:
                ax.axvline(cmp[key], color=col, ls=":", lw=1.0)
                ax.annotate(f"{nm}: {cmp[key]:,.0f}", (cmp[key], rtol), xytext=(4, 6), textcoords="offset points",
                            fontsize=7, color=col, rotation=90, va="bottom")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_ylim(floor / 1.5, None)
        ticks = [t for t in ax.get_yticks() if floor * 1.5 < t <= ax.get_ylim()[1]]
        ax.set_yticks(ticks + [floor], [f"$10^{{{np.log10(t):.0f}}}$" for t in ticks] + ["0"])   # floor = reached
        ax.set_ylim(floor / 1.5, None)
        ax.set_xlabel("counted rollouts")
        ax.set_ylabel("(best loss - CMA-ES final) / CMA-ES final")
        ratio = cmp["fraction_rtol"]
        ax.set_title(f"within {rtol:.1%} of CMA-ES's final loss {target:.4g}"
                     + (f": rollout ratio {ratio:.2f}" if ratio is not None else ""), fontsize=10)
        ax.legend(**below)
        ax.grid(alpha=0.3, which="both")
    return save_figure(fig, path, dpi=120)


def write_figures(out, prob, thetas: dict, grad_hist: dict | None = None, cma_hist: dict | None = None) -> list:
    """loss, trajectories_<paper> and errors_<paper> figures (``--format``, default png)."""
    from ftibvs_jax import plotting
    plt = plotting.pyplot()

    out = Path(out)
    files = []
    if grad_hist is not None or cma_hist is not None:
        files.append(Path(plot_loss(grad_hist, cma_hist, out / "loss.png")))
    styles = ("-", "-.", ":", (0, (6, 2)))   # the betas are thin dashed
    for nm, sc, cfg in _paper_sets(prob):
        cfg = cfg.replace(record_every=max(1, int(round(0.05 / cfg.control_period))))
        recs = {}
        for label, th in thetas.items():
            g = prob.obj.spec.gains_of(jnp.asarray(th), jax.tree_util.tree_map(jnp.asarray, sc.gains))
            r = fj.simulate(sc.replace(gains=jax.device_get(g)), cfg, prob.controller)
            recs[label] = r
        fig, ax = plt.subplots(figsize=(6, 5))
        first = next(iter(recs.values()))
        ax.plot(first.record["leader"][:, 0], first.record["leader"][:, 1], "k-", lw=1, label="leader")
        for i, (label, r) in enumerate(recs.items()):
            ax.plot(r.record["follower"][:, 0], r.record["follower"][:, 1], ls=styles[i % len(styles)],
                    label=f"follower ({label}, {r.status_name})")
        plotting.draw_obstacles(ax, sc, color="gray", alpha=0.5)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        plotting.legend_outside(ax)
        ax.set_title(f"{plotting.plain(nm)}: trajectories", fontsize=10)
        files.append(Path(plotting.save_figure(fig, out / f"trajectories_{nm}.png", dpi=120)))
        fig, axs = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
        for i, (label, r) in enumerate(recs.items()):
            t, e, b = r.record["t"], r.record["error"], r.record["beta"]
            for k, ax in enumerate(axs):
                line, = ax.plot(t, e[:, k], ls=styles[i % len(styles)], lw=1.6, label=label)
                ax.plot(t, b[:, 2 * k], "--", color=line.get_color(), lw=0.8)
                ax.plot(t, b[:, 2 * k + 1], "--", color=line.get_color(), lw=0.8)
        axs[0].set_ylabel("$e_m$ (px)")
        axs[1].set_ylabel("$e_n$ (px)")
        axs[1].set_xlabel("t (s)")
        for ax in axs:
            ax.grid(alpha=0.3)
        plotting.legend_outside(axs[0])
        axs[0].set_title(rf"{plotting.plain(nm)}: errors (solid) and boundaries $\beta$ (thin dashed, same colour)", fontsize=10)
        files.append(Path(plotting.save_figure(fig, out / f"errors_{nm}.png", dpi=120)))
    return files
