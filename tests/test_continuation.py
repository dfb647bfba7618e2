"""Tests of the continuation (ftibvs_jax.continuation): the annealing schedule and its config
errors; tuning and falsification on a surrogate report only what the exact law confirms;
a resumed tuning run continues on its own schedule.

Cheap: Case I at 0.5 s and Case II at 2 s, forward-mode gradients of 1-2 parameters; the
tuning runs of the module share one compiled program per stage.
"""
import numpy as np
import pytest

import ftibvs_jax as fj
from ftibvs_jax.continuation import Continuation, make_continuation, surrogate_fields


# ---------------------------------------------------------------- the schedule
def test_geometric_and_linear_schedules():
    c = make_continuation({"smooth_sig": {"start": 0.1, "end": 0.001}, "line0": "segment"}, {"stages": 3})
    assert c.enabled and c.stages == 3 and c.schedule == "geometric"
    assert [c.stage_of(k, 9) for k in range(9)] == [0, 0, 0, 1, 1, 1, 2, 2, 2]
    assert [c.stage_of(k, 4) for k in range(4)] == [0, 0, 1, 2]
    np.testing.assert_allclose([c.values(s)["smooth_sig"] for s in range(3)], [0.1, 0.01, 0.001], rtol=1e-12)
    assert c.values(1)["line0"] == "segment"
    base = fj.SimConfig(duration=1.0, dt=0.01, control_period=0.01)
    cfg = c.config(base, 2)
    assert cfg.smooth_sig == pytest.approx(0.001) and cfg.line0 == "segment" and cfg.duration == 1.0
    lin = make_continuation({"smooth_sig": {"start": 0.3, "end": 0.0}}, {"stages": 4, "schedule": "linear"})
    np.testing.assert_allclose([lin.values(s)["smooth_sig"] for s in range(4)], [0.3, 0.2, 0.1, 0.0], atol=1e-15)
    one = make_continuation({"smooth_sig": {"start": 0.2, "end": 0.01}})
    assert one.stages == 1 and one.values(0)["smooth_sig"] == 0.2 and one.stage_of(7, 8) == 0
    off = make_continuation(None, None)
    assert not off.enabled and off.config(base, 0) is base and off == Continuation()
    assert "dt" not in surrogate_fields() and "smooth_sig" in surrogate_fields()
    tau = make_continuation({"select_tau": {"start": 0.1, "end": 0.01}}, {"stages": 2}, base)
    assert [tau.config(base, s).select_tau for s in (0, 1)] == pytest.approx([0.1, 0.01])


@pytest.mark.parametrize("sur, cont, msg", [
    ({"dt": 0.001}, None, "surrogate.dt cannot be set (it changes the simulated rollouts)"),
    ({"colour": 1}, None, "surrogate.colour cannot be set (not a SimConfig field)"),
    ({"smooth_sig": {"start": 0.0, "end": 0.01}}, None, "geometric schedule needs start > 0"),
    ({"smooth_sig": {"start": 0.1}}, None, "{ start = .., end = .. }"),
    ({"smooth_sig": {"start": "a", "end": 0.1}}, None, "smooth_sig.start must be a finite number"),
    ({"smooth_sig": {"start": -0.1, "end": 0.1}}, {"schedule": "linear"}, "sim.smooth_sig"),
    ({"line0": "curve"}, None, "sim.line0 must be one of"),
    ({}, {"stages": 0}, "continuation.stages must be an integer >= 1"),
    ({}, {"schedule": "cubic"}, "continuation.schedule must be one of"),
    ({}, {"steps": 3}, "unknown key(s) ['steps'] in [continuation]"),
])
def test_schedule_errors(sur, cont, msg):
    with pytest.raises(ValueError) as e:
        make_continuation(sur, cont)
    assert msg in str(e.value)


def test_config_tables_are_checked():
    from test_tuning import small_config
    from tuning import load_config
    from falsify import load_config as falsify_config
    with pytest.raises(ValueError, match="surrogate.delay cannot be set"):
        load_config(small_config(surrogate={"delay": 1}))
    d = {"name": "x", "base": "case2", "sim": {"duration": 2.0}, "bounds": {"leader.omega[0]": [0.0, 0.1]},
         "search": {"smooth_sig": 0.01}, "surrogate": {"smooth_sig": 0.02}}
    with pytest.raises(ValueError, match="search.smooth_sig is no longer read.*surrogate.smooth_sig"):
        falsify_config(d)
    del d["surrogate"]                          # the legacy key alone is the same error
    with pytest.raises(ValueError, match="surrogate.smooth_sig"):
        falsify_config(d)


# ---------------------------------------------------------------- tuning on a surrogate
SUR = {"smooth_sig": {"start": 0.5, "end": 0.05}}   # far from the exact law: the losses differ


