"""Monte-Carlo sweeps and robustness studies of the FTIBVSC closed loop.

Public API: ``load_spec``, ``sample_vary``, ``SweepSpec``, ``run_sweep`` (returns the
table), ``summarize``/``format_summary``, ``read_table``; CLI ``ftibvs-sweep SPEC --out DIR``
(``python -m sweeps.cli``). See sweeps/spec.py for the spec keys and sweeps/runner.py for
devices, sharding, chunking and resume.
"""
from .spec import SweepSpec, Sweep, build_sweep, check_batch, load_spec, sample_vary
from .export import export_scenarios
from .store import read_table
from .summary import format_summary, summarize, wilson


def run_sweep(spec, out_dir, chunk_size=None, progress=True, **kw):
    """See ``sweeps.runner.run_sweep`` (imported lazily)."""
    from .runner import run_sweep as _run
    return _run(spec, out_dir, chunk_size=chunk_size, progress=progress, **kw)


def compare_controllers(spec, out_dir, names=None, **kw):
    """See ``sweeps.runner.compare_controllers`` (imported lazily)."""
    from .runner import compare_controllers as _cmp
    return _cmp(spec, out_dir, names, **kw)


__all__ = ["compare_controllers", "export_scenarios", "SweepSpec", "Sweep", "build_sweep", "check_batch", "load_spec", "sample_vary",
           "run_sweep", "read_table", "summarize", "format_summary", "wilson"]
