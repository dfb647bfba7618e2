"""The paper's scenarios, TOML loading/dumping and a registry by name."""
from __future__ import annotations

import math
import os
from importlib import resources
from pathlib import Path

import numpy as np

from .checks import array, real, short as _short
from .config import SimConfig
from .study.config import SCENARIO_NAMES as NAMES, read_toml
from .study.files import atomic_write
from .params import SHAPES, TABLES, Scenario, as_table, check_shapes, scenario_from_dict, scenario_to_dict

_SIM_KEYS = {f for f in SimConfig.__dataclass_fields__}
META_KEYS = ("name", "description", "marks")  # optional top-level keys


def scenario_path(name: str) -> Path:
    """Path of a shipped scenario file."""
    if name not in NAMES:
        raise ValueError(f"unknown scenario name {name!r}; shipped: {', '.join(NAMES)} (or give a .toml path)")
    return Path(str(resources.files("ftibvs_jax") / "scenarios" / f"{name}.toml"))


def check_meta(meta: dict) -> dict:
    """The optional top-level keys: ``name`` and ``description`` (strings), ``marks`` (a list
    of finite times in s, marked in the phase-plane figure). ValueError naming the key."""
    if not isinstance(meta, dict):
        raise ValueError(f"meta must be a dict with keys {META_KEYS}, got {type(meta).__name__}")
    bad = set(meta) - set(META_KEYS)
    if bad:
        raise ValueError(f"unknown top-level key(s) {sorted(map(str, bad))}; allowed: {list(META_KEYS)} "
                         f"and the tables [sim], {', '.join('[' + t + ']' for t in TABLES)}")
    out = {}
    for k in ("name", "description"):
        if k in meta:
            v = meta[k]
            if not isinstance(v, str):
                raise ValueError(f"{k} must be a string, got {_short(v)}")
            try:
                v.encode("utf-8")
            except UnicodeEncodeError:
                raise ValueError(f"{k} must be encodable as UTF-8 (no lone surrogates), got {_short(v)}") from None
            out[k] = v
    if "marks" in meta:
        v = meta["marks"]
        if not isinstance(v, (list, tuple)):
            raise ValueError(f"marks must be a list of times in s (e.g. marks = [0.0, 15.0]), got {_short(v)}")
        out["marks"] = [real(f"marks[{i}]", x, unit="s") for i, x in enumerate(v)]
    return out


def parse(d: dict) -> tuple[Scenario, SimConfig, dict]:
    """A parsed TOML document -> (Scenario, SimConfig, meta {name, description, marks})."""
    d = dict(as_table("document", d))
    sim = dict(as_table("sim", d.pop("sim", {})))
    meta = check_meta({k: d.pop(k) for k in META_KEYS if k in d})
    bad = set(sim) - _SIM_KEYS
    if bad:
        raise ValueError(f"unknown key(s) {sorted(map(str, bad))} in [sim]; allowed: {sorted(_SIM_KEYS)}")
    cfg = SimConfig(**sim)
    return scenario_from_dict(d), cfg, meta


def load(name_or_path: str | Path) -> tuple[Scenario, SimConfig, dict]:
    """Load a shipped scenario by name ("case1", "case2", "experiment") or a TOML file."""
    if not isinstance(name_or_path, (str, os.PathLike)):
        raise ValueError(f"load takes a shipped scenario name ({', '.join(NAMES)}) or a path to a .toml "
                         f"file, got {type(name_or_path).__name__} {_short(name_or_path)}")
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


# TOML basic strings: escape backslash, quote and every control character (a raw newline
# or tab in a name would end the string or be refused by the reader).
_ESCAPES = {"\\": "\\\\", '"': '\\"', "\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f", "\r": "\\r"}


def _str(v: str) -> str:
    out = []
    for ch in v:
        if ch in _ESCAPES:
            out.append(_ESCAPES[ch])
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04X}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return _str(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, float):
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        if math.isnan(v):
            return "nan"
        return repr(v)  # shortest repr: reads back to the same float64
    if isinstance(v, int):
        return str(v)
    raise ValueError(f"cannot write {type(v).__name__} {_short(v)} to TOML")


def dumps(sc: Scenario, cfg: SimConfig | None = None, meta: dict | None = None) -> str:
    """TOML text of ONE scenario (round-trips exactly through ``load``: same leaves to the
    bit, same SimConfig, same meta). ``meta`` holds the optional name, description, marks."""
    if not isinstance(sc, Scenario):
        raise ValueError(f"dumps takes a Scenario, got {type(sc).__name__}")
    if check_shapes(sc, batched=None) is not None:
        raise ValueError("dumps writes one scenario; this one is batched: pick one with "
                         "scenarios.unbatched(sc, i)")
    if cfg is not None and not isinstance(cfg, SimConfig):
        raise ValueError(f"cfg must be a SimConfig, got {type(cfg).__name__}")
    meta = check_meta(meta or {})
    lines = []
    for k, v in meta.items():
        lines.append(f"{k} = {_fmt(v)}")
    if cfg is not None:
        lines.append("\n[sim]")
        for k in SimConfig.__dataclass_fields__:
            if k == "implausible" and not cfg.implausible:
                continue        # the default: not written, so that files and sweep hashes stay as they were
            lines.append(f"{k} = {_fmt(getattr(cfg, k))}")
    for table, vals in scenario_to_dict(sc).items():
        lines.append(f"\n[{table}]")
        for k, v in vals.items():
            lines.append(f"{k} = {_fmt(v)}")
    return "\n".join(lines) + "\n"


def dump(path: str | Path, sc: Scenario, cfg: SimConfig | None = None, meta: dict | None = None) -> None:
    """Write ``dumps`` atomically to ``path`` (UTF-8; a unique temporary name beside it,
    removed if the write fails: ``study.files.atomic_write``)."""
    atomic_write(path, dumps(sc, cfg, meta))


