"""Tests of falsify.methods (issue 20, part 2): the searches descent, mala and cem on a toy
with a planted failure (no simulator: ``methods.Rollouts`` is replaced by a counting toy,
the box's assumption checks by a NumPy rule with a planted invalid strip), their rollout
accounting, and the validation of the new [search] keys (ValueError naming the field).
The real rollouts of cem are tested in test_rare.py (its compiled program is reused).
"""
import dataclasses

import numpy as np
import pytest

from falsify import load_config
from falsify import methods as M
from falsify import search as S

RATIO = 3.0


def box(**search):
    return {"name": "toy", "base": "case2", "seed": 0, "sim": {"duration": 1.0},
            "bounds": {"leader.omega[0]": [0.0, 0.1], "robots.h": [0.25, 0.35]},
            "search": {"starts": 8, "steps": 4, "lr": 0.5, **search}}


@pytest.fixture(scope="module")
def prob():
    return load_config(box())


class Toy:
    """J(u) = 10 (1.8 - u0 - u1), u = sigmoid(z): a slope whose end, u0 + u1 > 1.8 (2 % of
    the box), is the planted failure set (exact status 2 at t = 1 s). Counts the rows."""

    def __init__(self):
        self.train_rows = self.exact_rows = 0

    @staticmethod
    def J(Z):
        U = 1 / (1 + np.exp(-Z))
        return 10 * (1.8 - U[:, 0] - U[:, 1]), -10 * U * (1 - U)

    def train(self, period, step, Z):
        self.train_rows += len(Z)
        return self.J(Z)

    def exact(self, period, Z):
        self.exact_rows += len(Z)
        J, _ = self.J(Z)
        st = np.where(J < 0, 2, 0)
        return st, np.where(st != 0, 1.0, np.nan), np.where(st != 0, 0.0, J / 10)


def fake_check(prob, X):
    """Assumptions 'violated' on the strip u0 < 0.05 (planted): never simulated, never counted."""
    U = (np.atleast_2d(X) - prob.low) / (prob.high - prob.low)
    return np.where(U[:, 0] < 0.05, "planted_invalid", "").astype(object)


def fake_sample(prob, n, rng):
    U = rng.uniform(0.05, 1.0, (n, prob.layout.dim))
    U[:, 0] = rng.uniform(0.05, 0.6, n)        # starts away from the failure set
    return prob.low + (prob.high - prob.low) * U


@pytest.fixture
def toy(monkeypatch):
    for mod in (M, S):
        monkeypatch.setattr(mod, "check", fake_check)
    monkeypatch.setattr(M, "sample_valid", fake_sample)
    return Toy()


def confirmed(tr, prob):
    U = (np.array([f.x for f in tr.found]) - prob.low) / (prob.high - prob.low)
    return np.all(U.sum(axis=1) > 1.8) and np.all(U[:, 0] >= 0.05)


@pytest.mark.parametrize("method", ["descent", "mala"])
def test_gradient_methods_find_the_planted_failure_and_count_rollouts(prob, toy, method):
    fn = M.descent_search if method == "descent" else M.mala_search
    tr = fn(prob, RATIO, 200.0, log=lambda *a: None, rollouts=toy)
    assert tr.found and confirmed(tr, prob) and {f.source for f in tr.found} == {method}
    assert all(f.status == 2 and f.event_time == 1.0 for f in tr.found)
    c = np.asarray(tr.rollouts)
    assert np.all(np.diff(c) >= 0) and c[-1] >= 200.0 and c[-2] < 200.0     # stops at the budget
    if method == "descent":        # every row is simulated: a gradient (RATIO) and a confirmation (1)
        assert c[-1] == pytest.approx(RATIO * toy.train_rows + toy.exact_rows)
    else:                          # invalid proposals (the planted strip) are stood in for, not counted
        assert c[-1] <= (RATIO + 1) * toy.exact_rows
        assert np.isclose(c[-1] % (RATIO + 1), 0) and tr.failures[-1] == len(tr.found)
    assert max(f.rollouts for f in tr.found) <= c[-1]


def test_mala_rejects_invalid_proposals_unsimulated(prob, toy, monkeypatch):
    """Every proposal after the (valid) start invalid: nothing more is simulated or counted,
    and the chains give up after MAX_IDLE steps instead of looping for ever."""
    calls = []
    monkeypatch.setattr(M, "check", lambda prob, X: (calls.append(1), np.full(len(X), "x", object))[1])
    tr = M.mala_search(prob, RATIO, 1e9, log=lambda *a: None, rollouts=toy)
    assert len(calls) == M.MAX_IDLE and toy.exact_rows == toy.train_rows == prob.starts
    assert tr.rollouts[-1] == (RATIO + 1) * prob.starts and not tr.found


