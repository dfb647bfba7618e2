"""The paper's scenarios, TOML loading/dumping and a registry by name."""
from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np

from .config import SimConfig
from .params import Scenario, scenario_from_dict, scenario_to_dict

NAMES = ("case1", "case2", "experiment")
_SIM_KEYS = {f for f in SimConfig.__dataclass_fields__}
META_KEYS = ("name", "description", "marks")  # optional top-level keys


def scenario_path(name: str) -> Path:
    """Path of a shipped scenario file."""
    if name not in NAMES:
        raise ValueError(f"unknown scenario name {name!r}; shipped: {', '.join(NAMES)} (or give a .toml path)")
    return Path(str(resources.files("ftibvs_jax") / "scenarios" / f"{name}.toml"))


def parse(d: dict) -> tuple[Scenario, SimConfig, dict]:
    """A parsed TOML document -> (Scenario, SimConfig, meta {name, description, marks})."""
    d = dict(d)
    sim = dict(d.pop("sim", {}))
    meta = {k: d.pop(k) for k in META_KEYS if k in d}
    bad = set(sim) - _SIM_KEYS
    if bad:
        raise ValueError(f"unknown key(s) {sorted(bad)} in [sim]; allowed: {sorted(_SIM_KEYS)}")
    cfg = SimConfig(**sim)
    return scenario_from_dict(d), cfg, meta


def read_toml(path: str | Path) -> dict:
    """Parse a TOML file; a syntax error is a ValueError naming the file (shared by the
    scenario, sweep, tuning and falsification loaders)."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from None


def load(name_or_path: str | Path) -> tuple[Scenario, SimConfig, dict]:
    """Load a shipped scenario by name ("case1", "case2", "experiment") or a TOML file."""
    p = Path(name_or_path)
    if str(name_or_path) in NAMES:
        p = scenario_path(str(name_or_path))
    elif not p.exists():
        raise ValueError(f"no scenario {str(name_or_path)!r}: not a shipped name ({', '.join(NAMES)}) "
                         f"and no such file")
    doc = read_toml(p)
    try:
        return parse(doc)
    except ValueError as exc:
        raise ValueError(f"{p}: {exc}") from None


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, float):
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    return str(v)


def dumps(sc: Scenario, cfg: SimConfig | None = None, meta: dict | None = None) -> str:
    """TOML text of a scenario (round-trips exactly through ``load``)."""
    lines = []
    for k, v in (meta or {}).items():
        lines.append(f"{k} = {_fmt(v)}")
    if cfg is not None:
        lines.append("\n[sim]")
        for k in SimConfig.__dataclass_fields__:
            lines.append(f"{k} = {_fmt(getattr(cfg, k))}")
    for table, vals in scenario_to_dict(sc).items():
        lines.append(f"\n[{table}]")
        for k, v in vals.items():
            lines.append(f"{k} = {_fmt(v)}")
    return "\n".join(lines) + "\n"


def dump(path: str | Path, sc: Scenario, cfg: SimConfig | None = None, meta: dict | None = None) -> None:
    """Write ``dumps`` atomically to ``path``."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(dumps(sc, cfg, meta))
    tmp.replace(path)


def unbatched(sc: Scenario, i: int) -> Scenario:
    """Scenario i of a batched Scenario (leaves with a leading batch axis)."""
    import jax
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[i], sc)
