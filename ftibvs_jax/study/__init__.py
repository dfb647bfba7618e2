"""The toolbox every study (``ftibvs simulate``, ``sweeps``, ``tuning``, ``falsify``) shares.

- ``files``: atomic writes (``atomic_write``, ``atomic_savez``, ``atomic_json``) and the
  run-folder guard ``claim_folder`` (one rule for every command: a folder written by one
  study or command is refused by another).
- ``config``: TOML config loading with paths (``base``, scenario lists) resolved relative
  to the config file and one unknown-key error (``read_config``, ``resolve_path``,
  ``check_keys``).
- ``progress``: one progress line (``Progress``).
- ``provenance``: the one provenance record of every results folder (``provenance``:
  package, jax/jaxlib versions, backend, git commit when available, command, seeds,
  configuration) and the ``--version`` line (``version_string``).
- ``cli``: what every command shares: ``add_version(parser)`` and ``run_main`` (errors as
  one line with exit code 2, Ctrl-C as one line with the resume command and exit code 130).
- ``timing``: one gradient-cost timer (``cost_ratio``): how many forward rollouts one
  gradient step is counted as.

Nothing here imports matplotlib, optax or a study package.
"""
from .config import check_keys, read_config, resolve_path, shipped_names
from .files import RUN_FILE, atomic_json, atomic_savez, atomic_write, claim_folder
from .progress import Progress
from .provenance import git_info, package_version, provenance, version_string
from .cli import add_version, resume_line, run_main
from .timing import cost_ratio

__all__ = ["check_keys", "read_config", "resolve_path", "shipped_names",
           "RUN_FILE", "atomic_json", "atomic_savez", "atomic_write", "claim_folder", "Progress", "cost_ratio",
           "git_info", "package_version", "provenance", "version_string", "add_version", "resume_line", "run_main"]