def test_cem_finds_the_planted_failure_and_counts_rollouts(prob, toy):
    p = dataclasses.replace(prob, cem_batch=50)
    tr = M.cem_search(p, 400.0, log=lambda *a: None, rollouts=toy)
    assert tr.found and confirmed(tr, p)
    c = np.asarray(tr.rollouts)
    assert c[-1] >= 400.0 and c[-2] < 400.0
    # the uniform first batch hits the planted strip about 5 % of the time: those are not counted
    assert c[-1] < toy.exact_rows and c[0] < 50
    assert tr.failures[-1] > len(c)     # it concentrates: more than one failure per batch on average


def test_run_method_dispatch_and_budget(prob):
    assert M.default_budget(prob, 2.0) == prob.starts * prob.steps * 3.0
    assert M.default_budget(dataclasses.replace(prob, budget=123.0), 2.0) == 123.0
    with pytest.raises(ValueError, match="search.method must be one of"):
        M.run_method(prob, "hmc", 2.0)


@pytest.mark.parametrize("over, msg", [
    ({"method": "hmc"}, "search.method must be one of ['gradient', 'descent', 'mala', 'cem', 'random'], got 'hmc'"),
    ({"method": 3}, "search.method must be one of"),
    ({"budget": -1}, "search.budget must be a finite number >= 0.0 and <= 1000000000.0 rollouts"),
    ({"tempering": 0.0}, "search.tempering must be a finite number > 0.0"),
    ({"step_size": "big"}, "search.step_size must be a finite number > 0.0"),
    ({"cem_rho": 1.0}, "search.cem_rho must be a finite number > 0.0 and < 1.0"),
    ({"cem_batch": 1}, "search.cem_batch must be an integer >= 2 and <= 1048576 samples"),
    ({"patience": 0}, "search.patience must be an integer >= 1 and <= 1000000 steps"),
    ({"cem_defensive": 0.0}, "search.cem_defensive must be a finite number > 0.0 and <= 1.0"),
    ({"restart_jitter": -0.1}, "search.restart_jitter must be a finite number >= 0.0"),
])
def test_search_keys_are_validated(over, msg):
    with pytest.raises(ValueError) as e:
        load_config(box(**over))
    assert msg in str(e.value)


def test_shipped_edge_box_loads():
    p = load_config("case2_edge")
    assert p.method == "cem" and p.budget == 1000 and p.layout.names == ("robots.follower0[2]", "robots.follower0[1]", "leader.omega[0]")


def test_gallery_clusters_by_cause_and_place_and_writes_scenarios(prob, tmp_path):
    import json

    import ftibvs_jax as fj
    from falsify import gallery as G
    lo, hi = prob.low, prob.high
    at = lambda u0, u1: lo + (hi - lo) * np.array([u0, u1])
    pts = [(2, at(0.90, 0.90)), (2, at(0.93, 0.91)), (2, at(0.96, 0.92)),      # mode A: a chain of 3
           (2, at(0.10, 0.95)), (2, at(0.12, 0.97)),                           # mode B, far from A
           (3, at(0.93, 0.91))]                                                # another cause at A's place
    found = [S.Found(x, prob.periods[0], st, 1.0 + 0.1 * i, "toy", i) for i, (st, x) in enumerate(pts)]
    cl = G.clusters(found, lo, hi, radius=0.05)
    assert [(c["cause"], sorted(c["members"])) for c in cl] == [("fov", [0, 1, 2]), ("fov", [3, 4]),
                                                              ("boundary", [5])]
    assert cl[0]["representative"] == 1                 # the medoid of the chain
    rows = G.write_gallery(prob, found, tmp_path, radius=0.05, replay=False, log=lambda *a: None)
    assert [r["size"] for r in rows] == [3, 2, 1] and rows[0]["time"] == 1.1
    assert rows[0]["time_min"] == 1.0 and rows[0]["time_max"] == 1.2
    assert len((tmp_path / "gallery.csv").read_text().splitlines()) == 4
    assert json.loads((tmp_path / "gallery.json").read_text())["modes"][2]["cause"] == "boundary"
    sc, cfg, meta = fj.load(tmp_path / rows[0]["scenario"])      # replayable: the representative's scene
    assert float(sc.leader.omega[0]) == pytest.approx(found[1].x[0]) and float(sc.robots.h) == pytest.approx(found[1].x[1])
    assert "fov at t = 1.100 s" in meta["description"] and cfg.duration == prob.cfg.duration


def test_output_gallery_keys_are_validated():
    with pytest.raises(ValueError, match="output.gallery must be true or false"):
        load_config({**box(), "output": {"gallery": "yes"}})
    with pytest.raises(ValueError, match=r"output.gallery_radius must be a finite number > 0.0 and <= 1.0"):
        load_config({**box(), "output": {"gallery_radius": 2.0}})