def unbatched(sc: Scenario, i: int) -> Scenario:
    """Scenario i of a batched Scenario (leaves with a leading batch axis)."""
    import jax
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[i], sc)


# --------------------------------------------------------------------------------------
# gain sets: tuned.json, a scenario's [gains] table, a dict
# --------------------------------------------------------------------------------------
SHAPES_GAINS = SHAPES["gains"]


def gain_names() -> tuple:
    """Every name a gain set may use: the [gains] keys of (18)-(21), (36)-(38) (``K1``,
    ``K2`` are [2] diagonals) and the single diagonal entries ``K1[0]`` (m channel),
    ``K1[1]``, ``K2[0]``, ``K2[1]`` (the names ``ftibvs-tune`` writes)."""
    out = []
    for k, shape in SHAPES_GAINS.items():
        out.append(k)
        if shape:
            out += [f"{k}[{i}]" for i in range(shape[0])]
    return tuple(out)


def read_gains(source) -> dict:
    """A gain set {name: value} from ``source``:

    * a dict {name: value} (names of ``gain_names``), or a dict with a ``"gains"`` entry
      (the content of ``tuned.json``);
    * a ``.json`` file: ``tuned.json`` / ``tuned_cmaes.json`` of ``ftibvs-tune`` (its
      ``"gains"``) or a flat {name: value} object;
    * a ``.toml`` file: a scenario file (its ``[gains]`` table) or a bare ``[gains]`` table.

    The names and values are checked by ``with_gains``; a file that cannot be read or
    holds no gain set is a ValueError naming it.
    """
    import json
    where = "gains"
    if isinstance(source, (str, os.PathLike)):
        p = Path(source)
        where = str(p)
        if p.suffix.lower() == ".toml":
            d = read_toml(p)
        else:
            if p.is_dir():
                tuned = p / "tuned.json"
                if not tuned.exists():
                    raise ValueError(f"{p}: is a folder without tuned.json; give a gain file (tuned.json of "
                                     f"ftibvs-tune, a JSON {{name: value}} object or a scenario/[gains] TOML)")
                p, where = tuned, str(tuned)
            try:
                d = json.loads(p.read_text(encoding="utf-8"))
            except OSError as exc:
                raise ValueError(f"{p}: cannot read: {exc.strerror or exc}") from None
            except ValueError as exc:
                raise ValueError(f"{p}: not valid JSON ({exc}); give tuned.json of ftibvs-tune, a JSON "
                                 f"{{name: value}} object or a .toml scenario/[gains] file") from None
    elif isinstance(source, dict):
        d = source
    else:
        raise ValueError(f"a gain set is a dict {{name: value}} or the path of a .json / .toml file, "
                         f"got {type(source).__name__} {_short(source)}")
    if isinstance(d, dict) and "gains" in d:
        d = d["gains"]
    if not isinstance(d, dict) or not d:
        raise ValueError(f"{where}: holds no gain set (want {{name: value}} with names from "
                         f"{', '.join(gain_names())})")
    return dict(d)


def with_gains(sc: Scenario, gains) -> Scenario:
    """``sc`` with the gains of a gain set replaced (the other gains kept).

    Args:
      sc: a Scenario (unbatched, or batched: every scenario gets the same values).
      gains: a gain set, see ``read_gains``: a dict {name: value} such as
        ``{"K1[0]": 10.2, "kappa_m": 0.4}`` or ``{"K1": [3.0, 3.0]}``, ``tuned.json`` (or its
        folder), or a scenario / [gains] TOML file.
    Returns a new Scenario (NumPy leaves; the leaf dtypes are kept).
    Raises ValueError naming the gain (and the source) for an unknown name, a wrong shape
    (``K1`` takes [2] values, ``K1[0]`` and the others one number), a value that is not a
    finite number, or a name given twice (``K1`` and ``K1[0]``). The ranges (gains > 0)
    are checked by ``validate_scenario`` as for any scenario.
    """
    if not isinstance(sc, Scenario):
        raise ValueError(f"with_gains takes a Scenario, got {type(sc).__name__}")
    where = f"{gains}: " if isinstance(gains, (str, os.PathLike)) else ""
    d = read_gains(gains)
    names = gain_names()
    new = {k: np.array(getattr(sc.gains, k), copy=True) for k in SHAPES_GAINS}
    set_entries = {}
    for name, value in d.items():
        if name not in names:
            raise ValueError(f"{where}unknown gain {name!r}; allowed: {', '.join(names)}")
        base, _, idx = str(name).partition("[")
        shape = SHAPES_GAINS[base]
        want = () if idx else shape
        hint = (f"a list of {want[0]} numbers (the diagonal), or {base}[0] / {base}[1] for one entry" if want
                else "one number")
        try:   # booleans (np.array([True]) too), strings, tables and deep nesting refused
            v = array(f"{where}gain {name}", value)
        except ValueError:
            raise ValueError(f"{where}gain {name}: must be {hint}, got {_short(value)}") from None
        if v.shape != want:
            raise ValueError(f"{where}gain {name}: wrong shape {v.shape}, must be {hint}")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{where}gain {name} = {_short(value)}: must be finite")
        entries = [int(idx[:-1])] if idx else (list(range(shape[0])) if shape else [None])
        for i in entries:
            key = base if i is None else f"{base}[{i}]"
            if key in set_entries:
                raise ValueError(f"{where}gain {key} is given twice ({set_entries[key]!r} and {name!r})")
            set_entries[key] = name
        leaf = new[base]
        if idx:
            leaf[..., int(idx[:-1])] = v
        else:
            leaf[...] = v
    return sc.replace(gains=sc.gains.replace(**new))
