"""The sweep runner: one jitted, vmapped chunk, sharded over every JAX device.

Devices. The batch axis of a chunk is partitioned over a 1-D ``jax.sharding.Mesh`` of all
devices (``NamedSharding(mesh, PartitionSpec("batch"))``). On CPU, XLA runs a scan on one
core per device, so give JAX one device per core *before jax is imported*::

    XLA_FLAGS=--xla_force_host_platform_device_count=2 ftibvs-sweep SPEC --out DIR
    # or, in Python before any JAX computation:
    jax.config.update("jax_num_cpu_devices", 2)

(``ftibvs-sweep --devices N`` does the latter.) On a GPU host the mesh holds the GPUs.

Multi-host. Under ``jax.distributed.initialize(...)`` the same code runs in every process:
every process samples the same chunk (deterministic from the seed), the mesh spans the
devices of all processes, each process feeds and reads back only the rows of its own
devices and writes them as its part of each chunk (``chunks/*.p{I}of{P}.npz``); process 0
waits for every part, then writes the tables, the summary and the figures.

Chunks. The scenarios of each static group (distinct SimConfig: control period, delay)
are cut into chunks of ``chunk_size`` (rounded up to a multiple of the device count); the
last chunk is padded with copies of its last scenario (results dropped), so each group
compiles once. Each chunk is sampled just before it runs (``build.SweepPlan``: memory
bounded by the chunk size whatever n). A finished chunk is written atomically; a rerun
skips it, so a killed sweep resumed with the same command ends with the same results as
an uninterrupted one, and a rerun with a larger n grows the sweep (scenario i does not
depend on n: the full chunks are kept, the partial last chunk of each group recomputed).

The chunk program (mesh, ``chunk_function``, sharded feeding and reading back) is
``sweeps.chunks``; the results table (metric columns, Assumption 1, ``assemble``) is
``sweeps.results``; both are re-exported here.
"""
from __future__ import annotations

import json
import sys
import time
import zipfile
from pathlib import Path

import jax
import numpy as np

import ftibvs_jax as fj
from ftibvs_jax import metrics
from ftibvs_jax.study import Progress, atomic_savez, atomic_write, provenance, resume_line

from . import store
from .build import SweepPlan
# re-exported: the chunk program (sweeps.chunks) and the results table (sweeps.results)
from .chunks import (CHUNK_KEYS, chunk_function, effective_chunk_size, global_array, local_rows, make_mesh,
                     plan_chunks, run_padded)
from .results import (A1_DEFAULT, A1_HINT, METRIC_COLUMNS, METRIC_NAMES, apply_assumption1, assemble,
                      assumption1_codes, metrics_table, refuse_a1)
from .sampling import SAMPLER_VERSION
from .spec import SweepSpec, check_count, load_spec

__all__ = ["run_sweep", "compare_controllers", "CHUNK_KEYS", "chunk_function", "effective_chunk_size",
           "global_array", "make_mesh", "plan_chunks", "A1_DEFAULT", "A1_HINT", "METRIC_COLUMNS", "METRIC_NAMES",
           "apply_assumption1", "assemble", "assumption1_codes"]


