"""The output folder of a sweep: manifest, atomic chunk files, CSV/NPZ results.

Layout of ``OUT``::

    run.json                      kind "sweep", spec hash (fingerprint), name, n, chunk size,
                                  groups, the spec (``ftibvs_jax.study.claim_folder``)
    chunks/g{G:03d}_c{C:06d}.p{I}of{P}.npz
                                  one finished chunk (part I of P processes): global
                                  scenario indices, the metrics and the sampled
                                  parameters (``p:<column>``) of those scenarios, and
                                  the chunk's sampling report
    chunks/sha256.p{I}of{P}.txt   the index of process I: one line "FILE SHA256" per part
                                  it wrote (appended before the part is moved into place)
    results.csv, results.npz      one row per scenario (written at the end)
    summary.json, summary.txt     success rate, failure causes, quantiles
    sampling.json                 what the sampler rejected and why (written at the end)
    figures/*.png                 histograms, failure rate per parameter, 2-D map

Every file is written to a temporary name and moved into place with ``os.replace``, so
a killed run leaves either a complete chunk or none; a finished chunk is never rewritten.
On resume a part is trusted only when it reads as a chunk and its SHA-256 is the one the
index recorded: a part altered (still loadable, or with an array removed), truncated, or
missing from the index is moved aside to ``NAME.damaged`` and its chunk recomputed. (A
folder written before the index existed has no index file: its parts are trusted when
every array of a part is there with one row per scenario, so its work is not lost.)
"""
from __future__ import annotations

import glob
import hashlib
import os
import re
import zipfile
from pathlib import Path

import numpy as np

from ftibvs_jax.study import RUN_FILE, atomic_json, atomic_savez, atomic_write, claim_folder
from ftibvs_jax.study.files import replacing

MANIFEST = RUN_FILE
_PART = re.compile(r"^g(\d+)_c(\d+)\.p(\d+)of(\d+)\.npz$")


def open_folder(out: Path, manifest: dict, check_n: bool = True) -> dict | None:
    """Create ``out`` for this sweep, or check that it holds the same sweep
    (``ftibvs_jax.study.claim_folder``, kind "sweep", the spec hash as fingerprint).

    Returns the folder's previous manifest (None for a new folder). Raises ValueError when
    the folder holds another command's run, a different sweep (another spec hash), the
    same sweep chunked differently, or with a larger n (a sweep grows, never shrinks);
    nothing in it is touched then. A smaller n in the folder is a sweep to grow (the
    caller updates the manifest with ``write_manifest``).
    """
    out = Path(out)
    old = claim_folder(out, "sweep", manifest["hash"], {k: v for k, v in manifest.items() if k != "hash"})
    if old is not None:
        if old.get("chunk_size") != manifest["chunk_size"]:
            raise ValueError(f"output folder {out} holds this sweep with chunk_size = {old.get('chunk_size')}, "
                             f"not {manifest['chunk_size']}: rerun with the same chunk_size (its chunks are kept)")
        if check_n and int(old.get("n", 0)) > manifest["n"]:
            raise ValueError(f"output folder {out} holds this sweep with n = {old.get('n')}, more than "
                             f"n = {manifest['n']}: a sweep can grow (a larger --n keeps its chunks) but not "
                             f"shrink; rerun with --n {old.get('n')} or choose another --out")
    (out / "chunks").mkdir(parents=True, exist_ok=True)
    return old


def write_manifest(out: Path, manifest: dict) -> None:
    """Rewrite run.json with ``manifest`` (the sweep grew)."""
    atomic_json(Path(out) / MANIFEST, {"kind": "sweep", "fingerprint": manifest["hash"],
                                       **{k: v for k, v in manifest.items() if k != "hash"}},
                indent=1, sort_keys=True)


def part_path(out: Path, g: int, c: int, pid: int, nproc: int) -> Path:
    return Path(out) / "chunks" / f"g{g:03d}_c{c:06d}.p{pid}of{nproc}.npz"


def _parts(out: Path) -> dict:
    """{(g, c): {P: {pid: path}}} of every chunk part file in ``out/chunks`` (one listing)."""
    parts: dict = {}
    d = Path(out) / "chunks"
    if not d.is_dir():
        return parts
    for name in os.listdir(d):
        m = _PART.match(name)
        if m:
            g, c, i, P = (int(x) for x in m.groups())
            parts.setdefault((g, c), {}).setdefault(P, {})[i] = d / name
    return parts


def done_chunks(out: Path) -> set:
    """{(g, c)} of the chunks whose parts of some process count are all on disk."""
    return {gc for gc, byP in _parts(out).items() if any(set(f) == set(range(P)) for P, f in byP.items())}


def chunk_done(out: Path, g: int, c: int) -> bool:
    """True when every part of some process count is on disk."""
    parts = {}
    for p in glob.glob(str(Path(out) / "chunks" / f"g{g:03d}_c{c:06d}.p*of*.npz")):
        m = _PART.match(os.path.basename(p))
        if m:
            parts.setdefault(int(m.group(4)), set()).add(int(m.group(3)))
    return any(ids == set(range(P)) for P, ids in parts.items())


