"""The documentation site builds with --strict (broken links, anchors, snippets and
docstrings fail it), the examples it shows run on short horizons, and the short configs
of the tutorials stay in step with the shipped ones."""
import copy
import importlib.util
import os
import re
import runpy
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HAVE_MKDOCS = all(importlib.util.find_spec(m) is not None for m in ("mkdocs", "material", "mkdocstrings_handlers"))
needs_mkdocs = pytest.mark.skipif(not HAVE_MKDOCS, reason='mkdocs not installed (pip install -e ".[docs]")')


def _build(config: Path, site: Path):
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1", PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(config), "-d", str(site)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)


@needs_mkdocs
def test_site_builds_strict(tmp_path):
    p = _build(ROOT / "mkdocs.yml", tmp_path / "site")
    assert p.returncode == 0, p.stderr[-3000:]
    api = (tmp_path / "site" / "api" / "index.html").read_text()
    for name in ("ftibvs_jax.simulate", "ftibvs_jax.design.design_boundary", "sweeps.run_sweep", "tuning.train.train",
                 "falsify.gradient_search"):
        assert f'id="{name}"' in api, name
    # the home page shows examples/quickstart.py itself (a snippet, not a copy)
    text = re.sub(r"<[^>]+>", "", (tmp_path / "site" / "index.html").read_text())
    assert "print(jax.jacfwd(cost)(sc.gains.K1))" in text and "--8<--" not in text


@needs_mkdocs
def test_strict_build_fails_on_a_broken_link(tmp_path):
    """The project's validation settings turn a broken anchor into a failed build. A
    two-page site with them (no API page: mkdocstrings is what makes a build slow, and
    the full build above covers it)."""
    import yaml
    cfg = yaml.safe_load((ROOT / "mkdocs.yml").read_text())
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "design.md").write_text("# Design\n\n## 1. What is simulated\n\ntext\n", encoding="utf-8")
    (tmp_path / "docs" / "index.md").write_text("# x\n\n[broken](design.md#no-such-section)\n", encoding="utf-8")
    small = {"site_name": "x", "docs_dir": str(tmp_path / "docs"), "validation": cfg["validation"],
             "nav": ["index.md", "design.md"],
             "markdown_extensions": [e for e in cfg["markdown_extensions"] if not (isinstance(e, dict) and "pymdownx.snippets" in e)]}
    (tmp_path / "mkdocs.yml").write_text(yaml.safe_dump(small))
    p = _build(tmp_path / "mkdocs.yml", tmp_path / "site")
    assert p.returncode != 0 and "no-such-section" in p.stderr
    # and the same two pages with a valid anchor build
    (tmp_path / "docs" / "index.md").write_text("# x\n\n[ok](design.md#1-what-is-simulated)\n", encoding="utf-8")
    p = _build(tmp_path / "mkdocs.yml", tmp_path / "site")
    assert p.returncode == 0, p.stderr[-2000:]


def test_paths_named_in_the_docs_exist():
    pat = re.compile(r"\b((?:examples|sweeps/specs|tuning/configs|falsify/configs|ftibvs_jax/scenarios)/[\w.-]+\.(?:py|toml))")
    named = set()
    for md in (ROOT / "docs").glob("*.md"):
        named |= set(pat.findall(md.read_text(encoding="utf-8")))
    assert {"examples/quickstart.py", "examples/own_camera.py", "examples/sweep_quick.toml",
            "examples/tune_quick.toml"} <= named
    assert [p for p in sorted(named) if not (ROOT / p).exists()] == []


def _run_example(name, *argv, capsys):
    old = sys.argv
    sys.argv = [name, *argv]
    try:
        runpy.run_path(str(ROOT / "examples" / name), run_name="__main__")
    finally:
        sys.argv = old
    return capsys.readouterr().out


def test_example_quickstart(capsys):
    out = _run_example("quickstart.py", "--duration", "0.5", capsys=capsys)
    lines = out.strip().splitlines()
    assert lines[0].startswith("ok ") and lines[1].startswith("['ok', 'ok', 'ok']") and len(lines) == 3


def test_example_own_camera(tmp_path, capsys):
    out = _run_example("own_camera.py", "--duration", "1", "--out", str(tmp_path / "cam.toml"), capsys=capsys)
    assert "Assumption 3: holds" in out and "1 s: status ok" in out
    assert tomllib.loads((tmp_path / "cam.toml").read_text())["camera"]["a_m"] == 900.0


def test_sweep_tutorial_spec_runs(tmp_path):
    from sweeps import cli
    assert cli.main([str(ROOT / "examples" / "sweep_quick.toml"), "--out", str(tmp_path / "sw"), "--n", "8",
                     "--no-plots", "--no-progress"]) == 0
    assert (tmp_path / "sw" / "summary.json").exists() and (tmp_path / "sw" / "results.csv").exists()


def _load(p):
    with open(p, "rb") as fh:
        return tomllib.load(fh)


def test_short_configs_differ_from_the_shipped_ones_only_in_size():
    """The tutorials' short configs are the shipped studies with fewer scenarios, shorter
    horizons and fewer steps; anything else would make the tutorial teach another study."""
    quick, full = _load(ROOT / "examples" / "tune_quick.toml"), _load(ROOT / "tuning/configs/case1_tracking.toml")
    q = copy.deepcopy(quick)
    for d in (q, full):
        d.pop("name"), d.pop("description")
    assert q["train"]["sim"]["duration"] < full["train"]["sim"]["duration"]
    q["train"]["sim"]["duration"] = full["train"]["sim"]["duration"]
    q["train"]["n"], q["heldout"]["n"] = full["train"]["n"], full["heldout"]["n"]
    q["optimizer"]["iters"], q["cmaes"]["budget_factor"] = full["optimizer"]["iters"], full["cmaes"]["budget_factor"]
    q["paper"].pop("sim")
    assert q == full
    sq, sf = _load(ROOT / "examples" / "sweep_quick.toml"), _load(ROOT / "sweeps/specs/case1_calibration.toml")
    assert sq["base"] == sf["base"] and set(sq["calibration"]) == set(sf["calibration"])
    assert {k: v for k, v in sq["sim"].items() if k != "duration"} == {k: v for k, v in sf["sim"].items() if k != "duration"}


def test_tuning_tutorial_config_loads():
    from tuning import load_config
    cfg = load_config(str(ROOT / "examples" / "tune_quick.toml"))
    assert cfg.name == "tune_quick"
