"""A gallery of distinct failure modes (issue 20, part 4): the confirmed failures of a
falsification run clustered by cause and by where they lie in the box, one replayable
scenario per cluster.

``clusters``: failures of the same cause (exact status) and control period are linked when
they lie within ``radius`` of each other (max norm in box units, (x - low) / (high - low));
a cluster is a connected component of that graph (single linkage), so a failure set that is
a long thin sheet stays one mode while separate pockets are separate modes. Its
representative is the medoid (the member with the least summed distance to the others).
``write_gallery`` writes DIR/gallery.csv and DIR/gallery.json (per cluster: cause, size,
the representative's event time and the members' time range, the box centre and extent,
the representative's parameters) and DIR/gallery/<id>/scenario.toml for each cluster's
representative (``failures.save_failure``: replayed from the file to the same status and
time, with summary.json; or, ``replay = False``, only the scenario file).
"""
from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from .search import cause_name

GALLERY_RADIUS = 0.1     # box units (max norm): failures of one cause closer than this are one mode


def clusters(found: list, low, high, radius: float = GALLERY_RADIUS) -> list[dict]:
    """[{cause, status, period, members (indices into found), representative (an index)}],
    largest first (module docstring)."""
    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    out = []
    keys = sorted({(int(f.status), float(f.period)) for f in found})
    for status, period in keys:
        idx = [i for i, f in enumerate(found) if int(f.status) == status and float(f.period) == period]
        U = (np.array([found[i].x for i in idx], np.float64) - low) / (high - low)
        n = len(idx)
        parent = list(range(n))

        def root(a):
            while parent[a] != a:
                parent[a] = parent[parent[a]]
                a = parent[a]
            return a
        D = np.zeros((n, n))
        for d in range(U.shape[1]):          # max-norm distances, one coordinate at a time (memory n^2)
            D = np.maximum(D, np.abs(U[:, None, d] - U[None, :, d]))
        for a, b in zip(*np.nonzero(np.triu(D <= radius, 1))):
            parent[root(a)] = root(b)
        groups = {}
        for a in range(n):
            groups.setdefault(root(a), []).append(a)
        for g in groups.values():
            med = g[int(np.argmin(D[np.ix_(g, g)].sum(axis=1)))]
            out.append({"cause": cause_name(status), "status": status, "period": period,
                        "members": [idx[a] for a in g], "representative": idx[med]})
    out.sort(key=lambda c: (-len(c["members"]), c["cause"]))
    return out


def write_gallery(prob, found: list, out_dir, radius: float = GALLERY_RADIUS, replay: bool = True,
                  figures: bool = False, log=print) -> list[dict]:
    """Cluster ``found`` (``clusters``) and write the gallery (module docstring); returns the rows."""
    import ftibvs_jax as fj
    from ftibvs_jax.study import atomic_json, atomic_write

    from .failures import save_failure
    from .space import unbatched_scenario
    out = Path(out_dir)
    low, high = prob.low, prob.high
    rows = []
    for k, c in enumerate(clusters(found, low, high, radius)):
        f = found[c["representative"]]
        ident = f"{prob.name}_mode{k:02d}_{c['cause']}"
        folder = out / "gallery" / ident
        U = (np.array([found[i].x for i in c["members"]]) - low) / (high - low)
        times = [found[i].event_time for i in c["members"]]
        row = {"id": ident, "cause": c["cause"], "period": c["period"], "size": len(c["members"]),
               "time": round(float(f.event_time), 4), "time_min": round(float(min(times)), 4),
               "time_max": round(float(max(times)), 4), "source": f.source,
               "centre_box": [round(float(v), 4) for v in U.mean(axis=0)],
               "extent_box": [round(float(v), 4) for v in U.max(axis=0) - U.min(axis=0)],
               "parameters": {n: float(v) for n, v in zip(prob.layout.names, f.x)},
               "scenario": str(Path("gallery") / ident / "scenario.toml")}
        if replay:
            s = save_failure(prob, f, folder, ident, figures=figures)
            row["kind"], row["replay_matches"] = s["kind"], s["replay_matches"]
        else:
            folder.mkdir(parents=True, exist_ok=True)
            meta = {"name": ident, "description": f"{prob.name}: failure mode {k} ({c['cause']} at t = "
                                                  f"{f.event_time:.3f} s, {len(c['members'])} confirmed failures)",
                    "marks": [0.0, round(f.event_time, 3)]}
            fj.dump(folder / "scenario.toml", unbatched_scenario(f.x, prob.base, prob.layout),
                    prob.config_for(f.period, record=True), meta)
        rows.append(row)
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["id", "cause", "size", "time", "time_min", "time_max", "period", "source", "centre_box", "scenario"])
    for r in rows:
        w.writerow([r["id"], r["cause"], r["size"], r["time"], r["time_min"], r["time_max"], r["period"], r["source"],
                    " ".join(f"{v:g}" for v in r["centre_box"]), r["scenario"]])
    atomic_write(out / "gallery.csv", buf.getvalue())
    atomic_json(out / "gallery.json", {"name": prob.name, "radius": radius, "parameters": list(prob.layout.names),
                                       "modes": rows})
    log(f"  gallery: {len(rows)} failure modes of {len(found)} confirmed failures -> {out}/gallery.csv")
    return rows
