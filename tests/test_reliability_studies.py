"""Issue 13 (study packages) and issue 12 (sweep workflow): hostile CLI and config input
to the sweeps, tuning and replay; chunk-by-chunk sampling equal to all-at-once sampling;
growing, resuming and repairing a sweep folder; whole-leaf [vary] modes; config paths.

Cheap on purpose: Case I, 1 s horizons, a handful of scenarios, one chunk program shared
by the in-process sweeps of the module (same SimConfig, same mesh).
"""
from __future__ import annotations

import copy
import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

import ftibvs_jax as fj
from sweeps import load_spec, run_sweep, sample_vary
from sweeps.build import SweepPlan, build_sweep

ROOT = Path(__file__).resolve().parents[1]
TINY = {"name": "tiny", "base": "case1", "seed": 3, "n": 5, "chunk_size": 2,
        "sim": {"duration": 1.0, "dtype": "float64"},
        "vary": {"robots.h": {"dist": "uniform", "low": 0.2, "high": 0.4}}}


def _run(spec, out, **kw):
    return run_sweep(spec, out, progress=False, plots=False, quiet=kw.pop("quiet", True), **kw)


# ---------------------------------------------------------------- sweep CLI input
@pytest.mark.parametrize("args, match", [
    (["--n", "0"], r"n must be an integer in \[1, 2\^32\], got 0"),
    (["--n", "-5"], r"n must be an integer in \[1, 2\^32\], got -5"),
    (["--chunk-size", "-1"], r"chunk_size must be an integer in \[1, 2\^32\], got -1"),
    (["--duration", "-1"], r"duration"),
])
def test_sweep_cli_bad_counts_are_one_line(tmp_path, capsys, args, match):
    from sweeps.cli import main
    rc = main(["case1_calibration", "--out", str(tmp_path / "o"), "--no-plots", "--no-progress", *args])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("ftibvs-sweep: error: ") and err.count("\n") == 1, err
    assert __import__("re").search(match, err), err
    assert not (tmp_path / "o").exists()                       # refused before the folder is made


