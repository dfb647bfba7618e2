"""Help texts (issue 23): every command's --help names its shipped configs by the names it
accepts, and no repository path (a user who installed the wheel has no checkout)."""
import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# (module, argv prefix, folder of shipped configs or None)
COMMANDS = [
    ("ftibvs_jax.cli", [], None), ("ftibvs_jax.cli", ["simulate"], None), ("ftibvs_jax.cli", ["design"], None),
    ("ftibvs_jax.cli", ["reproduce"], None), ("ftibvs_jax.cli", ["compare"], None), ("ftibvs_jax.cli", ["animate"], None),
    ("sweeps.cli", [], ROOT / "sweeps" / "specs"), ("tuning.cli", [], ROOT / "tuning" / "configs"),
    ("falsify.cli", [], ROOT / "falsify" / "configs"),
]
REPO_PATH = re.compile(r"\b[\w/]+\.py\b|\b(?:sweeps|tuning|falsify|ftibvs_jax)/[\w/]+")


@pytest.mark.parametrize("module,prefix,shipped", COMMANDS, ids=lambda v: v if isinstance(v, str) else None)
def test_help_lists_shipped_names_and_no_repository_path(module, prefix, shipped, capsys):
    with pytest.raises(SystemExit) as e:
        importlib.import_module(module).main(prefix + ["--help"])
    assert e.value.code == 0
    text = " ".join(capsys.readouterr().out.split())          # argparse wraps at any space
    assert not REPO_PATH.findall(text), REPO_PATH.findall(text)
    if shipped is not None:
        names = sorted(p.stem for p in shipped.glob("*.toml"))
        assert len(names) >= 4
        missing = [n for n in names if n not in text.replace(" ", "")]
        assert not missing, f"--help of {module} does not list {missing}"
