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
"""
from __future__ import annotations

import functools
import json
import math
import sys
import time
import zipfile
from pathlib import Path

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

import ftibvs_jax as fj
from ftibvs_jax import assumption1 as a1
from ftibvs_jax import metrics
from ftibvs_jax.study import Progress, atomic_savez, atomic_write, provenance, resume_line

from . import store
from .build import SweepPlan, merge_reports
from .sampling import SAMPLER_VERSION, build_scenario
from .spec import SweepSpec, check_count, load_spec

# The table's metric columns, named by ftibvs_jax.metrics (units in metrics.UNITS).
METRIC_NAMES = tuple(f"min_{k}" for k in metrics.MARGIN_NAMES) + (
    "settle_m", "settle_n", "final_error_m", "final_error_n", "rms_error_m", "rms_error_n", "peak_v",
    "peak_omega", "effort", "ok_time")
METRIC_COLUMNS = ("status", "status_name", "event_time") + METRIC_NAMES
_CHUNK_KEYS = ("status", "event_time", "mins", "ints", "peaks", "settle", "final_error", "n_ok")
A1_DEFAULT = "drop"        # a sweep's default for scenarios that break Assumption 1 (spec key assumption1)
A1_HINT = ('set assumption1 = "drop" (leave them out and count them) or "flag" (keep and mark them) in the spec, '
           'or change the distributions')


def assumption1_codes(leaves: dict, cfg) -> tuple[np.ndarray, "a1.Check"]:
    """Reason codes [R] (fixed-width str; "" = holds) of Assumption 1 along each sampled
    leader path over the run (``ftibvs_jax.assumption1.check``), and the check itself."""
    chk = a1.check_leaves(leaves, cfg.duration)
    return np.asarray(chk.reason.astype(str), dtype="U40"), chk


def _refuse_a1(chk, idx) -> None:
    a1.refuse(chk, names=[f"scenario {int(i)} of the sweep" for i in idx],
              hint=f'assumption1 = "refuse"; {A1_HINT}')


def apply_assumption1(table: dict, mode: str) -> dict:
    """Apply the spec's ``assumption1`` mode to an assembled table (column ``assumption1``:
    the reason codes): "flag" keeps every row, "drop" leaves out the rows that break it,
    "refuse" raises. Returns the summary's record {mode, n, broken, by_reason, ok_broken}."""
    why = np.asarray(table["assumption1"]).astype(str)
    bad = why != ""
    st = np.asarray(table["status"])
    info = {"mode": mode, "n": int(why.size), "broken": int(bad.sum()),
            "by_reason": {r: int(np.sum(why == r)) for r in a1.REASONS if np.any(why == r)},
            "ok_broken": int(np.sum(bad & (st == 0)))}
    if mode == "refuse" and bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"scenario {int(table['index'][i])} of the sweep breaks Assumption 1 ({why[i]}; "
                         f"{int(bad.sum())} of {why.size} do); assumption1 = \"refuse\"; {A1_HINT}")
    if mode == "drop" and bad.any():
        keep = ~bad
        for k in list(table):
            v = np.asarray(table[k])
            if v.ndim and v.shape[0] == why.size:
                table[k] = v[keep]
    return info


def make_mesh(devices=None) -> Mesh:
    """A 1-D mesh named "batch" over ``devices`` (default: all devices of all processes)."""
    return Mesh(np.asarray(jax.devices() if devices is None else devices), ("batch",))


@functools.lru_cache(maxsize=None)
def chunk_function(cfg: fj.SimConfig, mesh: Mesh):
    """The jitted chunk: vmap of ``fj.rollout`` (metrics-only) sharded on the batch axis.

    (scenarios [B], keys [B, 2], controller) -> dict of [B, ...] arrays (status,
    event_time, mins, ints, peaks, settle, final_error, n_ok). The controller is an
    argument (a pytree: its switches are static, its parameters replicated), so one
    compile serves every controller of the same structure; cached per (cfg, mesh).
    """
    shard = NamedSharding(mesh, PartitionSpec("batch"))
    replicated = NamedSharding(mesh, PartitionSpec())

    def run(sc, keys, controller):
        st, m, _ = jax.vmap(lambda s, k: fj.rollout(s, cfg, controller, k))(sc, keys)
        return {"status": st.status, "event_time": st.event_time, "mins": m.mins,
                "ints": m.ints, "peaks": m.peaks, "settle": m.settle,
                "final_error": m.final_error, "n_ok": m.n_ok}

    return jax.jit(run, in_shardings=(shard, shard, replicated), out_shardings=shard)


