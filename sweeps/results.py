"""The results table of a sweep: its metric columns (named by ``ftibvs_jax.metrics``), the
Assumption 1 verdict of each sampled leader path and the spec's ``assumption1`` mode, and
the table assembled from the finished chunks (``assemble``). ``sweeps.runner`` re-exports
these names.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

import ftibvs_jax as fj
from ftibvs_jax import assumption1 as a1
from ftibvs_jax import metrics

from . import store
from .build import SweepPlan, merge_reports

# The table's metric columns, named by ftibvs_jax.metrics (units in metrics.UNITS).
METRIC_NAMES = tuple(f"min_{k}" for k in metrics.MARGIN_NAMES) + (
    "settle_m", "settle_n", "final_error_m", "final_error_n", "rms_error_m", "rms_error_n", "peak_v",
    "peak_omega", "effort", "ok_time")
METRIC_COLUMNS = ("status", "status_name", "event_time") + METRIC_NAMES
A1_DEFAULT = "drop"        # a sweep's default for scenarios that break Assumption 1 (spec key assumption1)
A1_HINT = ('set assumption1 = "drop" (leave them out and count them) or "flag" (keep and mark them) in the spec, '
           'or change the distributions')


def assumption1_codes(leaves: dict, cfg) -> tuple[np.ndarray, "a1.Check"]:
    """Reason codes [R] (fixed-width str; "" = holds) of Assumption 1 along each sampled
    leader path over the run (``ftibvs_jax.assumption1.check``), and the check itself."""
    chk = a1.check_leaves(leaves, cfg.duration)
    return np.asarray(chk.reason.astype(str), dtype="U40"), chk


def refuse_a1(chk, idx) -> None:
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


def metrics_table(data: dict, cfgs: list, group: np.ndarray) -> dict:
    """The metric columns (``METRIC_COLUMNS``) of the chunk arrays ``data`` (float64)."""
    st = data["status"].astype(np.int64)
    T_c = np.asarray([c.control_period for c in cfgs])[group]
    run = fj.Running(**{k: np.asarray(data[k], np.float64 if k != "n_ok" else np.int64)
                        for k in ("mins", "ints", "peaks", "settle", "final_error", "n_ok")})
    named = metrics.named(run, T_c)
    return {"status": st, "status_name": np.asarray(fj.STATUS_NAMES, dtype=object)[st],
            "event_time": np.asarray(data["event_time"], np.float64), **{k: named[k] for k in METRIC_NAMES}}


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
    table.update(metrics_table(data, cfgs, group))
    table["assumption1"] = np.asarray(data["assumption1"]).astype(object)
    for k, v in params.items():
        if k not in ("control.period", "control.delay"):
            table[k] = v
    return table, merge_reports(reports, n)
