"""Summaries of a sweep table: success rate (Wilson 95 % interval), failure causes,
quantiles of the metrics, success per static group and per grid value."""
from __future__ import annotations

import json
import math

import numpy as np

import ftibvs_jax as fj

QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)
QUANTITY_COLUMNS = ("event_time", "min_leader", "min_obstacle", "min_occlusion", "min_boundary", "settle_m",
                    "settle_n", "final_error_m", "final_error_n", "rms_error_m", "rms_error_n", "peak_v",
                    "peak_omega")   # names of ftibvs_jax.metrics


def wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k/n (95 % by default)."""
    if n == 0:
        return (float("nan"), float("nan"))
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def _quantiles(v: np.ndarray) -> dict:
    v = np.asarray(v, np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"n": 0}
    q = np.quantile(v, QUANTILES)
    return {"n": int(v.size), "mean": float(v.mean()), **{f"q{int(100 * a):02d}": float(x) for a, x in zip(QUANTILES, q)}}


def summarize(table: dict, sweep=None) -> dict:
    """A JSON-able summary of a sweep table."""
    st = np.asarray(table["status"])
    n = int(st.size)
    k = int(np.sum(st == 0))
    lo, hi = wilson(k, n)
    causes = {}
    for code in sorted(set(st.tolist()) - {0}):
        sel = st == code
        et = np.asarray(table["event_time"])[sel]
        causes[fj.STATUS_NAMES[code]] = {"count": int(sel.sum()), "fraction": float(sel.mean()),
                                         "median_event_time": float(np.nanmedian(et))}
    ok = st == 0
    out = {"name": getattr(getattr(sweep, "spec", None), "name", None), "n": n, "successes": k,
           "success_rate": k / n if n else float("nan"), "wilson95": [lo, hi], "failures": causes,
           "quantiles_all": {c: _quantiles(np.asarray(table[c])) for c in QUANTITY_COLUMNS if c in table},
           "quantiles_ok": {c: _quantiles(np.asarray(table[c])[ok]) for c in QUANTITY_COLUMNS
                            if c in table and c != "event_time"}}
    groups = {}
    if sweep is not None and len(sweep.configs) > 1:
        for g, cfg in enumerate(sweep.configs):
            sel = np.asarray(table["group"]) == g
            kk, nn = int(np.sum(st[sel] == 0)), int(sel.sum())
            if not nn:
                continue
            groups[f"T_c={cfg.control_period:g}s delay={cfg.delay}"] = {
                "n": nn, "success_rate": kk / nn if nn else float("nan"), "wilson95": list(wilson(kk, nn)),
                "failures": {fj.STATUS_NAMES[c]: int(np.sum(st[sel] == c)) for c in sorted(set(st[sel].tolist()) - {0})}}
    out["groups"] = groups
    # success rate per value of every discrete parameter column (grids, choices)
    per = {}
    for c, v in table.items():
        if "." not in c:
            continue
        v = np.asarray(v)
        u = np.unique(v)
        if 1 < u.size <= 12:
            per[c] = {repr(float(x)): {"n": int(np.sum(v == x)), "success_rate": float(np.mean(st[v == x] == 0)),
                                       "wilson95": list(wilson(int(np.sum(st[v == x] == 0)), int(np.sum(v == x))))}
                      for x in u}
    out["per_value"] = per
    if sweep is not None:
        out["sampling"] = sweep.report
    a1 = getattr(sweep, "assumption1", None)
    if a1 is None and "assumption1" in table:       # a table read back: its flagged rows
        why = np.asarray(table["assumption1"]).astype(str)
        a1 = {"mode": "flag", "n": n, "broken": int(np.sum(why != "")),
              "by_reason": {r: int(np.sum(why == r)) for r in sorted(set(why.tolist()) - {""})},
              "ok_broken": int(np.sum((why != "") & ok))}
    if a1 is not None:
        a1 = dict(a1)
        if a1["mode"] == "flag":                    # the success rate of the scenarios that keep it
            why = np.asarray(table["assumption1"]).astype(str)
            kk, nn = int(np.sum(ok & (why == ""))), int(np.sum(why == ""))
            a1["holds"] = {"n": nn, "successes": kk, "success_rate": kk / nn if nn else float("nan"),
                           "wilson95": list(wilson(kk, nn))}
        out["assumption1"] = a1
    return out


def format_assumption1(a1: dict) -> str | None:
    """The summary's Assumption 1 line (None when every scenario keeps it)."""
    if not a1 or not a1.get("broken"):
        return None
    why = ", ".join(f"{k} {v}" for k, v in a1["by_reason"].items())
    head = (f"Assumption 1: {a1['broken']} of {a1['n']} scenarios break it ({why}; the leader's path through or "
            f"too near an obstacle, ftibvs_jax.assumption1); {a1['ok_broken']} of them ended ok")
    if a1["mode"] == "drop":
        return head + (f"; left out of the table and of the success rate (assumption1 = \"drop\"; "
                       f"\"flag\" keeps and marks them)")
    h = a1.get("holds", {})
    rate = (f"; success rate of the {h['n']} that keep it {h['success_rate']:.4f} "
            f"(Wilson 95% CI {h['wilson95'][0]:.4f} - {h['wilson95'][1]:.4f})") if h.get("n") else ""
    return head + "; kept and flagged in column assumption1 (counted above)" + rate


