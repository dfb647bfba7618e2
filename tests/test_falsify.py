"""Tests of falsify/: config errors, impossible assumptions, the gradient search finds a
confirmed failure on an easy configuration, saved failures replay from their TOML to the
same status, the random baseline spends the same number of rollouts.

Tiny budgets and a 2 s horizon (the 2-core machine): one search is run once per module
(forward-mode gradient of one parameter, which compiles ~3x faster than reverse mode).
"""
import csv
import json
import math

import numpy as np
import pytest

import ftibvs_jax as fj
from ftibvs_jax.plotting import figure_options
from falsify import check, load_config
from falsify import cli as fcli
from falsify import from_box, sample_valid, to_box


def easy(**over):
    """Case II, 2 s, leader turn rate of the first segment in [0, 1.2] rad/s (fast turns
    carry the leader out of the FOV / the tube)."""
    d = {"name": "easy", "base": "case2", "seed": 0, "sim": {"duration": 2.0},
         "bounds": {"leader.omega[0]": [0.0, 1.2]},
         "search": {"starts": 4, "steps": 2, "lr": 0.5, "grad_mode": "forward"},
         "surrogate": {"smooth_sig": 0.01},
         "baseline": {"ratio": 2.0}, "output": {"figures": True, "max_saved": 1}}
    for k, v in over.items():
        d[k] = v
    return d


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("falsify")
    prob = load_config(easy())
    lines = []
    with figure_options("svg"):           # the search's one figure follows --format
        summ = fcli.run(prob, out, log=lines.append)
    assert "comparison.svg" in lines[-1] and "comparison.png" not in lines[-1]
    return prob, summ, out


# ---------------------------------------------------------------- config errors
@pytest.mark.parametrize("over, msg", [
    ({"bounds": {"gains.K1": [1.0, 2.0]}}, "cannot be searched"),
    ({"bounds": {"robots.foo": [1.0, 2.0]}}, "unknown leaf 'foo'"),
    ({"bounds": {"leader.omega[0]": [1.0, 0.5]}}, "empty range"),
    ({"bounds": {"leader.omega[7]": [0.0, 0.5]}}, "out of range"),
    ({"bounds": {"leader.omega": [0.0, 0.2], "leader.omega[1]": [0.0, 0.1]}}, "both set element"),
    ({"bounds": {"leader.omega[0]": [0.0, float("inf")]}}, "must be finite"),
    ({"bounds": {"robots.follower0": {"low": [0.0, 1.0], "high": [1.0, 2.0]}}}, "does not broadcast"),
    ({"bounds": {"leader.t[0]": [0.0, 1.0]}}, "leader.t[0] is 0"),
    ({"bounds": {}}, "non-empty"),
    ({"bogus": 1}, "unknown key(s) ['bogus']"),
    ({"search": {"startz": 4}}, "unknown key(s) ['startz'] in [search]"),
    ({"search": {"periods": [0.015]}}, "whole multiple"),
    ({"search": {"starts": 3, "periods": [0.01, 0.02]}}, "multiple of the number of periods"),
    ({"search": {"grad_mode": "sideways"}}, "grad_mode"),
    ({"search": {"objective": "max"}}, "search.objective"),
    ({"baseline": {"ratio": 1.5}}, "ratio"),
    ({"base": "case9"}, "case9"),
])
def test_config_errors(over, msg):
    with pytest.raises(ValueError) as e:
        load_config(easy(**over))
    assert msg in str(e.value)


def test_impossible_assumptions():
    # the follower starts in front of the leader: the feature is behind the camera
    with pytest.raises(ValueError, match="impossible.*behind"):
        load_config(easy(bounds={"robots.follower0[0]": [1.0, 2.0]}))
    # obstacle 0 sits on the leader's first half circle (centre (0, 10), radius 10)
    with pytest.raises(ValueError, match="impossible.*assumption1_leader_clearance"):
        load_config(easy(sim={"duration": 40.0},
                         bounds={"obstacles.centers[0,0]": [9.5, 10.5], "obstacles.centers[0,1]": [9.5, 10.5]}))


def test_checks_and_parameterisation():
    prob = load_config(easy(bounds={"robots.follower0": {"low": [-3.6, -0.6, -0.15], "high": [-2.4, 0.6, 0.15]},
                                    "obstacles.radii": [0.7, 1.3]}))
    X = sample_valid(prob, 16, np.random.default_rng(0))
    assert X.shape == (16, 7) and np.all(check(prob, X) == "")
    np.testing.assert_allclose(to_box(from_box(X, prob.low, prob.high), prob.low, prob.high), X, rtol=1e-12)
    bad = X[:2].copy()
    bad[:, 0] = [5.0, 5.0]                    # follower ahead of the leader
    assert all("behind" in r for r in check(prob, bad))


# ---------------------------------------------------------------- the search
# One test over the one search of the module (``result``): under pytest-xdist, tests that
# share a module fixture but land on different workers would each run the ~60 s search.
def test_search_saves_replayable_failures_and_counts_rollouts(result, monkeypatch):
    _search_finds_confirmed_failure(result)
    _saved_failures_replay(result)
    _random_baseline_counts_rollouts(result)
    _surrogate_only_failures_are_not_counted(result, monkeypatch)


