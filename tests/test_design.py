"""Boundary design (ftibvs_jax.design, `ftibvs design`): the paper's two parameter sets
come out of eq. (31) run backwards, Assumption 3 agrees with the simulator's own checks,
bad input is refused by name, and a new camera's design simulates without an event."""
import math
import tomllib

import numpy as np
import pytest

import ftibvs_jax as fj
from ftibvs_jax import cli
from ftibvs_jax.design import design_boundary
from ftibvs_jax.scenarios import scenario_path

CAM = dict(a_m=376.1587, a_n=376.1587, m0=320.0, n0=240.0, width=640, height=480)
SEC4 = dict(CAM, r_l=0.8, r_f=0.8, h=0.3, m_d=480, n_d=200, beta_inf_m=15, beta_inf_n=3, epsilon=2)
SEC5 = dict(CAM, r_l=0.3, r_f=0.4, h=0.205, m_d=160, n_d=160, beta_inf_m=15, beta_inf_n=10, epsilon=3,
            m_min=20, m_max=460, delta11=0.5, delta12=1.0, delta21=2.0, delta22=1.0, delta_d=1.0)


def shipped_boundary(name):
    with open(scenario_path(name), "rb") as fh:
        return tomllib.load(fh)["boundary"]


@pytest.mark.parametrize("name", ["case1", "case2"])
def test_sec4_effective_box_reproduces_the_shipped_table(name):
    des = design_boundary(**SEC4, n_min=175)
    assert des.table == shipped_boundary(name)
    # the eight bounds printed in Sec. IV
    assert des.lower == (478, 448, 23, 17) and des.upper == (128, 158, 32, 38)
    assert des.table["beta0"] == [-480, 160, -25, 40]
    assert not des.notes


def test_sec4_collision_bound_is_the_printed_n_bound():
    des = design_boundary(**SEC4)
    # Sec. IV prints "169.4702 <= n <= 480": the lower bound is the collision bound ...
    assert round(des.n_collision, 4) == 169.4702 and des.table["n_min"] == des.n_collision
    # ... but the top is n0 = 240 (the feature never has n > n0 for h > 0), not 480,
    assert des.table["n_max"] == 240 and des.n_image_max == 480
    # and with 169.47 the (31) n-bounds differ from the printed 23 / 17: they need 175.
    assert des.lower[2] == pytest.approx(200 - 169.4702 - 2, abs=1e-4) and des.lower[2] != 23


def test_sec5_reproduces_the_experiment_below_its_collision_bound():
    with pytest.raises(ValueError, match=r"n_min = 120 px is below the collision bound .* = 129\.8392"):
        design_boundary(**SEC5, n_min=120)
    des = design_boundary(**SEC5, n_min=120, allow_below_collision=True)
    assert des.table == shipped_boundary("experiment")
    assert des.lower == (137, 107, 37, 17) and des.upper == (267, 297, 57, 77)
    assert round(des.n_collision, 2) == 129.84
    assert any("below the collision bound" in n for n in des.notes)
    # the text's other value, n_ = 115, does not give the printed 37
    assert design_boundary(**SEC5, n_min=115, allow_below_collision=True).lower[2] == 42


def test_intervals_are_31_widened_by_epsilon_and_beta0_sits_on_their_ends():
    des = design_boundary(**SEC4, n_min=175)
    lo, hi = zip(*des.intervals)
    assert lo == (-480, -450, -25, -19) and hi == (130, 160, 34, 40)
    b = des.table["beta0"]
    assert (b[0], b[1], b[2], b[3]) == (lo[0], hi[1], lo[2], hi[3])


def test_desired_pixel_maps_to_the_relative_position():
    des = design_boundary(**SEC4, n_min=175)
    x, y = des.desired_relative
    assert x == pytest.approx(376.1587 * 0.3 / 40) and y == pytest.approx((320 - 480) * x / 376.1587)
    assert des.x_pf_range == (pytest.approx(376.1587 * 0.3 / 65), math.inf)


POSES = [[-3.0, 0.0, 0.0], [-3.0, 0.0, 1.2], [3.0, 0.0, 0.0], [-1.5, 0.0, 0.0], [-1.0, 0.0, 0.0],
         [-3.0, 1.0, 0.0], [-6.0, -2.0, 0.3], [-2.0, 0.5, -0.2], [-2.5, 0.0, 0.6]]


