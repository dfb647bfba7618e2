"""Sampling a sweep: the scenarios of a ``SweepSpec`` with its perturbation models applied,
checked (the core's ``fj.check_batch`` and Assumption 1 for obstacle fields) and redrawn
where invalid, grouped by static SimConfig.

``SweepPlan`` samples any set of scenario indices on its own (every draw of scenario i
depends on the seed and i only, sweeps/streams.py): the runner samples one chunk at a
time (memory bounded by the chunk size, whatever n), and ``build_sweep`` (all n at once)
gives the same scenarios. The static columns (control period, delay) are drawn once per
scenario and kept when it is redrawn, so the groups are known before any sampling.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import ftibvs_jax as fj
from ftibvs_jax.assumption1 import assumption1, leader_path

from .sampling import (MAX_ROWS, SHAPES, broadcast_scenario, build_scenario, columns_of, draw, path_key,
                       sample_columns, uniform01, vary_entries)
from .spec import ACT_KEYS, NOISE_KEYS, SweepSpec, as_dist, control_configs, control_values

@dataclasses.dataclass
class Sweep:
    """All scenarios of a sweep, sampled (NumPy, float64).

    scenarios: batched Scenario [n]; params: {column: [n]} of every sampled value;
    configs: every static SimConfig of the spec (control period x delay, in that
    order; a group may be empty); group: [n] index into configs; keys: [n, 2]
    uint32 per-scenario noise keys (fold_in of the "noise" stream with the scenario index,
    so chunking and sharding never change them); report: what the sampler rejected.
    """
    spec: SweepSpec
    scenarios: Any
    params: dict
    configs: list
    group: np.ndarray
    keys: np.ndarray
    report: dict
    controller: Any

    @property
    def n(self) -> int:
        return int(self.group.shape[0])


def _perturbation_entries(spec: SweepSpec, sc) -> list:
    """(column name, shape, dist) of the perturbation models' random columns."""
    ent = []
    for k, v in (spec.calibration or {}).items():
        if k != "target":
            ent.append((f"calibration.{k}", (), as_dist(f"calibration.{k}", v, list_is="choice")))
    for k, v in (spec.noise or {}).items():
        ent.append((f"noise.{k}", (), as_dist(f"noise.{k}", v, list_is="choice")))
    for k, v in (spec.actuator or {}).items():
        ent.append((f"actuator.{k}", (), as_dist(f"actuator.{k}", v, list_is="choice")))
    for k, d in control_values(spec, None):
        ent.append((f"control.{k}", (), d))
    return ent


def check_leaves(leaves: dict, rows: np.ndarray | None = None, cfg=None) -> np.ndarray:
    """Reason codes (object array of str, "" = valid) of every scenario of a batch given as
    ``leaves`` = {(table, leaf): [B, ...]} (or its ``rows``): ``fj.check_batch``, the
    core's own vectorised validation (the same checks as ``fj.validate_scenario``)."""
    L = {k: (v if rows is None else v[rows]) for k, v in leaves.items()}
    R = next(iter(L.values())).shape[0]
    if R == 0:
        return np.zeros(0, dtype=object)
    # padded to a power of two (>= 64) with copies of row 0: one compile per bucket, not per size
    pos = np.zeros(max(64, 1 << (R - 1).bit_length()), np.int64)
    pos[:R] = np.arange(R)
    why = fj.check_batch(build_scenario({k: v[pos] for k, v in L.items()}), cfg if cfg is not None else fj.SimConfig())
    return np.asarray(why)[:R]


def _radii(key, d: dict, idx: np.ndarray, N: int) -> np.ndarray:
    """[R, N] obstacle radii, every obstacle its own draw (a choice picks per obstacle)."""
    if d["dist"] == "grid":
        return np.broadcast_to(d["values"][0], (idx.size, N)).copy()
    if d["dist"] != "choice":
        return draw(key, d, idx, (N,))
    u = uniform01(key, idx, (N,))
    w = d.get("weights")
    k = len(d["values"])
    j = np.minimum((u * k).astype(np.int64), k - 1) if w is None else \
        np.minimum(np.searchsorted(np.cumsum(w), u, side="right"), k - 1)
    return d["values"][j]


