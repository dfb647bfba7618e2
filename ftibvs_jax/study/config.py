"""Config files of the studies: TOML (or an already-parsed dict), relative paths resolved
against the file, unknown keys refused with the allowed ones named."""
from __future__ import annotations

import copy
from pathlib import Path


def check_keys(where: str, got, allowed) -> None:
    """ValueError naming the unknown keys of ``got`` in ``where`` and the allowed ones."""
    bad = sorted(set(got) - set(allowed))
    if bad:
        raise ValueError(f"unknown key(s) {bad} in {where}; allowed: {sorted(allowed)}")


def read_config(source, what: str, shipped_dir: Path | None = None) -> tuple[dict, Path | None]:
    """(parsed dict, the file it came from or None) of a config given as a dict (deep-copied),
    a TOML path, or the name of a shipped config ``shipped_dir/NAME.toml``.

    ``what`` names the kind of file in the error, e.g. "sweep spec".
    """
    from ..scenarios import read_toml
    if isinstance(source, dict):
        return copy.deepcopy(source), None
    p = Path(source)
    if not p.exists():
        shipped = None if shipped_dir is None else Path(shipped_dir) / f"{source}.toml"
        if shipped is None or not shipped.exists():
            where = ""
            if shipped_dir is not None:
                names = sorted(q.stem for q in Path(shipped_dir).glob("*.toml"))
                where = (f" nor a shipped {what} in {Path(shipped_dir).parent.name}/{Path(shipped_dir).name}; "
                         f"shipped: {', '.join(names)}")
            raise ValueError(f"no {what} {str(source)!r} (not a file{where})")
        p = shipped
    return read_toml(p), p


def resolve_path(value, source, key: str = "base") -> str:
    """The scenario a config names (``base``, a scenario list entry): a shipped scenario
    name stays as it is; in a config FILE ``source`` a path must be relative, is taken
    relative to the file's folder, must name a ``.toml`` file and must stay inside the
    tree of the folder above the file's folder (``../scenarios/robot.toml`` beside a
    ``specs/`` folder is fine; absolute paths and ``../../..`` are refused before anything
    is opened). A config given as a dict (``source`` None, the Python API) names paths
    relative to the working directory, without the tree rule.

    ValueError names ``key`` and the rule; it never shows anything read from the named file.
    """
    from ..scenarios import NAMES
    if not isinstance(value, str) or not value:
        raise ValueError(f"{key} must be a shipped scenario name ({', '.join(NAMES)}) or a relative path to a "
                         f".toml scenario file, got {type(value).__name__}")
    if value in NAMES or source is None:
        return value
    folder = Path(source).parent
    if Path(value).is_absolute() or Path(value).drive:
        raise ValueError(f"{key} = {value!r} in {source}: an absolute path is refused in a config file; give the "
                         f"path relative to the file's folder (it may go up one folder: ../scenarios/x.toml)")
    root = folder.resolve().parent
    target = (folder / value).resolve()
    if root != target and root not in target.parents:
        raise ValueError(f"{key} = {value!r} in {source}: the path leaves {root} (a config file may name scenario "
                         f"files in its own folder's tree or one folder up, e.g. ../scenarios/x.toml); move the "
                         f"scenario there")
    if Path(value).suffix != ".toml":
        raise ValueError(f"{key} = {value!r} in {source}: a scenario file must be a .toml file (or use a shipped "
                         f"name: {', '.join(NAMES)})")
    return str(folder / value)