def test_unknown_spec_name_lists_the_shipped_ones(tmp_path, capsys):
    from sweeps.cli import main
    assert main(["case1_calibraton", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    shipped = sorted(p.stem for p in (ROOT / "sweeps" / "specs").glob("*.toml"))
    assert "shipped: " + ", ".join(shipped) in err


def test_ctrl_c_prints_the_resume_command(tmp_path, capsys, monkeypatch):
    import sweeps.runner
    from sweeps.cli import main

    def interrupted(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(sweeps.runner, "run_sweep", interrupted)
    argv = ["case1_calibration", "--out", str(tmp_path / "my out"), "--n", "8"]
    assert main(argv) == 130
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err
    assert err.endswith(f"resume with: ftibvs-sweep case1_calibration --out '{tmp_path / 'my out'}' --n 8"), err


def test_seed_and_duration_overrides():
    s = load_spec("case1_calibration", {"seed": 9, "sim.duration": 2.0})
    assert s.seed == 9 and s.sim["duration"] == 2.0 and s.source.endswith("case1_calibration.toml")
    assert s.hash() != load_spec("case1_calibration").hash()
    with pytest.raises(ValueError, match="seed must be an integer"):
        load_spec("case1_calibration", {"seed": -1})


# ---------------------------------------------------------------- vary paths and modes
def test_vary_path_naming_nothing_in_the_base_is_refused():
    with pytest.raises(ValueError, match=r"vary key 'obstacles.radii': the base scenario has no obstacles"):
        load_spec({"base": "case1", "vary": {"obstacles.radii": {"dist": "uniform", "low": 0.5, "high": 1.0}}})


def test_whole_leaf_scale_and_offset_modes():
    sc = fj.load("case2")[0]
    v0 = np.asarray(sc.leader.v)
    vary = {"leader.v": {"dist": "uniform", "low": 0.5, "high": 1.5, "mode": "scale"},
            "leader.omega": {"dist": "normal", "mean": 0.0, "std": 0.1, "mode": "offset"},
            "robots.follower0[2]": {"dist": "uniform", "low": -0.1, "high": 0.1}}
    b, t = sample_vary(sc, vary, 6, 1)
    assert set(t) == {"leader.v", "leader.omega", "robots.follower0[2]"}    # one column per whole leaf
    np.testing.assert_allclose(b.leader.v, t["leader.v"][:, None] * v0)   # the schedule keeps its shape
    np.testing.assert_allclose(b.leader.omega, np.asarray(sc.leader.omega) + t["leader.omega"][:, None])
    assert len(np.unique(t["leader.v"])) == 6
    # the default is per element: independent draws
    b2, t2 = sample_vary(sc, {"leader.v": {"dist": "uniform", "low": 0.5, "high": 1.5}}, 6, 1)
    assert len(t2) == v0.size and not np.allclose(b2.leader.v / v0, (b2.leader.v / v0)[:, :1])
    with pytest.raises(ValueError, match=r"vary.leader.v.mode must be one of \['per_element', 'scale', 'offset', 'set'\]"):
        sample_vary(sc, {"leader.v": {"dist": "uniform", "low": 0, "high": 1, "mode": "whole"}}, 2, 0)
    with pytest.raises(ValueError, match="does not broadcast"):   # scale draws ONE number: scalar parameters
        sample_vary(sc, {"leader.v": {"dist": "uniform", "low": [0, 0, 0, 0], "high": 1, "mode": "scale"}}, 2, 0)


# ---------------------------------------------------------------- chunked sampling
EVERY_KIND = {"name": "every_kind", "base": "case2", "seed": 11, "n": 40, "sim": {"duration": 30.0},
              "vary": {"robots.h": {"dist": "uniform", "low": 0.25, "high": 0.35},
                       "gains.K1": {"dist": "normal", "mean": [3.0, 10.0], "std": 0.3},
                       "leader.omega[1]": {"dist": "choice", "values": [0.0, 0.02], "weights": [1, 3]},
                       "leader.v": {"dist": "uniform", "low": 0.9, "high": 1.1, "mode": "scale"},
                       "gains.k1": {"dist": "grid", "values": [1.0, 1.2]}},
              "calibration": {"focal": {"dist": "uniform", "low": -0.1, "high": 0.1}, "m0": [0.0, 5.0]},
              "noise": {"pixel": 0.5},
              "actuator": {"v_max": {"dist": "uniform", "low": 3.0, "high": 4.0}},
              "control": {"period": [0.01, 0.02], "delay": {"dist": "choice", "values": [0, 1]}},
              "obstacle_field": {"count": 2, "radius": {"dist": "choice", "values": [0.5, 0.8]},
                                 "along": [5.0, 25.0], "offset": [1.8, 4.0], "clearance": 0.3}}


@pytest.fixture(scope="module")
def every_kind():
    spec = load_spec(EVERY_KIND)
    return spec, build_sweep(spec)


def test_chunked_sampling_equals_all_at_once(every_kind):
    """Every distribution kind, every perturbation model, static groups and an obstacle
    field (with redraws): chunks of any size, in any order, equal the one-batch sampling."""
    spec, sw = every_kind
    assert sw.report["resampled"] > 0 and len(set(sw.group.tolist())) == 4
    v0 = np.asarray(fj.load("case2")[0].leader.v)                  # mode = "scale" in a spec
    np.testing.assert_allclose(sw.scenarios.leader.v, sw.params["leader.v"][:, None] * v0)
    plan = SweepPlan(spec)
    for size in (7,):
        chunks = list(plan.chunks(sw.n, size))
        assert sorted(np.concatenate([i for _, _, i in chunks]).tolist()) == list(range(sw.n))
        for g, c, idx in reversed(chunks):
            assert np.all(sw.group[idx] == g) and idx.size <= size
            leaves, params, keys, _ = plan.sample(idx)
            for (t, k), v in leaves.items():
                np.testing.assert_array_equal(v, np.asarray(getattr(getattr(sw.scenarios, t), k))[idx], err_msg=k)
            assert set(params) == set(sw.params)
            for k, v in params.items():
                np.testing.assert_array_equal(v, sw.params[k][idx], err_msg=k)
            np.testing.assert_array_equal(keys, sw.keys[idx])


def test_a_larger_n_keeps_the_first_scenarios(every_kind):
    spec, sw = every_kind
    small = build_sweep(spec, 13)
    for k, v in small.params.items():
        np.testing.assert_array_equal(v, sw.params[k][:13], err_msg=k)
    np.testing.assert_array_equal(small.group, sw.group[:13])
    full = {(g, c): i.tolist() for g, c, i in SweepPlan(spec).chunks(40, 3) if i.size == 3}
    for g, c, i in SweepPlan(spec).chunks(13, 3):   # every full chunk of the smaller sweep is kept
        assert i.size < 3 or full[(g, c)] == i.tolist()


def test_chunk_sampling_memory_does_not_grow_with_n():
    """The plan of a 1e8-scenario sweep samples its last chunk without sampling the others."""
    import tracemalloc
    spec = load_spec({**TINY, "n": 10 ** 8, "chunk_size": 64})
    plan = SweepPlan(spec)
    tracemalloc.start()
    leaves, params, keys, _ = plan.sample(np.arange(10 ** 8 - 64, 10 ** 8))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert keys.shape == (64, 2) and peak < 20e6, peak
    g, c, idx = next(iter(plan.chunks(10 ** 8, 64)))
    assert (g, c) == (0, 0) and idx.tolist() == list(range(64))


# ---------------------------------------------------------------- sweep folders
def test_grow_resume_and_damaged_chunk(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    t5 = _run(TINY, a)
    chunks = {p.name: p.read_bytes() for p in (a / "chunks").glob("*.npz")}
    assert len(chunks) == 3
    t8 = _run(TINY, a, n=8, quiet=False)
    err = capsys.readouterr().err
    assert "growing" in err and "from n = 5 to n = 8" in err
    assert "resuming" in err and "4 of 8 scenarios already done" in err
    for name in ("g000_c000000.p0of1.npz", "g000_c000001.p0of1.npz"):   # full chunks kept, not rewritten
        assert (a / "chunks" / name).read_bytes() == chunks[name]
    fresh = _run(TINY, b, n=8)
    for k in fresh:
        np.testing.assert_array_equal(t8[k], fresh[k], err_msg=k)
        np.testing.assert_array_equal(t8[k][:5], t5[k], err_msg=k)
    assert json.loads((a / "run.json").read_text())["n"] == 8
    with pytest.raises(ValueError, match="can grow .* but not shrink"):
        _run(TINY, a, n=6)
    # a truncated chunk file: moved aside, its chunk recomputed, the same results
    part = a / "chunks" / "g000_c000001.p0of1.npz"
    part.write_bytes(part.read_bytes()[:100])
    again = _run(TINY, a, n=8, quiet=False)
    err = capsys.readouterr().err
    assert "g000_c000001.p0of1.npz is damaged" in err and "recomputing" in err
    assert (a / "chunks" / "g000_c000001.p0of1.npz.damaged").exists()
    for k in fresh:
        np.testing.assert_array_equal(again[k], fresh[k], err_msg=k)
    assert (a / "results.csv").read_bytes() == (b / "results.csv").read_bytes()


def test_unreadable_chunk_at_assembly_names_the_file(tmp_path):
    from sweeps import store
    out = tmp_path / "o"
    _run({**TINY, "n": 2}, out)
    p = out / "chunks" / "g000_c000000.p0of1.npz"
    p.write_bytes(b"PK\x03\x04 not a zip")
    with pytest.raises(ValueError, match=r"chunk file .*g000_c000000.p0of1.npz is damaged .*delete it and rerun"):
        store.read_chunk(out, 0, 0)


# ---------------------------------------------------------------- config paths
@pytest.mark.parametrize("base, match", [
    ("/etc/passwd", "an absolute path is refused"),
    ("../../../etc/passwd", "the path leaves"),
    ("../../scen.toml", "the path leaves"),
    ("../notes.txt", "must be a .toml file"),
    (5, "base must be a shipped scenario name"),
])
def test_config_paths_are_refused_before_opening(tmp_path, base, match):
    (tmp_path / "proj" / "specs").mkdir(parents=True)
    secret = tmp_path / "scen.toml"
    secret.write_text("SECRET_VALUE = 1\n")
    spec = tmp_path / "proj" / "specs" / "s.toml"
    spec.write_text(f"base = {json.dumps(base)}\n")
    with pytest.raises(ValueError, match=match) as exc:
        load_spec(str(spec))
    assert "SECRET" not in str(exc.value)


def test_config_paths_one_folder_up_work_for_every_package(tmp_path):
    from falsify.config import load_config as falsify_config
    from tuning.config import load_config as tune_config
    (tmp_path / "scenarios").mkdir()
    (tmp_path / "specs").mkdir()
    sc, cfg, meta = fj.load("case1")
    fj.dump(tmp_path / "scenarios" / "mine.toml", sc, cfg, meta)
    spec = tmp_path / "specs" / "s.toml"
    spec.write_text('base = "../scenarios/mine.toml"\nn = 2\n')
    assert load_spec(str(spec)).load_base()[0].robots.h == sc.robots.h
    text = (ROOT / "tuning" / "configs" / "case1_tracking.toml").read_text()
    t = tmp_path / "specs" / "t.toml"
    t.write_text(text.replace('base = "case1"', 'base = "/etc/passwd"', 1))
    with pytest.raises(ValueError, match="train.base = '/etc/passwd'.*absolute path is refused"):
        tune_config(str(t))
    f = tmp_path / "specs" / "f.toml"
    f.write_text('base = "../../x.toml"\n')
    with pytest.raises(ValueError, match="base = '../../x.toml'.*the path leaves"):
        falsify_config(str(f))


# ---------------------------------------------------------------- tuning config
TUNE = tomllib.loads((ROOT / "tuning" / "configs" / "case1_tracking.toml").read_text())


@pytest.mark.parametrize("section, key, value, match", [
    ("optimizer", "lr", float("inf"), r"optimizer.lr must be a finite number > 0.0, got inf"),
    ("optimizer", "lr", "0.1", r"optimizer.lr must be a finite number > 0.0, got '0.1'"),
    ("optimizer", "momentum", -5, r"optimizer.momentum must be a finite number >= 0.0 and < 1.0, got -5"),
    ("optimizer", "clip", True, r"optimizer.clip must be a finite number"),
    ("optimizer", "warmup", 1.5, r"optimizer.warmup must be an integer >= 0"),
    ("optimizer", "iters", "10", r"optimizer.iters must be an integer >= 1"),
    ("cmaes", "popsize", -5, r"cmaes.popsize must be an integer >= 0 and <= 100000 \(0 = pycma's default"),
    ("cmaes", "popsize", "8", r"cmaes.popsize must be an integer"),
    ("cmaes", "sigma0", "big", r"cmaes.sigma0 must be a finite number > 0.0, got 'big'"),
    ("cmaes", "enabled", "false", r"cmaes.enabled must be true or false"),
])
def test_tuning_optimizer_and_cmaes_values_fail_at_load(section, key, value, match):
    from tuning.config import load_config
    raw = copy.deepcopy(TUNE)
    raw.setdefault(section, {})[key] = value
    with pytest.raises(ValueError, match=match):
        load_config(raw)


def test_tune_cli_negative_iters(tmp_path, capsys):
    from tuning.cli import main
    assert main(["case1_tracking", "--out", str(tmp_path / "o"), "--iters", "-1", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err == "ftibvs-tune: error: --iters must be an integer >= 1, got -1\n"
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------- animate input
@pytest.fixture(scope="module")
def trajectory(tmp_path_factory):
    """A well-formed record of 10 rows (no simulation: the checks run before any drawing)."""
    d = tmp_path_factory.mktemp("traj")
    sc, cfg, meta = fj.load("case1")
    T = 10
    rec = {"t": 0.01 * np.arange(T), "leader": np.zeros((T, 3)), "follower": np.ones((T, 3)),
           "pixel": np.full((T, 2), 300.0), "beta": np.ones((T, 4)), "status": np.zeros(T, np.int32)}
    np.savez(d / "trajectory.npz", **rec)
    fj.dump(d / "scenario.toml", sc, cfg, meta)
    return d


@pytest.mark.parametrize("damage, match", [
    ("nan", r"trajectory key 'follower' holds NaN or inf \(first at row 3"),
    ("text", r"not a NumPy .npz archive"),
    ("pickle", r"holds pickled objects"),
])
def test_animate_bad_npz(tmp_path, capsys, trajectory, damage, match):
    import shutil
    from ftibvs_jax import replay
    from ftibvs_jax.cli import main
    d = tmp_path / "run"
    shutil.copytree(trajectory, d)
    z = dict(np.load(d / "trajectory.npz"))
    if damage == "nan":
        z["follower"][3:, 0] = np.nan
        np.savez(d / "trajectory.npz", **z)
    elif damage == "text":
        (d / "trajectory.npz").write_text("not an archive")
    else:
        np.savez(d / "trajectory.npz", **z, junk=np.asarray([{"a": 1}], dtype=object))
    with pytest.raises(ValueError, match=match):
        replay.load_run(d)
    assert main(["animate", str(d), "--out", str(tmp_path / "a.gif")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "a.gif").exists()


# ---------------------------------------------------------------- float32 near-margin recheck
QUICK32 = {"name": "quick32", "base": "case1", "seed": 1, "n": 8, "chunk_size": 8,
           "sim": {"duration": 1.0, "dtype": "float32"},
           "calibration": {"focal": {"dist": "uniform", "low": -0.5, "high": 0.5},
                           "n0": {"dist": "normal", "mean": 0.0, "std": 60.0}}}


def test_float32_recheck_in_float64(tmp_path):
    """Flags from the float32 run's own margins; rechecking every scenario gives exactly the
    float64 sweep's verdicts and metrics (the float32 status kept in status_f32)."""
    from sweeps.recheck import near_margin
    t32 = _run(QUICK32, tmp_path / "a")
    mins = np.stack([t32[f"min_{k}"] for k in ("boundary", "fov", "leader", "obstacle", "occlusion")], 1)
    np.testing.assert_array_equal(t32["near_margin"], near_margin(t32["status"], mins))
    assert 0 < t32["near_margin"].sum() and "status_f32" not in t32
    t64 = _run({**QUICK32, "sim": {**QUICK32["sim"], "dtype": "float64"}}, tmp_path / "b")
    assert "near_margin" not in t64
    spec = {**QUICK32, "recheck": {"float64": True, "delta": 1e9, "failures": "all"}}
    tr = _run(spec, tmp_path / "c")
    assert tr["near_margin"].all() and (tmp_path / "c" / "recheck.npz").exists()
    np.testing.assert_array_equal(tr["status_f32"], t32["status"])
    for k in ("status", "event_time", "min_boundary", "rms_error_n"):
        np.testing.assert_array_equal(tr[k], t64[k], err_msg=k)
    again = _run(spec, tmp_path / "c")                                  # the cache is reused
    np.testing.assert_array_equal(again["event_time"], tr["event_time"])
    with pytest.raises(ValueError, match="recheck.failures must be 'ambiguous' or 'all'"):
        load_spec({**QUICK32, "recheck": {"failures": "some"}})


# ---------------------------------------------------------------- hostile study configs (hypothesis)
from hypothesis import HealthCheck, example, given, settings            # noqa: E402
from hypothesis import strategies as st                                  # noqa: E402

HOSTILE = st.one_of(st.none(), st.booleans(), st.integers(-10 ** 20, 10 ** 20),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8),
                    st.lists(st.integers(-3, 3), max_size=3), st.dictionaries(st.text(max_size=3), st.integers(), max_size=2))
SWEEP_KEYS = ["n", "seed", "chunk_size", "max_attempts", "on_invalid", "base", "sim.duration", "sim.dtype",
              "vary.robots.h", "vary.robots.h.low", "vary.robots.h.mode", "vary.robots.h.dist", "noise.pixel",
              "control.period", "recheck.delta", "recheck.float64", "obstacle_field.count", "calibration.focal"]
TUNE_KEYS = ["optimizer.lr", "optimizer.momentum", "optimizer.iters", "optimizer.warmup", "optimizer.clip",
             "optimizer.progress", "cmaes.popsize", "cmaes.sigma0", "cmaes.seed", "cmaes.enabled",
             "cmaes.max_generations", "train.base", "train.n"]


def _put(d, path, v):
    keys = path.split(".")
    if keys[0] == "vary":
        keys = ["vary", ".".join(keys[1:3])] + keys[3:]
    for k in keys[:-1]:
        d = d.setdefault(k, {}) if isinstance(d.get(k, {}), dict) else {}
    d[keys[-1]] = v


def _load_edited(loader, base, edits):
    """Load a copy of ``base`` with the (dotted key, value) edits applied: it loads or raises
    ValueError (any other exception fails the property test)."""
    d = copy.deepcopy(base)
    for k, v in edits:
        _put(d, k, v)
    try:
        loader(d)
    except ValueError:
        pass


@settings(max_examples=60, deadline=None, database=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(SWEEP_KEYS), HOSTILE), min_size=1, max_size=3))
@example([("vary.robots.h.dist", [])])       # was a TypeError (a list is not hashable)
def test_hostile_sweep_specs_are_valueerrors(edits):
    _load_edited(load_spec, TINY, edits)


@settings(max_examples=40, deadline=None, database=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(TUNE_KEYS), HOSTILE), min_size=1, max_size=2))
def test_hostile_tuning_configs_are_valueerrors(edits):
    from tuning.config import load_config
    _load_edited(load_config, TUNE, edits)
