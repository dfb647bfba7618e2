"""Assumption 1 (the leader's path keeps clear of every obstacle, and R_f fits wherever R_l
passes between two) for every scenario: simulate and simulate_batch, ``ftibvs simulate`` and
``ftibvs compare``, ``[vary]`` sweeps (drop / flag / refuse, counted in the summary) and
tuning sets. The check is the exact closed-form path (ftibvs_jax.assumption1.check)."""
import json

import numpy as np
import pytest

import ftibvs_jax as fj
from ftibvs_jax import api, assumption1 as a1
from ftibvs_jax import cli

CASE2, CFG2, _ = fj.load("case2")


def pole_scenario(y=0.96, centers=None, radii=None, v=1.0, omega=0.0):
    """Case II with a straight (or turning) leader and poles; y: the first pole's offset
    (r_l = 0.8, radius 0.5: y = 0.96 puts the leader's disc 0.34 m inside it)."""
    C = np.asarray(centers if centers is not None else [[6.0, y]], float)
    R = np.asarray(radii if radii is not None else [0.5] * len(C), float)
    return CASE2.replace(leader=fj.Leader(t=np.asarray([0.0]), v=np.asarray([v]), omega=np.asarray([omega])),
                         obstacles=fj.Obstacles(centers=C, radii=R))


def test_exact_path_clearance_matches_a_dense_sampling():
    rng = np.random.default_rng(1)
    B = 100
    l0 = rng.normal(size=(B, 3))
    t = np.cumsum(np.concatenate([np.zeros((B, 1)), rng.uniform(1, 10, (B, 3))], 1), 1)
    v, w = rng.uniform(-1, 2, (B, 4)), rng.uniform(-2, 2, (B, 4))
    C, R, r = rng.uniform(-10, 10, (B, 3, 2)), rng.uniform(0.2, 1, (B, 3)), np.full(B, 0.3)
    chk = a1.check(l0, t, v, w, C, R, r, r, 20.0)
    x, y, th, T = a1.path_segments(l0, t, v, w, 20.0)
    f = np.linspace(0, 1, 2001)
    px, py, _ = a1._arc_end(x[..., None], y[..., None], th[..., None], v[..., None], w[..., None], T[..., None] * f)
    px, py = px.reshape(B, -1), py.reshape(B, -1)
    dense = (np.hypot(C[:, :, 0, None] - px[:, None], C[:, :, 1, None] - py[:, None]).min(-1) - R - 0.3).min(1)
    np.testing.assert_allclose(chk.clearance, dense, atol=2e-3)
    assert set(chk.reason[chk.clearance < 0]) == {a1.LEADER_CLEARANCE}


def test_a_batch_sharing_its_geometry_is_checked_once_per_distinct_row():
    """``check`` computes each distinct (path, field, radii) once and copies the verdict to
    its duplicates: every field equals the single-scenario check of that row."""
    rng = np.random.default_rng(3)
    n = 5
    l0 = rng.normal(size=(n, 3))
    t = np.cumsum(np.concatenate([np.zeros((n, 1)), rng.uniform(1, 10, (n, 2))], 1), 1)
    v, w = rng.uniform(-1, 2, (n, 3)), rng.uniform(-2, 2, (n, 3))
    C, R = rng.uniform(-6, 6, (n, 4, 2)), rng.uniform(0.2, 1.5, (n, 4))
    r_l, r_f = np.full(n, 0.3), rng.uniform(0.2, 1.2, n)
    C[:2] += 100.0                                   # two fields far from the path: they pass
    rows = (l0, t, v, w, C, R, r_l, r_f)
    idx = rng.integers(0, n, 40)
    big = a1.check(*(a[idx] for a in rows), 20.0)
    one = [a1.check(*(a[i:i + 1] for a in rows), 20.0) for i in idx]
    assert 0 < (~big.ok).sum() < len(idx)
    for k in ("reason", "clearance", "obstacle", "time", "gap", "pair", "need_gap", "centers", "radii"):
        want = np.concatenate([getattr(c, k) for c in one])
        assert np.array_equal(getattr(big, k), want), k
    key = np.concatenate([a[idx].reshape(len(idx), -1) for a in rows], 1)
    first, inv = a1._distinct(key)
    assert first.size == np.unique(idx).size and np.array_equal(key[first][inv], key)
    two = np.stack([key[0], key[0]])
    assert a1._distinct(two) is not None
    two[0, 0], two[1, 0] = 0.0, -0.0                 # equal as numbers, not as bits: kept apart
    assert a1._distinct(two) is None


