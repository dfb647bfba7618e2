"""Atomic writes and the run-folder guard.

Every file a study writes goes to a temporary name beside it, is flushed to disk and moved
into place with ``os.replace``, so a killed run leaves the old file or the new one, never
half of one.

Every output folder (``ftibvs simulate --out``, ``ftibvs-sweep --out``, ``ftibvs-tune
--out``, ``ftibvs-falsify --out``) holds ``run.json`` = {"kind": the command, "fingerprint":
what identifies the run, "provenance": ``provenance.provenance()`` (package, jax and jaxlib
versions, backend, git commit, command line, time), ...}. ``claim_folder`` creates it, or
reopens a folder of the same kind (and fingerprint, where the command resumes), and
refuses anything else. A resumed run keeps the ``run.json`` (and provenance) of its start.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

RUN_FILE = "run.json"


def atomic_write(path, data: bytes | str) -> None:
    """Write ``data`` (str as UTF-8) to ``path`` atomically (temporary file + fsync + os.replace)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as fh:
        fh.write(data.encode() if isinstance(data, str) else data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def atomic_savez(path, **arrays) -> None:
    """``np.savez`` to ``path`` atomically."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def to_jsonable(o):
    """A JSON ``default``: arrays as lists, NumPy scalars as numbers, anything else as str."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    a = np.asarray(o) if hasattr(o, "__array__") else None
    if a is not None:
        return a.tolist() if a.ndim else a.item()
    return str(o)


def atomic_json(path, obj, indent: int = 2, **kw) -> None:
    """JSON of ``obj`` (NumPy/JAX arrays and scalars as lists and numbers) to ``path`` atomically."""
    atomic_write(path, json.dumps(obj, indent=indent, default=to_jsonable, **kw) + "\n")


def claim_folder(out, kind: str, fingerprint: str | None = None, info: dict | None = None) -> dict | None:
    """Create output folder ``out`` for a run of ``kind``, or reopen it.

    Args:
      out: the folder.
      kind: the command writing it ("simulate", "sweep", "tune", "falsify").
      fingerprint: what identifies a resumable run (a spec or config hash); None: any run
        of this kind may write the folder again.
      info: more JSON-able fields for ``run.json`` (name, config, seeds, ...); the
        ``provenance`` field is added here.
    Returns:
      the previous ``run.json`` dict when the folder already held this run, else None
      (the folder was created or was empty, and ``run.json`` was written).
    Raises:
      ValueError when ``out`` is a file, holds a run of another kind or another
      fingerprint, or is not empty and holds no ``run.json``. Nothing in it is touched then.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"output folder {out} exists and is not a folder")
    marker = out / RUN_FILE
    if marker.exists():
        try:
            old = json.loads(marker.read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"output folder {out}: unreadable {RUN_FILE} ({exc}); choose another --out") from None
        old_kind = old.get("kind")
        if old_kind != kind:
            raise ValueError(f"output folder {out} holds a {old_kind!r} run ({old.get('name')!r}), not a {kind!r} "
                             f"run: choose another --out")
        if fingerprint is not None and old.get("fingerprint") != fingerprint:
            raise ValueError(f"output folder {out} holds another {kind} run ({old.get('name')!r}, fingerprint "
                             f"{old.get('fingerprint')}) than this one ({(info or {}).get('name')!r}, fingerprint "
                             f"{fingerprint}); its files are kept: choose another --out or delete the folder")
        if fingerprint is None:           # a non-resumable run of the same kind: rewrite the marker
            _write_marker(marker, kind, None, info)
        return old
    if out.exists() and any(not p.name.startswith(".") for p in out.iterdir()):
        raise ValueError(f"output folder {out} is not empty and holds no {RUN_FILE}: not a folder written by an "
                         f"ftibvs command; choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    _write_marker(marker, kind, fingerprint, info)
    return None


def _write_marker(marker: Path, kind: str, fingerprint, info) -> None:
    from .provenance import provenance
    atomic_json(marker, {"kind": kind, "fingerprint": fingerprint, "provenance": provenance(), **(info or {})},
                indent=1, sort_keys=True)