def run_sweep(spec, out_dir, chunk_size: int | None = None, progress: bool = True,
              n: int | None = None, plots: bool = True, devices=None, max_chunks: int | None = None,
              quiet: bool = False) -> dict:
    """Run (or resume, or grow) a sweep and return its table.

    Args:
      spec: a SweepSpec, a spec dict or a TOML path (see ``sweeps.spec.load_spec``).
      out_dir: output folder (created; resumed when it holds the same sweep; grown when it
        holds the same sweep with a smaller n: its full chunks are kept, the scenarios of
        the smaller n are the first ones of the larger).
      chunk_size: scenarios per chunk (default spec.chunk_size); fixed for a folder.
      progress: print the progress line to stderr.
      n: override spec.n.  plots: write figures.  devices: mesh devices (default all).
      max_chunks: stop after computing this many new chunks (returns None; for tests).
      quiet: do not print the summary (nor the resume line).
    Returns:
      {column: numpy array [n]}: index, group, control_period, delay, the sampled
      parameters and ``METRIC_COLUMNS`` (on every process under jax.distributed only
      process 0 returns the table; the others return None).
    Scenarios are sampled chunk by chunk (``SweepPlan``): memory is bounded by the chunk
    size, not n (the final table holds one row of numbers per scenario).
    A float64 sweep needs ``jax_enable_x64`` on (the CLI and the tests switch it; a library
    call does not): a ValueError says so otherwise. A damaged (e.g. truncated) chunk file
    is moved aside to ``*.damaged`` and its chunk recomputed.
    """
    spec = load_spec(spec)
    out = Path(out_dir)
    n = check_count("n", spec.n if n is None else n)
    chunk_size = check_count("chunk_size", spec.chunk_size if chunk_size is None else chunk_size)
    plan = SweepPlan(spec)
    a1_mode = spec.assumption1 or A1_DEFAULT
    rc = dict(spec.recheck or {})
    _check_x64(plan, rc)
    mesh = make_mesh(devices)
    csize = effective_chunk_size(chunk_size, mesh.devices.size)
    h = spec.hash()
    manifest = {"name": spec.name, "hash": h, "n": n, "chunk_size": chunk_size,
                "configs": [vars(c) for c in plan.configs], "spec": spec.to_dict(), "sampler": SAMPLER_VERSION,
                "jax": jax.__version__}
    pid = jax.process_index()
    say = (lambda msg: print(f"ftibvs-sweep: {msg}", file=sys.stderr)) if (pid == 0 and not quiet) else (lambda m: None)
    done = _open_folder(out, plan, manifest, csize, say)
    n_done = sum(idx.size for g, c, idx in plan.chunks(n, csize) if (g, c) in done) if done else 0
    if n_done:
        say(resume_line("ftibvs-sweep", out, n_done, n, "scenarios already done",
                        f"{len(done)} chunk(s); computing the other {n - n_done}").removeprefix("ftibvs-sweep: "))
    # the first chunk includes the compile: the rate counts from the next ones
    prog = Progress(n, "ftibvs-sweep", "scenarios", done=n_done, enabled=progress and pid == 0, skip_first=True)
    computed, compiled = 0, set()
    for g, c, idx in plan.chunks(n, csize):
        if (g, c) in done:
            continue
        if max_chunks is not None and computed >= max_chunks:
            prog.close()
            return None
        cfg = plan.configs[g]
        if g not in compiled and progress and pid == 0:    # said before the wait, not after it
            compiled.add(g)
            say(f"compiling the rollout of config group {g} ({csize} scenarios a chunk, {cfg.n_control} "
                f"instants, {cfg.dtype}); its first chunk includes the compile")
        _run_chunk(plan, g, c, idx, csize, mesh, a1_mode, h, out)
        computed += 1
        prog.update(idx.size)
    prog.close()
    if pid != 0:
        return None
    for g, c, _ in plan.chunks(n, csize):
        _wait_for_chunk(out, g, c)
    return _finish(spec, plan, n, out, csize, h, mesh, rc, a1_mode, say, quiet=quiet, plots=plots)


def _check_x64(plan: SweepPlan, rc: dict) -> None:
    """A float64 sweep, or a float64 recheck, needs jax_enable_x64 on (and the recheck one
    process): a ValueError that says so otherwise."""
    if any(c.dtype == "float64" for c in plan.configs) and not jax.config.jax_enable_x64:
        raise ValueError('this sweep runs in float64 (sim.dtype): call jax.config.update("jax_enable_x64", True) '
                         'first (ftibvs-sweep does), or set [sim] dtype = "float32"')
    if rc.get("float64") and jax.process_count() > 1:
        raise ValueError("recheck.float64 runs on process 0 alone: not available under jax.distributed (run the "
                         "sweep with near_margin flags only, then recheck the flagged scenarios in one process)")
    if rc.get("float64") and not jax.config.jax_enable_x64:
        raise ValueError('recheck.float64 re-runs scenarios in float64: call jax.config.update("jax_enable_x64", '
                         'True) first (ftibvs-sweep does)')


