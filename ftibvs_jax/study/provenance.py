"""Provenance of a result: what produced it, so a number in a results folder can be traced.

``provenance(config=..., seeds=...)`` is the one record every writer stores (``ftibvs
simulate`` / ``reproduce`` in ``summary.json``, every study's ``run.json`` through
``claim_folder``, the tuning ``results.json``, the falsification ``summary.json``)::

    {"package": "ftibvs-jax", "version": "0.1.0", "python": "3.12.3",
     "jax": "0.7.0", "jaxlib": "0.7.0", "backend": "cpu", "devices": 1, "x64": true,
     "git": {"commit": "829189c...", "dirty": false} | null,
     "command": ["ftibvs", "simulate", ...] | null, "time": "2026-12-16T16:50:00Z",
     "seeds": {...} | null, "config": {...} | null}

``git`` is null when the package is not imported from a git checkout (an installed
wheel, an exported tree) or when git is not on the PATH: that is never an error.
"""
from __future__ import annotations

import datetime
import functools
import platform
import subprocess
import sys
from pathlib import Path

from .._version import __version__

PACKAGE = "ftibvs-jax"


def package_version() -> str:
    """The version of ftibvs-jax (``ftibvs_jax.__version__``)."""
    return __version__


@functools.lru_cache(maxsize=1)
def git_info() -> dict | None:
    """{"commit": full hash, "dirty": tracked files modified} of the git checkout the
    package is imported from, or None (not a checkout, the package is not tracked by the
    enclosing repository, git missing or failing). Cached per process."""
    root = Path(__file__).resolve().parents[2]          # the folder holding ftibvs_jax/

    def git(*args):
        r = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10)
        if r.returncode != 0:
            raise OSError(r.stderr.strip())
        return r.stdout.strip()
    try:
        # the enclosing repository must track this package (not e.g. a project that
        # happens to hold a virtual environment with ftibvs_jax installed inside it)
        git("ls-files", "--error-unmatch", "ftibvs_jax/__init__.py")
        commit = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError, ValueError):
        return None
    return {"commit": commit, "dirty": dirty}


def versions() -> dict:
    """{"package", "version", "python", "jax", "jaxlib"} without initialising a JAX backend."""
    from importlib import metadata
    out = {"package": PACKAGE, "version": package_version(), "python": platform.python_version()}
    for name in ("jax", "jaxlib"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def version_string(prog: str) -> str:
    """``PROG 0.1.0 (jax 0.7.0, jaxlib 0.7.0, git 829189c)``: the ``--version`` line."""
    v = versions()
    g = git_info()
    git = "" if g is None else f", git {g['commit'][:10]}{'+dirty' if g['dirty'] else ''}"
    return f"{prog} {v['version']} (jax {v['jax']}, jaxlib {v['jaxlib']}{git})"


def provenance(config=None, seeds=None, command=None) -> dict:
    """The provenance record (see the module docstring).

    Args:
      config: the full configuration of the run (JSON-able: a dict, a parsed TOML), or None.
      seeds: the seeds of the run, e.g. {"noise": 3} or {"train": 0, "heldout": 1}, or None.
      command: the command line (list of str); None: ``sys.argv`` (its program as a file
        name: ``ftibvs``, ``cli.py`` under ``python -m``, ``pytest`` ...).
    Returns a JSON-able dict. Queries the JAX backend (initialising it if needed).
    """
    import jax
    if command is None and sys.argv:
        command = [Path(sys.argv[0]).name, *sys.argv[1:]]
    out = versions()
    out.update(backend=jax.default_backend(), devices=jax.device_count(), x64=bool(jax.config.jax_enable_x64),
               git=git_info(), command=None if command is None else [str(c) for c in command],
               time=datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
               seeds=seeds, config=config)
    return out
