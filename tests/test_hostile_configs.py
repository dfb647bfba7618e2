"""Hostile study configs (issue 24): every class of bad input is a ValueError naming the
field (or a clean one-line CLI exit 2), never a traceback and never a silent coercion.

Loader level only (no rollout): sweep specs, tuning and falsification configs, the
scenario reader, ``with_gains``, the sweep CLI's integer flags, the TOML reader (BOM,
duplicated keys) and a ``$`` in a name on a figure. The falsification loader's
feasibility sampling (a batched physics check) is replaced by a stub where a test
reaches it."""
from __future__ import annotations

import copy
import math
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest

import falsify.config
import ftibvs_jax as fj
import sweeps.spec
import tuning.config
from ftibvs_jax import plotting
from ftibvs_jax.study.config import read_toml

ROOT = Path(__file__).resolve().parents[1]
SPEC = ROOT / "sweeps/specs/case2_obstacle_fields.toml"
TUNE = ROOT / "tuning/configs/case1_tracking.toml"
FALS = ROOT / "falsify/configs/case2.toml"
DEEP = 1.0
for _ in range(5000):
    DEEP = [DEEP]


@pytest.fixture(autouse=True)
def no_feasibility(monkeypatch):
    monkeypatch.setattr(falsify.config, "feasibility", lambda prob: 1.0)


def doc(path) -> dict:
    return tomllib.loads(Path(path).read_text())


def spec_doc():
    d = doc(SPEC)
    d["vary"] = {"robots.h": {"dist": "uniform", "low": 0.26, "high": 0.34},
                 "leader.v": {"dist": "choice", "values": [0.8, 1.2], "weights": [1.0, 1.0]}}
    return d


LOADERS = {"spec": (sweeps.spec.load_spec, spec_doc), "tune": (tuning.config.load_config, lambda: doc(TUNE)),
           "falsify": (falsify.config.load_config, lambda: doc(FALS))}


def edited(kind, path, value):
    d = copy.deepcopy(LOADERS[kind][1]())
    t = d
    for p in path[:-1]:
        t = t.setdefault(p, {})
    t[path[-1]] = value
    return d


def refused(kind, path, value, *words):
    """The edited config is refused with a ValueError naming every one of ``words``."""
    with pytest.raises(ValueError) as e:
        LOADERS[kind][0](edited(kind, path, value))
    msg = str(e.value)
    for w in words:
        assert w in msg, msg
    assert "\n" not in msg, msg


def test_shipped_configs_load(monkeypatch):
    for kind, (load, make) in LOADERS.items():
        load(make())


# -- tracebacks on main ----------------------------------------------------------------
@pytest.mark.parametrize("kind, path, value, words", [
    ("tune", ("train", "sim"), "fast", ["train.sim", "table"]),
    ("tune", ("train", "vary"), 5, ["vary", "table"]),
    ("falsify", ("surrogate",), 5, ["surrogate", "table"]),
    ("falsify", ("surrogate",), [1, 2], ["surrogate", "table"]),
    ("spec", ("controllers",), [{"x": "fast"}], ["controllers[0]"]),
])
def test_non_table_sections(kind, path, value, words):
    refused(kind, path, value, *words)


@pytest.mark.parametrize("kind, path, words", [
    ("spec", ("sim", "duration"), ["sim.duration", "nested"]),
    ("spec", ("vary", "robots.h", "low"), ["robots.h", "nested"]),
    ("spec", ("obstacle_field", "along"), ["along", "nested"]),
    ("tune", ("objective", "rate"), ["objective.rate", "nested"]),
    ("tune", ("params", "bounds", "K1"), ["bounds.K1", "nested"]),
    ("falsify", ("bounds", "robots.h", "low"), ["robots.h", "nested"]),
    ("falsify", ("search", "starts"), ["search.starts", "nested"]),
])
def test_deep_nesting_is_refused_before_anything_recurses(kind, path, words):
    refused(kind, path, DEEP, *words)