def global_array(x: np.ndarray, sharding: NamedSharding):
    # Each process provides the shards of its own devices (all processes hold x).
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def _local_rows(arr) -> tuple[np.ndarray, np.ndarray]:
    """(row indices, values) of the shards of ``arr`` addressable by this process."""
    rows, vals, seen = [], [], set()
    for s in arr.addressable_shards:
        sl = s.index[0]
        start = 0 if sl.start is None else sl.start
        if start in seen:
            continue  # a replicated shard
        seen.add(start)
        data = np.asarray(s.data)
        rows.append(np.arange(start, start + data.shape[0]))
        vals.append(data)
    order = np.argsort([r[0] for r in rows])
    return np.concatenate([rows[i] for i in order]), np.concatenate([vals[i] for i in order])


def plan_chunks(sweep, chunk_size: int, n: int | None = None) -> list:
    """[(group, chunk id, global indices)] of a ``Sweep`` (or ``SweepPlan`` with ``n``):
    chunk c of group g = the scenarios c*chunk_size .. of group g, in index order."""
    if isinstance(sweep, SweepPlan):
        return list(sweep.chunks(int(n), chunk_size))
    plan = []
    for g in range(len(sweep.configs)):
        idx = np.flatnonzero(sweep.group == g)
        for c in range(math.ceil(idx.size / chunk_size)):
            plan.append((g, c, idx[c * chunk_size:(c + 1) * chunk_size]))
    return plan


def effective_chunk_size(chunk_size: int, n_devices: int) -> int:
    return int(math.ceil(chunk_size / n_devices) * n_devices)


def _metrics_table(data: dict, cfgs: list, group: np.ndarray) -> dict:
    """The metric columns (``METRIC_COLUMNS``) of the chunk arrays ``data`` (float64)."""
    st = data["status"].astype(np.int64)
    T_c = np.asarray([c.control_period for c in cfgs])[group]
    run = fj.Running(**{k: np.asarray(data[k], np.float64 if k != "n_ok" else np.int64)
                        for k in ("mins", "ints", "peaks", "settle", "final_error", "n_ok")})
    named = metrics.named(run, T_c)
    return {"status": st, "status_name": np.asarray(fj.STATUS_NAMES, dtype=object)[st],
            "event_time": np.asarray(data["event_time"], np.float64), **{k: named[k] for k in METRIC_NAMES}}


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
    from types import SimpleNamespace

    from . import summary as summ

    spec = load_spec(spec)
    out = Path(out_dir)
    n = check_count("n", spec.n if n is None else n)
    chunk_size = check_count("chunk_size", spec.chunk_size if chunk_size is None else chunk_size)
    plan = SweepPlan(spec)
    a1_mode = spec.assumption1 or A1_DEFAULT
    if any(c.dtype == "float64" for c in plan.configs) and not jax.config.jax_enable_x64:
        raise ValueError('this sweep runs in float64 (sim.dtype): call jax.config.update("jax_enable_x64", True) '
                         'first (ftibvs-sweep does), or set [sim] dtype = "float32"')
    rc = dict(spec.recheck or {})
    if rc.get("float64") and jax.process_count() > 1:
        raise ValueError("recheck.float64 runs on process 0 alone: not available under jax.distributed (run the "
                         "sweep with near_margin flags only, then recheck the flagged scenarios in one process)")
    if rc.get("float64") and not jax.config.jax_enable_x64:
        raise ValueError('recheck.float64 re-runs scenarios in float64: call jax.config.update("jax_enable_x64", '
                         'True) first (ftibvs-sweep does)')
    mesh = make_mesh(devices)
    n_dev = mesh.devices.size
    csize = effective_chunk_size(chunk_size, n_dev)
    h = spec.hash()
    manifest = {"name": spec.name, "hash": h, "n": n, "chunk_size": chunk_size,
                "configs": [vars(c) for c in plan.configs], "spec": spec.to_dict(), "sampler": SAMPLER_VERSION,
                "jax": jax.__version__}
    pid, nproc = jax.process_index(), jax.process_count()
    say = (lambda msg: print(f"ftibvs-sweep: {msg}", file=sys.stderr)) if (pid == 0 and not quiet) else (lambda m: None)
    if pid == 0:
        old = store.open_folder(out, manifest)
        if old is not None and old.get("n") != n:           # grow: the old partial chunks are recomputed
            for g, c, idx in plan.chunks(int(old["n"]), csize):
                if idx.size < csize:
                    store.remove_chunk(out, g, c)
            store.write_manifest(out, manifest)
            say(f"growing {out} from n = {old['n']} to n = {n} (its full chunks are kept)")
    else:
        _wait_for(out / store.MANIFEST)
        store.open_folder(out, manifest, check_n=False)
    done = store.done_chunks(out)
    if pid == 0:
        for p in store.damaged_parts(out, done):
            say(f"{p} is damaged (unreadable, or its SHA-256 is not the one in the chunk index: truncated "
                f"or altered?): moved to {p.name}.damaged, "
                "recomputing its chunk")
        done = store.done_chunks(out)
    n_done = sum(idx.size for g, c, idx in plan.chunks(n, csize) if (g, c) in done) if done else 0
    if n_done:
        say(resume_line("ftibvs-sweep", out, n_done, n, "scenarios already done",
                        f"{len(done)} chunk(s); computing the other {n - n_done}").removeprefix("ftibvs-sweep: "))
    # the first chunk includes the compile: the rate counts from the next ones
    prog = Progress(n, "ftibvs-sweep", "scenarios", done=n_done, enabled=progress and pid == 0, skip_first=True)
    shard = NamedSharding(mesh, PartitionSpec("batch"))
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
        leaves, params, keys, report = plan.sample(idx)
        codes, chk = assumption1_codes(leaves, cfg)
        if a1_mode == "refuse" and not chk.ok.all():
            _refuse_a1(chk, idx)
        pos = np.concatenate([np.arange(idx.size), np.full(csize - idx.size, idx.size - 1)])
        sc = build_scenario({k: np.asarray(v[pos], np.dtype(cfg.dtype)) for k, v in leaves.items()})
        fn = chunk_function(cfg, mesh)
        res = fn(jax.tree_util.tree_map(lambda x: global_array(x, shard), sc), global_array(keys[pos], shard),
                 plan.controller)
        part = {}
        rows = None
        for k in _CHUNK_KEYS:
            r, v = _local_rows(res[k])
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
        path = store.part_path(out, g, c, pid, nproc)
        if not path.exists():  # never overwrite a finished part
            store.write_part(path, part)
        computed += 1
        prog.update(idx.size)
    prog.close()
    if pid != 0:
        return None
    for g, c, _ in plan.chunks(n, csize):
        _wait_for_chunk(out, g, c)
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
        shard = NamedSharding(mesh, PartitionSpec("batch"))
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
                sc = build_scenario({k: np.asarray(v[pos], np.float64) for k, v in leaves.items()})
                res = fn(jax.tree_util.tree_map(lambda x: global_array(x, shard), sc), global_array(keys[pos], shard),
                         plan.controller)
                for k in _CHUNK_KEYS:
                    v = np.asarray(jax.device_get(res[k]))[:sub.size]
                    buf = data.setdefault(k, np.zeros((idx.size,) + v.shape[1:], v.dtype))
                    buf[np.searchsorted(idx, sub)] = v
        if idx.size:
            atomic_savez(cache, hash=np.asarray(h), index=idx, **data)
    table["status_f32"] = table["status"].copy()
    if idx.size:
        new = _metrics_table(data, plan.configs, table["group"][idx])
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