def test_separation_only_between_obstacles_the_leader_passes_between():
    l0, t, v, w = np.zeros((3, 3)), np.zeros((3, 1)), np.ones((3, 1)), np.zeros((3, 1))
    C = np.asarray([[[5, 1.5], [5, -1.5]]] * 3, float)
    C[2, 1] = [5, 3.5]                       # both on one side: a 1 m gap the leader never passes
    chk = a1.check(l0, t, v, w, C, np.full((3, 2), 0.5), np.full(3, 0.3), np.asarray([0.5, 1.2, 1.2]), 10.0)
    assert chk.reason.tolist() == ["", a1.OBSTACLE_SEPARATION, ""]
    assert "between obstacles 0 and 1, whose edges are 2 m apart, required >= 2.4 m" in chk.message(1)


def test_check_of_10000_scenarios_is_vectorised(monkeypatch):
    """One vectorised pass over the batch (no loop over scenarios): the exact path distance
    is computed once, on all 10,000 rows (a wall-clock bound would test the machine)."""
    B = 10000
    rng = np.random.default_rng(0)
    tile = lambda x: np.tile(np.asarray(x), (B,) + (1,) * np.ndim(x))
    l = CASE2.leader
    args = (tile(CASE2.robots.leader0), tile(l.t), tile(l.v) * rng.uniform(0.5, 1.5, (B, 1)), tile(l.omega),
            tile(CASE2.obstacles.centers), tile(CASE2.obstacles.radii), np.full(B, 0.8), np.full(B, 0.8))
    calls, inner = [], a1.path_distance
    monkeypatch.setattr(a1, "path_distance", lambda cx, *a: calls.append(cx.shape) or inner(cx, *a))
    chk = a1.check(*args, CFG2.duration)
    assert 0 < (~chk.ok).sum() < B
    assert calls == [(B, 4)]


def test_simulate_refuses_a_leader_path_through_a_pole():
    sc = pole_scenario()
    with pytest.raises(ValueError, match=r"obstacle 0 .*clearance .* -0\.34 m, required >= 0 m"):
        fj.simulate(sc, CFG2.replace(duration=20.0))
    with pytest.raises(ValueError, match=r"scenario 1: Assumption 1 fails .*obstacle 0.*\(1 of 2 scenarios"):
        fj.simulate_batch(fj.stack([pole_scenario(3.0), sc]), CFG2.replace(duration=20.0))
    with pytest.raises(ValueError, match="assumption1 must be one of 'refuse', 'flag'"):
        fj.simulate(sc, CFG2, assumption1="drop")
    assert a1.check_scenario(CASE2, CFG2.duration).ok.all()          # the paper's scenarios keep it