def test_deep_nesting_in_a_file_and_a_scenario(tmp_path):
    p = tmp_path / "deep.toml"
    p.write_text("name = 'x'\nlow = " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(ValueError, match="'low' .line 2.: arrays or inline tables nested too deep"):
        read_toml(p)
    d = doc(ROOT / "ftibvs_jax/scenarios/case1.toml")
    d["robots"]["h"] = DEEP
    with pytest.raises(ValueError, match=r"robots.h\[0\].*nested more than"):
        fj.scenarios.parse(d)


@pytest.mark.parametrize("kind, path, value, words", [
    ("tune", ("params", "bounds", "K1"), 5.0, ["params.bounds.K1", "list of 2"]),
    ("spec", ("obstacle_field", "along"), [0, "5"], ["obstacle_field.along[1]", "finite number"]),
])
def test_scalar_or_string_bounds(kind, path, value, words):
    refused(kind, path, value, *words)


# -- silent coercions on main ----------------------------------------------------------
@pytest.mark.parametrize("kind, path, value, words", [
    ("spec", ("vary", "robots.h", "low"), "0.26", ["vary.robots.h.low", "numeric"]),
    ("spec", ("vary", "robots.h", "low"), False, ["vary.robots.h.low", "numeric"]),
    ("spec", ("vary", "leader.v", "weights"), [True, False], ["vary.leader.v.weights[0]"]),
    ("spec", ("vary", "leader.v", "weights"), [math.inf, 1.0], ["vary.leader.v.weights[0]", "finite"]),
    ("spec", ("obstacle_field", "separation"), -math.inf, ["obstacle_field.separation", "(m)"]),
    ("spec", ("seed",), 2 ** 32, ["seed", "[0, 2^32 - 1]"]),
    ("tune", ("params", "bounds", "K1"), ["0.05", "100"], ["params.bounds.K1[0]"]),
    ("tune", ("objective", "normalise"), "yes", ["objective.normalise", "true or false"]),
    ("tune", ("cmaes", "seed"), 2 ** 70, ["cmaes.seed", "[0, 2^32 - 1]"]),
    ("tune", ("cmaes", "popsize"), 2 ** 62, ["cmaes.popsize", "<= 100000"]),
    ("tune", ("train", "seed"), "3", ["train", "seed"]),
    ("tune", ("train", "vary", "robots.h", "high"), True, ["vary.robots.h.high"]),
    ("falsify", ("bounds", "robots.h", "low"), "0.25", ["bounds.robots.h.low", "numeric"]),
    ("falsify", ("seed",), 2 ** 70, ["seed", "[0, 2^32 - 1]"]),
])
def test_no_silent_coercion(kind, path, value, words):
    refused(kind, path, value, *words)


def test_with_gains_refuses_boolean_arrays():
    sc, _, _ = fj.load("case1")
    for v in (np.array([True]), np.array(True)):
        with pytest.raises(ValueError, match="gain k1: must be one number"):
            fj.with_gains(sc, {"k1": v})
    with pytest.raises(ValueError, match="gain K1: must be a list of 2"):
        fj.with_gains(sc, {"K1": np.array([True, False])})


@pytest.mark.parametrize("flag, value", [("--devices", "0"), ("--devices", "-1"), ("--export-failures", "-1")])
def test_sweep_integer_flags(tmp_path, capsys, flag, value):
    from sweeps.cli import main
    rc = main(["case1_calibration", "--out", str(tmp_path / "o"), "--no-plots", "--no-progress",
               "--duration", "-1", flag, value])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1, err
    assert f"{flag} must be an integer in [" in err and f"got {value}" in err, err
    assert not (tmp_path / "o").exists()


# -- unclear messages on main ----------------------------------------------------------
def test_duplicated_key_is_named(tmp_path):
    p = tmp_path / "spec.toml"
    p.write_text(SPEC.read_text().replace("seed = 2\n", "seed = 2\nseed = 3\n"))
    with pytest.raises(ValueError, match=r"the key 'seed' at the top level is set twice .*line \d+"):
        sweeps.spec.load_spec(p)
    p.write_text("[sim]\ndt = 0.01\n[sim]\ndt = 0.02\n")
    with pytest.raises(ValueError, match=r"the table \[sim\] is declared twice"):
        read_toml(p)


def test_bom_is_accepted(tmp_path):
    for src in (SPEC, ROOT / "ftibvs_jax/scenarios/case1.toml"):
        p = tmp_path / src.name
        p.write_bytes(b"\xef\xbb\xbf" + src.read_bytes())
        assert read_toml(p) == tomllib.loads(src.read_text())
    assert sweeps.spec.load_spec(tmp_path / SPEC.name).seed == 2


def test_dollar_in_a_name_does_not_break_figures(monkeypatch):
    import io
    drawn = []

    def draw(fig, path, dpi=None, fmt=None):     # render (mathtext is parsed here), small and in memory
        fig.savefig(io.BytesIO(), dpi=10, format="png")
        drawn.append(fig)
        return str(path)
    monkeypatch.setattr(plotting, "save_figure", draw)
    sc, _, _ = fj.load("case2")
    T = 5
    t = np.linspace(0.0, 2.0, T)
    rec = {"t": t, "leader": np.stack([t, 0 * t, 0 * t], 1), "follower": np.stack([t - 3, 0 * t, 0 * t], 1),
           "error": np.ones((T, 2)), "beta": np.tile([-200.0, 100.0, -20.0, 30.0], (T, 1)),
           "control": np.ones((T, 2)), "h_hat": np.full(T, 0.25), "vartheta_hat": np.full(T, 3.0)}
    name = r"robot $x^$ \foo 50%"
    assert len(plotting.save_all(rec, sc, "unused", title=name)) == 4
    assert drawn[0]._suptitle.get_text().startswith(r"robot \$x^\$")
    ax = plotting.phase_plane(rec, sc, label=name)
    draw(ax.figure, "unused")
    plotting.pyplot().close("all")