def assemble(plan: SweepPlan, n: int, out: Path, csize: int, h: str) -> tuple[dict, dict]:
    """Read every finished chunk back into one table in scenario-index order; returns
    (table, merged sampling report)."""
    data, params, reports = {}, {}, []
    group = np.zeros(n, np.int64)
    for g, c, idx in plan.chunks(n, csize):
        ch = store.read_chunk(out, g, c)
        if str(ch["hash"]) != h:
            raise ValueError(f"chunk g{g} c{c} in {out} belongs to another sweep (hash {ch['hash']})")
        if not np.array_equal(ch["index"], idx):
            raise ValueError(f"chunk g{g} c{c} in {out} holds scenarios {ch['index'][:4]}..., expected "
                             f"{idx[:4]}...: the folder was written with another chunking")
        group[idx] = g
        reports.append(json.loads(str(ch["report"])))
        if "assumption1" not in ch:           # a chunk written before the check: check it now
            ch = dict(ch)
            ch["assumption1"] = assumption1_codes(plan.sample(idx)[0], plan.configs[g])[0]
        for k, v in ch.items():
            if k in ("hash", "report", "index"):
                continue
            dst = params if k.startswith("p:") else data
            name = k[2:] if k.startswith("p:") else k
            buf = dst.get(name)
            if buf is None:
                buf = dst[name] = np.zeros((n,) + v.shape[1:], np.float64 if v.dtype.kind == "f" else v.dtype)
            buf[idx] = v
    cfgs = plan.configs
    table = {"index": np.arange(n), "group": group,
             "control_period": np.asarray([c.control_period for c in cfgs])[group],
             "delay": np.asarray([c.delay for c in cfgs], np.int64)[group]}
    table.update(_metrics_table(data, cfgs, group))
    table["assumption1"] = np.asarray(data["assumption1"]).astype(object)
    for k, v in params.items():
        if k not in ("control.period", "control.delay"):
            table[k] = v
    return table, merge_reports(reports, n)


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
