"""Bad input raises ValueError naming the field and the allowed range, before any
compilation of the rollout."""
import copy

import numpy as np
import pytest

import ftibvs_jax as fj
from ftibvs_jax.params import scenario_from_dict, scenario_to_dict
from ftibvs_jax.scenarios import parse

SC, CFG, _ = fj.load("case1")
BASE = scenario_to_dict(SC)


def with_(changes, base=BASE):
    d = copy.deepcopy(base)
    for key, val in changes.items():
        t, k = key.split(".")
        if val is None:
            del d[t][k]
        else:
            d[t][k] = val
    return d


def check(changes, match, cfg=CFG):
    with pytest.raises(ValueError, match=match):
        sc = scenario_from_dict(with_(changes))
        fj.validate_scenario(sc, cfg)


@pytest.mark.parametrize("changes,match", [
    ({"gains.K1": None}, r"missing key\(s\) \['K1'\] in \[gains\]"),
    ({"gains.K3": [1.0, 2.0]}, r"unknown key\(s\) \['K3'\] in \[gains\]"),
    ({"gains.K1": [1.0, 2.0, 3.0]}, r"gains.K1 must have shape \(2,\)"),
    ({"robots.leader0": [0.0, 0.0]}, r"robots.leader0 must have shape \(3,\)"),
    ({"gains.gamma1": 0.0}, r"gains.gamma1 must be > 0 \(allowed range \(0, inf\)\)"),
    ({"gains.K2": [0.5, -3.0]}, r"gains.K2 must be > 0"),
    ({"boundary.delta_d": -1.0}, r"boundary.delta_d must be > 0"),
    ({"robots.h": 0.0}, r"robots.h must be > 0"),
    ({"gains.k1": float("nan")}, r"gains.k1 must be finite"),
    ({"boundary.beta0": [10.0, 160.0, -25.0, 40.0]}, r"beta0 interval for e_m .* must be non-empty and contain 0"),
    ({"boundary.beta0": [-480.0, 160.0, 5.0, 2.0]}, r"contain 0"),
    ({"boundary.beta0": [-600.0, 160.0, -25.0, 40.0]}, r"beta0\[0\] \(beta_mL\) must lie in the admissible interval of \(31\) .* = \[-480, 130\], got -600"),
    ({"leader.t": [1.0]}, r"leader.t must start at 0"),
    ({"leader.t": [0.0, 5.0], "leader.v": [1.0]}, r"same length"),
    ({"boundary.m_d": 700.0}, r"boundary.m_d must lie in \(m_min, m_max\)"),
    ({"noise.pixel": -1.0}, r"noise.pixel must be >= 0"),
    # Assumption 3 at t = 0
    ({"robots.follower0": [-3.0, 0.0, 1.2]}, r"FOV box \(10\)"),
    ({"robots.follower0": [3.0, 0.0, 0.0]}, r"behind the camera"),
    ({"boundary.beta0": [-100.0, 160.0, -25.0, 40.0]}, r"initial error .* inside the initial boundaries"),
    ({"boundary.n_min": 100.0, "boundary.beta0": [-480.0, 160.0, -60.0, 40.0], "robots.follower0": [-1.5, 0.0, 0.0]},
     r"robots collide at t = 0 .* r_l \+ r_f"),
    ({"obstacles.centers": [[-1.5, 0.0]], "obstacles.radii": [0.3]}, r"obstacle 0 occludes the leader"),
    ({"obstacles.centers": [[-3.5, 0.5]], "obstacles.radii": [0.5]}, r"follower inside obstacle 0"),
    ({"obstacles.centers": [[0.5, 0.5]], "obstacles.radii": [0.5]}, r"leader inside obstacle 0"),
    ({"obstacles.centers": [[10.0, 10.0]], "obstacles.radii": [0.5, 1.0]}, r"obstacles.centers has 1 rows"),
])
def test_bad_scenario(changes, match):
    check(changes, match)


@pytest.mark.parametrize("kw,match", [
    (dict(dt=0.0), r"sim.dt must be a finite number > 0"),
    (dict(dt=-1e-3), r"sim.dt"),
    (dict(duration=0.0), r"sim.duration"),
    (dict(dt=0.01, control_period=0.015), r"sim.control_period must be a whole multiple"),
    (dict(dt=0.01, control_period=0.005), r"whole multiple \(>= 1\)"),
    (dict(selection="nearest"), r"sim.selection must be one of \('window', 'strict'\)"),
    (dict(line0="ray"), r"sim.line0 must be one of"),
    (dict(dtype="float16"), r"sim.dtype must be one of"),
    (dict(record_every=-1), r"sim.record_every"),
    (dict(delay=-2), r"sim.delay"),
])
def test_bad_config(kw, match):
    with pytest.raises(ValueError, match=match):
        fj.SimConfig(**kw)


def test_bad_files(tmp_path):
    with pytest.raises(ValueError, match=r"no scenario 'case9'.*case1, case2, experiment"):
        fj.load("case9")
    text = fj.dumps(SC, CFG)
    p = tmp_path / "a.toml"
    p.write_text(text.replace("[gains]", "[gainz]"))
    with pytest.raises(ValueError, match=r"unknown scenario table\(s\) \['gainz'\]"):
        fj.load(p)
    p.write_text(text.replace("[sim]", "[sim]\nspeed = 3"))
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['speed'\] in \[sim\]"):
        fj.load(p)
    p.write_text(text + "\n[[[")
    with pytest.raises(ValueError, match="not valid TOML"):
        fj.load(p)
    with pytest.raises(ValueError, match=r"gains.K1 must be numeric"):
        scenario_from_dict(with_({"gains.K1": ["a", "b"]}))


def test_batch_errors_name_the_scenario():
    bad = scenario_from_dict(with_({"gains.sigma2": 0.0}))
    with pytest.raises(ValueError, match=r"scenario 1 of the batch: gains.sigma2 must be > 0"):
        fj.simulate_batch(fj.stack([SC, bad]), CFG)
    with pytest.raises(ValueError, match="same obstacle count"):
        fj.stack([SC, fj.load("case2")[0]])


def test_float64_without_x64_is_a_clear_error():
    import jax
    jax.config.update("jax_enable_x64", False)
    try:
        with pytest.raises(ValueError, match=r"jax_enable_x64"):
            fj.rollout(SC, CFG)
    finally:
        jax.config.update("jax_enable_x64", True)


def test_check_batch_reports_each_scenarios_first_failure():
    sc2, cfg2, _ = fj.load("case2")
    good = scenario_to_dict(sc2)
    variants = [{}, {"gains.gamma1": 0.0}, {"robots.follower0": [-3.0, 0.0, 1.2]},
                {"obstacles.centers": [[-1.5, 0.0], [-11.0, 17.5], [-11.0, 22.5], [11.3599, 2.7059]]}]
    scs = [scenario_from_dict(with_(v, base=good)) for v in variants]
    why = fj.check_batch(fj.stack(scs), cfg2)
    assert list(why) == ["", "gains.gamma1 <= 0", "assumption3_fov", "assumption3_follower_in_obstacle"]
    for s, w in zip(scs, why):  # the same verdicts as the one-scenario path
        try:
            fj.validate_scenario(s, cfg2)
            assert w == ""
        except ValueError:
            assert w != ""