def _place_obstacles(f: dict, leaves: dict, idx: np.ndarray, key, cfg) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One placement attempt of the random obstacle field for the scenarios ``idx`` [R]
    (global indices; ``leaves`` = their leaves {(table, leaf): [R, ...]}).

    Returns (centers [R, N, 2], radii [R, N], reason [R] "" or why rejected): Assumption 1
    (``ftibvs_jax.assumption1``, the check the falsification search uses too) along
    the leader's path (closed form, every path_step s over the run): ``clearance`` from
    every obstacle edge beyond r_l, ``separation`` between obstacle edges (R_f passes).
    """
    N = int(f["count"])
    R = idx.size
    kr, kt, ks, ko, kb = (path_key(key, f"obstacle_field.{s}") for s in ("radius", "t", "side", "offset", "box"))
    radii = _radii(kr, as_dist("obstacle_field.radius", f.get("radius", 1.0), list_is="choice"), idx, N)
    l0 = leaves[("robots", "leader0")]
    r_l = leaves[("robots", "r_l")]
    r_f = leaves[("robots", "r_f")]
    step = float(f.get("path_step", 0.05))
    times, px, py, pth = leader_path(l0, leaves[("leader", "t")], leaves[("leader", "v")],
                                     leaves[("leader", "omega")], cfg.duration, step)
    clearance = float(f.get("clearance", 0.2))
    if f.get("placement", "path") == "box":
        x0, x1, y0, y1 = map(float, f["region"])
        u = uniform01(kb, idx, (2, N))
        cx, cy = x0 + (x1 - x0) * u[:, 0], y0 + (y1 - y0) * u[:, 1]
    else:
        t0, t1 = f.get("along", [0.0, cfg.duration])
        t1 = min(float(t1), cfg.duration)
        tt = float(t0) + (t1 - float(t0)) * uniform01(kt, idx, (N,))
        j = np.clip(np.round(tt / step).astype(np.int64), 0, times.size - 1)
        bx, by = np.take_along_axis(px, j, 1), np.take_along_axis(py, j, 1)
        bth = np.take_along_axis(pth, j, 1)
        side = np.where(uniform01(ks, idx, (N,)) < 0.5, -1.0, 1.0)
        if "offset" in f:
            lo, hi = map(float, f["offset"])
            lo, hi = np.full((R, N), lo), np.full((R, N), hi)
        else:
            lo = r_l[:, None] + radii + clearance
            hi = lo + 3.0
        off = lo + (hi - lo) * uniform01(ko, idx, (N,))
        cx, cy = bx - side * off * np.sin(bth), by + side * off * np.cos(bth)
    sep = float(f["separation"]) if "separation" in f else None
    why = assumption1(np.stack([cx, cy], axis=-1), radii, px, py, r_l, r_f, clearance, sep)
    return np.stack([cx, cy], axis=-1), radii, why


class SweepPlan:
    """What is needed to sample any scenarios of a sweep: the base scenario and config,
    the checked distributions, the static groups (``configs``) and the controller.

    ``groups(idx)`` gives the static group of scenarios ``idx`` without sampling them,
    ``chunks(n, size)`` the chunks (group, chunk id, indices), ``sample(idx)`` the
    scenarios themselves. Memory is that of the scenarios asked for, never of all n.
    """

    def __init__(self, spec: SweepSpec):
        self.spec = spec
        self.base, self.cfg, _ = spec.load_base()
        sc = self.base
        self.vary = vary_entries(spec.vary, sc)
        self.entries = [(e.name, e.shape, e.dist) for e in self.vary] + _perturbation_entries(spec, sc)
        self.configs = control_configs(spec, self.cfg)
        ctl = dict(control_values(spec, self.cfg))
        self._periods = list(ctl["period"]["values"]) if "period" in ctl else [self.cfg.control_period]
        self._delays = list(ctl["delay"]["values"]) if "delay" in ctl else [float(self.cfg.delay)]
        self.root = jax.random.key(int(spec.seed))
        self.controller = spec.make_controller()

    # -- static groups ---------------------------------------------------------------
    def static_columns(self, idx: np.ndarray) -> dict:
        """{control.period, control.delay: [R]} of scenarios ``idx`` (drawn once, attempt 0)."""
        names = {"control.period", "control.delay"}
        vals = sample_columns(self.entries, idx, jax.random.fold_in(self.root, 0), only=names)
        return {k: v for k, v in vals.items() if k in names}

    def groups(self, idx: np.ndarray) -> np.ndarray:
        """int64 [R]: index into ``configs`` of every scenario of ``idx``."""
        idx = np.asarray(idx, np.int64)
        if len(self.configs) == 1:
            return np.zeros(idx.size, np.int64)
        st = self.static_columns(idx)
        ip = _index_of(self._periods, st.get("control.period", np.full(idx.size, self._periods[0])))
        idl = _index_of(self._delays, st.get("control.delay", np.full(idx.size, self._delays[0])))
        return ip * len(self._delays) + idl

    def chunks(self, n: int, size: int, block: int = 1 << 16):
        """Yield (group g, chunk id c, global indices) of every chunk: chunk c of group g
        holds the scenarios c*size .. (c+1)*size - 1 of group g in index order (the last
        one of a group may be smaller). Streams over the indices in blocks (memory
        O(groups x size + block), whatever n); a larger n keeps every full chunk."""
        if len(self.configs) == 1:
            for c in range(math.ceil(n / size)):
                yield 0, c, np.arange(c * size, min(n, (c + 1) * size))
            return
        bufs = {g: [] for g in range(len(self.configs))}
        count = {g: 0 for g in bufs}
        fill = {g: 0 for g in bufs}
        for a in range(0, n, block):
            idx = np.arange(a, min(n, a + block))
            grp = self.groups(idx)
            for g in bufs:
                sel = idx[grp == g]
                while sel.size:
                    take = size - fill[g]
                    bufs[g].append(sel[:take])
                    fill[g] += min(take, sel.size)
                    sel = sel[take:]
                    if fill[g] == size:
                        yield g, count[g], np.concatenate(bufs[g])
                        bufs[g], fill[g] = [], 0
                        count[g] += 1
        for g in bufs:
            if fill[g]:
                yield g, count[g], np.concatenate(bufs[g])

    # -- sampling --------------------------------------------------------------------
    def sample(self, idx) -> tuple[dict, dict, np.ndarray, dict]:
        """Sample the scenarios ``idx`` [R] (global indices, any order).

        Returns (leaves {(table, leaf): float64 [R, ...]}, params {column: [R]}, noise keys
        uint32 [R, 2], report {"attempts", "rejected": {reason: count}, "resampled",
        "invalid_kept"}). With on_invalid = "resample" a rejected scenario is redrawn
        (attempt a uses fold_in(seed key, a) for its random columns, the static columns
        are kept); "error" raises naming the first invalid scenario; "keep" keeps it.
        """
        spec, f, cfg = self.spec, self.spec.obstacle_field, self.cfg
        idx = np.asarray(idx, np.int64)
        R = idx.size
        leaves = _with_field_slots(broadcast_scenario(self.base, R), f, self.base.n_obstacles)
        static = self.static_columns(idx)
        params = {}
        pending = np.arange(R)            # positions in idx still to draw
        rejected: dict[str, int] = {}
        attempts = 0
        while pending.size and attempts < (spec.max_attempts if spec.on_invalid == "resample" else 1):
            key = jax.random.fold_in(self.root, attempts)
            attempts += 1
            rows = idx[pending]
            vals = sample_columns(self.entries, rows, key, only={n for n, _, _ in self.entries} - set(static))
            vals.update({k: v[pending] for k, v in static.items()})
            new = self._drawn_leaves({k: v[pending].copy() for k, v in leaves.items()}, vals, rows.size)
            why = np.full(rows.size, "", dtype=object)
            if f is not None:
                N = int(f["count"])
                C, Rr, why = _place_obstacles(f, new, rows, key, cfg)
                new[("obstacles", "centers")][:, -N:] = C
                new[("obstacles", "radii")][:, -N:] = Rr
            why2 = check_leaves(new, cfg=cfg)
            why = np.where(why == "", why2, why)
            good = why == ""
            if spec.on_invalid == "error" and not good.all():
                i = int(np.flatnonzero(~good)[0])
                raise ValueError(f"scenario {int(rows[i])} of the sweep is invalid: {why[i]} (on_invalid = 'error')")
            keep = good if spec.on_invalid == "resample" else np.ones_like(good)
            for r in why[~good]:
                rejected[r] = rejected.get(r, 0) + 1
            for k in leaves:
                leaves[k][pending[keep]] = new[k][keep]
            for name, v in vals.items():
                col = params.setdefault(name, np.zeros((R,) + v.shape[1:]))
                col[pending[keep]] = v[keep]
            pending = pending[~keep]
        if pending.size:
            raise ValueError(_impossible(f, pending.size, R, int(idx[pending[0]]), attempts, rejected))
        report = {"attempts": attempts, "rejected": rejected,
                  "resampled": int(sum(rejected.values())) if spec.on_invalid == "resample" else 0,
                  "invalid_kept": int(sum(rejected.values())) if spec.on_invalid == "keep" else 0}
        return leaves, _param_table(params, leaves, f, R), self.keys(idx), report

    def _drawn_leaves(self, new: dict, vals: dict, n_rows: int) -> dict:
        """``new`` (leaves of the rows being drawn) with the drawn columns ``vals`` written in:
        the [vary] entries, actuator limits, sensor noise and the calibration errors (relative
        errors of the focal scalings, pixel offsets of the principal point)."""
        spec = self.spec
        for e in self.vary:
            e.apply(new, vals[e.name])
        for k in ACT_KEYS:
            if f"actuator.{k}" in vals:
                new[("robots", k)][...] = vals[f"actuator.{k}"]
        for k in NOISE_KEYS:
            if f"noise.{k}" in vals:
                new[("noise", k)][...] = vals[f"noise.{k}"]
        cal_target = "camera_model" if (spec.calibration or {}).get("target", "model") == "model" else "camera"
        nominal = {k: new[("camera_model", k)] for k in SHAPES["camera"]}
        for k in ("a_m", "a_n"):
            rel = np.ones(n_rows)
            if "calibration.focal" in vals:
                rel = rel * (1.0 + vals["calibration.focal"])
            if f"calibration.{k}" in vals:
                rel = rel * (1.0 + vals[f"calibration.{k}"])
            if spec.calibration:
                new[(cal_target, k)] = nominal[k] * rel
        for k in ("m0", "n0"):
            if f"calibration.{k}" in vals:
                new[(cal_target, k)] = nominal[k] + vals[f"calibration.{k}"]
        return new

    def keys(self, idx) -> np.ndarray:
        """uint32 [R, 2]: the noise key of every scenario, fold_in(noise stream, i)."""
        return row_keys(path_key(self.root, "noise"), np.asarray(idx, np.int64))


def _with_field_slots(leaves: dict, f: dict | None, n_base: int) -> dict:
    """``leaves`` with the obstacle arrays sized for an ``[obstacle_field]``: its ``count``
    new slots, after the base scenario's obstacles with ``mode = "add"``."""
    if f is None:
        return leaves
    R = leaves[("obstacles", "radii")].shape[0]
    N = int(f["count"])
    N0 = n_base if f.get("mode", "replace") == "add" else 0
    C = np.zeros((R, N0 + N, 2))
    Rr = np.ones((R, N0 + N))
    if N0:
        C[:, :N0], Rr[:, :N0] = leaves[("obstacles", "centers")], leaves[("obstacles", "radii")]
    leaves[("obstacles", "centers")], leaves[("obstacles", "radii")] = C, Rr
    return leaves