def test_assumption3_agrees_with_the_simulator_checks():
    sc, cfg, _ = fj.load("case2")
    bd = shipped_boundary("case2")
    obst = (np.asarray(sc.obstacles.centers), np.asarray(sc.obstacles.radii))
    # an obstacle on Line 0 between the robots (occlusion) and one around the follower
    cases = [(p, obst) for p in POSES] + [
        ([-3.0, 0.0, 0.0], (np.array([[-1.5, 0.0]]), np.array([0.3]))),
        ([-3.0, 0.0, 0.0], (np.array([[-3.5, 0.5]]), np.array([0.5])))]
    scs, verdicts = [], []
    for pose, (C, R) in cases:
        des = design_boundary(**SEC4, n_min=175, leader0=[0, 0, 0], follower0=pose, obstacles=(C, R))
        assert des.table == bd
        verdicts.append(des.ok)
        one = sc.replace(robots=sc.robots.replace(follower0=np.asarray(pose)),
                         obstacles=sc.obstacles.replace(centers=np.asarray(C), radii=np.asarray(R)))
        scs.append(one)
    by_n = {}
    for i, s in enumerate(scs):
        by_n.setdefault(s.n_obstacles, []).append(i)
    why = {}
    for idx in by_n.values():
        for i, w in zip(idx, fj.check_batch(fj.stack([scs[i] for i in idx]), cfg)):
            why[i] = w
    assert [why[i] == "" for i in range(len(cases))] == verdicts
    assert verdicts.count(True) >= 3 and verdicts.count(False) >= 5


def test_assumption3_failures_say_what_to_move():
    des = design_boundary(**SEC4, n_min=175, leader0=[0, 0, 0], follower0=[-1.0, 0.0, 0.0])
    text = "\n".join(des.assumption3["failures"])
    assert not des.ok and "x_pf = 1 m must lie in [1.736, inf] m" in text and "robots collide" in text
    des = design_boundary(**SEC4, n_min=175, leader0=[0, 0, 0], follower0=[3.0, 0.0, 0.0])
    assert "behind the camera" in des.assumption3["failures"][0]


@pytest.mark.parametrize("changes,match", [
    ({"m_d": 700}, r"m_d must lie strictly inside the box \(m_min, m_max\) = \(0, 640\)"),
    ({"n_d": 250}, r"n_d must lie strictly inside the box"),
    ({"beta_inf_n": 30}, r"beta_inf_n = 30 px is too wide .* = 23 px"),
    ({"beta0": [-600, 160, -25, 40]}, r"beta0\[0\] \(beta_mL\) = -600 must lie in its admissible interval of \(31\) \[-480, 130\]"),
    ({"beta0": [-480, 160, 5, 40]}, r"beta_nL\(0\) < 0 < beta_nH\(0\)"),
    ({"h": 0}, r"h must be a finite number > 0"),
    ({"n_max": 500}, r"n_min, n_max must satisfy"),
    ({"r_l": 1e30, "n_min": None}, r"collision bound .* leaves no row below n_max .* r_l \+ r_f = 1e\+30 m are too large"),
    ({"m0": 700}, r"m0 must lie inside the image"),
    ({"delta3": 1.0}, r"unknown argument"),
    ({"follower0": [0, 0]}, r"give both leader0 and follower0"),
])
def test_bad_input_names_the_field(changes, match):
    kw = dict(SEC4, n_min=175) | changes
    with pytest.raises(ValueError, match=match):
        design_boundary(**kw)


def test_cli_writes_the_table(tmp_path, capsys):
    out = tmp_path / "b.toml"
    assert cli.main(["design", "--from", "case1", "--n-min", "175", "--out", str(out)]) == 0
    assert tomllib.loads(out.read_text())["boundary"] == shipped_boundary("case1")
    assert "Assumption 3: holds" in capsys.readouterr().out
    # explicit flags instead of a file, the experiment's set
    assert cli.main(["design", "--width", "640", "--height", "480", "--focal", "376.1587", "--r-l", "0.3",
                     "--r-f", "0.4", "--h", "0.205", "--desired", "160", "160", "--beta-inf", "15", "10",
                     "--epsilon", "3", "--m-min", "20", "--m-max", "460", "--n-min", "120",
                     "--allow-below-collision", "--out", str(out)]) == 0
    got = tomllib.loads(out.read_text())["boundary"]
    want = shipped_boundary("experiment")
    assert {k: got[k] for k in got if not k.startswith("delta")} == {k: want[k] for k in want if not k.startswith("delta")}