def test_ftibvs_simulate_and_compare_refuse_in_one_line(tmp_path, capsys):
    path = tmp_path / "poles.toml"
    fj.dump(path, pole_scenario(), CFG2.replace(duration=20.0), {"name": "poles"})
    assert cli.main(["simulate", str(path), "--out", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: scenario: Assumption 1 fails") and "-0.34 m" in err and err.count("\n") == 1, err
    assert not (tmp_path / "s").exists()
    assert cli.main(["compare", str(path), "--gains", str(path), "--out", str(tmp_path / "c")]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]               # after its "poles / initial ..." line
    assert last.startswith("error: scenario: Assumption 1 fails") and "obstacle 0" in last, last


def _pole_spec(tmp_path, **kw):
    """A [vary] sweep scaling leader.v in [0.5, 3]: over 2 s the straight leader reaches the
    pole at (5, 1) (radius 0.3, r_l 0.8: 0.1 m inside) from v ~ 2.27 m/s on."""
    base = tmp_path / "pole.toml"
    fj.dump(base, pole_scenario(centers=[[5.0, 1.0]], radii=[0.3]), CFG2.replace(duration=2.0), {"name": "pole"})
    d = {"name": "pole", "base": str(base), "seed": 0, "n": 12, "chunk_size": 12,
         "vary": {"leader.v": {"dist": "uniform", "low": 0.5, "high": 3.0, "mode": "scale"}}}
    return {**d, **kw}


def _fake_chunk(cfg, mesh):
    """The sweep's chunk program without the rollout (the hooks are the point): every
    scenario "ok", zero metrics, the runner's shapes and sharding."""
    import jax
    from jax.sharding import NamedSharding, PartitionSpec
    shard = NamedSharding(mesh, PartitionSpec("batch"))

    def run(sc, keys, controller):
        B = keys.shape[0]
        z = lambda *s: jax.device_put(np.zeros((B,) + s), shard)
        return {"status": jax.device_put(np.zeros(B, np.int32), shard), "event_time": z(), "mins": z(5),
                "ints": z(12), "peaks": z(2), "settle": z(2), "final_error": z(2),
                "n_ok": jax.device_put(np.zeros(B, np.int32), shard)}
    return run


def test_vary_sweep_counts_assumption1_drop_flag_refuse(tmp_path, monkeypatch):
    from sweeps import runner
    monkeypatch.setattr(runner, "chunk_function", _fake_chunk)
    run = lambda spec, out: runner.run_sweep(spec, tmp_path / out, plots=False, progress=False, quiet=True)
    flag = run(_pole_spec(tmp_path, assumption1="flag"), "flag")
    why = np.asarray(flag["assumption1"]).astype(str)
    v = flag["leader.v"]
    assert flag["status"].size == 12 and 0 < (why != "").sum() < 12
    assert (why != "").tolist() == (v > 2.3).tolist() or np.all((v > 2.2) == (why != ""))
    s = json.loads((tmp_path / "flag" / "summary.json").read_text())
    assert s["assumption1"]["broken"] == (why != "").sum() and s["assumption1"]["ok_broken"] == (why != "").sum()
    assert s["assumption1"]["holds"]["n"] == (why == "").sum()
    assert f"Assumption 1: {(why != '').sum()} of 12 scenarios break it" in (tmp_path / "flag" / "summary.txt").read_text()
    drop = run(_pole_spec(tmp_path), "drop")                      # the default: left out and counted
    assert drop["index"].tolist() == np.flatnonzero(why == "").tolist()
    s = json.loads((tmp_path / "drop" / "summary.json").read_text())
    assert s["n"] == (why == "").sum() and s["assumption1"]["mode"] == "drop"
    assert "left out of the table" in (tmp_path / "drop" / "summary.txt").read_text()
    with pytest.raises(ValueError, match=r"scenario \d+ of the sweep: Assumption 1 fails .*obstacle 0"):
        run(_pole_spec(tmp_path, assumption1="refuse"), "refuse")
    with pytest.raises(ValueError, match="assumption1 must be one of"):
        run(_pole_spec(tmp_path, assumption1="skip"), "bad")


def test_tuning_sets_drop_or_refuse_assumption1(tmp_path):
    from tuning.problem import build_set
    d = _pole_spec(tmp_path)
    d.pop("name")
    sampled = build_set(d)
    rep = sampled.report["assumption1"]
    assert rep["mode"] == "drop" and rep["dropped"] > 0 and sampled.n == 12 - rep["dropped"]
    fj.dump(tmp_path / "clear.toml", pole_scenario(3.0), CFG2, {"name": "clear"})
    fj.dump(tmp_path / "poles.toml", pole_scenario(), CFG2, {"name": "poles"})
    with pytest.raises(ValueError, match="poles.toml: Assumption 1 fails .*obstacle 0"):
        build_set({"scenarios": [str(tmp_path / "clear.toml"), str(tmp_path / "poles.toml")]})