def _impossible(f: dict | None, n_bad: int, R: int, first: int, attempts: int, rejected: dict) -> str:
    """The message of a draw that stays invalid after max_attempts, with the rejections by reason."""
    top = ", ".join(f"{k}: {v}" for k, v in sorted(rejected.items(), key=lambda kv: -kv[1]))
    what = "obstacle field" if f is not None else "scenario distribution"
    return (f"impossible {what}: {n_bad} of {R} scenarios (e.g. scenario {first}) "
            f"still invalid after {attempts} attempts (max_attempts); rejections by reason: {top}. "
            + ("Relax obstacle_field.clearance/separation, widen offset/region or lower count."
               if f is not None else "Narrow the distributions."))


def _param_table(params: dict, leaves: dict, f: dict | None, R: int) -> dict:
    """{column: [R]}: the drawn columns (one per element of a vector value) and, with an
    ``[obstacle_field]``, every obstacle's centre and radius."""
    table = {}
    for name, v in params.items():
        flat = v.reshape(R, -1)
        for j, col in enumerate(columns_of(name, v.shape[1:])):
            table[col] = np.ascontiguousarray(flat[:, j])
    if f is not None:
        C, Rr = leaves[("obstacles", "centers")], leaves[("obstacles", "radii")]
        for j in range(C.shape[1]):
            table[f"obstacles.centers[{j},0]"] = C[:, j, 0].copy()
            table[f"obstacles.centers[{j},1]"] = C[:, j, 1].copy()
            table[f"obstacles.radii[{j}]"] = Rr[:, j].copy()
    return table