def _open_folder(out: Path, plan: SweepPlan, manifest: dict, csize: int, say) -> set:
    """Create, resume or grow the output folder (process 0; the others wait for its
    manifest) and return the finished chunks {(group, chunk)}. Growing removes the old
    partial chunks; a damaged chunk file is moved aside (said) and its chunk recomputed."""
    if jax.process_index() == 0:
        old = store.open_folder(out, manifest)
        if old is not None and old.get("n") != manifest["n"]:      # grow: the old partial chunks are recomputed
            for g, c, idx in plan.chunks(int(old["n"]), csize):
                if idx.size < csize:
                    store.remove_chunk(out, g, c)
            store.write_manifest(out, manifest)
            say(f"growing {out} from n = {old['n']} to n = {manifest['n']} (its full chunks are kept)")
    else:
        _wait_for(out / store.MANIFEST)
        store.open_folder(out, manifest, check_n=False)
    done = store.done_chunks(out)
    if jax.process_index() == 0:
        for p in store.damaged_parts(out, done):
            say(f"{p} is damaged (unreadable, or its SHA-256 is not the one in the chunk index: truncated "
                f"or altered?): moved to {p.name}.damaged, "
                "recomputing its chunk")
        done = store.done_chunks(out)
    return done


def _run_chunk(plan: SweepPlan, g: int, c: int, idx: np.ndarray, csize: int, mesh, a1_mode: str, h: str,
               out: Path) -> None:
    """Sample chunk ``c`` of group ``g`` (scenarios ``idx``), check Assumption 1, run it padded
    to ``csize`` and write this process's rows as its part of the chunk (never over a
    finished part)."""
    cfg = plan.configs[g]
    leaves, params, keys, report = plan.sample(idx)
    codes, chk = assumption1_codes(leaves, cfg)
    if a1_mode == "refuse" and not chk.ok.all():
        refuse_a1(chk, idx)
    pos = np.concatenate([np.arange(idx.size), np.full(csize - idx.size, idx.size - 1)])
    res = run_padded(chunk_function(cfg, mesh), leaves, keys, pos, cfg.dtype, mesh, plan.controller)
    part = {}
    rows = None
    for k in CHUNK_KEYS:
        r, v = local_rows(res[k])
        rows = r if rows is None else rows
        part[k] = v
    keep = rows < idx.size
    part = {k: v[keep] for k, v in part.items()}
    local = pos[rows[keep]]
    part["index"] = idx[local]
    part["assumption1"] = codes[local]
    part.update({f"p:{k}": v[local] for k, v in params.items()})
    part["hash"] = np.asarray(h)
    part["report"] = np.asarray(json.dumps(report))
    path = store.part_path(out, g, c, jax.process_index(), jax.process_count())
    if not path.exists():  # never overwrite a finished part
        store.write_part(path, part)


def _finish(spec, plan: SweepPlan, n: int, out: Path, csize: int, h: str, mesh, rc: dict, a1_mode: str, say, *,
            quiet: bool, plots: bool) -> dict:
    """Process 0, every chunk done: assemble the table, flag (and recheck) float32 verdicts
    near a margin, apply the assumption1 mode, write the table, sampling.json, the summary
    (printed unless ``quiet``) and the figures; return the table."""
    from types import SimpleNamespace

    from . import summary as summ
    table, report = assemble(plan, n, out, csize, h)
    if any(c.dtype == "float32" for c in plan.configs):
        _near_margin(table, plan, out, csize, h, mesh, rc, say)
    a1_info = apply_assumption1(table, a1_mode)
    store.write_table(out, table)
    atomic_write(out / "sampling.json", summ.json_dumps(report))
    s = summ.summarize(table, SimpleNamespace(spec=spec, configs=plan.configs, report=report, assumption1=a1_info))
    s["provenance"] = provenance(config=spec.to_dict(), seeds={"seed": spec.seed})
    atomic_write(out / "summary.json", summ.json_dumps(s))
    text = summ.format_summary(s)
    atomic_write(out / "summary.txt", text)
    if not quiet:
        print(text)
    if plots:
        from . import plots as pl
        pl.write_figures(table, None, out / "figures")
    return table


