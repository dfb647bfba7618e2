"""Tests of falsify.estimate (issue 20, part 3): the CE importance-sampling estimator of a
failure probability and the plain Monte-Carlo helper; and the CEM search (part 2) on the
same real box (``test_cem_search_on_the_real_box``).

(a) Toy problems, no simulator: the proposal's density / weights and the Beta fit against
independent NumPy formulas, the IS stage against a direct NumPy computation, unbiasedness
(the known p in every seed's CI) and fewer samples than plain MC for the same CI width.
(b) One end-to-end check on a real box (case2_rare's first 4 s narrowed to a corner where
about 2 % of samples fail): the CE-IS interval overlaps plain MC's; then the CLI on the
same box (the compiled program is reused: ``search._programs`` is cached per config).
Every test is seeded; nothing depends on the machine's speed.
"""
import json
import math
from pathlib import Path

import numpy as np
import pytest

from falsify import cli as fcli
from falsify import estimate as E
from falsify import load_config

A = math.sqrt(1e-3)          # the toy failure set [1 - A, 1]^2 has probability 1e-3 under p0


def corner(U):
    """Toy score on the unit square: >= 0 iff both coordinates are above 1 - A."""
    return np.min(np.asarray(U) - (1 - A), axis=1)


# ---------------------------------------------------------------- (a) pure parts
def test_special_functions():
    g = 0.5772156649015329
    assert E.digamma(np.array([1.0]))[0] == pytest.approx(-g, abs=1e-10)
    assert E.digamma(np.array([0.5]))[0] == pytest.approx(-g - 2 * math.log(2), abs=1e-10)
    assert E.digamma(np.array([10.0]))[0] == pytest.approx(sum(1 / k for k in range(1, 10)) - g, abs=1e-10)
    assert E.trigamma(np.array([1.0]))[0] == pytest.approx(math.pi ** 2 / 6, abs=1e-9)
    assert E.trigamma(np.array([0.5]))[0] == pytest.approx(math.pi ** 2 / 2, abs=1e-9)


def test_proposal_density_and_weights_match_numpy():
    a, b, alpha = np.array([2.5, 0.7]), np.array([1.3, 4.0]), 0.2
    q = E.Proposal(a, b, alpha)
    rng = np.random.default_rng(3)
    U = rng.random((50, 2))
    beta = np.ones(50)
    for i in range(2):            # Gamma-function form of the Beta density, coordinate by coordinate
        c = math.gamma(a[i] + b[i]) / (math.gamma(a[i]) * math.gamma(b[i]))
        beta *= c * U[:, i] ** (a[i] - 1) * (1 - U[:, i]) ** (b[i] - 1)
    np.testing.assert_allclose(q.density(U), alpha + (1 - alpha) * beta, rtol=1e-12)
    np.testing.assert_allclose(q.weights(U), 1 / (alpha + (1 - alpha) * beta), rtol=1e-12)
    assert np.all(q.weights(U) <= 1 / alpha)                       # the defensive bound
    np.testing.assert_array_equal(E.Proposal(None, None, alpha).weights(U), np.ones(50))   # p0
    # E_q[p0 / q] = 1 and samples follow the mixture (mean of the Beta part known)
    S = q.sample(200_000, 2, rng)
    assert np.mean(q.weights(S)) == pytest.approx(1.0, abs=0.01)
    np.testing.assert_allclose(S.mean(0), alpha * 0.5 + (1 - alpha) * a / (a + b), atol=0.003)


def test_ce_fit_is_the_weighted_beta_mle():
    rng = np.random.default_rng(0)
    U = rng.beta([2.0, 0.6], [5.0, 3.0], size=(100_000, 2))
    a, b = E.ce_fit(U, np.ones(len(U)))
    np.testing.assert_allclose(a, [2.0, 0.6], rtol=0.03)
    np.testing.assert_allclose(b, [5.0, 3.0], rtol=0.03)
    # weights: duplicating a point = doubling its weight
    V = U[:500]
    w = rng.random(500) + 0.5
    k = rng.integers(1, 3, 500)
    a1, b1 = E.ce_fit(V, w * k)
    a2, b2 = E.ce_fit(np.repeat(V, k, 0), np.repeat(w, k))
    np.testing.assert_allclose(a1, a2, rtol=1e-8)
    np.testing.assert_allclose(b1, b2, rtol=1e-8)


def test_is_stage_matches_numpy():
    rng = np.random.default_rng(1)
    s = rng.normal(size=1000) - 1.5
    w = rng.random(1000) * 3
    r = E.is_stage(s, w)
    y = (s >= 0) * w
    p = y.sum() / 1000
    se = math.sqrt(np.sum((y - p) ** 2) / 999 / 1000)
    assert r["p"] == pytest.approx(p, rel=1e-12) and r["se"] == pytest.approx(se, rel=1e-12)
    assert r["ci"] == pytest.approx([p - 1.959963984540054 * se, p + 1.959963984540054 * se], rel=1e-12)


