"""The time-local margins (issue 20, item 1): ``SimConfig.margin_windows`` carries the
minima of the five margins over W equal time windows (``Running.windows``), opt-in; the
falsification objective ``"windows"`` (``search.smooth_margin``) is their soft mean.

(a) One compiled Case II rollout (3 s, record kept) against an independent NumPy
computation of the five margins from its record (pixel, error, beta, poses, obstacles),
grouped into the windows in NumPy. (b) Pure: the config errors, the default carries no
windows (traced, not compiled), the objective against its NumPy formula, and the switch
from ``[search] objective`` to the search rollouts' config.
"""
import math
from types import SimpleNamespace

import jax
import numpy as np
import pytest

import ftibvs_jax as fj
from ftibvs_jax import metrics
from falsify import load_config
from falsify.methods import train_config
from falsify.search import search_config, smooth_margin

W = 4


def numpy_margins(rec, sc):
    """[K, 5] the margins of every recorded instant (MARGIN_NAMES order), from the record alone."""
    bd, rb, ob = sc.boundary, sc.robots, sc.obstacles
    g = lambda x: np.asarray(x, np.float64)
    e, b, px = g(rec["error"]), g(rec["beta"]), g(rec["pixel"])
    mb = np.minimum(np.minimum(e[:, 0] - b[:, 0], b[:, 1] - e[:, 0]), np.minimum(e[:, 1] - b[:, 2], b[:, 3] - e[:, 1]))
    mf = np.minimum(np.minimum(px[:, 0] - g(bd.m_min), g(bd.m_max) - px[:, 0]),
                    np.minimum(px[:, 1] - g(bd.n_min), g(bd.n_max) - px[:, 1]))
    L, F = g(rec["leader"])[:, :2], g(rec["follower"])[:, :2]
    ml = np.hypot(*(L - F).T) - g(rb.r_l) - g(rb.r_f)
    c, r = g(ob.centers), g(ob.radii)
    rjf = np.linalg.norm(c[None] - F[:, None], axis=-1) - r                   # [K, N]
    mo = rjf.min(axis=1) - g(rb.r_f)
    u = F - L                                                                  # Line 0, leader -> follower
    w = c[None] - L[:, None]
    lam = np.einsum("kni,ki->kn", w, u) / np.sum(u * u, axis=1)[:, None]
    d = np.abs(u[:, None, 0] * w[..., 1] - u[:, None, 1] * w[..., 0]) / np.linalg.norm(u, axis=1)[:, None] - r
    mocc = np.where((lam > 0) & (lam < 1), d, np.inf).min(axis=1)
    return np.stack([mb, mf, ml, mo, mocc], axis=1)


