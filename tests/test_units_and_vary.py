"""Issue 23 (units and [vary]): plausibility ranges per field with an explicit override,
[vary] distributions whose draws would be invalid refused at load, coupled sweep variables,
the absolute ``set`` mode. Loader-level only (no rollout, no compiled check)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import ftibvs_jax as fj
import sweeps
from ftibvs_jax.config import PLAUSIBLE
from sweeps.sampling import sample_vary

CASE1 = fj.load("case1")
CASE2 = fj.load("case2")


def _with(sc, table, **kw):
    return dataclasses.replace(sc, **{table: dataclasses.replace(getattr(sc, table), **kw)})


@pytest.mark.parametrize("table, kw, field, unit", [
    ("leader", {"v": np.asarray([36.0])}, "leader.v", "m/s"),                  # 10 m/s written in km/h
    ("leader", {"omega": np.asarray([5.73])}, "leader.omega", "rad/s"),        # 0.1 rad/s written in deg/s
    ("robots", {"r_l": np.asarray(800.0)}, "robots.r_l", "m"),                 # mm
    ("robots", {"h": np.asarray(300.0)}, "robots.h", "m"),
    ("camera", {"a_m": np.asarray(4.0)}, "camera.a_m", "px"),                  # a focal length in mm
    ("boundary", {"m_max": np.asarray(0.64)}, "boundary.m_max", "px"),         # an image width in m
    ("robots", {"leader0": np.asarray([1.5e23, 0.0, 0.0])}, "robots.leader0", "m"),   # hostile harness, seed 14
])
def test_implausible_field_names_field_value_unit_range_and_override(table, kw, field, unit):
    sc, cfg, _ = CASE1
    bad = _with(sc, table, **kw)
    with pytest.raises(ValueError) as e:
        fj.validate_scenario(bad, cfg)
    msg = str(e.value)
    lo, hi = PLAUSIBLE[field][:2]
    assert msg.startswith(f"{field} = ") and unit in msg and f"[{lo:g}, {hi:g}]" in msg, msg
    assert "implausible" in msg, msg                                           # says how to override
    batched = fj.stack([bad, sc])
    assert list(fj.check_batch(batched, cfg)) == [f"{field} implausible", ""]
    # the explicit override: this field only
    ok = cfg.replace(implausible=[field])
    assert ok.implausible == (field,)
    if table in ("leader", "camera"):        # the others also break Assumption 3 at t = 0
        fj.validate_scenario(bad, ok)


def test_leader_schedule_in_ms_refused_and_truncated_runs_keep_their_schedule():
    sc, cfg, _ = CASE2
    ms = _with(sc, "leader", t=np.asarray(sc.leader.t) * 1000.0)
    with pytest.raises(ValueError, match=r"leader\.t = .* s is outside its plausible range \[0, 3600\] s"):
        fj.validate_scenario(ms, cfg)
    fj.validate_scenario(sc, cfg.replace(duration=1.0))     # a shortened run: the schedule stays plausible
    fj.validate_scenario(ms, cfg.replace(implausible=("leader.t",)))


def test_implausible_from_toml_round_trips_and_unknown_names_are_refused():
    sc, cfg, meta = CASE1
    text = fj.dumps(sc, cfg.replace(implausible=("leader.v", "leader.omega")), meta)
    assert 'implausible = ["leader.omega", "leader.v"]' in text
    import tomllib
    sc2, cfg2, _ = fj.scenarios.parse(tomllib.loads(text))
    assert cfg2.implausible == ("leader.omega", "leader.v")
    for bad in ("leader.v", ["leader.speed"], [1], {"leader.v": 1}):
        with pytest.raises(ValueError, match=r"^sim\.implausible must be a list of field names"):
            fj.SimConfig(implausible=bad)


def _spec(vary, base="case1", **kw):
    return {"name": "t", "base": base, "n": 8, "sim": {"duration": 1.0}, "vary": vary, **kw}


def test_sweep_whose_draws_go_implausible_is_refused_at_load_unless_overridden():
    vary = {"leader.v": {"dist": "uniform", "low": 0.5, "high": 30.0, "mode": "scale"}}
    with pytest.raises(ValueError) as e:
        sweeps.load_spec(_spec(vary))
    msg = str(e.value)
    assert msg.startswith("vary.leader.v: dist = 'uniform', mode = 'scale'") and "[-20, 20] m/s" in msg, msg
    assert "[0.5, 30] m/s" in msg and "implausible" in msg, msg
    spec = sweeps.load_spec(_spec(vary, sim={"duration": 1.0, "implausible": ["leader.v"]}))
    assert spec.load_base()[1].implausible == ("leader.v",)


def test_scale_with_negative_low_on_positive_field_refused_at_load():
    # today: 56 of such draws were redrawn quietly; now refused with the field, dist and range
    vary = {"robots.h": {"dist": "uniform", "low": -0.5, "high": 2.0, "mode": "scale"}}
    with pytest.raises(ValueError) as e:
        sweeps.load_spec(_spec(vary))
    msg = str(e.value)
    assert "vary.robots.h" in msg and "low = -0.5" in msg and "(0, inf)" in msg and "-0.15" in msg, msg
    # a normal whose 5-sigma support reaches 0, an offset below 0, a choice with a 0: the same
    for t in ({"dist": "normal", "mean": 1.0, "std": 0.3, "mode": "scale"},
              {"dist": "uniform", "low": -0.4, "high": 0.0, "mode": "offset"},
              {"dist": "choice", "values": [0.0, 0.3], "mode": "set"}):
        with pytest.raises(ValueError, match=r"vary\.robots\.h: .*must be > 0 \(allowed range \(0, inf\)\)"):
            sweeps.load_spec(_spec({"robots.h": t}))
    sweeps.load_spec(_spec({"robots.h": {"dist": "uniform", "low": 0.5, "high": 2.0, "mode": "scale"}}))


COUPLED = {"dist": "uniform", "low": 0.5, "high": 2.0,
           "fields": ["leader.v", "leader.omega", "leader.t"], "powers": [1, 1, -1]}


def test_coupled_variables_scale_together_and_keep_the_path():
    sc = CASE2[0]
    spec = sweeps.load_spec(_spec({"faster": COUPLED}, base="case2"))
    batch, table = sample_vary(sc, spec.vary, 16, 3)
    x = table["faster"]
    assert list(table) == ["faster"] and np.all((x >= 0.5) & (x < 2.0))
    np.testing.assert_allclose(batch.leader.v, np.asarray(sc.leader.v)[None] * x[:, None])
    np.testing.assert_allclose(batch.leader.omega, np.asarray(sc.leader.omega)[None] * x[:, None])
    np.testing.assert_allclose(batch.leader.t, np.asarray(sc.leader.t)[None] / x[:, None])
    # distance v*t and heading change omega*t of every segment are those of the base path
    np.testing.assert_allclose(batch.leader.v[:, :-1] * np.diff(batch.leader.t, axis=1),
                               np.broadcast_to(np.asarray(sc.leader.v)[:-1] * np.diff(sc.leader.t), (16, 3)))


@pytest.mark.parametrize("entry, match", [
    ({**COUPLED, "fields": ["leader.v", "leader.speed"]}, r"vary\.faster\.fields key 'leader\.speed': unknown leaf"),
    ({**COUPLED, "powers": [1, -1]}, r"vary\.faster\.powers must be a list of 3 finite numbers"),
    ({**COUPLED, "low": -1.0}, r"vary\.faster: a coupled factor .* must be > 0"),
    ({**COUPLED, "mode": "offset"}, r"vary\.faster\.mode must be one of \['scale'\]"),
    ({**COUPLED, "fields": "leader.v"}, r"vary\.faster\.fields must be a non-empty list"),
    ({**COUPLED, "high": 50.0}, r"vary\.faster \(field leader\.v\): .*plausible range \[-20, 20\] m/s"),
])
def test_coupled_entry_errors_name_the_field_path(entry, match):
    with pytest.raises(ValueError, match=match):
        sweeps.load_spec(_spec({"faster": entry}, base="case2"))


def test_coupled_entry_overlapping_a_path_and_a_path_like_name_are_refused():
    with pytest.raises(ValueError, match=r"vary keys 'faster' and 'leader\.v' both set element"):
        sweeps.load_spec(_spec({"faster": COUPLED, "leader.v": {"dist": "uniform", "low": 0.5, "high": 1.0}},
                               base="case2"))
    with pytest.raises(ValueError, match=r"vary key 'leader\.x': a coupled entry .* plain identifier"):
        sweeps.load_spec(_spec({"leader.x": COUPLED}, base="case2"))


def test_set_mode_gives_one_absolute_value_recorded_as_the_physical_column():
    sc = CASE2[0]
    vary = {"leader.v": {"dist": "uniform", "low": 0.5, "high": 1.5, "mode": "set"}}
    spec = sweeps.load_spec(_spec(vary, base="case2"))
    batch, table = sample_vary(sc, spec.vary, 16, 0)
    v = table["leader.v"]                        # the runner writes it as the p:leader.v column
    assert np.all((v >= 0.5) & (v < 1.5)) and len(np.unique(v)) == 16
    np.testing.assert_array_equal(batch.leader.v, np.repeat(v[:, None], 4, axis=1))
    from sweeps.build import SweepPlan
    assert [e.name for e in SweepPlan(spec).vary] == ["leader.v"]
    with pytest.raises(ValueError, match=r"vary\.leader\.v\.mode must be one of .*'set'"):
        sweeps.load_spec(_spec({"leader.v": {**vary["leader.v"], "mode": "absolute"}}, base="case2"))


@pytest.mark.parametrize("extra, match", [
    ({"noise": {"pixel": {"dist": "uniform", "low": -1.0, "high": 1.0}}},
     r"noise\.pixel must be >= 0 px \(a standard deviation\), but dist = 'uniform', low = -1\.0, high = 1\.0 "
     r"would draw values in \[-1, 1\] px"),
    ({"actuator": {"v_max": {"dist": "normal", "mean": 1.0, "std": 0.5}}},
     r"actuator\.v_max must be > 0 m/s .*mean = 1\.0, std = 0\.5 would draw values in \[-1\.5, 3\.5\] m/s"),
    ({"calibration": {"focal": {"dist": "uniform", "low": -1.5, "high": 0.1}}},
     r"calibration\.focal must be > -1 relative error .* would draw values in \[-1\.5, 0\.1\]"),
    ({"obstacle_field": {"count": 2, "radius": {"dist": "uniform", "low": 100.0, "high": 900.0}}},
     r"obstacle_field\.radius must be in \[0\.01, 100\] m \(.*implausible.*would draw values in \[100, 900\] m"),
])
def test_perturbation_draws_that_would_be_invalid_are_refused_at_load(extra, match):
    with pytest.raises(ValueError, match=match):
        sweeps.load_spec({"name": "t", "base": "case1", "n": 8, "sim": {"duration": 1.0}, **extra})