def _tiny(**over):
    from test_tuning import small_config
    return small_config(surrogate=SUR, continuation={"stages": 2}, **over)


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    from tuning import build_problem, read_log, train
    d = tmp_path_factory.mktemp("cont")
    cfg = _tiny()
    prob = build_problem(cfg)
    full = train(cfg, d / "full", problem=prob)
    return prob, full, read_log(d / "full" / "log.csv"), d


def test_tuning_counts_the_exact_law(tuned):
    """The logged loss, failures and the best iterate are the exact law's (re-simulated);
    the surrogate's loss is logged apart and differs; the re-simulation is counted."""
    prob, full, log, _ = tuned
    assert prob.obj.cfg.smooth_sig == 0.0                       # the problem's objective is exact
    spec = prob.obj.spec
    for i in range(len(log["iter"])):
        z = spec.z_of([log[f"p:{n}"][i] for n in spec.names])
        exact = float(prob.loss(z)[0])
        assert log["loss"][i] == pytest.approx(exact, rel=1e-8)
        assert abs(log["loss_surrogate"][i] - exact) > 1e-4 * exact
    assert full["best_loss"] == pytest.approx(min(log["loss"].min(), float(prob.loss(full["best_theta"])[0])))
    np.testing.assert_array_equal(log["stage"], [0, 0, 1, 1])
    np.testing.assert_allclose(log["s:smooth_sig"], [0.5, 0.5, 0.05, 0.05])
    B, ratio = prob.train.n, full["cost"]["ratio"]
    assert full["rollouts_per_iter"] == pytest.approx(ratio * B + B)


def test_resumed_tuning_keeps_its_schedule(tuned):
    """Stopped after one iteration and resumed, the run continues on its schedule (stage of
    the iteration index, over the run's own iterations kept in the checkpoint) and matches
    the uninterrupted run."""
    from tuning import read_log, train
    from tuning.train import load_checkpoint
    prob, full, log, d = tuned
    part = train(_tiny(), d / "part", problem=prob, stop_after=1)
    assert not part["finished"] and int(load_checkpoint(d / "part" / "checkpoint.npz")["cont_iters"]) == 4
    rest = train(_tiny(), d / "part", problem=prob)
    assert rest["finished"]
    lp = read_log(d / "part" / "log.csv")
    for k in ("iter", "stage", "s:smooth_sig"):
        np.testing.assert_array_equal(lp[k], log[k])
    np.testing.assert_allclose(lp["loss"], log["loss"], rtol=1e-9)
    np.testing.assert_allclose(lp["loss_surrogate"], log["loss_surrogate"], rtol=1e-9)
    np.testing.assert_allclose(rest["best_theta"], full["best_theta"], rtol=1e-12)


# ---------------------------------------------------------------- falsification on a surrogate
# (the search itself on a surrogate, and that a surrogate-only failure is not counted, are
# tested in tests/test_falsify.py on its module search: no second compile of a rollout here)
def test_falsify_search_config_follows_the_schedule():
    from falsify import load_config
    from falsify.search import search_config, surrogate_is_exact
    d = {"name": "calm", "base": "case2", "sim": {"duration": 2.0}, "bounds": {"leader.omega[0]": [0.0, 0.1]},
         "search": {"steps": 4}, "surrogate": {"smooth_sig": {"start": 0.04, "end": 0.01}, "line0": "segment"},
         "continuation": {"stages": 2}}
    prob = load_config(d)
    sig = [search_config(prob, 0.01, k).smooth_sig for k in range(4)]
    np.testing.assert_allclose(sig, [0.04, 0.04, 0.01, 0.01])
    c = search_config(prob, 0.01, 3)
    assert c.line0 == "segment" and c.checkpoint and c.record_every == 0 and c.duration == 2.0
    ex = prob.config_for(0.01)
    assert ex.smooth_sig == 0.0 and ex.line0 == "line" and not surrogate_is_exact(prob)
    d["surrogate"] = {}
    assert surrogate_is_exact(load_config(d))          # an empty surrogate: the exact law, no confirmation
    del d["surrogate"], d["continuation"]
    assert not surrogate_is_exact(load_config(d))      # legacy search.smooth_sig = 0.01 (default)


def test_distinct_failures():
    from falsify.search import Found, Trace, distinct, distinct_failures
    X = np.array([[0.0, 0.0], [0.01, 0.0], [0.5, 0.5], [0.5, 0.515], [1.0, 1.0]])
    np.testing.assert_array_equal(distinct(X, np.zeros(2), np.ones(2), 0.02), [0, 2, 4])
    np.testing.assert_array_equal(distinct(X, np.zeros(2), np.ones(2) * 0.1, 0.02), [0, 1, 2, 3, 4])
    tr = Trace("t")
    tr.found = [Found(x, p, 1, 0.0, "t", 0.0) for x, p in zip(X, [0.1, 0.1, 0.1, 0.2, 0.2])]
    assert distinct_failures(tr, np.zeros(2), np.ones(2), 0.02) == 4    # per period