def _search_finds_confirmed_failure(result):
    prob, summ, out = result
    g = summ["gradient"]
    assert g["failures"] >= 1 and g["worst_margin"] == 0.0
    assert 1 <= g["distinct_failures"] <= g["failures"] and "smooth_sig" in summ["surrogate"]
    assert sum(g["by_cause"].values()) == g["failures"]
    assert set(g["by_cause"]) <= set(fj.STATUS_NAMES[1:])
    rows = list(csv.DictReader(open(out / "failures.csv")))
    assert len(rows) == g["failures"] + (summ["random"]["failures"] if summ["random"] else 0)
    for name in ("history.csv", "comparison.svg", "summary.json"):
        assert (out / name).exists()
    # every found point satisfies the assumptions it was searched under
    params = [json.load(open(out / "failures" / s / "summary.json"))["parameters"] for s in summ["saved"]]
    X = np.array([[p[n] for n in prob.layout.names] for p in params])
    assert np.all(check(prob, X) == "")


def _saved_failures_replay(result):
    prob, summ, out = result
    assert summ["saved"] and summ["all_replays_match"]
    for ident in summ["saved"]:
        d = out / "failures" / ident
        s = json.load(open(d / "summary.json"))
        assert s["cause"] != "ok" and s["event"]["cause"] == s["cause"]
        sc, cfg, meta = fj.load(d / "scenario.toml")   # what `ftibvs simulate FILE` does
        assert cfg.smooth_sig == 0.0 and meta["name"] == ident
        res = fj.simulate(sc, cfg)
        assert res.status_name == s["cause"]
        assert float(res.event_time) == pytest.approx(s["time"], abs=1e-9)
        assert (d / "phase_plane.svg").exists() and "kind" in s and "geometry" in s


def _random_baseline_counts_rollouts(result):
    prob, summ, out = result
    ratio = summ["cost_ratio"]
    assert ratio == 2.0
    # each step: starts x (ratio for the smoothed gradient + 1 exact confirmation)
    expected = prob.steps * prob.starts * (ratio + 1.0)
    assert summ["gradient"]["rollouts"] == pytest.approx(expected)
    assert summ["random"]["rollouts"] == math.ceil(expected)
    hist = list(csv.DictReader(open(out / "history.csv")))
    for method in ("gradient", "random"):
        h = [r for r in hist if r["method"] == method]
        c = [float(r["rollouts"]) for r in h]
        assert np.all(np.diff(c) > 0) and c[-1] == pytest.approx(summ[method]["rollouts"])
        w = [float(r["worst_margin"]) for r in h]
        assert np.all(np.diff(w) <= 0)           # running minimum



def _surrogate_only_failures_are_not_counted(result, monkeypatch):
    """The same search with a surrogate that reports every start as failed (and J = -1):
    the failures, causes and margins are the exact law's, the same as the module's run
    (the surrogate's gradients are unchanged, so the iterates are too)."""
    import jax.numpy as jnp
    from falsify import search
    prob, summ, out = result
    real, calls = search._programs, []

    def lying(cfg, *a):
        grad, fwd = real(cfg, *a)
        if cfg.smooth_sig == 0:                       # the exact law: unchanged
            return grad, fwd

        def g(*args):
            calls.append(1)
            gr, (J, st, tev, run) = grad(*args)
            return gr, (J * 0 - 1.0, jnp.ones_like(st), tev, run)
        return g, fwd
    monkeypatch.setattr(search, "_programs", lying)
    tr = search.gradient_search(prob, summ["cost_ratio"], log=lambda *a: None)
    assert calls and len(tr.found) == summ["gradient"]["failures"] < prob.steps * prob.starts
    assert {fj.STATUS_NAMES[f.status] for f in tr.found} == set(summ["gradient"]["by_cause"])
    assert tr.worst[-1] == summ["gradient"]["worst_margin"]
    hist = [float(r["worst_margin"]) for r in csv.DictReader(open(out / "history.csv")) if r["method"] == "gradient"]
    np.testing.assert_allclose(tr.worst, hist, atol=1e-6)


def test_reset_rows_resets_the_moments_of_restarted_starts_only():
    """A restarted start gets fresh optimiser moments; the others and the shared step count
    are kept (``reset_rows`` names no field of the optax state)."""
    import jax.numpy as jnp
    import optax
    from falsify.search import reset_rows
    opt = optax.adam(0.1)
    Z = jnp.ones((3, 2))
    st = opt.init(Z)
    _, st = opt.update(jnp.arange(1.0, 7.0).reshape(3, 2), st, Z)
    new = reset_rows(st, opt.init(Z), [1], Z.shape)
    for old_m, new_m in ((st[0].mu, new[0].mu), (st[0].nu, new[0].nu)):
        assert np.asarray(new_m)[1].tolist() == [0.0, 0.0]
        np.testing.assert_array_equal(np.asarray(new_m)[[0, 2]], np.asarray(old_m)[[0, 2]])
    assert int(new[0].count) == int(st[0].count) == 1
