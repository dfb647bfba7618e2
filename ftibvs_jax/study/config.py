"""Config files of the studies: TOML (or an already-parsed dict), relative paths resolved
against the file, unknown keys refused with the allowed ones named. The one TOML reader
(``read_toml``: scenarios, sweep specs, tuning and falsification configs)."""
from __future__ import annotations

import copy
import re
import tempfile
import tomllib
from pathlib import Path

from ftibvs_jax.checks import depth

# the scenarios shipped in ftibvs_jax/scenarios/ (``ftibvs_jax.NAMES``, ``fj.load(name)``)
SCENARIO_NAMES = ("case1", "case2", "experiment")
# the top-level keys of a scenario file (``scenarios.META_KEYS``, [sim] and ``params.TABLES``;
# tests/test_hostile_files.py keeps them equal): a base naming another kind of file is refused
SCENARIO_KEYS = ("name", "description", "marks", "sim", "camera", "camera_model", "robots", "leader", "obstacles",
                 "boundary", "gains", "noise")


def _toml_error(text: str, exc) -> str:
    """tomllib's message, with the key named for a duplicated key or table (tomllib says
    only "Cannot overwrite a value (at line 12, column 5)")."""
    msg = str(exc)
    m = re.search(r"at line (\d+)", msg)
    if not m or not re.match(r"Cannot (overwrite|declare|mutate)", msg):
        return f"not valid TOML: {msg}"
    lines = text.splitlines()
    n = int(m.group(1))
    line = lines[n - 1].strip() if 0 < n <= len(lines) else ""
    table = next((ln.strip() for ln in reversed(lines[:n - 1]) if ln.lstrip().startswith("[")), "")
    if line.startswith("["):
        return (f"not valid TOML: the table {line.split('#')[0].strip()} is declared twice or clashes with "
                f"a key of the same name (line {n}); give each table once")
    key = line.split("=", 1)[0].strip()
    where = f" in {table.split('#')[0].strip()}" if table else " at the top level"
    return (f"not valid TOML: the key {key!r}{where} is set twice or clashes with a table of that name "
            f"(line {n}); a key may be set once per table")


def _deep_line(text: str) -> str:
    """The key of the first line with deeply nested brackets (for tomllib's RecursionError)."""
    for n, line in enumerate(text.splitlines(), 1):
        if re.search(r"[\[{]\s*[\[{]\s*[\[{]\s*[\[{]\s*[\[{]\s*[\[{]", line.split("#")[0]):
            return f"{line.split('=', 1)[0].strip()!r} (line {n})"
    return "a value"


