"""Parameter pytrees of one scenario (all leaves are arrays; traced).

Units: metres, radians, seconds, pixels (px). Shapes are per scenario; a batch
adds a leading axis to every leaf (``jax.vmap`` at the caller, STYLE 1).
``validate_scenario`` does the eager checks (it is never called under jit).
"""
from __future__ import annotations

import numpy as np

from ._types import Array, pytree_dataclass
from .checks import array as _array, short as _short


@pytree_dataclass
class Camera:
    """Pinhole intrinsics of eq. (6): a_m, a_n scaling (px), (m0, n0) principal point (px)."""
    a_m: Array
    a_n: Array
    m0: Array
    n0: Array


@pytree_dataclass
class Robots:
    """Robots, feature and initial conditions.

    r_l, r_f: safe radii (m); h: true feature height (m, > 0);
    leader0, follower0: [3] initial poses (x m, y m, theta rad);
    h_hat0 (m), vartheta_hat0 (1/s): initial estimates of h and v_l / h;
    v_max (m/s), omega_max (rad/s): actuator limits on |v_f|, |omega_f| (inf = none).
    """
    r_l: Array
    r_f: Array
    h: Array
    leader0: Array
    follower0: Array
    h_hat0: Array
    vartheta_hat0: Array
    v_max: Array
    omega_max: Array


@pytree_dataclass
class Leader:
    """Piecewise-constant leader inputs: segment i holds (v[i], omega[i]) from t[i].

    t: [S] start times (s), t[0] = 0, increasing; v: [S] (m/s); omega: [S] (rad/s).
    """
    t: Array
    v: Array
    omega: Array


@pytree_dataclass
class Obstacles:
    """Circular obstacles: centers [N, 2] (m), radii [N] (m). N is static (may be 0)."""
    centers: Array
    radii: Array


@pytree_dataclass
class Boundary:
    """Desired pixel, constraint box (10) and boundary-function design, (14)-(31).

    m_d, n_d: desired pixel (px); m_min..n_max: the box of (10) (px) used by (31)
    and by the FOV event; beta0: [4] = (beta_mL, beta_mH, beta_nL, beta_nH) at t = 0
    (px); beta_inf_m, beta_inf_n: steady-state boundaries (px); epsilon: projection
    margin of (22) (px); delta11, delta12, delta21, delta22, delta_d: activation
    widths of (24)-(26).
    """
    m_d: Array
    n_d: Array
    m_min: Array
    m_max: Array
    n_min: Array
    n_max: Array
    beta0: Array
    beta_inf_m: Array
    beta_inf_n: Array
    epsilon: Array
    delta11: Array
    delta12: Array
    delta21: Array
    delta22: Array
    delta_d: Array


@pytree_dataclass
class Gains:
    """Tunable gains: K1, K2 [2] diagonals of (36); gamma1, sigma1 of (37);
    gamma2, sigma2 of (38); kappa_m, kappa_n, kappa_p, k1, k2 of (18)-(21)."""
    K1: Array
    K2: Array
    gamma1: Array
    sigma1: Array
    gamma2: Array
    sigma2: Array
    kappa_m: Array
    kappa_n: Array
    kappa_p: Array
    k1: Array
    k2: Array


@pytree_dataclass
class Noise:
    """Sensor-noise standard deviations (used when SimConfig.noise): pixel (px),
    theta_lf (rad), LiDAR ranges d_j and r_jf (m). Gaussian, per control instant."""
    pixel: Array
    theta_lf: Array
    lidar: Array


@pytree_dataclass
class Scenario:
    """One closed-loop scenario. ``camera`` projects in the plant; ``camera_model``
    is the controller's nominal intrinsics (calibration error when they differ)."""
    camera: Camera
    camera_model: Camera
    robots: Robots
    leader: Leader
    obstacles: Obstacles
    boundary: Boundary
    gains: Gains
    noise: Noise

    @property
    def n_obstacles(self) -> int:
        return int(self.obstacles.radii.shape[-1])