def test_cli_exit_codes(capsys):
    # Assumption 3 fails -> 1, with the reason printed
    assert cli.main(["design", "--from", "case1", "--follower0", "3", "0", "0"]) == 1
    assert "behind the camera" in capsys.readouterr().out
    # no valid design -> 2 (the CLI's error line), naming the flag
    assert cli.main(["design", "--from", "case1", "--desired", "700", "200"]) == 2
    assert "m_d must lie strictly inside" in capsys.readouterr().err
    assert cli.main(["design", "--width", "640"]) == 2
    assert "--focal or --a-m" in capsys.readouterr().err


def test_new_camera_design_simulates_without_an_event(tmp_path):
    """A 1280x720 camera with focal 900 px, Case I's robots and gains: the designed
    scenario passes validation and runs 3 s (float64) without an event."""
    out = tmp_path / "cam1280.toml"
    assert cli.main(["design", "--width", "1280", "--height", "720", "--focal", "900", "--r-l", "0.8",
                     "--r-f", "0.8", "--h", "0.3", "--desired", "1023", "264", "--beta-inf", "36", "7",
                     "--epsilon", "5", "--leader0", "0", "0", "0", "--follower0", "-3", "0", "0",
                     "--base", "case1", "--out", str(out)]) == 0
    sc, cfg, meta = fj.load(out)
    assert meta["name"] == "cam1280" and float(sc.camera.a_m) == 900.0 and float(sc.camera_model.n0) == 360.0
    assert float(sc.boundary.n_min) == pytest.approx(360 - 900 * 0.3 / 1.6)
    res = fj.simulate(sc, cfg.replace(duration=3.0, record_every=0))
    assert res.status_name == "ok" and int(res.metrics.n_ok) == 300


def test_desired_pixel_from_a_relative_position(capsys):
    from ftibvs_jax.design import desired_pixel
    x = 376.1587 * 0.3 / 40                              # Sec. IV: n_d = 200
    m, n = desired_pixel(x, (320 - 480) * x / 376.1587, a_m=376.1587, a_n=376.1587, m0=320, n0=240, h=0.3)
    assert (m, n) == (pytest.approx(480), pytest.approx(200))
    with pytest.raises(ValueError, match=r"x_pf must be a finite number > 0"):
        desired_pixel(0.0, 0.0, a_m=1, a_n=1, m0=0, n0=0, h=0.3)
    # the CLI flag gives the same table as the pixel
    assert cli.main(["design", "--from", "case1", "--n-min", "175", "--desired-at", str(x),
                     str((320 - 480) * x / 376.1587)]) == 0
    txt = capsys.readouterr().out
    got = tomllib.loads(txt[txt.index("[boundary]"):])["boundary"]
    assert got["m_d"] == pytest.approx(480) and got["n_d"] == pytest.approx(200)
    assert got["beta0"] == pytest.approx([-480, 160, -25, 40])


def test_cli_checks_assumption3_at_the_base_scenarios_start(tmp_path, capsys):
    out = tmp_path / "s.toml"
    # no poses given: the base's poses and obstacles are checked (and hold for Case II)
    assert cli.main(["design", "--from", "case1", "--n-min", "175", "--base", "case2", "--out", str(out)]) == 0
    assert "t = 0: pixel (320.0000, 202.3841)" in capsys.readouterr().out
    sc, _, _ = fj.load(out)
    assert sc.n_obstacles == 4
    # a follower inside one of the base's obstacles is reported, and nothing is written
    out2 = tmp_path / "bad.toml"
    assert cli.main(["design", "--from", "case1", "--n-min", "175", "--base", "case2",
                     "--follower0", "5.3084", "4.0", "0", "--out", str(out2)]) == 1
    assert "inside obstacle 0" in capsys.readouterr().out and not out2.exists()


def test_a_from_scenario_missing_fields_names_them(tmp_path, capsys):
    """--from a scenario whose [boundary] lost its numbers: the error names the file's missing
    fields and the flags that give them (it used to ask for '--from SCENARIO', already given)."""
    p = tmp_path / "no_boundary.toml"
    p.write_text('name = "x"\n[camera]\na_m = 600.0\na_n = 600.0\nm0 = 320.0\nn0 = 240.0\n'
                 '[robots]\nr_l = 0.3\nr_f = 0.4\nh = 0.2\n[boundary]\n')
    assert cli.main(["design", "--from", str(p)]) == 2
    err = capsys.readouterr().err
    assert f"--from {p} lacks boundary.beta_inf_m" in err and "give --beta-inf" in err and "(or --from" not in err
