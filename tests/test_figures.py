"""Figures (issue 12): --format png|pdf|svg and --dpi on every figure command, legend entries
for obstacles and safe circles, units on the sweep histograms, per-bin n on the failure-rate
plots, the compare legend outside the curves, the tuning loss clipped, the falsification
comparison. Tiny synthetic records and tables, Agg backend, no simulation."""
from __future__ import annotations

import csv
import types

import numpy as np
import pytest
from PIL import Image

import ftibvs_jax as fj
from ftibvs_jax import plotting

MAGIC = {"png": b"\x89PNG", "pdf": b"%PDF", "svg": b"<?xml"}


@pytest.fixture(scope="module")
def case2():
    """The shipped Case II scenario (4 obstacles) and a 40-instant synthetic record."""
    sc, cfg, _ = fj.load("case2")
    T = 40
    t = np.linspace(0.0, 4.0, T)
    L = np.stack([t, np.zeros(T), np.zeros(T)], 1)
    F = np.stack([t - 3.0, 0.1 * np.sin(t), np.zeros(T)], 1)
    rec = {"t": t, "leader": L, "follower": F, "error": np.stack([-100 * np.exp(-t), 5 * np.exp(-t)], 1),
           "beta": np.tile([-200.0, 100.0, -20.0, 30.0], (T, 1)), "control": np.ones((T, 2)),
           "h_hat": np.full(T, 0.25), "vartheta_hat": np.full(T, 3.0), "status": np.zeros(T, int)}
    return sc, cfg, rec


@pytest.fixture(autouse=True)
def _default_options():
    """Each test starts (and leaves) the process-wide figure options at png / own dpi."""
    plotting.use_figure_args(types.SimpleNamespace())
    yield
    plotting.use_figure_args(types.SimpleNamespace())


@pytest.fixture
def captured(monkeypatch):
    """save_figure replaced by a recorder of (figure, path): the figure stays open to inspect."""
    figs = []

    def keep(fig, path, dpi=None, fmt=None):
        figs.append((fig, str(plotting.figure_path(path, fmt))))
        return str(plotting.figure_path(path, fmt))
    monkeypatch.setattr(plotting, "save_figure", keep)
    yield figs
    for fig, _ in figs:
        plotting.pyplot().close(fig)


def _texts(fig) -> list[str]:
    import matplotlib.text
    return [a.get_text() for a in fig.findobj(matplotlib.text.Text) if a.get_text()]


def _legend_labels(ax) -> list[str]:
    leg = ax.get_legend()
    return [t.get_text() for t in leg.get_texts()] if leg is not None else []


# ------------------------------------------------------------------ format and dpi

def test_save_all_writes_the_four_figures_in_the_format(case2, tmp_path):
    sc, _, rec = case2
    with plotting.figure_options("svg"):
        paths = plotting.save_all(rec, sc, tmp_path, marks=(0, 2), title="t")
    assert [p.rsplit("/", 1)[1] for p in paths] == [f"{n}.svg" for n in
                                                     ("phase_plane", "errors", "velocities", "estimates")]
    assert all(open(p, "rb").read(5) == MAGIC["svg"] for p in paths) and not list(tmp_path.glob("*.png"))


def test_each_format_at_the_requested_dpi(case2, tmp_path):
    _, _, rec = case2
    for fmt in plotting.FORMATS:
        with plotting.figure_options(fmt, 45):
            p = plotting.save_figure(plotting.velocities(rec)[0].figure, tmp_path / "v.png", dpi=300)
        assert p.endswith(f"v.{fmt}") and open(p, "rb").read(5).startswith(MAGIC[fmt])
    with Image.open(tmp_path / "v.png") as im:   # 6.4 in wide at 45 dpi (--dpi wins), a tight box
        assert im.info["dpi"][0] == pytest.approx(45, abs=0.1) and 150 < im.size[0] <= 6.4 * 45 + 5
    # after the block: png at the figure's own dpi
    p = plotting.save_figure(plotting.pyplot().figure(figsize=(2, 1)), tmp_path / "after.svg", dpi=30)
    assert p.endswith("after.png")
    with Image.open(p) as im:
        assert im.info["dpi"][0] == pytest.approx(30, abs=0.1)