def merge_reports(reports, n: int) -> dict:
    """One sampling report from the per-chunk reports of ``SweepPlan.sample``."""
    rej: dict[str, int] = {}
    for r in reports:
        for k, v in r["rejected"].items():
            rej[k] = rej.get(k, 0) + int(v)
    return {"n": int(n), "attempts": max([int(r["attempts"]) for r in reports] or [0]), "rejected": rej,
            "resampled": sum(int(r["resampled"]) for r in reports),
            "invalid_kept": sum(int(r["invalid_kept"]) for r in reports)}


@functools.lru_cache(maxsize=None)
def _keys_fn():
    return jax.jit(jax.vmap(lambda kd, i: jax.random.key_data(jax.random.fold_in(jax.random.wrap_key_data(kd), i)),
                            in_axes=(None, 0)))


def row_keys(key, idx: np.ndarray) -> np.ndarray:
    if idx.size == 0:
        return np.zeros((0, 2), np.uint32)
    R = idx.size
    padded = np.zeros(max(64, 1 << (R - 1).bit_length()), np.uint32)   # one compile per power of two
    padded[:R] = idx
    return np.asarray(_keys_fn()(jax.random.key_data(key), jnp.asarray(padded)))[:R].astype(np.uint32)


def _index_of(values: list, v: np.ndarray) -> np.ndarray:
    first = {}
    for i, x in enumerate(values):
        first.setdefault(float(x), i)
    return np.asarray([first[float(x)] for x in v.tolist()], np.int64)


def build_sweep(spec: SweepSpec, n: int | None = None) -> Sweep:
    """Sample all scenarios of ``spec`` at once (n overrides spec.n): the same scenarios
    as the runner's chunk-by-chunk sampling (``SweepPlan.sample``), in one batch."""
    n = int(spec.n if n is None else n)
    if not 1 <= n <= MAX_ROWS:
        raise ValueError(f"n must be an integer in [1, 2^32], got {n}")
    plan = SweepPlan(spec)
    idx = np.arange(n)
    leaves, params, keys, report = plan.sample(idx)
    return Sweep(spec=spec, scenarios=build_scenario(leaves), params=params, configs=plan.configs,
                 group=plan.groups(idx), keys=keys, report=merge_reports([report], n), controller=plan.controller)
