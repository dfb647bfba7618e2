"""The obstacle terms of ``ftibvs design`` (issue 23): delta_*, kappa_p, k1, k2 and line0
proposed for a camera, a follower and a leader speed, one explained line per parameter;
Case II's inputs give Case II's values back; user scenarios get line0 = "segment"; the
tutorial's slalom among three poles is designed from examples/slalom.toml."""
import tomllib
from pathlib import Path

import pytest

from ftibvs_jax import cli
from ftibvs_jax.design import CASE2_INPUTS, CASE2_OBSTACLE_TERMS, design_obstacles
from ftibvs_jax.scenarios import scenario_path

ROOT = Path(__file__).resolve().parents[1]
SLALOM = ["design", "--width", "1280", "--height", "720", "--focal", "900", "--r-l", "0.8", "--r-f", "0.8",
          "--h", "0.3", "--desired-at", "2.8", "0", "--beta-inf", "36", "7", "--epsilon", "5",
          "--leader0", "0", "0", "0", "--follower0", "-2.8", "0", "0", "--base", str(ROOT / "examples/slalom.toml")]


def _load(name):
    with open(scenario_path(name), "rb") as fh:
        return tomllib.load(fh)


def test_case2_inputs_give_case2_values():
    prop = design_obstacles(**CASE2_INPUTS)
    doc = _load("case2")
    shipped = {k: doc["boundary"][k] for k in prop.boundary} | {k: doc["gains"][k] for k in prop.gains}
    assert shipped == CASE2_OBSTACLE_TERMS
    assert {k: v for k, v in prop.values.items() if k != "line0"} == shipped
    # the one that differs on purpose: the paper's scenarios keep the paper's law
    assert prop.values["line0"] == "segment" and doc["sim"]["line0"] == "line"


def test_each_parameter_has_one_line_with_value_rule_and_inputs():
    prop = design_obstacles(a_m=900, a_n=900, m0=640, n0=360, m_d=640, n_d=264, h=0.3, r_f=0.4, speed=2.0)
    assert len(prop.reasons) == len(prop.values) == 9
    for line, (k, v) in zip(prop.reasons, prop.values.items()):
        assert line.startswith(f"{k} = ")
    text = prop.report()
    assert "r_f 0.4 m" in text and "v_l 2 m/s" in text and "a_m 900 px" in text and "Case II's" in text
    # the scaling: kappa_p with 1/r_f, k1 with a_m r_f v_l, look-ahead widths with v_l / d_lf
    assert prop.values["kappa_p"] == 4.0
    assert prop.values["k1"] == pytest.approx(40 * 900 / 376.1587 * 0.5 * 2, rel=1e-3)
    ref = design_obstacles(**CASE2_INPUTS)
    ratio = 2.0 / prop.d_lf * ref.d_lf
    assert prop.values["delta11"] == pytest.approx(1.8 * ratio, rel=1e-3)


def test_ramps_span_at_least_ten_control_periods():
    prop = design_obstacles(**(CASE2_INPUTS | {"control_period": 0.2, "r_f": 0.2}))
    floor = 10 * 1.0 * 0.2 / prop.d_lf
    assert prop.values["delta12"] == pytest.approx(floor, rel=1e-3) and "raised to 10 control periods" in prop.reasons[2]


@pytest.mark.parametrize("kw,match", [({"speed": 0}, r"speed .* must be a finite number > 0 \(m/s\)"),
                                      ({"control_period": -1}, r"control_period must be .* > 0 \(s\)"),
                                      ({"line0": "ray"}, r"line0 must be 'line' or 'segment'"),
                                      ({"n_d": 250}, r"n_d must be < n0 = 240 px")])
def test_bad_input_names_the_field(kw, match):
    with pytest.raises(ValueError, match=match):
        design_obstacles(**(CASE2_INPUTS | kw))


def test_cli_prints_the_proposal_and_keeps_the_paper_scenarios(capsys):
    assert cli.main(["design", "--from", "case2", "--n-min", "175"]) == 0
    out = capsys.readouterr().out
    assert "obstacle terms (18)-(28)" in out and "k1 = 40 px m^2/s" in out
    assert 'line0 = "line" kept from --from case2' in out
    b = tomllib.loads(out[out.index("[boundary]"):])["boundary"]
    assert b == _load("case2")["boundary"]
    # the experiment's own widths are kept from its file, and the note says what was proposed
    assert cli.main(["design", "--from", "experiment", "--m-min", "20", "--m-max", "460", "--n-min", "120",
                     "--allow-below-collision"]) == 0
    out = capsys.readouterr().out
    assert tomllib.loads(out[out.index("[boundary]"):])["boundary"] == _load("experiment")["boundary"]
    assert "note: k1 = 10 kept from --from experiment (proposed" in out


def test_cli_writes_the_slalom_with_proposed_terms_and_segment(tmp_path, capsys):
    out = tmp_path / "slalom.toml"
    assert cli.main([*SLALOM, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "leader speed v_l = 1 m/s (the largest [leader] v of --base" in text
    doc = tomllib.loads(out.read_text())
    assert doc["sim"]["line0"] == "segment"
    prop = design_obstacles(a_m=900, a_n=900, m0=640, n0=360, m_d=640, n_d=doc["boundary"]["n_d"], h=0.3,
                            r_f=0.8, speed=1.0)
    assert {k: doc["gains"][k] for k in prop.gains} == prop.gains and prop.gains["k1"] != 40.0
    assert {k: doc["boundary"][k] for k in prop.boundary} == prop.boundary
    assert cli.main([*SLALOM, "--line0", "line", "--out", str(out)]) == 0
    assert tomllib.loads(out.read_text())["sim"]["line0"] == "line"


def test_slalom_runs_its_first_bends(tmp_path, capsys):
    """The tutorial's designed slalom passes Assumptions 1 and 3 and runs (float32, 13 s:
    the first bend and pole) without an event; the tutorial's text runs all 45 s."""
    import ftibvs_jax as fj
    out = tmp_path / "slalom.toml"
    assert cli.main([*SLALOM, "--out", str(out)]) == 0
    sc, cfg, _ = fj.load(out)
    res = fj.simulate(sc, cfg.replace(duration=13.0, record_every=0, dtype="float32"))
    assert res.status_name == "ok"