def _f(x, w=9):
    return f"{x:{w}.4g}" if isinstance(x, float) else f"{x!s:>{w}}"


def format_summary(s: dict) -> str:
    """The printed summary."""
    lines = [f"sweep {s.get('name')!r}: {s['n']} scenarios",
             f"success rate {s['success_rate']:.4f}  (Wilson 95% CI {s['wilson95'][0]:.4f} - {s['wilson95'][1]:.4f}; "
             f"{s['successes']}/{s['n']})"]
    if s["failures"]:
        lines.append("failure causes:")
        for name, d in sorted(s["failures"].items(), key=lambda kv: -kv[1]["count"]):
            lines.append(f"  {name:20s} {d['count']:7d}  ({100 * d['fraction']:5.1f}%)  median first-event time "
                         f"{d['median_event_time']:.3g} s")
    if s.get("groups"):
        lines.append("by control group:")
        for g, d in s["groups"].items():
            fl = ", ".join(f"{k} {v}" for k, v in d["failures"].items())
            lines.append(f"  {g:28s} n={d['n']:6d}  success {d['success_rate']:.3f} "
                         f"[{d['wilson95'][0]:.3f}, {d['wilson95'][1]:.3f}]  {fl}")
    for c, d in s.get("per_value", {}).items():
        if c.startswith("control."):
            continue
        lines.append(f"by {c}:")
        for x, dd in d.items():
            lines.append(f"  {x:>12s}  n={dd['n']:6d}  success {dd['success_rate']:.3f} "
                         f"[{dd['wilson95'][0]:.3f}, {dd['wilson95'][1]:.3f}]")
    hdr = "  ".join(f"{h:>9s}" for h in ("n", "mean", "q05", "q25", "q50", "q75", "q95"))
    lines.append(f"quantiles over successful scenarios:\n  {'metric':24s}{hdr}")
    for c, d in s["quantiles_ok"].items():
        if d.get("n", 0) == 0:
            continue
        lines.append(f"  {c:24s}" + "  ".join(_f(d[k]) for k in ("n", "mean", "q05", "q25", "q50", "q75", "q95")))
    a1 = format_assumption1(s.get("assumption1"))
    if a1:
        lines.insert(2, a1)
    sm = s.get("sampling")
    if sm and sm.get("rejected"):
        rej = ", ".join(f"{k} {v}" for k, v in sorted(sm["rejected"].items(), key=lambda kv: -kv[1]))
        lines.append(f"sampling: {sm['attempts']} attempts; rejected and redrawn: {rej}")
    return "\n".join(lines)


def json_dumps(obj) -> str:
    def default(o):
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, (np.floating, np.integer)):
            return o.item()
        return str(o)
    return json.dumps(obj, indent=1, default=default, allow_nan=True)