def test_window_minima_match_numpy_from_the_record():
    sc, cfg, _ = fj.load("case2")
    sc = sc.replace(leader=sc.leader.replace(omega=np.asarray(sc.leader.omega).copy()))
    cfg = cfg.replace(duration=3.0, record_every=1, margin_windows=W)
    st, run, rec = jax.jit(lambda s: fj.rollout(s, cfg))(sc)
    assert int(st.status) == 0
    K = cfg.n_control
    m = numpy_margins(jax.device_get(rec), sc)[:K]
    k = np.arange(K)
    want = np.stack([m[k * W // K == i].min(axis=0) for i in range(W)])        # [W, 5]
    got = np.asarray(run.windows)
    assert got.shape == (W, 5)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
    # the windows hold different minima (the test can fail) and their minimum is the run's
    assert np.ptp(got[:, 1]) > 1.0
    np.testing.assert_allclose(got.min(axis=0), np.asarray(run.mins), rtol=1e-12)
    x = np.asarray(metrics.window_margins(run))
    want_x = np.minimum(np.where(np.isfinite(want), want / np.asarray(metrics.MARGIN_SCALES), metrics.PENALTY_CAP),
                        metrics.PENALTY_CAP)
    np.testing.assert_allclose(x, want_x, rtol=1e-9)


def test_default_carries_no_windows_and_bad_counts_are_refused():
    sc, cfg, _ = fj.load("case2")
    cfg = cfg.replace(duration=0.5, record_every=0)
    _, run, _ = jax.eval_shape(lambda s: fj.rollout(s, cfg), sc)         # traced, not compiled
    assert run.windows is None and cfg.margin_windows == 0
    with pytest.raises(ValueError, match="the run carries no window margins"):
        metrics.window_margins(SimpleNamespace(windows=None))
    for bad, msg in ((-1, r"sim.margin_windows must be an integer >= 0"), (2.0, "sim.margin_windows"),
                     (True, "sim.margin_windows"), (51, r"sim.margin_windows = 51 exceeds .* K = 50")):
        with pytest.raises(ValueError, match=msg):
            cfg.replace(margin_windows=bad)


def _box(**search):
    return {"name": "w", "base": "case2", "seed": 0, "sim": {"duration": 2.0},
            "bounds": {"leader.omega[0]": [0.0, 0.5]}, "search": {"starts": 2, "steps": 2, **search},
            "surrogate": {"smooth_sig": 0.01}, "baseline": {"ratio": 2.0}, "output": {"figures": False}}


def test_search_objective_windows_switches_the_search_rollouts_on():
    p = load_config(_box(objective="windows", windows=5, window_temperature=0.5))
    assert (p.windows, p.window_temperature) == (5, 0.5)
    assert search_config(p, p.periods[0]).margin_windows == 5
    assert train_config(p, p.periods[0]).margin_windows == 5
    assert p.config_for(p.periods[0]).margin_windows == 0          # the exact law's confirmations: default
    h = load_config(_box())
    assert search_config(h, h.periods[0]).margin_windows == 0 and train_config(h, h.periods[0]).margin_windows == 0
    for bad, msg in (({"windows": 0}, "search.windows"), ({"windows": 201}, "search.windows"),
                     ({"windows": 2.5}, "search.windows"), ({"window_temperature": 0.0}, "search.window_temperature"),
                     ({"objective": "window"}, "search.objective")):
        with pytest.raises(ValueError, match=msg):
            load_config(_box(**{"objective": "windows", **bad}))


def test_windows_objective_is_the_soft_mean_of_the_window_softmins():
    rng = np.random.default_rng(0)
    raw = rng.uniform(5, 40, (6, 5)) * np.asarray(metrics.MARGIN_SCALES) / 10     # [W, 5] raw window minima
    run = SimpleNamespace(windows=raw, mins=raw.min(axis=0))
    tau, tw = 0.1, 0.7
    x = raw / np.asarray(metrics.MARGIN_SCALES)
    m = -tau * np.log(np.sum(np.exp(-x / tau), axis=1))
    want = -tw * np.log(np.mean(np.exp(-m / tw)))
    J = float(smooth_margin(run, 0.01, tau, "windows", tw))
    assert J == pytest.approx(want, rel=1e-10)
    assert m.min() <= J <= m.mean()
    # a near-miss in a window that does not hold the global minimum lowers J ("hard" does not see it)
    i_min = int(np.argmin(m))
    j = (i_min + 1) % len(m)
    raw2 = raw.copy()
    raw2[j] = raw.min(axis=0) * 1.0001          # window j: every margin just above its global minimum
    run2 = SimpleNamespace(windows=raw2, mins=raw2.min(axis=0))
    assert float(smooth_margin(run2, 0.01, tau, "windows", tw)) < J - 1e-3
    assert float(smooth_margin(run2, 0.01, tau, "hard")) == pytest.approx(float(smooth_margin(run, 0.01, tau, "hard")))
    assert math.isfinite(float(smooth_margin(SimpleNamespace(windows=np.full((3, 5), np.inf), mins=None),
                                             0.01, tau, "windows", tw)))