def test_wilson():
    lo, hi = E.wilson(0, 100)
    assert lo == 0 and hi == pytest.approx(1.959963984540054 ** 2 / (100 + 1.959963984540054 ** 2), rel=1e-12)
    lo, hi = E.wilson(30, 100)
    assert 0.21 < lo < 0.22 and 0.39 < hi < 0.40          # the textbook 0.2189 - 0.3958


def test_ce_is_unbiased_on_the_toy_and_cheaper_than_mc():
    p_true = A * A
    res = [E.ce_is(corner, 2, n_level=500, n_final=2000, levels=6, rho=0.1, seed=s, family="beta") for s in range(5)]
    for r in res:
        assert r["ci"][0] <= p_true <= r["ci"][1], r
        assert r["rollouts"] == r["rollouts_adapt"] + 2000 and len(r["levels"]) <= 6
        assert r["levels"][-1]["gamma"] == 0.0 and r["failures"] > 1000   # adapted onto the set
    mean = np.mean([r["p"] for r in res])
    assert abs(mean - p_true) < 3 * math.sqrt(sum(r["se"] ** 2 for r in res)) / len(res)
    # the same CI width by plain MC needs n = p (1 - p) (1.96 / half-width)^2 samples
    half = max((r["ci"][1] - r["ci"][0]) / 2 for r in res)
    n_mc = p_true * (1 - p_true) * (1.959963984540054 / half) ** 2
    assert max(r["rollouts"] for r in res) * 10 < n_mc
    # and plain MC with CE-IS's rollouts gives a wider interval
    m = E.monte_carlo(corner, res[0]["rollouts"], 2, seed=0)
    assert m["rollouts"] == res[0]["rollouts"]
    assert m["ci"][1] - m["ci"][0] > 5 * (res[0]["ci"][1] - res[0]["ci"][0])


def _mc_ratio(res, p):
    """Plain MC's samples for the widest of the intervals of ``res``, over the most rollouts of one."""
    half = max((r["ci"][1] - r["ci"][0]) / 2 for r in res)
    return p * (1 - p) * (E.Z95 / half) ** 2 / max(r["rollouts"] for r in res)


def oblique_sheet(U):
    """Toy: failure iff |u_0 + u_1 - 1.5| <= 1e-3, a thin sheet oblique to the axes, of
    probability exactly 1e-3 (u_0 + u_1 has density 2 - s on [1, 2])."""
    U = np.asarray(U)
    return 1e-3 - np.abs(U[:, 0] + U[:, 1] - 1.5)


def test_the_normal_and_the_mixture_follow_an_oblique_sheet():
    """The Beta product cannot align with a sheet oblique to the axes (case2_edge's failure
    set); the full-covariance normal and the Beta+normal mixture (the default) can, and the
    mixture keeps the Beta's win on the corner set. Five seeds each, 2,000 final samples."""
    run = lambda f, fam: [E.ce_is(f, 2, n_level=500, n_final=2000, levels=6, seed=s, family=fam) for s in range(5)]
    beta = run(oblique_sheet, "beta")
    assert _mc_ratio(beta, 1e-3) < 2 and max(abs(r["p"] - 1e-3) / r["se"] for r in beta) > 3
    for fam in ("gauss", "mix"):
        res = run(oblique_sheet, fam)
        assert all(abs(r["p"] - 1e-3) < 3 * r["se"] and r["levels"][-1]["gamma"] == 0 for r in res), (fam, res)
        assert _mc_ratio(res, 1e-3) > 30, fam
    mix = run(corner, "mix")
    assert all(abs(r["p"] - 1e-3) < 3 * r["se"] for r in mix) and _mc_ratio(mix, 1e-3) > 30
    q = E.GaussProposal(np.array([0.9, 0.5]), np.array([[0.04, 0.01], [0.01, 0.02]]), 0.1)
    U = q.sample(200_000, 2, np.random.default_rng(1))
    w = q.weights(U)
    assert np.all(w[~E.inside(U)] == 0) and np.all(w <= 1 / 0.1)
    assert np.mean(w) == pytest.approx(1.0, abs=0.01)                   # E_q[p0 / q] = P_p0(cube) = 1
    with pytest.raises(ValueError, match="family must be one of"):
        E.ce_is(corner, 2, family="normal")


def test_cli_refuses_an_unknown_proposal(tmp_path, capsys):
    cfg = str(Path(__file__).resolve().parents[1] / "falsify" / "configs" / "case2_edge.toml")
    rc = fcli.main([cfg, "--estimate", "--proposal", "normal", "--out", str(tmp_path / "e")])
    assert rc == 2 and "--proposal must be one of ['beta', 'gauss', 'mix'], got 'normal'" in capsys.readouterr().err
    assert not (tmp_path / "e").exists()


def test_points_outside_the_support_cost_nothing():
    """-inf scores (outside p0's support) are no rollouts and never failures: on a support
    of half the square the estimate is P(fail and in support) = A^2 / 2."""
    def score(U):
        s = corner(U)
        return np.where(U[:, 0] < 1 - A / 2, s, -np.inf)
    r = E.ce_is(score, 2, n_level=500, n_final=2000, levels=6, seed=0)
    assert r["rollouts"] < 500 * len(r["levels"]) + 2000
    assert r["ci"][0] <= A * A / 2 <= r["ci"][1]
    c = E._conditional(r, 0.5, 0.0)
    assert c["p"] == pytest.approx(2 * r["p"]) and c["p_joint"] == r["p"]


