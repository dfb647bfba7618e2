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
Every command that writes a folder claims it (simulate, reproduce, compare, the sweep, its
``--controllers`` comparison, tune, falsify), so none writes into a user's folder or another
command's.

Temporary files get unique hidden names (``tempfile.mkstemp``: ``.NAME.XXXXXXXX.tmp``) in the
destination folder and are removed when the write fails, so no user file beside the output
is touched. ``folder_lock`` makes a long run (sweep, tune, falsify) own its folder while it
runs: a second run started into the same folder stops at once.
"""
from __future__ import annotations

import contextlib
import json
import os
import socket
import tempfile
from pathlib import Path

import numpy as np

RUN_FILE = "run.json"
LOCK_FILE = ".ftibvs.lock"


def temp_path(path, suffix: str = ".tmp") -> Path:
    """A new empty file with a unique hidden name beside ``path`` (``.NAME.XXXXXXXX`` +
    ``suffix``, created with O_EXCL): it never collides with a user's file."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent if str(path.parent) else ".", prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    return Path(tmp)


@contextlib.contextmanager
def replacing(path, suffix: str = ".tmp"):
    """Yield a temporary path beside ``path``; moved onto ``path`` when the block ends
    normally, removed when it raises."""
    tmp = temp_path(path, suffix)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write(path, data: bytes | str) -> None:
    """Write ``data`` (str as UTF-8) to ``path`` atomically (temporary file + fsync + os.replace)."""
    with replacing(path) as tmp, open(tmp, "wb") as fh:
        fh.write(data.encode() if isinstance(data, str) else data)
        fh.flush()
        os.fsync(fh.fileno())


def atomic_savez(path, **arrays) -> None:
    """``np.savez`` to ``path`` atomically."""
    with replacing(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
        fh.flush()
        os.fsync(fh.fileno())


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
      kind: the command writing it ("simulate", "reproduce", "compare", "sweep",
        "sweep-controllers", "tune", "falsify", "falsify-estimate").
      fingerprint: what identifies a resumable run (a spec or config hash); None: any run
        of this kind may write the folder again.
      info: more JSON-able fields for ``run.json`` (name, config, seeds, ...); the
        ``provenance`` field is added here.
    Returns:
      the previous ``run.json`` dict when the folder already held this run, else None
      (the folder was created or was empty, and ``run.json`` was written).
    Raises:
      ValueError when ``out`` is a file, holds a run of another kind or another
      fingerprint, is not empty and holds no ``run.json``, or cannot be written (an
      OSError such as PermissionError, as one line). Nothing in it is touched then.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"output folder {out} exists and is not a folder")
    marker = out / RUN_FILE
    try:
        if marker.exists():
            try:
                old = json.loads(marker.read_text())
                old = old if isinstance(old, dict) else {}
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
            _probe(out)
            if fingerprint is None:           # a non-resumable run of the same kind: rewrite the marker
                _write_marker(marker, kind, None, info)
            return old
        if out.exists() and any(not p.name.startswith(".") for p in out.iterdir()):
            raise ValueError(f"output folder {out} is not empty and holds no {RUN_FILE}: not a folder written by an "
                             f"ftibvs command; choose another --out")
        out.mkdir(parents=True, exist_ok=True)
        _probe(out)
        _write_marker(marker, kind, fingerprint, info)
    except OSError as exc:
        raise _os_error(out, exc) from None
    return None


def _os_error(out, exc: OSError, flag: str = "output folder") -> ValueError:
    return ValueError(f"{flag} {out}: cannot write there ({exc.strerror or exc}); give a writable folder")


def _probe(folder: Path) -> None:
    """Create and remove a file in ``folder``: an OSError when it is not writable."""
    temp_path(folder / "write_test").unlink()


def out_path(value, flag: str = "--out") -> Path:
    """``value`` as an output path; an empty (or blank) one is a ValueError naming ``flag``
    (it would write into the working directory)."""
    if not str(value).strip():
        raise ValueError(f"{flag}: an empty path is not an output path; give a folder or file name "
                         f"(use --out . for the working directory)")
    return Path(value)


def check_out_dir(path, flag: str = "--out") -> Path:
    """Create the output folder ``path`` if needed and check that files can be written in it,
    BEFORE any simulation runs; an empty path, a path that is a file, lies under a file, or
    is not writable is a ValueError naming the flag and the path."""
    p = out_path(path, flag)
    if p.exists() and not p.is_dir():
        raise ValueError(f"{flag} {path}: is a file, not a folder; give a folder path (it is created if needed)")
    for parent in p.parents:
        if parent.exists() and not parent.is_dir():
            raise ValueError(f"{flag} {path}: {parent} is a file, so no folder can be created under it; "
                             f"give another folder")
    try:
        p.mkdir(parents=True, exist_ok=True)
        _probe(p)
    except OSError as exc:
        raise _os_error(path, exc, flag) from None
    return p


def check_out_file(path, flag: str = "--out", example: str = "run.gif") -> Path:
    """The same check for an output FILE: its folder must be writable, the path no folder."""
    p = out_path(path, flag)
    if p.is_dir():
        raise ValueError(f"{flag} {path}: is a folder; give a file path such as {p / example}")
    check_out_dir(p.parent if str(p.parent) else ".", flag=f"{flag} {path}: its folder")
    return p


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:                  # e.g. PermissionError: it exists, owned by another user
        return True
    return True


@contextlib.contextmanager
def folder_lock(out, flag: str = "--out"):
    """Own the output folder ``out`` while the block runs: ``out/.ftibvs.lock`` (created
    with O_EXCL) holds "PID HOST". Another live process's lock is a ValueError at once (two
    runs into one folder); a lock whose process is gone (same host) is stale and taken over.
    The folder is created (an empty or unwritable ``out`` is a ValueError naming ``flag``);
    the lock is removed when the block ends, and the folders created here too if the block
    left them empty (a run refused by a later check leaves nothing)."""
    out = out_path(out, flag)
    lock = out / LOCK_FILE
    me = f"{os.getpid()} {socket.gethostname()}"
    try:
        if out.exists() and not out.is_dir():
            raise ValueError(f"{flag} {out}: is a file, not a folder; give a folder path")
        new = [p for p in (out, *out.parents) if not p.exists()]
        out.mkdir(parents=True, exist_ok=True)
        for attempt in range(2):
            try:
                fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
                break
            except FileExistsError:
                try:
                    pid_s, _, host = lock.read_text().strip().partition(" ")
                    pid = int(pid_s)
                except (OSError, ValueError):
                    pid, host = None, "?"
                if attempt or pid is None or host != socket.gethostname() or _pid_alive(pid):
                    raise ValueError(f"{flag} {out}: another run is writing this folder (process "
                                     f"{'?' if pid is None else pid} on {host or '?'}, see {lock}); wait for it to "
                                     f"end or choose another --out (delete {LOCK_FILE} if no such run is alive)"
                                     ) from None
                lock.unlink(missing_ok=True)          # stale: its process is gone
        with os.fdopen(fd, "w") as fh:
            fh.write(me + "\n")
    except OSError as exc:
        raise _os_error(out, exc, flag) from None
    try:
        yield out
    finally:
        with contextlib.suppress(OSError):
            if lock.read_text().strip() == me:
                lock.unlink()
            for p in new:                     # deepest first; stops at the first one not empty
                p.rmdir()


def _write_marker(marker: Path, kind: str, fingerprint, info) -> None:
    from .provenance import provenance
    atomic_json(marker, {"kind": kind, "fingerprint": fingerprint, "provenance": provenance(), **(info or {})},
                indent=1, sort_keys=True)
