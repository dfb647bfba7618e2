"""Monte-Carlo sweeps and robustness studies of the FTIBVSC closed loop.

Modules: ``sampling`` (the ``[vary]`` language: leaf paths, modes, coupled entries; drawing
a batch: ``sample_vary``), ``dists`` (its distributions), ``streams`` (the random streams),
``spec`` (the spec schema, ``load_spec``), ``build`` (sampling any chunk of a sweep:
``SweepPlan``; all of it: ``build_sweep``), ``recheck`` (float32 verdicts near a margin), ``runner``
(sharded, chunked, resumable runs), ``chunks`` (its sharded chunk program), ``results`` (the
results table: metric columns, Assumption 1, assembling the chunks), ``store`` (the output folder), ``summary``, ``plots``,
``export`` (failures as replayable TOML), ``cli`` (``ftibvs-sweep SPEC --out DIR``).
"""
from .sampling import (LeafPath, as_key, broadcast_number, broadcast_scenario, build_scenario, check_dist,
                       parse_path, path_key, sample_vary)
from .spec import SweepSpec, load_spec
from .build import Sweep, SweepPlan, build_sweep
from .export import export_scenarios
from .store import read_table
from .summary import format_summary, summarize, wilson


def run_sweep(spec, out_dir, chunk_size=None, progress=True, **kw):
    """See ``sweeps.runner.run_sweep`` (imported lazily: it sets up devices)."""
    from .runner import run_sweep as _run
    return _run(spec, out_dir, chunk_size=chunk_size, progress=progress, **kw)


def compare_controllers(spec, out_dir, names=None, **kw):
    """See ``sweeps.runner.compare_controllers`` (imported lazily)."""
    from .runner import compare_controllers as _cmp
    return _cmp(spec, out_dir, names, **kw)


__all__ = ["LeafPath", "as_key", "broadcast_number", "broadcast_scenario", "build_scenario", "check_dist",
           "parse_path", "path_key", "sample_vary", "SweepSpec", "load_spec", "Sweep", "SweepPlan", "build_sweep",
           "export_scenarios", "read_table", "format_summary", "summarize", "wilson", "run_sweep",
           "compare_controllers"]