# Shapes of every leaf of one scenario ("N" = obstacle count, "S" = leader segments).
SHAPES = {
    "camera": {"a_m": (), "a_n": (), "m0": (), "n0": ()},
    "robots": {"r_l": (), "r_f": (), "h": (), "leader0": (3,), "follower0": (3,),
               "h_hat0": (), "vartheta_hat0": (), "v_max": (), "omega_max": ()},
    "leader": {"t": ("S",), "v": ("S",), "omega": ("S",)},
    "obstacles": {"centers": ("N", 2), "radii": ("N",)},
    "boundary": {k: () for k in ("m_d", "n_d", "m_min", "m_max", "n_min", "n_max",
                                 "beta_inf_m", "beta_inf_n", "epsilon", "delta11",
                                 "delta12", "delta21", "delta22", "delta_d")} | {"beta0": (4,)},
    "gains": {"K1": (2,), "K2": (2,)} | {k: () for k in (
        "gamma1", "sigma1", "gamma2", "sigma2", "kappa_m", "kappa_n", "kappa_p", "k1", "k2")},
    "noise": {"pixel": (), "theta_lf": (), "lidar": ()},
}
SHAPES["camera_model"] = SHAPES["camera"]

# Defaults for keys a file may omit.
DEFAULTS = {
    "robots": {"h_hat0": 0.2, "vartheta_hat0": 0.0, "v_max": float("inf"), "omega_max": float("inf")},
    "noise": {"pixel": 0.0, "theta_lf": 0.0, "lidar": 0.0},
}

# Scenario table name -> pytree class (public: the study packages build scenarios from it).
TABLES = _CLASSES = {"camera": Camera, "camera_model": Camera, "robots": Robots, "leader": Leader,
            "obstacles": Obstacles, "boundary": Boundary, "gains": Gains, "noise": Noise}


def as_table(name: str, v) -> dict:
    """``v`` if it is a TOML table (a dict), else a ValueError: ``sim = 5`` or ``[[gains]]``
    (an array of tables) where a table belongs."""
    if not isinstance(v, dict):
        kind = "an array of tables ([[...]])" if isinstance(v, list) else f"{_short(v)} ({type(v).__name__})"
        raise ValueError(f"[{name}] must be a table (a [{name}] header followed by key = value lines), got {kind}")
    return v


def scenario_from_dict(d: dict, dtype=np.float64) -> Scenario:
    """Build a Scenario from nested plain values, checking keys, types and shapes.

    ``d`` has one table per pytree (camera, robots, leader, obstacles, boundary,
    gains; optional camera_model, noise). Unknown or missing keys, values that are not
    numbers (booleans and strings included) and wrong shapes raise ValueError naming
    the field.
    """
    if not isinstance(d, dict):
        raise ValueError(f"a scenario must be a table of tables, got {type(d).__name__}")
    d = dict(d)
    for table, v in d.items():
        if table in _CLASSES:
            as_table(table, v)
    if "camera_model" not in d and "camera" in d:
        d["camera_model"] = d["camera"]
    d.setdefault("noise", {})
    unknown = set(d) - set(_CLASSES)
    if unknown:
        raise ValueError(f"unknown scenario table(s) {sorted(map(str, unknown))}; allowed: {sorted(_CLASSES)}")
    parts = {}
    for table, cls in _CLASSES.items():
        if table not in d:
            raise ValueError(f"missing scenario table [{table}]")
        vals = dict(DEFAULTS.get(table, {})) | dict(d[table])
        bad = set(vals) - set(SHAPES[table])
        if bad:
            raise ValueError(f"unknown key(s) {sorted(map(str, bad))} in [{table}]; allowed: {sorted(SHAPES[table])}")
        missing = set(SHAPES[table]) - set(vals)
        if missing:
            raise ValueError(f"missing key(s) {sorted(missing)} in [{table}]")
        leaves = {}
        for key, shape in SHAPES[table].items():
            raw = vals[key]
            if table == "obstacles" and key == "centers" and isinstance(raw, (list, tuple)) and len(raw) == 0:
                raw = np.zeros((0, 2))
            arr = _array(f"{table}.{key}", raw, dtype)  # booleans, strings, ragged or deep lists refused
            if len(arr.shape) != len(shape) or any(
                    isinstance(s, int) and s != a for s, a in zip(shape, arr.shape)):
                raise ValueError(f"{table}.{key} must have shape {shape}, got {arr.shape}")
            leaves[key] = arr
        parts[table] = cls(**leaves)
    sc = Scenario(**parts)
    if sc.obstacles.centers.shape[0] != sc.obstacles.radii.shape[0]:
        raise ValueError(f"obstacles.centers has {sc.obstacles.centers.shape[0]} rows but "
                         f"obstacles.radii has {sc.obstacles.radii.shape[0]} entries")
    S = sc.leader.t.shape[0]
    if S < 1 or sc.leader.v.shape[0] != S or sc.leader.omega.shape[0] != S:
        raise ValueError(f"leader.t, leader.v, leader.omega must have the same length >= 1, got "
                         f"{sc.leader.t.shape[0]}, {sc.leader.v.shape[0]}, {sc.leader.omega.shape[0]}")
    return sc


