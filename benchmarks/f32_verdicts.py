"""Float32 verdicts against float64: status and first-event time on every shipped sweep
spec (sweeps/specs/*.toml, a subsample of n scenarios each) and on random obstacle fields,
and what the near-margin recheck (``sweeps.recheck``) makes of them; then the chattering of
the law near eta = 0 on Case II for two control periods.

    nice -n 10 python benchmarks/f32_verdicts.py --n 256          # every spec, full horizons
    nice -n 10 python benchmarks/f32_verdicts.py --n 64 --duration 20 --specs case1_calibration

Prints one row per spec: n, f32 and f64 success rates (Wilson 95 %), status agreement,
ok/failure flips, median |dt| of the first event where both fail with the same cause, the
fraction flagged near a margin, and the f32 success rate after the flagged scenarios are
re-run in float64 (the recheck), with its agreement with float64.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

RANDOM_FIELDS = {
    "name": "random_fields", "base": "case2", "seed": 17, "n": 256,
    "sim": {"duration": 60.0, "dtype": "float32"},
    "vary": {"robots.h": {"dist": "uniform", "low": 0.2, "high": 0.45},
             "leader.v": {"dist": "uniform", "low": 0.7, "high": 1.3, "mode": "scale"}},
    "obstacle_field": {"count": 6, "radius": {"dist": "uniform", "low": 0.3, "high": 1.2},
                       "placement": "path", "along": [3.0, 58.0], "offset": [1.2, 4.0], "clearance": 0.3}}


def _runs(spec, n, duration):
    """(sweep, {dtype: chunk arrays}) of the first n scenarios of ``spec`` in both dtypes."""
    import jax
    from sweeps import load_spec
    from sweeps.build import build_sweep
    from sweeps.runner import chunk_function, make_mesh
    ov = {"sim.dtype": "float32"}
    if duration:
        ov["sim.duration"] = float(duration)
    spec = load_spec(spec, ov)
    sw = build_sweep(spec, n)
    mesh = make_mesh()
    out = {}
    for dt in ("float32", "float64"):
        res = {}
        for g, cfg in enumerate(sw.configs):
            idx = np.flatnonzero(sw.group == g)
            if not idx.size:
                continue
            c = cfg.replace(dtype=dt)
            nd = mesh.devices.size
            pad = np.concatenate([idx, np.full(-idx.size % nd, idx[-1])])
            sc = jax.tree_util.tree_map(lambda x: np.asarray(x[pad], dt), sw.scenarios)
            r = chunk_function(c, mesh)(sc, sw.keys[pad], sw.controller)
            for k, v in r.items():
                res.setdefault(k, np.zeros((sw.n,) + v.shape[1:], np.asarray(v).dtype))[idx] = np.asarray(v)[:idx.size]
        out[dt] = res
    return spec, sw, out


def table_row(name, sw, out, delta):
    from sweeps.recheck import near_margin
    from sweeps.summary import wilson
    s32, s64 = out["float32"]["status"].astype(int), out["float64"]["status"].astype(int)
    t32, t64 = out["float32"]["event_time"], out["float64"]["event_time"]
    n = s32.size
    agree = s32 == s64
    flips = int(np.sum((s32 == 0) != (s64 == 0)))
    same_fail = agree & (s32 != 0)
    dt = np.abs(t32 - t64)[same_fail]
    flag = near_margin(s32, out["float32"]["mins"], delta)
    fixed = np.where(flag, s64, s32)           # the recheck re-runs the flagged ones in float64
    k32, k64, kfx = (int(np.sum(s == 0)) for s in (s32, s64, fixed))
    # [recheck] failures = "all": every failure and every near-margin ok re-run in float64
    flag_all = near_margin(s32, out["float32"]["mins"], delta, failures="all")
    fixed_all = np.where(flag_all, s64, s32)
    w = lambda k: "%.3f (%.3f-%.3f)" % ((k / n,) + wilson(k, n))
    return (f"| {name} | {n} | {w(k32)} | {w(k64)} | {agree.mean():.3f} | {flips} | "
            f"{(np.median(dt) if dt.size else float('nan')):.3g} | {flag.mean():.3f} | {w(kfx)} | "
            f"{(fixed == s64).mean():.3f} | {int(np.sum((fixed == 0) != (s64 == 0)))} | "
            f"{flag_all.mean():.3f} | {(fixed_all == s64).mean():.3f} |")


def chattering(periods=(0.01, 0.001)):
    """Case II (100 s, float64): the period-2 component (chattering) of e and of the
    commands, |x[k+1] - 2 x[k] + x[k-1]| / 4 per control instant, for each T_c: its
    largest value, where (t, e there) and its median. Returns rows for ``main``'s table."""
    import ftibvs_jax as fj
    sc, cfg, _ = fj.load("case2")
    rows = []
    for T in periods:
        r = fj.simulate(sc, cfg.replace(control_period=T, dt=min(cfg.dt, T), record_every=1))
        t = np.asarray(r.record["t"])[1:-1]
        e, b = np.asarray(r.record["error"]), np.asarray(r.record["beta"])
        with np.errstate(all="ignore"):      # eq. (32): eta = ln((e - b_L) / (b_H - e))
            eta = np.stack([np.log((e[:, s] - b[:, 2 * s]) / (b[:, 2 * s + 1] - e[:, s])) for s in (0, 1)], 1)
        for name, x in (("e_m (px)", e[:, 0]), ("e_n (px)", e[:, 1]),
                        ("v_f (m/s)", r.record["control"][:, 0]), ("omega_f (rad/s)", r.record["control"][:, 1])):
            x = np.asarray(x)
            d2 = np.abs(x[2:] - 2 * x[1:-1] + x[:-2]) / 4
            k = int(np.argmax(d2))
            rows.append((T, name, float(d2[k]), float(t[k]), float(x[k + 1]), float(eta[k + 1, 0]),
                         float(eta[k + 1, 1]), float(np.median(d2))))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=256, help="scenarios per spec (the first n of each)")
    ap.add_argument("--duration", type=float, default=None, help="override the specs' horizons (s)")
    ap.add_argument("--specs", default=None, help="comma-separated spec names (default: every shipped one + random_fields)")
    ap.add_argument("--delta", type=float, default=None, help="near-margin threshold (default sweeps.recheck.DELTA)")
    ap.add_argument("--devices", type=int, default=2)
    ap.add_argument("--no-chattering", action="store_true")
    a = ap.parse_args(argv)
    import jax
    jax.config.update("jax_num_cpu_devices", a.devices)
    jax.config.update("jax_enable_x64", True)
    from sweeps.recheck import DELTA
    delta = DELTA if a.delta is None else a.delta
    names = a.specs.split(",") if a.specs else sorted(p.stem for p in (ROOT / "sweeps" / "specs").glob("*.toml")) + ["random_fields"]
    print(f"f32 vs f64 verdicts, first {a.n} scenarios of each spec, near-margin threshold {delta}"
          + (f", duration {a.duration} s" if a.duration else ", full horizons"))
    print("| spec | n | ok f32 (95% CI) | ok f64 | status agree | ok<->fail flips | median abs dt same failure (s) | "
          "flagged | ok after recheck | agree after | flips after | flagged (failures=all) | agree after (all) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name in names:
        t0 = time.time()
        spec = RANDOM_FIELDS if name == "random_fields" else name
        s, sw, out = _runs(spec, a.n, a.duration)
        print(table_row(name, sw, out, delta) + f"  <!-- {time.time() - t0:.0f} s -->", flush=True)
    if not a.no_chattering:
        print("\nchattering (period-2 component |x[k+1] - 2x[k] + x[k-1]| / 4), Case II, 100 s, float64:")
        print("| T_c (s) | signal | largest | at t (s) | value there | eta_m there | eta_n there | median |")
        print("|---|---|---|---|---|---|---|---|")
        for r in chattering():
            print("| %g | %s | %.3g | %.2f | %.4g | %.3g | %.3g | %.3g |" % r, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