def remove_chunk(out: Path, g: int, c: int) -> None:
    """Delete every part of chunk (g, c) (a partial last chunk of a sweep that grows)."""
    for byP in _parts(out).get((g, c), {}).values():
        for p in byP.values():
            p.unlink(missing_ok=True)


def _sha256(p: Path) -> str:
    h = hashlib.sha256()
    with open(p, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _index_path(part: Path) -> Path:
    m = _PART.match(part.name)
    return part.with_name(f"sha256.p{m.group(3)}of{m.group(4)}.txt")


def write_part(path: Path, part: dict) -> None:
    """Write one chunk part atomically; its SHA-256 is appended to its process's index
    before the part is moved into place (a part on disk always has its line)."""
    path = Path(path)
    with replacing(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **part)
            fh.flush()
            os.fsync(fh.fileno())
        with open(_index_path(path), "a") as fh:
            fh.write(f"{path.name} {_sha256(tmp)}\n")
            fh.flush()
            os.fsync(fh.fileno())


def _index(out: Path) -> dict:
    """{part file name: SHA-256} from every process's index (the last line of a name wins;
    a line cut short by a kill is ignored)."""
    sums = {}
    for f in sorted((Path(out) / "chunks").glob("sha256.p*of*.txt")):
        for line in f.read_text().splitlines():
            name, _, digest = line.partition(" ")
            if len(digest) == 64:
                sums[name] = digest
    return sums


# the arrays every part holds (a folder written before the SHA-256 index is checked by them)
_PART_KEYS = {"index", "hash", "status", "event_time", "mins", "ints", "peaks", "settle", "final_error", "n_ok"}


def _readable(p: Path, sums: dict) -> bool:
    try:
        if p.name in sums or _index_path(p).exists():
            if sums.get(p.name) != _sha256(p):
                return False
        with np.load(p, allow_pickle=False) as z:
            rows = z["index"].shape
            # an index file records every part of its process: a part with no index file is
            # one of a folder written before the index, trusted when every array is there
            return _PART_KEYS <= set(z.files) and all(z[k].shape[:1] == rows for k in _PART_KEYS - {"hash"})
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError):
        return False


def damaged_parts(out: Path, chunks=None) -> list[Path]:
    """Move every part file (of ``chunks``, default all) that is unreadable or whose SHA-256
    is not the one in the index aside to ``NAME.damaged`` (then its chunk is no longer done
    and is recomputed); returns them."""
    bad, sums = [], _index(out)
    for gc, byP in _parts(out).items():
        if chunks is not None and gc not in chunks:
            continue
        for files in byP.values():
            for p in files.values():
                if not _readable(p, sums):
                    os.replace(p, p.with_name(p.name + ".damaged"))
                    bad.append(p)
    return bad


def read_chunk(out: Path, g: int, c: int) -> dict:
    """The concatenated parts of one finished chunk (rows in global-index order); the
    0-d entries (hash, report) are taken from part 0. A file that cannot be read is a
    ValueError naming it (delete it and rerun the same command: its chunk is recomputed)."""
    for P, files in sorted(_parts(out).get((g, c), {}).items()):
        if set(files) == set(range(P)):
            data = []
            for i in range(P):
                try:
                    with np.load(files[i], allow_pickle=False) as z:
                        data.append({k: z[k] for k in z.files})
                except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
                    raise ValueError(f"chunk file {files[i]} is damaged ({type(exc).__name__}): delete it and "
                                     f"rerun the same command (its chunk is recomputed)") from None
            cat = {k: np.concatenate([d[k] for d in data]) for k in data[0] if data[0][k].ndim}
            order = np.argsort(cat["index"], kind="stable")
            cat = {k: v[order] for k, v in cat.items()}
            cat.update({k: v for k, v in data[0].items() if not v.ndim})
            return cat
    raise FileNotFoundError(f"chunk g{g} c{c} is not finished in {out}")


def _fmt_col(v: np.ndarray) -> list[str]:
    if v.dtype.kind in "iub":
        return [str(int(x)) for x in v]
    if v.dtype.kind == "f":
        return [repr(float(x)) for x in v]
    return [str(x) for x in v]


def write_table(out: Path, table: dict) -> None:
    """results.csv (repr floats: exact and deterministic) and results.npz."""
    cols = list(table)
    n = len(next(iter(table.values())))
    text = [",".join(cols)]
    fmt = [_fmt_col(np.asarray(table[c])) for c in cols]
    for i in range(n):
        text.append(",".join(f[i] for f in fmt))
    atomic_write(Path(out) / "results.csv", "\n".join(text) + "\n")
    arrays = {c: (np.asarray(v).astype(str) if np.asarray(v).dtype == object else np.asarray(v))
              for c, v in table.items()}
    atomic_savez(Path(out) / "results.npz", **arrays)


def read_table(path: Path) -> dict:
    """Read results.npz (or the folder holding it) back into {column: array}."""
    p = Path(path)
    if p.is_dir():
        p = p / "results.npz"
    with np.load(p) as z:
        return {k: z[k] for k in z.files}
