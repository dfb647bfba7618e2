"""Confirmed failures of a falsification search: the scene at the event (geometry), a short
kind label, and the saved folder (replayable scenario.toml, summary.json, figures)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

import ftibvs_jax as fj
from ftibvs_jax.obstacles import lidar

from .config import FalsifyProblem
from .search import Found, cause_name
from .space import unbatched_scenario

# --------------------------------------------------------------------------------------
# confirmed failures: files, replay, geometry
# --------------------------------------------------------------------------------------
def geometry(rec: dict, sc, period: float, event_time: float) -> dict:
    """What the scene looks like at a failure (from the exact record): which side of the
    box or tube was left, the selected obstacles and where they lie on Line 0 (lam < 0:
    beyond the leader, the far-side selection of design §7), speeds before the event."""
    k = int(round(event_time / period))
    k = min(max(k, 0), len(rec["t"]) - 1)
    kp = max(k - 1, 0)
    bd = sc.boundary
    m, n = (float(v) for v in rec["pixel"][k])
    e_m, e_n = (float(v) for v in rec["error"][k])
    b = [float(v) for v in rec["beta"][k]]
    out = {"pixel_at_event": [m, n], "error_at_event": [e_m, e_n], "beta_at_event": b}
    sides = {"e_m <= beta_mL": e_m - b[0], "e_m >= beta_mH": b[1] - e_m,
             "e_n <= beta_nL": e_n - b[2], "e_n >= beta_nH": b[3] - e_n}
    out["tube_side"] = min(sides, key=sides.get)
    box = {"m < m_min": m - float(bd.m_min), "m > m_max": float(bd.m_max) - m,
           "n < n_min": n - float(bd.n_min), "n > n_max": float(bd.n_max) - n}
    out["fov_side"] = min(box, key=box.get)
    Lp, Fp = rec["leader"][kp], rec["follower"][kp]
    C, R = np.asarray(sc.obstacles.centers), np.asarray(sc.obstacles.radii)
    sel = [int(v) for v in rec["sel"][kp]]
    out["selected_before_event"] = sel
    obs = []
    if len(R):
        # the core's Line 0 geometry (infinite line, design §7), not a NumPy copy of it
        li = lidar(Lp[0], Lp[1], Fp[0], Fp[1], math.cos(Lp[2]), math.sin(Lp[2]), fj.Obstacles(C, R))
        lam, d, r_jf = (np.asarray(v, np.float64) for v in (li.lam, li.d, li.r_jf))
        for j in range(len(R)):
            obs.append({"index": j, "lam": float(lam[j]), "d_line0": float(d[j]), "r_jf": float(r_jf[j])})
        far = [j for j in sel if j >= 0 and lam[j] < 0]
        out["far_side_selected"] = far
    out["obstacles_before_event"] = obs
    t = rec["t"]
    w = (t >= event_time - 1.0) & (t < event_time)
    ctl = np.abs(rec["control"][w]) if w.any() else np.zeros((1, 2))
    out["max_abs_control_last_1s"] = [float(ctl[:, 0].max()), float(ctl[:, 1].max())]
    out["follower_before_event"] = [float(v) for v in Fp]
    out["leader_before_event"] = [float(v) for v in Lp]
    return out


def classify(f: Found, geo: dict | None) -> str:
    """A short kind label: cause, plus the side left and a far-side Line 0 selection."""
    c = cause_name(f.status)
    if geo is None:
        return c
    if c == "boundary":
        c += f" ({geo['tube_side']})"
    elif c == "fov":
        c += f" ({geo['fov_side']})"
    if geo.get("far_side_selected"):
        c += ", far-side obstacle selected (Line 0)"
    return c


def save_failure(prob: FalsifyProblem, f: Found, out_dir, ident: str, figures: bool = True, ctrl=None) -> dict:
    """Write scenario.toml (replayable by ``ftibvs simulate``), replay it from the file with
    a record, write its figures and summary.json; returns the summary."""
    from ftibvs_jax import io
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sc = unbatched_scenario(f.x, prob.base, prob.layout)
    cfg = prob.config_for(f.period, record=True)
    t_ev = f.event_time
    meta = {"name": ident,
            "description": f"{prob.name}: {f.source} search found {cause_name(f.status)} at t = {t_ev:.3f} s "
                           f"(control period {f.period} s); falsify/ of ftibvs-jax",
            "marks": [0.0, round(t_ev / 2, 3), round(t_ev, 3)]}
    path = out / "scenario.toml"
    fj.dump(path, sc, cfg, meta)
    sc2, cfg2, meta2 = fj.load(path)                # replay from the file, as `ftibvs simulate` does
    res = fj.simulate(sc2, cfg2, ctrl or fj.FTIBVSC())
    geo = geometry(res.record, sc2, cfg2.control_period, float(res.event_time)) if int(res.status) else None
    s = io.summary(res, cfg2, meta2)
    s.update({
        "source": f.source, "found_after_rollouts": f.rollouts, "start": f.start, "step": f.step,
        "control_period": f.period, "cause": cause_name(f.status), "time": t_ev,
        "replayed_status": res.status_name, "replayed_time": float(res.event_time),
        "replay_matches": bool(int(res.status) == f.status and
                               abs(float(res.event_time) - t_ev) <= 0.5 * f.period),
        "kind": classify(f, geo), "geometry": geo,
        "parameters": {n: float(v) for n, v in zip(prob.layout.names, f.x)},
    })
    io.save_json(out / "summary.json", s)
    if figures:
        from ftibvs_jax import plotting
        plotting.save_all(res.record, sc2, out, marks=meta["marks"], title=ident)
    return s
