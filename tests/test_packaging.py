"""The README's first command is a non-editable ``pip install .``: the wheel must hold every
module and data file of the four packages, and import on its own (the editable install the
suite runs from would hide a missing subpackage: ftibvs_jax.study once was)."""
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("ftibvs_jax", "sweeps", "tuning", "falsify")
DATA = ("*.py", "scenarios/*.toml", "specs/*.toml", "configs/*.toml")


def _expected():
    """Every module (at any depth) and shipped TOML of the four packages, as wheel paths."""
    out = set()
    for pkg in PACKAGES:
        for p in (ROOT / pkg).rglob("*"):
            rel = p.relative_to(ROOT)
            if p.is_file() and "__pycache__" not in rel.parts and any(rel.relative_to(pkg).match(d) for d in DATA):
                out.add(rel.as_posix())
    return out


def test_wheel_holds_every_module_and_imports_alone(tmp_path):
    src = tmp_path / "src"                # a copy, so that the build leaves nothing in the checkout
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, src / name)
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, src / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(tmp_path / "dist"), str(src)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    (whl,) = (tmp_path / "dist").glob("*.whl")
    names = set(zipfile.ZipFile(whl).namelist())
    expected = _expected()
    assert len(expected) > 60 and "ftibvs_jax/study/progress.py" in expected
    assert not expected - names, f"missing from the wheel: {sorted(expected - names)}"

    site = tmp_path / "site"
    zipfile.ZipFile(whl).extractall(site)
    mods = sorted(n[:-3].replace("/", ".").removesuffix(".__init__") for n in names if n.endswith(".py"))
    script = ("import importlib, sys\n"
              f"for m in {mods!r}: importlib.import_module(m)\n"
              "import ftibvs_jax as fj\n"
              f"assert fj.__file__.startswith({str(site)!r}), fj.__file__\n"
              "fj.load('case2'); print('OK')\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, env={**env, "PYTHONPATH": str(site)},
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.strip().endswith("OK"), r.stderr[-3000:]
