"""Tests of the study toolbox (ftibvs_jax.study) and the metrics vocabulary (ftibvs_jax.metrics):
the run-folder guard across commands, atomic writes, the config helpers, the progress line,
the cost timer, Assumption 1, and the named metrics every table uses. No rollout is compiled
except one tiny Case I run (0.2 s) shared by the metric tests."""
import io as _io
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ftibvs_jax as fj
from ftibvs_jax import metrics, study
from ftibvs_jax.assumption1 import REASONS, assumption1, leader_path
from ftibvs_jax.cli import main as ftibvs_main


# ---------------------------------------------------------------- run-folder guard
def test_claim_folder_rules(tmp_path):
    out = tmp_path / "run"
    assert study.claim_folder(out, "sweep", "abc", {"name": "s"}) is None
    meta = json.loads((out / study.RUN_FILE).read_text())
    assert meta["kind"] == "sweep" and meta["fingerprint"] == "abc" and meta["name"] == "s"
    assert study.claim_folder(out, "sweep", "abc")["name"] == "s"          # the same run: reopened
    with pytest.raises(ValueError, match="holds another sweep run"):
        study.claim_folder(out, "sweep", "xyz")
    for kind in ("tune", "falsify", "simulate"):
        with pytest.raises(ValueError, match="holds a 'sweep' run.*not a '%s' run" % kind):
            study.claim_folder(out, kind, None)
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "x.txt").write_text("x")
    with pytest.raises(ValueError, match="not empty and holds no run.json"):
        study.claim_folder(tmp_path / "junk", "simulate")
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="not a folder"):
        study.claim_folder(tmp_path / "file", "simulate")
    # a non-resumable kind (fingerprint None) may write its folder again
    assert study.claim_folder(tmp_path / "sim", "simulate") is None
    assert study.claim_folder(tmp_path / "sim", "simulate")["kind"] == "simulate"


def test_simulate_cli_refuses_a_folder_of_another_command(tmp_path, capsys):
    out = tmp_path / "sweep_out"
    study.claim_folder(out, "sweep", "h", {"name": "a sweep"})
    rc = ftibvs_main(["simulate", "case1", "--out", str(out), "--duration", "0.1", "--no-figures"])
    assert rc == 2 and "holds a 'sweep' run" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == [study.RUN_FILE]      # nothing written


def test_atomic_writes_leave_no_temporary(tmp_path):
    study.atomic_write(tmp_path / "a.txt", "héllo")
    study.atomic_write(tmp_path / "b.bin", b"\x00\x01")
    study.atomic_savez(tmp_path / "c.npz", x=np.arange(3))
    study.atomic_json(tmp_path / "d.json", {"x": np.arange(2), "y": np.float32(1.5), "z": jnp.asarray(2.0)})
    assert (tmp_path / "a.txt").read_text() == "héllo" and (tmp_path / "b.bin").read_bytes() == b"\x00\x01"
    assert np.load(tmp_path / "c.npz")["x"].tolist() == [0, 1, 2]
    assert json.loads((tmp_path / "d.json").read_text()) == {"x": [0, 1], "y": 1.5, "z": 2.0}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.bin", "c.npz", "d.json"]


# ---------------------------------------------------------------- config helpers
def test_config_helpers(tmp_path):
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['b'\] in \[t\]; allowed: \['a'\]"):
        study.check_keys("[t]", {"a": 1, "b": 2}, {"a"})
    (tmp_path / "sub").mkdir()
    p = tmp_path / "sub" / "c.toml"
    p.write_text('base = "../scen.toml"\n[x]\nk = 1\n')
    d, path = study.read_config(p, "thing")
    assert d == {"base": "../scen.toml", "x": {"k": 1}} and path == p
    assert study.resolve_path(d["base"], path) == str(tmp_path / "sub" / ".." / "scen.toml")
    assert study.resolve_path("case2", path) == "case2"                     # shipped names stay
    src = {"a": {"b": 1}}
    d2, none = study.read_config(src, "thing")
    d2["a"]["b"] = 2
    assert none is None and src["a"]["b"] == 1                              # a deep copy
    with pytest.raises(ValueError, match="no thing 'nope' \\(not a file nor a shipped thing in"):
        study.read_config("nope", "thing", tmp_path / "sub")


# ---------------------------------------------------------------- progress and timing
class _Tty(_io.StringIO):
    def isatty(self):
        return False


