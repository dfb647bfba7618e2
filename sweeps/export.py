"""Scenarios of a finished sweep as replayable TOML files (for `ftibvs simulate` / `ftibvs animate`).

Sampling is deterministic from the spec's seed, so scenario i is rebuilt exactly rather
than stored. Noisy sweeps replay with the default noise key (the sweep's per-scenario key
is not carried by a scenario file).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

import ftibvs_jax as fj

from .build import SweepPlan
from .sampling import build_scenario
from .spec import SweepSpec, load_spec


def export_scenarios(spec, out_dir, indices=None, table=None, max_failures: int = 4, n=None) -> list[str]:
    """Write scenarios ``indices`` of the sweep (default: its first ``max_failures``
    failures, read from ``table``, the run's results) to ``out_dir/scenario_<i>.toml``."""
    spec = spec if isinstance(spec, SweepSpec) else load_spec(spec)
    if indices is None:
        if table is None:
            raise ValueError("export_scenarios needs indices or the sweep's results table")
        status = np.asarray(table["status"])
        indices = np.flatnonzero(status != 0)[:max_failures]
        n = len(status) if n is None else n
    n = spec.n if n is None else n
    indices = [int(j) for j in indices]
    for i in indices:
        if not 0 <= i < n:
            raise ValueError(f"scenario index {i} out of range [0, {n})")
    plan = SweepPlan(spec)       # only the exported scenarios are sampled (scenario i depends on i only)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    if not indices:
        return paths
    leaves, _, _, _ = plan.sample(np.asarray(indices))
    batch = build_scenario(leaves)
    groups = plan.groups(np.asarray(indices))
    for j, i in enumerate(indices):
        sc = fj.unbatched(batch, j)
        cfg = plan.configs[int(groups[j])].replace(record_every=1)
        status = "" if table is None else fj.STATUS_NAMES[int(np.asarray(table["status"])[i])]
        meta = {"name": f"{spec.name}_{i:06d}",
                "description": f"scenario {i} of sweep {spec.name!r}" + (f" (status in the sweep: {status})" if status else "")}
        p = out / f"scenario_{i:06d}.toml"
        fj.dump(p, sc, cfg, meta)
        paths.append(str(p))
    return paths