def read_toml(path: str | Path) -> dict:
    """Parse a TOML file; a missing file, a folder, unreadable or non-UTF-8 bytes and a
    syntax error are each a ValueError naming the file (shared by the scenario, sweep,
    tuning and falsification loaders). A UTF-8 byte-order mark is dropped; a duplicated
    key is named; lists or tables nested deeper than ``checks.MAX_DEPTH`` are refused."""
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{path}: is a folder, not a TOML file (give the path of a .toml file)")
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ValueError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text (byte {data[exc.start]:#04x} at offset {exc.start}); "
                         f"TOML files must be UTF-8: re-save it as UTF-8") from None
    text = text.removeprefix("\ufeff")      # a BOM written by some Windows editors
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: {_toml_error(text, exc)}") from None
    except RecursionError:
        raise ValueError(f"{path}: {_deep_line(text)}: arrays or inline tables nested too deep to read; "
                         f"no config field takes more than a few levels") from None
    try:
        return depth("", doc)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def check_keys(where: str, got, allowed) -> None:
    """ValueError naming the unknown keys of ``got`` in ``where`` and the allowed ones."""
    bad = sorted(set(got) - set(allowed))
    if bad:
        raise ValueError(f"unknown key(s) {bad} in {where}; allowed: {sorted(allowed)}")


def shipped_names(shipped_dir: Path) -> str:
    """The shipped configs of ``shipped_dir`` by name, comma-separated (for --help texts:
    read from the folder, so a help text never lists a stale set)."""
    return ", ".join(sorted(q.stem for q in Path(shipped_dir).glob("*.toml")))


def read_config(source, what: str, shipped_dir: Path | None = None) -> tuple[dict, Path | None]:
    """(parsed dict, the file it came from or None) of a config given as a dict (deep-copied),
    a TOML path, or the name of a shipped config ``shipped_dir/NAME.toml``.

    ``what`` names the kind of file in the error, e.g. "sweep spec".
    """
    if isinstance(source, dict):
        return copy.deepcopy(depth("", source)), None
    p = Path(source)
    if not p.exists():
        shipped = None if shipped_dir is None else Path(shipped_dir) / f"{source}.toml"
        if shipped is None or not shipped.exists():
            where = ""
            if shipped_dir is not None:
                where = (f" nor a shipped {what} in {Path(shipped_dir).parent.name}/{Path(shipped_dir).name}; "
                         f"shipped: {shipped_names(shipped_dir)}")
            raise ValueError(f"no {what} {str(source)!r} (not a file{where})")
        p = shipped
    return read_toml(p), p


def _shared(folder: Path) -> bool:
    """A folder too wide to be a config's tree: the filesystem root, a folder directly
    under it (/tmp, /home, ...), the temporary folder or the home folder."""
    return len(folder.parts) <= 2 or folder in (Path(tempfile.gettempdir()).resolve(), Path.home().resolve())


def resolve_path(value, source, key: str = "base") -> str:
    """The scenario a config names (``base``, a scenario list entry): a shipped scenario
    name stays as it is; in a config FILE ``source`` a path must be relative, is taken
    relative to the file's folder, must name a ``.toml`` file and must stay inside the
    config's tree: the folder above the file's folder (``../scenarios/robot.toml`` beside a
    ``specs/`` folder is fine), or the file's own folder when the folder above is shared
    (the filesystem root, a top-level folder such as /tmp, the temporary or home folder),
    or only the files beside the config when its own folder is shared too (absolute paths
    and ``../../..`` are refused before anything is opened). The named file must be a
    scenario (its top-level keys those of a scenario). A config given as a dict (``source``
    None, the Python API) names paths relative to the working directory, without the rules.

    ValueError names ``key`` and the rule; it never shows anything read from the named file.
    """
    if not isinstance(value, str) or not value:
        raise ValueError(f"{key} must be a shipped scenario name ({', '.join(SCENARIO_NAMES)}) or a relative "
                         f"path to a .toml scenario file, got {type(value).__name__}")
    if value in SCENARIO_NAMES or source is None:
        return value
    folder = Path(source).parent
    if Path(value).is_absolute() or Path(value).drive:
        raise ValueError(f"{key} = {value!r} in {source}: an absolute path is refused in a config file; give the "
                         f"path relative to the file's folder (it may go up one folder: ../scenarios/x.toml)")
    here = folder.resolve()
    root = next((t for t in (here.parent, here) if not _shared(t)), None)
    target = (folder / value).resolve()
    inside = target.parent == here if root is None else (root != target and root in target.parents)
    if not inside:
        tree = (f"the folder {here} (a shared folder: only the files beside the config)" if root is None
                else f"{root}")
        raise ValueError(f"{key} = {value!r} in {source}: the path leaves {tree} (a config file may name scenario "
                         f"files in its own folder's tree or one folder up, e.g. ../scenarios/x.toml, never in a "
                         f"shared folder such as / or /tmp); move the scenario there")
    if Path(value).suffix != ".toml":
        raise ValueError(f"{key} = {value!r} in {source}: a scenario file must be a .toml file (or use a shipped "
                         f"name: {', '.join(SCENARIO_NAMES)})")
    if target.is_file() and not set(read_toml(target)) <= set(SCENARIO_KEYS):
        raise ValueError(f"{key} = {value!r} in {source}: not a scenario file (it has top-level keys a scenario "
                         f"does not have; a scenario has {', '.join(SCENARIO_KEYS)})")
    return str(folder / value)
