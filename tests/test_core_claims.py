"""The paper's qualitative claims on the full horizons (slow; CI runs them)."""
import numpy as np
import pytest

import ftibvs_jax as fj

pytestmark = pytest.mark.slow


def test_case1_errors_end_inside_the_steady_state_tube():
    sc, cfg, _ = fj.load("case1")
    res = fj.simulate(sc, cfg)
    assert res.status_name == "ok"
    e = res.record["error"][-1]
    assert abs(e[0]) < float(sc.boundary.beta_inf_m) and abs(e[1]) < float(sc.boundary.beta_inf_n)
    # the estimates approach h and v_l / h (Fig. 6a)
    assert abs(res.record["h_hat"][-1] - 0.3) < 0.03
    assert abs(res.record["vartheta_hat"][-1] - 1 / 0.3) < 0.1


@pytest.mark.parametrize("name", ["case2", "experiment"])
def test_obstacle_scenarios_end_with_no_event_and_positive_clearances(name):
    sc, cfg, _ = fj.load(name)
    res = fj.simulate(sc, cfg)
    assert res.status_name == "ok"
    for k in ("leader", "obstacle", "occlusion", "boundary", "fov"):
        assert float(res.metrics.get(k)) > 0, k
    assert res.record["f"].max() > 0  # an obstacle was active


def test_case2_without_obstacle_terms_collides():
    sc, cfg, _ = fj.load("case2")
    blind = sc.replace(gains=sc.gains.replace(k1=np.asarray(0.0), k2=np.asarray(0.0)))
    res = fj.simulate(blind, cfg, validate=False)  # k1 = k2 = 0 is outside the validated (0, inf)
    assert res.status_name == "collision_obstacle"
    assert 5.0 < float(res.event_time) < 15.0  # the first obstacle, at about 10 s (Fig. 7a)