def scenario_to_dict(sc: Scenario) -> dict:
    """Inverse of ``scenario_from_dict`` (plain Python lists and floats)."""
    out = {}
    for table in _CLASSES:
        obj = getattr(sc, table)
        out[table] = {k: np.asarray(getattr(obj, k)).tolist() for k in SHAPES[table]}
    return out


def check_shapes(sc, batched: bool | None = False, allow_empty: bool = False) -> int | None:
    """Check that ``sc`` is a Scenario whose every leaf is numeric with the shape of
    ``SHAPES`` (one obstacle count N, one segment count S), plus a common leading batch
    axis B >= 1 (>= 0 with ``allow_empty``) when ``batched``. ``batched=None`` infers it
    from ``robots.h``.

    Returns B for a batch, None for one scenario; a ValueError names the leaf and says
    which entry point or shape was expected.
    """
    if not isinstance(sc, Scenario):
        raise ValueError(f"expected a Scenario (e.g. fj.load('case1')[0]), got {type(sc).__name__}")
    for table, cls in _CLASSES.items():
        if not isinstance(getattr(sc, table), cls):
            raise ValueError(f"scenario.{table} must be a {cls.__name__}, got {type(getattr(sc, table)).__name__}")
    rank_h = len(np.shape(sc.robots.h))
    if batched is None:
        batched = rank_h >= 1
    if batched and rank_h == 0:
        raise ValueError("simulate_batch takes a batched Scenario (every leaf with a leading batch axis, "
                         "e.g. fj.stack([sc1, sc2])); this is a single scenario: use fj.simulate, or "
                         "fj.stack([sc])")
    if not batched and rank_h != 0:
        raise ValueError(f"expected one scenario (no batch axis, as fj.simulate takes); this one is batched "
                         f"(robots.h has shape {np.shape(sc.robots.h)}): use fj.simulate_batch, or pick one "
                         f"with scenarios.unbatched(sc, i)")
    pre = tuple(np.shape(sc.robots.h)[:1]) if batched else ()
    if batched and pre[0] == 0 and not allow_empty:
        raise ValueError("empty batch (B = 0): simulate_batch needs at least one scenario")
    p = len(pre)
    sym = {}
    for name, (table, key) in (("N", ("obstacles", "radii")), ("S", ("leader", "t"))):
        shp = np.shape(getattr(getattr(sc, table), key))
        if len(shp) != p + 1:
            raise ValueError(f"{table}.{key} must have shape {pre + (name,)}, got {shp}")
        sym[name] = shp[p]
    for table in _CLASSES:
        obj = getattr(sc, table)
        for key, shape in SHAPES[table].items():
            leaf = getattr(obj, key)
            dt = getattr(leaf, "dtype", None)
            if dt is None:
                dt = np.asarray(leaf).dtype
            if np.dtype(dt).kind not in "iuf":
                raise ValueError(f"{table}.{key} must be a numeric array, got dtype {dt}")
            want = pre + tuple(sym[s] if isinstance(s, str) else s for s in shape)
            got = tuple(np.shape(leaf))
            if got != want:
                per = f" ({shape} per scenario after the batch axis)" if batched else ""
                raise ValueError(f"{table}.{key} must have shape {want}{per}, got {got}")
    return pre[0] if batched else None