def _near_margin(table: dict, plan: SweepPlan, out: Path, csize: int, h: str, mesh, rc: dict, say) -> None:
    """Add the ``near_margin`` column of a float32 sweep (``sweeps.recheck``) and, with
    ``recheck.float64``, replace the metrics of the flagged scenarios by their float64
    run (``status_f32`` keeps the float32 status; ``recheck.npz`` caches the re-runs)."""
    from .recheck import DELTA, near_margin
    mins = np.stack([table[f"min_{k}"] for k in metrics.MARGIN_NAMES], axis=1)
    flag = near_margin(table["status"], mins, float(rc.get("delta", DELTA)), rc.get("failures", "ambiguous"))
    table["near_margin"] = flag
    if not rc.get("float64"):
        return
    idx = np.flatnonzero(flag)
    cache = out / "recheck.npz"
    data = None
    if cache.exists():
        try:
            with np.load(cache, allow_pickle=False) as z:
                if str(z["hash"]) == h and np.array_equal(z["index"], idx):
                    data = {k: z[k] for k in z.files if k not in ("hash", "index")}
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile):
            data = None
    if data is None:
        say(f"recheck: re-running {idx.size} of {table['status'].size} float32 scenarios near a margin in float64")
        data = {}
        grp = table["group"][idx]
        for g in np.unique(grp):
            gi = idx[grp == g]
            cfg = plan.configs[int(g)].replace(dtype="float64")
            fn = chunk_function(cfg, mesh)
            for a in range(0, gi.size, csize):
                sub = gi[a:a + csize]
                leaves, _, keys, _ = plan.sample(sub)
                pos = np.concatenate([np.arange(sub.size), np.full(-sub.size % mesh.devices.size, sub.size - 1)])
                res = run_padded(fn, leaves, keys, pos, "float64", mesh, plan.controller)
                for k in CHUNK_KEYS:
                    v = np.asarray(jax.device_get(res[k]))[:sub.size]
                    buf = data.setdefault(k, np.zeros((idx.size,) + v.shape[1:], v.dtype))
                    buf[np.searchsorted(idx, sub)] = v
        if idx.size:
            atomic_savez(cache, hash=np.asarray(h), index=idx, **data)
    table["status_f32"] = table["status"].copy()
    if idx.size:
        new = metrics_table(data, plan.configs, table["group"][idx])
        for k, v in new.items():
            col = np.array(table[k])          # (a writable copy)
            col[idx] = v
            table[k] = col


def _wait_for(path: Path, timeout: float = 600.0):
    t0 = time.time()
    while not Path(path).exists():
        if time.time() - t0 > timeout:
            raise TimeoutError(f"waited {timeout} s for {path}")
        time.sleep(0.05)


def _wait_for_chunk(out, g, c, timeout: float = 600.0):
    t0 = time.time()
    while not store.chunk_done(out, g, c):
        if time.time() - t0 > timeout:
            raise TimeoutError(f"waited {timeout} s for chunk g{g} c{c} from the other processes")
        time.sleep(0.05)


def compare_controllers(spec, out_dir, names=None, **kw) -> dict:
    """Run the same sweep once per controller (the spec's ``controllers`` list, or
    ``names``) into ``out_dir/<name>`` (each resumable) and return
    {name: (success rate, Wilson 95% low, high, failure counts by cause)}; also writes
    ``out_dir/controllers.md``."""
    import dataclasses

    from .summary import wilson
    spec = spec if isinstance(spec, SweepSpec) else load_spec(spec)
    names = list(names or spec.controllers)
    if not names:
        raise ValueError("no controllers to compare: give names or a `controllers = [...]` list in the spec")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows, res = [], {}
    for name in names:
        sub = dataclasses.replace(spec, controller={"name": name}, controllers=[], name=f"{spec.name}:{name}")
        table = run_sweep(sub, out / name, **kw)
        st = np.asarray(table["status"])
        ok = int(np.sum(st == 0))
        lo, hi = wilson(ok, st.size)
        causes = {fj.STATUS_NAMES[c]: int(np.sum(st == c)) for c in sorted(set(st.tolist())) if c != 0}
        res[name] = (ok / st.size, lo, hi, causes)
        rows.append(f"| {name} | {ok}/{st.size} | {ok / st.size:.3f} ({lo:.3f}-{hi:.3f}) | "
                    + (", ".join(f"{k} {v}" for k, v in causes.items()) or "-") + " |")
    md = ("| controller | ok | success rate (Wilson 95%) | failures |\n|---|---|---|---|\n"
          + "\n".join(rows) + "\n")
    atomic_write(out / "controllers.md", md)
    print(md)
    return res
