"""The sharded chunk program of a sweep: the device mesh, the jitted and vmapped rollout of
one chunk (``chunk_function``), feeding it global arrays and reading back this process's
rows (see ``sweeps.runner`` for devices, processes and chunking; it re-exports these names).
"""
from __future__ import annotations

import functools
import math

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

import ftibvs_jax as fj

from .build import SweepPlan
from .sampling import build_scenario

CHUNK_KEYS = ("status", "event_time", "mins", "ints", "peaks", "settle", "final_error", "n_ok")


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


def run_padded(fn, leaves: dict, keys: np.ndarray, pos: np.ndarray, dtype, mesh: Mesh, controller) -> dict:
    """``fn`` (a ``chunk_function``) on the rows ``pos`` of the sampled ``leaves`` and
    ``keys`` (a chunk padded with copies of its last scenario), in ``dtype``, fed as global
    arrays sharded on the batch axis of ``mesh``."""
    shard = NamedSharding(mesh, PartitionSpec("batch"))
    sc = build_scenario({k: np.asarray(v[pos], np.dtype(dtype)) for k, v in leaves.items()})
    return fn(jax.tree_util.tree_map(lambda x: global_array(x, shard), sc), global_array(keys[pos], shard), controller)


def local_rows(arr) -> tuple[np.ndarray, np.ndarray]:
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
