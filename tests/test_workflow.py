"""Tests of the workflow around the simulator (issue 12): gain sets into scenarios
(``fj.with_gains``, ``ftibvs simulate --gains``, ``ftibvs compare --gains``, the tuned
scenario files of ``ftibvs-tune``), the shared command-line pieces (``--version``, Ctrl-C,
overrides), provenance, settling times, named metrics and pandas tables.

Cheap by design: every rollout is Case I over 0.2 s (one compiled program for the noisy
simulate runs, one for the compare runs); the tuning and falsification CLIs are tested
with their heavy parts (training, search) replaced by stubs, so nothing is trained.
"""
import importlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import ftibvs_jax as fj
from ftibvs_jax import cli, metrics, study

ROOT = Path(__file__).resolve().parents[1]

DUR = "0.2"


def _noisy_case1(tmp_path):
    """Case I with sensor noise on (pixel std 2 px), as a scenario file."""
    sc, cfg, meta = fj.load("case1")
    sc = sc.replace(noise=sc.noise.replace(pixel=np.asarray(2.0)))
    p = tmp_path / "noisy.toml"
    fj.dump(p, sc, cfg.replace(noise=True), dict(meta, name="noisy"))
    return p


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Three `ftibvs simulate` runs of noisy Case I (0.2 s): seeds 1, 1, 2, the first two
    with a tuned.json gain set (one compiled program)."""
    tmp = tmp_path_factory.mktemp("wf")
    src = _noisy_case1(tmp)
    (tmp / "tuned.json").write_text(json.dumps({"name": "x", "gains": {"K1[0]": 5.0, "kappa_m": 0.3}}))
    out = {}
    for name, seed, gains in (("a", 1, True), ("b", 1, True), ("c", 2, False)):
        argv = ["simulate", str(src), "--out", str(tmp / name), "--duration", DUR, "--seed", str(seed), "--no-figures"]
        if gains:
            argv += ["--gains", str(tmp / "tuned.json")]
        assert cli.main(argv) == 0
        out[name] = tmp / name
    out["tmp"] = tmp
    return out


# ---------------------------------------------------------------- gain sets
def test_with_gains_from_dict_json_folder_and_toml(tmp_path):
    sc, cfg, _ = fj.load("case1")
    g = fj.with_gains(sc, {"K1[0]": 9.0, "K2": [1.0, 2.0], "kappa_m": 0.5})
    assert g.gains.K1.tolist() == [9.0, 10.0] and g.gains.K2.tolist() == [1.0, 2.0]
    assert float(g.gains.kappa_m) == 0.5 and float(g.gains.k1) == float(sc.gains.k1)
    assert sc.gains.K1.tolist() == [3.0, 10.0]                                  # the input is not changed
    run = tmp_path / "run"
    run.mkdir()
    (run / "tuned.json").write_text(json.dumps({"gains": {"K2[1]": 4.5}, "best_loss": 1.0}))
    assert fj.with_gains(sc, run / "tuned.json").gains.K2.tolist() == [0.5, 4.5]
    assert fj.with_gains(sc, run).gains.K2.tolist() == [0.5, 4.5]             # the folder of a tuning run
    (tmp_path / "flat.json").write_text(json.dumps({"k2": 0.2}))
    assert float(fj.with_gains(sc, tmp_path / "flat.json").gains.k2) == 0.2
    fj.dump(tmp_path / "other.toml", g, cfg)                                    # a scenario file: its [gains]
    assert fj.with_gains(sc, tmp_path / "other.toml").gains.K1.tolist() == [9.0, 10.0]
    (tmp_path / "bare.toml").write_text("[gains]\nK1 = [7.0, 8.0]\n")
    assert fj.with_gains(sc, tmp_path / "bare.toml").gains.K1.tolist() == [7.0, 8.0]
    batch = fj.with_gains(fj.stack([sc, sc]), {"K1[1]": 2.0})                   # a batch: every scenario
    assert batch.gains.K1.tolist() == [[3.0, 2.0], [3.0, 2.0]]


@pytest.mark.parametrize("gains, msg", [
    ({"K3": 1.0}, r"unknown gain 'K3'; allowed: K1, K1\[0\], K1\[1\], K2"),
    ({"K1": 1.0}, r"gain K1: wrong shape \(\), must be a list of 2 numbers"),
    ({"K1[0]": [1.0, 2.0]}, r"gain K1\[0\]: wrong shape \(2,\), must be one number"),
    ({"gamma1": float("nan")}, "gain gamma1 = nan: must be finite"),
    ({"k1": float("inf")}, "must be finite"),
    ({"k1": True}, "gain k1: must be one number"),
    ({"k1": "3"}, "gain k1: must be one number"),
    ({"K1": [1.0, 2.0], "K1[0]": 3.0}, r"gain K1\[0\] is given twice"),
    ({}, "holds no gain set"),
    (3.0, "a gain set is a dict"),
])
def test_with_gains_errors(gains, msg):
    sc, _, _ = fj.load("case1")
    with pytest.raises(ValueError, match=msg):
        fj.with_gains(sc, gains)


def test_with_gains_file_errors_name_the_file(tmp_path):
    sc, _, _ = fj.load("case1")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="bad.json: not valid JSON"):
        fj.with_gains(sc, tmp_path / "bad.json")
    (tmp_path / "t.json").write_text(json.dumps({"gains": {"K9": 1}}))
    with pytest.raises(ValueError, match=r"t.json: unknown gain 'K9'"):
        fj.with_gains(sc, tmp_path / "t.json")
    with pytest.raises(ValueError, match="folder without tuned.json"):
        fj.with_gains(sc, tmp_path)
    assert cli.main(["simulate", "case1", "--gains", str(tmp_path / "t.json"), "--out", str(tmp_path / "o")]) == 2


# ---------------------------------------------------------------- simulate: gains, seed, provenance
def test_simulate_gains_seed_and_provenance(runs):
    a, b, c = (json.loads((runs[k] / "summary.json").read_text()) for k in "abc")
    ta, tb, tc = (np.load(runs[k] / "trajectory.npz")["pixel"] for k in "abc")
    np.testing.assert_array_equal(ta, tb)                                      # same seed: same noise
    assert not np.array_equal(ta, tc)                                          # another seed: other noise
    assert (a["seed"], c["seed"]) == (1, 2) and a["gains_file"].endswith("tuned.json") and c["gains_file"] is None
    sc, _, _ = fj.load(runs["a"] / "scenario.toml")                            # the gains that ran
    assert sc.gains.K1.tolist() == [5.0, 10.0] and float(sc.gains.kappa_m) == 0.3
    p = a["provenance"]
    assert p["version"] == fj.__version__ and p["package"] == "ftibvs-jax"
    assert p["jax"] and p["jaxlib"] and p["backend"] == "cpu" and p["x64"] is True
    assert p["seeds"] == {"noise": 1}
    assert p["config"]["gains"]["K1"] == [5.0, 10.0] and p["config"]["sim"]["noise"] is True
    assert set(p["config"]) >= {"camera", "robots", "leader", "obstacles", "boundary", "gains", "noise", "sim"}
    assert p["git"] is None or len(p["git"]["commit"]) == 40                   # this checkout: a commit
    marker = json.loads((runs["a"] / study.RUN_FILE).read_text())
    assert marker["provenance"]["version"] == fj.__version__ and marker["seed"] == 1


def test_git_info_is_none_without_git(monkeypatch):
    prov = importlib.import_module("ftibvs_jax.study.provenance")

    def no_git(*a, **k):
        raise FileNotFoundError("git")
    prov.git_info.cache_clear()
    monkeypatch.setattr(prov.subprocess, "run", no_git)
    try:
        assert prov.git_info() is None
        assert prov.provenance()["git"] is None
        assert "git" not in prov.version_string("ftibvs")
    finally:
        prov.git_info.cache_clear()


# ---------------------------------------------------------------- compare two gain sets
def test_compare_gain_sets(tmp_path, capsys):
    (tmp_path / "slow.json").write_text(json.dumps({"gains": {"K1": [0.5, 0.5]}}))
    (tmp_path / "fast.toml").write_text("[gains]\nK1 = [20.0, 20.0]\n")
    out = tmp_path / "cmp"
    rc = cli.main(["compare", "case1", "--duration", DUR, "--gains", str(tmp_path / "slow.json"),
                   "--gains", str(tmp_path / "fast.toml"), "--label", "slow", "--label", "fast", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    rows = json.loads((out / "compare.json").read_text())
    assert [r["gains"] for r in rows] == ["initial", "slow", "fast"]
    assert rows[1]["peak_v"] < rows[0]["peak_v"] < rows[2]["peak_v"]           # the gains acted (K1 scales u)
    md = (out / "compare.md").read_text()
    assert "| case | gains |" in md and "| case1 | fast |" in md
    assert (out / "case1_errors.png").exists() and (out / "case1_trajectories.png").exists()
    assert json.loads((out / "provenance.json").read_text())["config"]["labels"] == ["slow", "fast"]
    assert cli.main(["compare", "case1", "case2", "--gains", str(tmp_path / "slow.json"), "--out", str(out)]) == 2
    assert "exactly one SCENARIO" in capsys.readouterr().err
    assert cli.main(["compare", "case1", "--gains", str(tmp_path / "slow.json"), "--label", "a", "--label", "b",
                     "--out", str(out)]) == 2
    assert "one label per --gains" in capsys.readouterr().err


def test_animate_takes_a_gain_set(tmp_path, monkeypatch):
    from ftibvs_jax import animate
    seen = {}

    def fake(source, out, **kw):
        seen["gains"] = fj.load(source)[0].gains
        return {"path": str(out), "frames": 0}
    monkeypatch.setattr(animate, "animate", fake)
    (tmp_path / "g.json").write_text(json.dumps({"K2[0]": 1.5}))
    assert cli.main(["animate", "case1", "--gains", str(tmp_path / "g.json"), "--out", str(tmp_path / "a.gif")]) == 0
    assert seen["gains"].K2.tolist() == [1.5, 3.0]
    (tmp_path / "run").mkdir()
    assert cli.main(["animate", str(tmp_path / "run"), "--gains", str(tmp_path / "g.json"),
                     "--out", str(tmp_path / "a.gif")]) == 2


def test_gain_labels_default_to_the_file_or_run_folder(tmp_path):
    from ftibvs_jax.compare import gain_labels
    assert gain_labels(["runs/tune_a/tuned.json", "b.json", "x/b.json", "initial.json"]) == \
        ["tune_a", "b", "b-2", "initial-2"]


# ---------------------------------------------------------------- settling times, named metrics
def test_settle_distinguishes_never_settled_from_settling_at_the_end():
    T = 0.01
    n_ok = np.asarray([200, 200, 200, 0])                       # 2 s runs (raw = t_k + T_c of the last exceedance)
    raw = np.asarray([[1.0, 0.0], [200 * T, 199 * T], [0.5, 200 * T], [0.0, 0.0]])
    s = metrics.settling_times(raw, n_ok, T)
    assert s[0].tolist() == [1.0, 0.0]                         # settled at 1 s; always inside
    assert s[1, 0] == np.inf and s[1, 1] == pytest.approx(1.99)  # outside at the last instant; settled at the end
    assert s[2, 1] == np.inf and np.isnan(s[3]).all()           # never settled; no ok instant
    sj = metrics.settling_times(jnp.asarray(raw), jnp.asarray(n_ok), jnp.asarray([T] * 4))   # JAX, one T_c each
    np.testing.assert_array_equal(np.asarray(sj), s)


def test_running_as_dict_and_summary_settled(runs):
    s = json.loads((runs["a"] / "summary.json").read_text())
    assert s["settled"] == [False, False] and s["settling_time"] == [None, None]   # 0.2 s: not settled
    run = fj.Running(mins=np.zeros(5), ints=np.zeros(12), peaks=np.zeros(2), settle=np.asarray([0.2, 0.05]),
                     final_error=np.zeros(2), n_ok=np.asarray(20))
    d = run.as_dict(0.01)
    assert set(d) == set(metrics.NAMES) and d["settle_m"] == np.inf and d["settle_n"] == pytest.approx(0.05)
    u = run.as_dict(0.01, units=True)
    assert u["min_leader"][1] == "m" and u["settle_m"] == (np.inf, "s") and u["ise_m"][1] == "px^2 s"


# ---------------------------------------------------------------- tables (pandas)
def test_to_frame_of_runs_results_and_folders(runs, tmp_path):
    pd = pytest.importorskip("pandas")
    sc, cfg, _ = fj.load("case1")
    res = fj.simulate(sc, cfg.replace(duration=float(DUR)))                # the program of test_compare_gain_sets
    f = res.frame()
    assert len(f) == 1 and set(metrics.NAMES) <= set(f.columns) and f["status"][0] == "ok" and f["status_code"][0] == 0
    assert f["settle_m"][0] == np.inf
    assert res.named()["min_leader"] == pytest.approx(float(f["min_leader"][0]))
    tr = res.frame("trajectory")
    assert len(tr) == 20 and {"t", "e_m", "e_n", "follower_x", "v_f", "beta_nH"} <= set(tr.columns)
    two = fj.Running(**{k: np.stack([np.asarray(v)] * 2) for k, v in vars(res.metrics).items()})
    assert len(fj.to_frame(two, control_period=0.01)) == 2
    row = fj.to_frame(runs["a"])                                        # a run folder: its summary.json
    s = json.loads((runs["a"] / "summary.json").read_text())
    assert row["min_leader"][0] == pytest.approx(s["min_margins"]["leader"]) and row["settle_m"][0] == np.inf
    assert row["min_obstacle"][0] == np.inf and row["seed"][0] == 1     # absent obstacles: inf
    assert len(fj.to_frame(runs["a"], "trajectory")) == 20
    rep = fj.to_frame(runs["tmp"])                                      # reproduce-like: one row per run
    assert set(rep["run"]) >= {"a", "b", "c"}
    sweep = tmp_path / "sweep"                                          # a sweep folder: results.npz
    sweep.mkdir()
    np.savez(sweep / "results.npz", index=np.arange(3), status=np.zeros(3, int), settle_m=[1.0, np.inf, 2.0])
    assert fj.to_frame(sweep)["settle_m"].tolist() == [1.0, np.inf, 2.0]
    tune = tmp_path / "tune"
    tune.mkdir()
    (tune / "results.json").write_text(json.dumps({"tables": {"train": {
        "initial": {"cost": 1.0, "failures": {}}, "gradient": {"cost": 0.5, "failures": {"fov": 1}}}}}))
    t = fj.to_frame(tune)
    assert t["gains"].tolist() == ["initial", "gradient"] and t["failures"].tolist() == ["", "fov 1"]
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="not a results folder"):
        fj.to_frame(tmp_path / "empty")
    with pytest.raises(ValueError, match="needs control_period"):
        fj.to_frame(two)


def test_to_frame_without_pandas_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pandas", None)
    with pytest.raises(ImportError, match=r"pip install 'ftibvs-jax\[tables\]'"):
        fj.io.pandas()


# ---------------------------------------------------------------- the command lines
def _mains():
    import falsify.cli
    import sweeps.cli
    import tuning.cli
    return {"ftibvs": cli.main, "ftibvs-sweep": sweeps.cli.main, "ftibvs-tune": tuning.cli.main,
            "ftibvs-falsify": falsify.cli.main}


@pytest.mark.parametrize("prog", ["ftibvs", "ftibvs-sweep", "ftibvs-tune", "ftibvs-falsify"])
def test_version_on_every_command(prog, capsys):
    with pytest.raises(SystemExit) as e:
        _mains()[prog](["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.startswith(f"{prog} {fj.__version__} (jax ")


def test_run_main_one_line_messages():
    import io
    buf = io.StringIO()

    def stop():
        raise KeyboardInterrupt
    assert study.run_main("ftibvs-x", stop, ["cfg.toml", "--out", "my dir"], stream=buf) == 130
    assert buf.getvalue() == "ftibvs-x: interrupted; finished work is kept: resume with: " \
                             "ftibvs-x cfg.toml --out 'my dir'\n"
    buf = io.StringIO()
    assert study.run_main("ftibvs-x", stop, [], resumable=False, stream=buf) == 130
    assert "does not resume); rerun with: ftibvs-x" in buf.getvalue()

    def bad():
        raise ValueError("n must be >= 1")
    buf = io.StringIO()
    assert study.run_main("ftibvs-x", bad, [], stream=buf) == 2 and buf.getvalue() == "ftibvs-x: error: n must be >= 1\n"
    assert study.run_main("ftibvs-x", lambda: None, []) == 0
    assert study.resume_line("ftibvs-sweep", "runs/s", 3000, 10000, "scenarios", "12 chunks done") == \
        "ftibvs-sweep: resuming runs/s at 3000 of 10000 scenarios (12 chunks done)"


def test_ctrl_c_in_each_command_is_one_line(tmp_path, capsys, monkeypatch):
    import falsify.cli
    import tuning.cli

    def stop(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(cli, "run_one", stop)
    monkeypatch.setattr(tuning.cli, "run", stop)
    monkeypatch.setattr(falsify.cli, "run", stop)
    cases = [(cli.main, ["simulate", "case1", "--out", str(tmp_path / "s")], "ftibvs: interrupted (this command "
              "does not resume); rerun with: ftibvs simulate case1"),
             (tuning.cli.main, ["case1_tracking", "--out", str(tmp_path / "t")], "ftibvs-tune: interrupted; finished "
              "work is kept: resume with: ftibvs-tune case1_tracking --out"),
             (falsify.cli.main, ["case2", "--out", str(tmp_path / "f")], "ftibvs-falsify: interrupted (this command "
              "does not resume); rerun with: ftibvs-falsify case2")]
    for main, argv, msg in cases:
        assert main(argv) == 130
        err = capsys.readouterr().err
        assert err.startswith(msg) and err.count("\n") == 1 and "Traceback" not in err, err


def test_unknown_config_names_are_one_error_line_listing_the_shipped_ones(tmp_path, capsys):
    import falsify.cli
    import sweeps.cli
    import tuning.cli
    for main, prog, shipped in ((sweeps.cli.main, "ftibvs-sweep", "case1_calibration"),
                                (tuning.cli.main, "ftibvs-tune", "case1_tracking"),
                                (falsify.cli.main, "ftibvs-falsify", "case2_rare")):
        assert main(["nosuch", "--out", str(tmp_path / prog)]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"{prog}: error: no ") and "'nosuch'" in err and shipped in err, err
        assert err.count("\n") == 1 and not (tmp_path / prog).exists()


def test_ctrl_c_mid_run_exits_130_not_a_crash(tmp_path):
    """A console run interrupted mid-run ends with 130 and the one line. (Before run_main's
    os._exit, the same command interrupted at 3-5 s from a plain Python parent ended in
    SIGSEGV, -11; under pytest the crash did not reproduce, so this holds the exit path.)"""
    from tests._env import subprocess_env
    env = subprocess_env(default_compiler=True)     # the default compiler, as a user runs it (the crash needed it)
    p = subprocess.Popen([sys.executable, "-m", "ftibvs_jax.cli", "simulate", "case2", "--duration", "600",
                          "--out", str(tmp_path / "s")], cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    # wait for the event, not for a time: the first progress line says it is compiled and
    # running (a fixed 4 s sleep sent the signal during the import on a loaded machine)
    chunks, seen = [], threading.Event()

    def read():
        for ch in iter(lambda: p.stderr.read(1), ""):
            chunks.append(ch)
            if not seen.is_set() and "s simulated" in "".join(chunks[-64:]):
                seen.set()
    t = threading.Thread(target=read, daemon=True)
    t.start()
    assert seen.wait(timeout=300), "".join(chunks)[-2000:]
    p.send_signal(signal.SIGINT)
    p.wait(timeout=120)
    t.join(timeout=30)
    err = "".join(chunks)
    assert p.returncode == 130, (p.returncode, err[-2000:])
    assert err.count("ftibvs: interrupted (this command does not resume)") == 1 and "Fatal" not in err


# ---------------------------------------------------------------- tuning: overrides, tuned scenarios, labels
def test_tune_overrides():
    from tuning.cli import main, with_overrides
    base = with_overrides("case1_tracking")
    c = with_overrides("case1_tracking", duration=3.0, n=4, seed=7)
    assert c.raw["train"]["sim"]["duration"] == 3.0 and c.raw["train"]["n"] == 4 and c.raw["train"]["seed"] == 7
    assert c.raw["heldout"]["seed"] == 1007 and c.name == base.name and c.source == base.source
    assert c.fingerprint != base.fingerprint                     # another run: another folder
    fixed = {"name": "f", "params": {"tune": ["K1"]}, "objective": {"ise_m": 1.0},
             "train": {"scenarios": ["case1"]}, "optimizer": {"iters": 1}}
    with pytest.raises(ValueError, match="--n: the training set of 'f' is a fixed list"):
        with_overrides(fixed, n=3)
    assert with_overrides(fixed, duration=0.5).raw["train"]["sim"]["duration"] == 0.5
    assert main(["case1_tracking", "--out", "unused", "--n", "0"]) == 2


def test_tuned_scenarios_are_the_bases_with_the_tuned_gains(tmp_path):
    from tuning import load_config
    from tuning.evaluate import write_tuned_scenarios
    gains = {"K1[0]": 4.25, "kappa_m": 0.125}
    (tmp_path / "a").mkdir()
    one = write_tuned_scenarios(tmp_path / "a", load_config("case1_tracking"), gains, "gradient", 0.5)
    assert [p.name for p in one] == ["tuned_scenario.toml"]
    sc, cfg, meta = fj.load(one[0])
    base, bcfg, _ = fj.load("case1")
    assert sc.gains.K1.tolist() == [4.25, 10.0] and float(sc.gains.kappa_m) == 0.125
    assert cfg == bcfg and meta["name"] == "case1_tuned" and "gradient" in meta["description"]
    assert np.array_equal(sc.robots.follower0, base.robots.follower0)
    fj.dump(tmp_path / "mine.toml", base.replace(robots=base.robots.replace(h=np.asarray(0.31))), bcfg, {"name": "mine"})
    two = {"name": "two", "params": {"tune": ["K1[0]", "kappa_m"]}, "objective": {"ise_m": 1.0},
           "train": {"scenarios": ["case1", str(tmp_path / "mine.toml"), "case1"]}, "optimizer": {"iters": 1}}
    (tmp_path / "b").mkdir()
    paths = write_tuned_scenarios(tmp_path / "b", load_config(two), gains)
    assert [p.name for p in paths] == ["tuned_scenario_case1.toml", "tuned_scenario_mine.toml"]
    mine, _, _ = fj.load(paths[1])
    assert float(mine.robots.h) == 0.31 and mine.gains.K1.tolist() == [4.25, 10.0]


def test_tune_run_labels_initial_writes_tuned_scenario_and_notes_resume(tmp_path, monkeypatch):
    """tuning.cli.run with the training and evaluation stubbed: the wiring of the labels,
    tuned_scenario.toml, results.json provenance and the resume line."""
    import tuning.cli
    from tuning import load_config, make_spec
    tmod, pmod, emod = (importlib.import_module(m) for m in ("tuning.train", "tuning.problem", "tuning.evaluate"))
    config = load_config({"name": "stub", "params": {"tune": ["K1[0]"]}, "objective": {"ise_m": 1.0},
                          "train": {"scenarios": ["case1"]}, "optimizer": {"iters": 4}})
    sc, _, _ = fj.load("case1")
    spec = make_spec(["K1[0]"], sc.gains)

    class Prob:
        obj = type("O", (), {"spec": spec})()
        theta0 = spec.theta0(sc.gains)
        train = type("S", (), {"report": {}, "n": 1})()
        heldout = None

    best = np.log([6.0])
    fake = {"best_theta": best, "best_gains": {"K1[0]": 6.0}, "initial_gains": {"K1[0]": 3.0}, "best_loss": 0.5,
            "history": {"loss": np.asarray([1.0, 0.5]), "rollouts": np.asarray([2.0, 4.0])}, "rollouts": 4.0,
            "cost": {"ratio": 2.0, "grad_s": 0.1, "forward_s": 0.05, "measured_ratio": 2.0},
            "estimator": "mean", "surrogate": "exact law", "training_mode": False}
    row = {c: 1.0 for c in emod.COLUMNS} | {"n": 1, "failures": {}}
    monkeypatch.setattr(pmod, "build_problem", lambda c: Prob())
    monkeypatch.setattr(tmod, "train", lambda *a, **k: fake)
    monkeypatch.setattr(emod, "evaluate", lambda prob, thetas: {"train": {k: row for k in thetas}})
    out = tmp_path / "run"
    tmod.prepare_out(out, config)
    tmod.save_checkpoint(out / tmod.CKPT_FILE, iteration=2)          # a run killed after 2 iterations
    notes = []
    res = tuning.cli.run(config, out, cmaes=False, figures=False, log=notes.append)
    assert notes == [f"ftibvs-tune: resuming {out} at iteration 2 of 4 (checkpoint.npz)"]
    md = (out / "results.md").read_text()
    assert "| parameter | initial | gradient |" in md and "| initial |" in md and "| paper" not in md
    assert "Estimator: mean. Law of the gradient's rollouts: exact law." in md
    assert res["initial_gains"] == {"K1[0]": 3.0} and res["tuned_scenarios"] == ["tuned_scenario.toml"]
    assert res["provenance"]["config"]["name"] == "stub" and res["provenance"]["seeds"]["cmaes"] == 0
    tuned, _, _ = fj.load(out / "tuned_scenario.toml")
    assert tuned.gains.K1.tolist() == [6.0, 10.0]
    assert json.loads((out / "run.json").read_text())["provenance"]["version"] == fj.__version__


# ---------------------------------------------------------------- falsification records
def test_falsify_summary_records_config_seed_and_provenance(tmp_path, monkeypatch):
    import falsify.cli
    from falsify import load_config
    smod = importlib.import_module("falsify.search")

    def fake_search(prob, ratio, ctrl=None, log=print):
        tr = smod.Trace("gradient")
        tr.add(4.0, 0, 0.5)
        return tr
    monkeypatch.setattr(smod, "gradient_search", fake_search)
    monkeypatch.setattr(importlib.import_module("falsify.methods"), "gradient_search", fake_search)
    over = {"search.starts": 2, "seed": 3, "baseline.ratio": 2.0, "baseline.enabled": False}
    prob = load_config("case2", over)
    s = falsify.cli.run(prob, tmp_path / "f", log=lambda m: None, figures=False,
                        config=falsify.cli.config_dict("case2", over))
    saved = json.loads((tmp_path / "f" / "summary.json").read_text())
    assert saved["seed"] == 3 and saved["config"]["search"]["starts"] == 2 and saved["config"]["base"] == "case2"
    assert saved["provenance"]["seeds"] == {"seed": 3} and saved["provenance"]["version"] == fj.__version__
    assert s["provenance"]["config"] == saved["config"]
