"""Each status code is produced by a scenario built to trigger it; the rest of its
batch is unaffected (bit-identical) and nothing non-finite leaves the rollout."""
import jax
import numpy as np
import pytest

import ftibvs_jax as fj

A = np.asarray


def mk(sc, **tables):
    """Replace leaves of a scenario: mk(sc, robots=dict(h=0.4), leader=dict(t=..., v=..., omega=...))."""
    for table, vals in tables.items():
        obj = getattr(sc, table)
        sc = sc.replace(**{table: obj.replace(**{k: A(v, float) for k, v in vals.items()})})
    return sc


CASE1, CFG1, _ = fj.load("case1")
CASE2, CFG2, _ = fj.load("case2")
CASE1_2SEG = mk(CASE1, leader=dict(t=[0, 30], v=[1, 1], omega=[0.1, 0.1]))  # Case I's leader as two segments
ONE_OBST = mk(CASE1, obstacles=dict(centers=[[0.0, 40.0]], radii=[0.1]))  # far away, same shape as the occlusion case

# name -> (scenario, config, controller, nominal scenario of the same shapes)
CASES = {
    # the leader reverses past the follower within one 0.5 s control period, 1.7 m to its side
    # (0.5 m drove it through the follower: a collision, seen at the integration steps)
    "behind": (mk(CASE1, robots=dict(leader0=[0, 1.7, 0]), leader=dict(t=[0], v=[-20], omega=[0])),
               CFG1.replace(control_period=0.5, duration=2.0), None, CASE1),
    # the leader jumps sideways out of the image within one period
    "fov": (mk(CASE1, robots=dict(leader0=[0, 0, np.pi / 2]), leader=dict(t=[0], v=[20], omega=[0])),
            CFG1.replace(control_period=0.5, duration=2.0), None, CASE1),
    # once the tube is narrow, the leader speeds up beyond the follower's actuator limit
    "boundary": (mk(CASE1, robots=dict(v_max=1.5), leader=dict(t=[0, 30], v=[1, 5], omega=[0.1, 0.1])),
                 CFG1.replace(duration=40.0), None, CASE1_2SEG),
    # n_min below the collision bound (as in Sec. V): the leader reverses into the follower
    "collision_leader": (mk(CASE1, robots=dict(v_max=0.01), boundary=dict(n_min=100, beta0=[-480, 160, -60, 40]),
                            leader=dict(t=[0], v=[-3], omega=[0])),
                         CFG1.replace(control_period=0.5, duration=2.0), None, CASE1),
    # Case II with the obstacle terms switched off (Fig. 7a's obstacle-blind follower)
    "collision_obstacle": (CASE2, CFG2.replace(duration=20.0), fj.FTIBVSC(no_obstacles=True), CASE2),
    # a small obstacle just inside the leader's circle: Line 0 sweeps over it
    "occlusion": (mk(CASE1, obstacles=dict(centers=[[10 * np.sin(1.0) * 0.95, 10 - 10 * np.cos(1.0) * 0.95 - 0.5]],
                                            radii=[0.1])),
                  CFG1.replace(duration=20.0), fj.FTIBVSC(no_obstacles=True), ONE_OBST),
    # gains that overflow float64 (the config of "boundary": the same compiled programs)
    "nonfinite": (mk(CASE1_2SEG, gains=dict(K1=[1e308, 1e308], K2=[1e308, 1e308])), CFG1.replace(duration=40.0), None,
                  CASE1_2SEG),
}


@pytest.mark.parametrize("name", list(CASES))
def test_status_code_is_produced_and_batch_unaffected(name):
    sc, cfg, ctl, nominal = CASES[name]
    ctl = ctl or fj.FTIBVSC()
    a1 = "flag" if name == "occlusion" else "refuse"      # its obstacle sits on the leader's path on purpose
    solo = fj.simulate(sc, cfg, ctl, assumption1=a1)
    assert solo.status_name == name
    assert np.isfinite(solo.event_time) and 0 <= solo.event_time < cfg.duration
    k = int(round(float(solo.event_time) / cfg.control_period))
    rec = solo.record
    assert rec["status"][k] == fj.STATUS_NAMES.index(name) and np.all(rec["status"][:k] == 0)
    # frozen from the event on, controls zero, everything finite
    for key in ("leader", "follower", "beta", "h_hat", "vartheta_hat"):
        assert np.all(rec[key][k:] == rec[key][k]), key
        assert np.all(np.isfinite(rec[key])), key
    assert np.all(rec["control"][k:] == 0)
    # Between two nominal scenarios in a batch: they are bit-identical to a batch of
    # nominals (same compiled program) and match their solo runs to round-off.
    nom = fj.simulate(nominal, cfg, ctl)
    batch = fj.simulate_batch(fj.stack([nominal, sc, nominal]), cfg, ctl, assumption1=a1)
    clean = fj.simulate_batch(fj.stack([nominal, nominal, nominal]), cfg, ctl)
    assert list(batch.status) == [int(nom.status), int(solo.status), int(nom.status)]
    for key in nom.record:
        np.testing.assert_array_equal(batch.record[key][0], clean.record[key][0])
        np.testing.assert_array_equal(batch.record[key][2], clean.record[key][2])
        np.testing.assert_allclose(batch.record[key][0], nom.record[key], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(batch.record[key][1], solo.record[key], rtol=1e-9, atol=1e-9)
    for leaf in jax.tree_util.tree_leaves(batch.metrics):
        a = np.asarray(leaf, np.float64)
        assert not np.any(np.isnan(a))


@pytest.mark.parametrize("name", ["behind", "fov", "nonfinite"])
@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_running_integrals_stay_finite_at_events(name, dtype):
    """At an event instant e or a margin may be huge (behind the camera, float32
    overflow): the masked integrals must not turn into inf * 0 = nan."""
    sc, cfg, ctl, _ = CASES[name]
    res = fj.simulate(sc, cfg.replace(dtype=dtype, record_every=0), ctl or fj.FTIBVSC())
    assert res.status_name == name
    assert np.all(np.isfinite(res.metrics.ints)) and np.all(np.isfinite(res.metrics.peaks))
