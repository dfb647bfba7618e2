"""Comparing controllers on the same sweep (issue 5): one sub-sweep per controller."""
import numpy as np
import pytest

import ftibvs_jax as fj
from sweeps import compare_controllers, load_spec

SPEC = {"name": "cmp", "base": "case2", "seed": 0, "n": 4, "chunk_size": 4,
        "controllers": ["ftibvsc", "no_obstacles", "ibvs"],
        "sim": {"duration": 12.0, "dtype": "float32"},
        "vary": {"robots.h": {"dist": "uniform", "low": 0.28, "high": 0.32}}}


def test_compare_controllers_same_scenarios(tmp_path):
    res = compare_controllers(SPEC, tmp_path, progress=False, plots=False, quiet=True)
    assert list(res) == ["ftibvsc", "no_obstacles", "ibvs"]
    assert res["ftibvsc"][0] == 1.0                      # the paper's law passes the first obstacle
    assert res["no_obstacles"][3].get("collision_obstacle", 0) > 0   # the blind ablation hits it
    assert (tmp_path / "controllers.md").exists() and (tmp_path / "ibvs" / "results.csv").exists()


def test_controller_names_are_checked():
    with pytest.raises(ValueError, match="unknown controller 'sngc'"):
        load_spec({**SPEC, "controllers": ["sngc"]})
    with pytest.raises(ValueError, match="either name or FTIBVSC options"):
        load_spec({**SPEC, "controller": {"name": "ibvs", "linear": True}}).make_controller()


def test_exported_failures_replay_to_the_sweeps_status(tmp_path):
    from sweeps import export_scenarios, run_sweep
    spec = {**SPEC, "controllers": [], "controller": {"name": "no_obstacles"}, "name": "blind"}
    table = run_sweep(spec, tmp_path / "run", progress=False, plots=False, quiet=True)
    paths = export_scenarios(spec, tmp_path / "failures", table=table, max_failures=2)
    assert len(paths) == 2
    for p in paths:
        sc, cfg, meta = fj.load(p)
        i = int(p.rsplit("_", 1)[1].split(".")[0])
        res = fj.simulate(sc, cfg, fj.FTIBVSC(no_obstacles=True))
        assert int(res.status) == int(table["status"][i]) != 0
        assert float(res.event_time) == pytest.approx(float(table["event_time"][i]), abs=1e-6)