def test_progress_lines_and_restart():
    buf = _Tty()
    p = study.Progress(4, "lbl", "items", every=0.0, stream=buf)
    for i in range(4):
        p.update(1, f"note{i}")
    lines = buf.getvalue().splitlines()
    assert len(lines) == 4 and lines[-1].startswith("[lbl] 4/4 items (100.0%)") and lines[-1].endswith("note3")
    p.set(1)                                  # a lower count restarts (a compiled rollout called again)
    assert p.done == 1 and p.done0 == 0
    quiet = _Tty()
    study.Progress(2, enabled=False, stream=quiet).update(2)
    assert quiet.getvalue() == ""
    one = _Tty()                              # one update that ends the run (a sweep of one chunk)
    study.Progress(64, "sw", "scenarios", skip_first=True, stream=one).update(64)
    assert "nan" not in one.getvalue() and "ETA 0 s" in one.getvalue(), one.getvalue()


def test_cost_ratio_floor_and_keys():
    f = jax.jit(lambda x: jnp.sum(x * x))
    g = jax.jit(jax.grad(lambda x: jnp.sum(x * x)))
    x = jnp.ones(8)
    t = study.cost_ratio(lambda: g(x), lambda: f(x), repeat=1, floor=2.0)
    assert set(t) == {"forward_s", "grad_s", "measured_ratio", "ratio", "compile_forward_s", "compile_grad_s"}
    assert t["ratio"] == max(2.0, t["measured_ratio"]) and t["forward_s"] > 0


# ---------------------------------------------------------------- Assumption 1
def test_assumption1_reason_codes():
    _, px, py, _ = leader_path(np.zeros((3, 3)), np.zeros((3, 1)), np.ones((3, 1)), np.zeros((3, 1)), 10.0)
    assert px[0, -1] == pytest.approx(10.0) and np.all(py == 0)             # straight along x
    C = np.array([[[5.0, 3.0], [5.0, -3.0]],       # clear of the path, 6 m apart
                  [[5.0, 1.0], [5.0, -3.0]],       # the first is 0.5 m from the leader's disc
                  [[5.0, 3.0], [7.0, 3.0]]])       # clear, edges 1.4 m apart (> 2 r_f = 0.4 m)
    R = np.full((3, 2), 0.3)
    r = np.full(3, 0.2)
    why = assumption1(C, R, px, py, r, r, clearance=0.6)
    assert why.tolist() == ["", REASONS[0], ""]
    why = assumption1(C, R, px, py, r, r, clearance=0.6, separation=1.5)
    assert why.tolist() == ["", "assumption1_leader_clearance", "assumption1_obstacle_separation"]


# ---------------------------------------------------------------- the metrics vocabulary
@pytest.fixture(scope="module")
def tiny():
    sc, cfg, meta = fj.load("case2")
    cfg = cfg.replace(duration=0.2, record_every=1)
    return sc, cfg, fj.simulate(sc, cfg)


def test_margin_order_is_the_running_order(tiny):
    sc, cfg, res = tiny
    m = res.metrics
    assert metrics.MARGIN_NAMES == ("boundary", "fov", "leader", "obstacle", "occlusion")
    for i, k in enumerate(metrics.MARGIN_NAMES):
        assert float(m.get(k)) == float(np.asarray(m.mins)[i]) == float(metrics.margin(m, k))
    # the leader margin from the record: d_lf - r_l - r_f
    L, F = res.record["leader"], res.record["follower"]
    d = np.hypot(L[:, 0] - F[:, 0], L[:, 1] - F[:, 1]) - float(sc.robots.r_l) - float(sc.robots.r_f)
    assert float(m.get("leader")) == pytest.approx(d.min(), rel=1e-12)