def test_figure_args_parse_apply_and_reject(tmp_path, capsys):
    import argparse
    ap = argparse.ArgumentParser(prog="x")
    plotting.add_figure_args(ap)
    plotting.use_figure_args(ap.parse_args(["--format", "pdf", "--dpi", "72"]))
    p = plotting.save_figure(plotting.pyplot().figure(figsize=(2, 1)), tmp_path / "f.png", dpi=300)
    assert p.endswith("f.pdf") and open(p, "rb").read(4) == b"%PDF"
    for bad, msg in ((["--format", "jpg"], "invalid choice: 'jpg'"), (["--dpi", "0"], "[20, 2400]"),
                     (["--dpi", "many"], "[20, 2400]")):
        with pytest.raises(SystemExit) as e:
            ap.parse_args(bad)
        assert e.value.code == 2 and msg in capsys.readouterr().err
    with pytest.raises(ValueError, match="figure format 'eps': must be one of png, pdf, svg"):
        plotting.check_figure_options("eps")
    with pytest.raises(ValueError, match=r"figure dpi -1: must be a number in \[20, 2400\]"):
        plotting.check_figure_options(None, -1)


def _main_of(tool):
    if tool == "ftibvs":
        from ftibvs_jax.cli import main
    elif tool == "sweep":
        from sweeps.cli import main
    elif tool == "tune":
        from tuning.cli import main
    else:
        from falsify.cli import main
    return main


CLI = [("ftibvs", ["simulate", "case1", "--out", "{out}"], "ftibvs_jax.cli", "cmd_simulate"),
       ("ftibvs", ["reproduce", "--out", "{out}"], "ftibvs_jax.cli", "cmd_reproduce"),
       ("ftibvs", ["compare", "--out", "{out}"], "ftibvs_jax.cli", "cmd_compare"),
       ("sweep", ["case1_calibration", "--out", "{out}"], "sweeps.runner", "run_sweep"),
       ("tune", ["case1_tracking", "--out", "{out}"], "tuning.cli", "run"),
       ("falsify", ["falsify/configs/case2.toml", "--out", "{out}"], "falsify.cli", "run")]


