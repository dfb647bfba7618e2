"""How far the sampled-data loop is from the paper's continuous-time closed loop.

For each case, one continuous-time run (``SimConfig.continuous``: controller and its ODEs
at every RK4 stage, step dt) is the reference; sampled-data runs at several control
periods T_c (inputs held over T_c, Euler for beta, h_hat, vartheta_hat; the plant
integrated with the same RK4 step dt) are compared with it at their control instants:
max |delta e_m|, |delta e_n| (px) and max |delta P_f| (m, follower position) over the
horizon, then the order p of each column in T_c (least squares of log err on log T_c).

    nice -n 10 env PYTHONPATH=. python benchmarks/sampled_vs_continuous.py
    nice -n 10 env PYTHONPATH=. python benchmarks/sampled_vs_continuous.py --cases case2 --duration 2
    nice -n 10 env PYTHONPATH=. python benchmarks/sampled_vs_continuous.py --cases case2 --shipped-dt

Prints a markdown table (design §5 and docs/results.md quote it).
"""
from __future__ import annotations

import argparse
import math
import time

import jax
import numpy as np


def compare(name, periods, dt=1e-3, duration=None, shipped_dt=False):
    """Rows (T_c, max|de_m|, max|de_n|, max|dP_f|, status) of the sampled runs of ``name``
    against its continuous-time run (both with RK4 step dt, or the sampled ones with
    dt = T_c as the shipped scenarios run if ``shipped_dt``), and the continuous status."""
    import ftibvs_jax as fj
    sc, cfg, _ = fj.load(name)
    cfg = cfg.replace(dt=dt, control_period=dt, record_every=1, **({} if duration is None else {"duration": duration}))
    ref = fj.simulate(sc, cfg.replace(continuous=True))
    rows = []
    for T in periods:
        # the longest whole number of periods T within the horizon (0.003 s: 99.999 s of 100)
        res = fj.simulate(sc, cfg.replace(control_period=T, duration=math.floor(cfg.duration / T + 1e-9) * T,
                                          **({"dt": T} if shipped_dt else {})))
        k = np.rint(res.record["t"] / dt).astype(int)         # the continuous row at each t_k
        ok = (res.record["status"] == 0) & (ref.record["status"][k] == 0)
        de = np.abs(res.record["error"][ok] - ref.record["error"][k[ok]])
        dp = np.hypot(*(res.record["follower"][ok, :2] - ref.record["follower"][k[ok], :2]).T)
        rows.append((T, de[:, 0].max(), de[:, 1].max(), dp.max(), res.status_name))
    return rows, ref.status_name


def order(periods, errs):
    """Slope of log(err) against log(T_c) (the observed order in T_c)."""
    return float(np.polyfit(np.log(periods), np.log(errs), 1)[0])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", default=["case2", "case1"])
    ap.add_argument("--periods", nargs="+", type=float, default=[0.01, 0.003, 0.001])
    ap.add_argument("--dt", type=float, default=1e-3, help="RK4 step of every run (s), a divisor of each T_c")
    ap.add_argument("--duration", type=float, help="horizon (s); default the scenario's own")
    ap.add_argument("--shipped-dt", action="store_true",
                    help="sampled runs with dt = T_c (one RK4 step per period, as the shipped scenarios)")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    sdt = "dt = T_c" if args.shipped_dt else f"dt = {args.dt:g} s"
    print(f"sampled-data ({sdt}) vs continuous-time closed loop (dt = {args.dt:g} s), float64\n")
    print("| case | T_c (s) | max abs de_m (px) | max abs de_n (px) | max abs dP_f (m) | status |")
    print("|---|---|---|---|---|---|")
    for name in args.cases:
        t0 = time.perf_counter()
        rows, st = compare(name, args.periods, args.dt, args.duration, args.shipped_dt)
        for T, em, en, dp, s in rows:
            print(f"| {name} | {T:g} | {em:.3g} | {en:.3g} | {dp:.3g} | {s} (continuous: {st}) |")
        P = [r[0] for r in rows]
        print(f"| {name} | order p | {order(P, [r[1] for r in rows]):.2f} | {order(P, [r[2] for r in rows]):.2f} | "
              f"{order(P, [r[3] for r in rows]):.2f} | ({time.perf_counter() - t0:.0f} s) |", flush=True)


if __name__ == "__main__":
    main()