def test_named_numbers_and_one_rms(tiny):
    sc, cfg, res = tiny
    v = metrics.named(res.metrics, cfg.control_period)
    assert set(v) == set(metrics.NAMES) and set(metrics.UNITS) == set(metrics.NAMES)
    e = res.record["error"]
    np.testing.assert_allclose([v["rms_error_m"], v["rms_error_n"]], np.sqrt(np.mean(e ** 2, axis=0)), rtol=1e-12)
    np.testing.assert_allclose(res.metrics.rms_error(cfg.control_period), [v["rms_error_m"], v["rms_error_n"]])
    s = fj.io.summary(res, cfg)                                    # summary.json uses the same names
    assert s["min_margins"] == {k: fj.io.json_number(v[f"min_{k}"]) for k in metrics.MARGIN_NAMES}
    assert s["min_margins"]["occlusion"] is None          # inf (no obstacle between) -> null in JSON
    assert s["rms_error"] == [pytest.approx(float(v["rms_error_m"])), pytest.approx(float(v["rms_error_n"]))]
    # NumPy in, NumPy out; no ok instant: nan, and aggregate skips it
    run = jax.tree_util.tree_map(lambda x: np.stack([np.asarray(x)] * 2), res.metrics)
    run = run.replace(n_ok=np.array([int(run.n_ok[0]), 0]))
    vn = metrics.named(run, cfg.control_period)
    assert isinstance(vn["rms_error_m"], np.ndarray) and np.isnan(vn["rms_error_m"][1])
    row = metrics.aggregate(vn)
    assert row["rms_error_m"] == pytest.approx(float(v["rms_error_m"]))
    assert row["min_leader"] == float(np.min(vn["min_leader"])) and row["peak_v"] == float(np.max(vn["peak_v"]))


def test_normalised_margins_capped_and_softmin(tiny):
    sc, cfg, res = tiny
    m = res.metrics
    x = np.asarray(metrics.normalised_margins(m))
    expect = np.minimum([float(m.get(k)) / s for k, s in zip(metrics.MARGIN_NAMES, metrics.MARGIN_SCALES)],
                        metrics.PENALTY_CAP)
    expect = np.where(np.isfinite(expect), expect, metrics.PENALTY_CAP)
    np.testing.assert_allclose(x, expect, rtol=1e-12)
    assert float(metrics.softmin(jnp.asarray(x), 0.1)) <= x.min() + 1e-12
    assert float(metrics.softmin(jnp.asarray(x), 1e-4)) == pytest.approx(x.min(), abs=1e-3)
    assert float(metrics.worst_margin(m, 0)) == pytest.approx(x.min()) and float(metrics.worst_margin(m, 3)) == 0.0
    y = np.asarray(metrics.time_softmin_margins(m, cfg.control_period))
    assert y.shape == (5,) and np.all(np.isfinite(y)) and np.all(y <= metrics.PENALTY_CAP)


def test_rollout_progress_reports_the_end_and_changes_nothing(capsys):
    """The rollout's progress callback (on ~200 of its blocks; here 500 blocks of one
    instant, so every second one) prints the final count, single and batched, and the
    numbers equal the run without it to rounding (another compiled program: 1 ulp here)."""
    import jax
    import numpy as np

    import ftibvs_jax as fj
    sc, cfg, _ = fj.load("case1")
    cfg = cfg.replace(duration=5.0, record_every=1)
    quiet = fj.simulate(sc, cfg)
    loud = fj.simulate(sc, cfg.replace(progress=True))
    err = capsys.readouterr().err
    assert "[ftibvs] 500/500 instants (100.0%)" in err and "nan" not in err.splitlines()[-1], err
    for a, b in zip(jax.tree_util.tree_leaves(quiet.record), jax.tree_util.tree_leaves(loud.record)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-12, atol=1e-12)
    fj.simulate_batch(fj.stack([sc, sc]), cfg.replace(progress=True, record_every=0))
    assert "[ftibvs] 500/500 instants (100.0%)" in capsys.readouterr().err


def test_rollout_takes_its_progress_reporter_from_the_caller(capsys):
    """The model prints nothing itself: ``rollout(progress=factory)`` calls the factory once
    with (K, T_c) when traced and its reporter with the instants done; SimConfig.progress
    alone does nothing at this floor (the public API turns it into the toolbox's line)."""
    import jax

    import ftibvs_jax as fj
    sc, cfg, _ = fj.load("case1")
    cfg = cfg.replace(duration=0.5, record_every=0, progress=True)
    seen = []

    def factory(K, control_period):
        seen.append((K, control_period))
        return lambda k: seen.append(int(k))
    jax.block_until_ready(fj.rollout(sc, cfg, progress=factory))
    jax.block_until_ready(fj.rollout(sc, cfg))
    jax.effects_barrier()
    assert seen[0] == (cfg.n_control, cfg.control_period) and seen[-1] == cfg.n_control
    assert capsys.readouterr().err == ""