def test_argument_errors():
    with pytest.raises(ValueError, match="rho"):
        E.ce_is(corner, 2, rho=1.5)
    with pytest.raises(ValueError, match="defensive"):
        E.ce_is(corner, 2, defensive=0.0)


# ---------------------------------------------------------------- (b) a real box
def corner_box():
    """case2_rare's first 4 s narrowed to the fast-turn corner: about 2 % fail (measured:
    44 of 2,048 uniform samples, Wilson 95 % 1.6-2.9 %)."""
    return {"name": "rare_corner", "base": "case2", "seed": 0, "sim": {"duration": 4.0},
            "bounds": {"leader.v[0]": [0.8, 1.2], "leader.omega[0]": [0.19, 0.215], "robots.h": [0.25, 0.35]},
            "assumptions": {"clearance": 0.0, "path_step": 0.05}}


TOML = """name = "rare_corner"
base = "case2"
seed = 0
[sim]
duration = 4.0
[bounds]
"leader.v[0]" = { low = 0.8, high = 1.2 }
"leader.omega[0]" = { low = 0.19, high = 0.215 }
"robots.h" = { low = 0.25, high = 0.35 }
[assumptions]
clearance = 0.0
path_step = 0.05
"""


def test_end_to_end_ce_is_overlaps_mc(tmp_path):
    prob = load_config(corner_box())
    m = E.mc_estimate(prob, 2048)
    r = E.estimate(prob, n_final=1024, n_level=512, levels=4, rho=0.1)
    assert 0.005 < m["p"] < 0.06 and m["rollouts"] == 2048
    assert r["ci"][0] <= m["ci"][1] and m["ci"][0] <= r["ci"][1], (r["ci"], m["ci"])
    assert r["rollouts"] <= 512 * 4 + 1024 and r["failures"] > 0
    assert r["valid_fraction"] == pytest.approx(1.0, abs=0.02)
    g = E.with_gains(prob, {"K1": 2.0, "gamma1": 0.5}).base.gains           # given gains, no rollout
    np.testing.assert_array_equal(g.K1, np.full(np.shape(prob.base.gains.K1), 2.0))
    assert float(g.gamma1) == 0.5 and np.array_equal(g.K2, prob.base.gains.K2)
    with pytest.raises(ValueError, match="unknown gain"):
        E.with_gains(prob, {"K9": 1.0})
    # the CLI on the same box (same compiled program): estimate.json and one line
    cfg = tmp_path / "rare_corner.toml"
    cfg.write_text(TOML)
    out = tmp_path / "est"
    assert fcli.main([str(cfg), "--estimate", "--out", str(out), "--n-final", "256", "--n-level", "256",
                      "--levels", "2", "--mc", "256"]) == 0
    rec = json.loads((out / "estimate.json").read_text())
    assert rec["ce_is"]["rollouts"] <= 3 * 256 and rec["mc"]["rollouts"] == 256
    assert json.loads((out / "run.json").read_text())["kind"] == "falsify-estimate"
    assert fcli.main([str(cfg), "--estimate", "--out", str(tmp_path / "e2"), "--gain", "nope=1"]) == 2


def test_cem_search_on_the_real_box(tmp_path):
    """``[search] method = "cem"`` through ``ftibvs-falsify``'s run on the same box (the same
    compiled exact program, batch 256; one batch, the CE adaptation is tested on the toy of
    test_search.py): exact failures, one rollout per valid sample, the records agree."""
    d = corner_box()
    d.update(search={"method": "cem", "cem_batch": 256, "budget": 256},
             baseline={"enabled": False}, output={"figures": False, "max_saved": 0})
    summ = fcli.run(load_config(d), tmp_path / "cem", log=lambda *a: None)
    c = summ["cem"]
    assert summ["method"] == "cem" and summ["random"] is None and summ["cost_ratio"] == 0.0
    assert c["rollouts"] == 256 and c["failures"] >= 1 and 1 <= c["distinct_failures"] <= c["failures"]
    assert set(c["by_cause"]) <= {"boundary", "fov"} and sum(c["by_cause"].values()) == c["failures"]
    rows = (tmp_path / "cem" / "history.csv").read_text().splitlines()[1:]
    assert len(rows) == 1 and rows[0].split(",")[:4] == ["cem", "0", "256.0", str(c["failures"])]


def test_few_failures_are_flagged():
    """No failure set reached (levels = 0: the final stage is plain MC of a 1e-3 set with
    200 samples): p = 0 and a warning, not a silent [0, 0] interval."""
    r = E.ce_is(corner, 2, n_final=200, levels=0, seed=0)
    assert r["failures"] < E.MIN_FAILURES and "unreliable" in r["warning"]
    assert r["rollouts"] == 200 and r["levels"] == []
    ok = E.ce_is(corner, 2, n_level=500, n_final=2000, seed=0)
    assert ok["warning"] is None