@pytest.mark.parametrize("tool,argv,module,fn", CLI, ids=[f"{c[0]}-{c[1][0]}" for c in CLI])
def test_every_figure_command_takes_format_and_dpi(tool, argv, module, fn, tmp_path, monkeypatch, capsys):
    """The flags reach save_figure (the command itself replaced by a recorder), and a bad
    --format is an argparse error (exit 2) naming the allowed values."""
    import importlib
    seen = {}

    def record(*a, **k):
        seen.update(plotting._OPTIONS)
        return 0 if tool == "ftibvs" else {}
    monkeypatch.setattr(importlib.import_module(module), fn, record)
    if tool == "sweep":        # the command prints the table after run_sweep; nothing to export
        monkeypatch.setattr("sweeps.spec.load_spec", lambda s, *a, **k: types.SimpleNamespace(controllers=None))
    if tool == "falsify":      # skip the eager feasibility sampling of the config
        monkeypatch.setattr("falsify.config.load_config", lambda *a: object())
    if tool == "tune":
        (tmp_path / "results.md").write_text("")
    argv = [a.format(out=tmp_path) for a in argv]
    main = _main_of(tool)
    assert main(argv + ["--format", "svg", "--dpi", "250"]) in (0, None)
    assert seen == {"format": "svg", "dpi": 250.0}
    main(argv)
    assert seen == {"format": "png", "dpi": None}          # the defaults, not the previous call's
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(argv + ["--format", "jpg"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "--format" in err and "'png', 'pdf', 'svg'" in err


# ------------------------------------------------------------------ legends

def test_obstacles_and_safe_circles_have_legend_entries_once(case2):
    sc, _, rec = case2
    ax = plotting.phase_plane(rec, sc, marks=(0, 2))
    plotting.phase_plane(rec, sc, marks=(1,), ax=ax, label="other", color="tab:green", show_leader=False)
    ax.legend()
    labels = _legend_labels(ax)
    assert labels.count(plotting.OBSTACLE_LABEL) == 1 and labels.count(plotting.SAFE_LABEL) == 1
    assert "follower $R_f$ (other)" in labels
    nums = sorted(t.get_text() for t in ax.texts if t.get_text().isdigit())
    assert nums == ["0", "1", "2", "3"] and len(ax.patches) == 4 + 5    # obstacles once; 2 + 2 + 1 safe circles
    plotting.pyplot().close(ax.figure)
    ax = plotting.phase_plane(rec, sc, marks=())            # no marks: no safe circle drawn, no entry
    assert plotting.SAFE_LABEL not in _legend_labels(ax) and plotting.OBSTACLE_LABEL in _legend_labels(ax)
    plotting.pyplot().close(ax.figure)


def _outside(fig):
    """Every legend of ``fig`` lies right of its axes (asserted); returns how many there are."""
    fig.canvas.draw()
    n = 0
    for ax in fig.axes:
        leg = ax.get_legend()
        if leg is not None:
            assert leg.get_window_extent().x0 >= ax.get_window_extent().x1, "the legend overlaps the axes"
            n += 1
    return n


def test_error_plot_has_one_legend_outside_for_both_axes(case2):
    _, _, rec = case2
    axes = plotting.errors(rec)
    assert _outside(axes[0].figure) == 1 and axes[1].get_legend() is None
    assert _legend_labels(axes[0])[0] == "FTIBVSC"
    plotting.pyplot().close(axes[0].figure)


def test_compare_legends_lie_outside_the_axes(case2, tmp_path, captured):
    from ftibvs_jax import compare
    sc, cfg, rec = case2
    ev = dict(rec, status=np.r_[np.zeros(30, int), np.full(10, 5)])
    res = {"case2": {nm: (sc, cfg, types.SimpleNamespace(record=r))
                     for nm, r in (("ftibvsc", rec), ("linear", rec), ("ibvs", ev))}}
    paths = compare.figures(res, tmp_path)
    assert [p.rsplit("/", 1)[1] for p in paths] == ["case2_trajectories.png", "case2_errors.png"]
    assert [_outside(fig) for fig, _ in captured] == [1, 1]
    traj, err = captured[0][0].axes[0], captured[1][0].axes[0]
    labels = _legend_labels(traj)
    assert plotting.OBSTACLE_LABEL in labels and labels.count("x: first event") == 1
    assert {"ftibvsc", "linear", "ibvs"} <= set(_legend_labels(err))


# ------------------------------------------------------------------ sweeps

def _table(n=60, seed=0):
    rng = np.random.default_rng(seed)
    v = np.repeat([0.8, 1.0, 1.2], n // 3)
    h = rng.uniform(0.25, 0.35, n)
    st = np.where(rng.uniform(size=n) < v - 0.7, 3, 0)
    tab = {"status": st, "leader.v": v, "robots.h": h, "event_time": np.where(st > 0, 5.0, np.nan)}
    for c in ("min_leader", "min_obstacle", "min_boundary", "rms_error_m", "settle_m", "peak_v", "peak_omega"):
        tab[c] = rng.uniform(0, 2, n)
    tab["min_obstacle"][:5] = np.inf
    return tab


def test_sweep_histograms_have_titles_with_units_and_xlabels():
    from sweeps import plots
    tab = _table()
    fig = plots.histograms(tab, tab["status"] != 0)
    axes = [a for a in fig.axes if a.axison]
    titles = {a.get_title(): a.get_xlabel() for a in axes}
    for title in ("min leader clearance (m)", "min obstacle clearance (m)", "min boundary margin (px)",
                  "RMS $e_m$ (px)", "settling time of $e_m$ (s)", r"peak $|v_f|$ (m/s)",
                  r"peak $|\omega_f|$ (rad/s)", "time of the first event (s)"):
        assert title in titles, title
    assert titles["min leader clearance (m)"] == "min_leader (m)"
    assert all(a.get_ylabel() == "scenarios" for a in axes)
    assert "5 not finite" in _texts(fig)      # the inf obstacle margins are counted, not hidden
    plotting.pyplot().close(fig)


def test_failure_rate_plots_show_the_per_bin_n(tmp_path, captured):
    from sweeps import plots
    tab = _table()
    paths = plots.write_figures(tab, None, tmp_path)
    names = [p.name for p in paths]
    assert names == ["histograms.png", "failure_vs_leader.v.png", "failure_vs_robots.h.png", "failure_map.png"]
    fig_v = captured[1][0]
    counts = [t.get_text() for t in fig_v.axes[0].texts if t.get_text().isdigit()]
    assert counts == ["20", "20", "20"] and "n per bin" in _texts(fig_v)
    assert fig_v.axes[0].get_xlabel() == "leader.v"
    fig_h = captured[2][0]
    assert sum(int(t.get_text()) for t in fig_h.axes[0].texts if t.get_text().isdigit()) == 60          # 12 quantile bins of 5
    fig_m = captured[3][0]
    cells = [int(t.get_text()) for t in fig_m.axes[0].texts]
    assert len(cells) == 3 * 10 and sum(cells) == 60


def test_sweep_figures_follow_the_format(tmp_path):
    from sweeps import plots
    tab = {k: v for k, v in _table().items() if k in ("status", "leader.v", "min_leader")}
    with plotting.figure_options("svg", 40):
        paths = plots.write_figures(tab, None, tmp_path)
    assert [p.name for p in paths] == ["histograms.svg", "failure_vs_leader.v.svg"]
    assert paths and all(p.suffix == ".svg" and p.read_bytes()[:5] == MAGIC["svg"] for p in paths)


# ------------------------------------------------------------------ tuning and falsification

def test_tune_loss_clips_a_cma_spike_and_marks_the_crossings(tmp_path, captured):
    from tuning.evaluate import compare
    from tuning.evaluate import plot_loss
    g = {"rollouts": np.array([100.0, 200, 400, 800, 1600]), "loss": np.array([3.0, 2.0, 1.2, 1.01, 1.0005])}
    c = {"rollouts": np.array([50.0, 500, 1000, 2000, 4000]), "best": np.array([3.5, 2.0, 1.1, 1.001, 1.0]),
         "mean": np.array([4.0, 3e5, 1.5, 1.01, 1.0])}
    path = plot_loss(g, c, tmp_path / "loss.png")
    assert path.endswith("loss.png")
    fig = captured[0][0]
    left, right = fig.axes[:2]
    assert left.get_ylim()[1] < 10          # the 3e5 generation mean does not set the scale
    assert any("off scale (1; max 3e+05)" in s for s in _legend_labels(left))
    cmp = compare(g, {"history": c}, 1e-3)
    notes = [t for t in _texts(right) if ":" in t]
    assert f"gradient: {cmp['grad_rollouts_to_cma_final_rtol']:,.0f}" in notes
    assert f"CMA-ES: {cmp['cma_rollouts_to_cma_final_rtol']:,.0f}" in notes
    assert "ratio 0.80" in right.get_title()


def test_falsify_comparison_drops_a_flat_margin_panel_and_redraws_from_csv(tmp_path):
    from falsify.cli import plot_comparison, redraw
    from falsify.search import Found, Trace
    import json
    g, r = Trace("gradient"), Trace("random")
    for k in range(3):
        g.add(10.0, k % 2, 0.5 - 0.25 * k)
        r.add(10.0, 4, 0.0)
    g.found = [Found(np.zeros(2), 0.01, 2, 1.0, "gradient", 10.0)]
    with plotting.figure_options(None, 20):
        p = plot_comparison([g, r], tmp_path / "c.png", "t")
    assert p.endswith("c.png")
    with Image.open(p) as im:
        wide = im.size[0]
    flat_g = Trace("gradient")
    flat_g.add(10.0, 1, 0.0)
    with plotting.figure_options(None, 20):
        p2 = plot_comparison([flat_g, r], tmp_path / "flat.png")
    with Image.open(p2) as im:
        assert im.size[0] < 0.8 * wide          # two panels, not three
    with open(tmp_path / "history.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["method", "batch", "rollouts", "failures", "worst_margin"])
        for tr in (g, r):
            for b, (c, n, m) in enumerate(zip(tr.rollouts, tr.failures, tr.worst)):
                w.writerow([tr.method, b, c, n, m])
    with open(tmp_path / "failures.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "source", "cause"])
        w.writerows([["a", "gradient", "fov"], ["b", "random", "boundary"], ["c", "random", "boundary"]])
    (tmp_path / "summary.json").write_text(json.dumps({"name": "case2"}))
    with plotting.figure_options("pdf"):
        out = redraw(tmp_path)
    # the causes come from failures.csv; the title from summary.json
    assert out.endswith("comparison.pdf") and open(out, "rb").read(4) == b"%PDF"
