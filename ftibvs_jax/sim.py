"""Closed-loop rollout: SimState, sensing, events, one control step, lax.scan.

Discretisation (design §5): at each control instant t_k = k T_c the sensors are
read from the true state, the controller computes (v_f, omega_f) and its
internal rates, the inputs are held while both unicycles take S = T_c/dt RK4
steps (leader schedule at the stage times), and the controller's internal state
takes one Euler step of T_c. With ``SimConfig.continuous`` (T_c = dt) the plant and
the internal state instead take one joint RK4 step with the sensors read and the law
evaluated at every stage (``_rk4_closed_loop``): the paper's continuous-time loop.
Events (design §6) freeze a scenario at the first one; a frozen or failing scenario
feeds the controller its (valid) initial observation instead of its own, so no NaN/inf
is ever computed, in values or in gradients, and the rest of a batch is untouched.

XLA:CPU rules (issue 10; found with ``benchmarks/hlo_fusions.py`` and
a per-kernel XLA:CPU profiler, guarded by tests/test_core_compiled.py). A vmapped
step is a few hundred elementwise loop kernels over the batch; each is fast (vectorised
over B) only if it is a plain loop, and the step is only as fast as the total work of all
kernels. Three things broke that, and the step is written so they cannot happen:

1. A value read at more than one index inside one kernel (a ``jnp.stack`` of values that
   share a sub-expression, or slices ``x[j]`` of a computed [N] array) makes the fusion
   emitter outline the shared part into a function called per element: the whole kernel
   becomes scalar code. So per-scenario quantities are scalars: the four boundaries are
   separate leaves of ``FTState``, the LiDAR readings are computed one obstacle at a time
   and stacked once (a consumer's ``li.d[j]`` folds back to the scalar), and stacks appear
   only in the record.
2. XLA duplicates every chain of cheap ops (select, compare, add, multiply) into each
   consumer kernel and stores only "expensive" results (divide, exp, log, sqrt). A value
   with many consumers is therefore recomputed in each of them; ``_math.materialize`` (an
   exact division by a runtime 1) makes it be computed once and stored. It is applied at
   the stage boundaries: sensed pixel and body-frame position, event margins, the selected
   obstacle per side and the activation terms, u of (36), the controller's outputs and new
   internal state, the RK4 rotation factors.
3. A [B, k] array with a short minor axis (u_prev as [2] did this) cannot be vectorised
   along B: carry such values as k separate [B] scalars.
Also: ``jnp.searchsorted`` defaults to a binary search that is a while loop per call; the
leader schedule uses ``method="compare_all"`` (a vectorised count).
"""
from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ._math import materialize, rotate
from ._types import Array, pytree_dataclass
from .camera import body_frame, project
from .config import SimConfig
from .controller import FTIBVSC, Observation
from .kinematics import (Pose, leader_inputs, pose_from_array, pose_rate, pose_stage, rk4_combine, rk4_held,
                         rk4_leader)
from .metrics import INT_KEYS, MARGIN_NAMES as MIN_KEYS, MARGIN_SCALES, PENALTY_CAP, PENALTY_SCALES, rms_error
from .obstacles import Lidar, lidar, vectorised
from .params import Scenario

# Status codes (design §6), in the order they are checked.
OK, BEHIND, FOV, BOUNDARY, COLLISION_LEADER, COLLISION_OBSTACLE, OCCLUSION, NONFINITE, CONTROL_RANGE_CODE = range(9)
STATUS_NAMES = ("ok", "behind", "fov", "boundary", "collision_leader", "collision_obstacle",
                "occlusion", "nonfinite", "control_range")
# The physical range of a commanded control, |v_f| (m/s) and |omega_f| (rad/s): a command
# beyond it means the sampled-data loop has diverged (status "control_range"). Actuator
# limits (Robots.v_max, omega_max) clip commands inside it.
CONTROL_RANGE = (1.0e3, 1.0e3)
# Training mode (SimConfig.training, design §8): the depth used by the
# projection is at least TRAIN_DEPTH_MIN (m); the smooth penalties exp(-margin / scale) see
# margins down to -TRAIN_PEN_FLOOR scales (e^5 = 148 times the penalty at the event), so a
# failed scenario still has a slope towards safety but no single scenario's cost explodes.
TRAIN_DEPTH_MIN = 0.1
TRAIN_PEN_FLOOR = 5.0
# Training mode: commands are clipped to |v_f| <= 20 m/s, |omega_f| <= 20 rad/s (the paper's
# scenarios that stay ok peak at ~4 m/s, 0.8 rad/s; a diverging law asks for 1e3), so that the
# unfrozen state after an event stays in the field instead of being thrown around.
TRAIN_COMMAND_MAX = (20.0, 20.0)

DEFAULT_CONTROLLER = FTIBVSC()


@pytree_dataclass
class SimState:
    """The evolving state of one scenario.

    leader, follower: Pose; ctrl: the controller's internal pytree (FTState for
    the FTIBVSC); k: control-instant index (int32); status: int32 code;
    event_time: time of the first event (s; nan while ok); v_prev, w_prev: the last applied
    (v_f, omega_f) (m/s, rad/s; scalars, not a [2] array: XLA:CPU rule 3); queue: [delay, 2] computed but not yet applied controls;
    key: PRNG key data (uint32[2]) for sensor noise.
    """
    leader: Pose
    follower: Pose
    ctrl: Any
    k: Array
    status: Array
    event_time: Array
    v_prev: Array
    w_prev: Array
    queue: Array
    key: Array


@pytree_dataclass
class Running:
    """Metrics accumulated over the instants while ok (metrics-only and full mode give
    the same values), returned grouped in a few vectors; read them by name with
    ``Running.as_dict(T_c)``, ``Running.get`` or ``io.summary``. (Inside the scan they are
    carried as separate scalars, ``init_running``: a [B, 12] carry with a short minor axis
    was slower.)

    mins [5] (metrics.MARGIN_NAMES): minima of the boundary margin
      min_s min(e_s - beta_sL, beta_sH - e_s) (px), the distance to the box (10) (px),
      d_lf - r_l - r_f (m), min_j r_jf - r_f (m), d_j over obstacles with 0 < lam_j < 1 (m);
    ints [12] (INT_KEYS): integrals over t of e_m^2, e_n^2, |e_m|, |e_n|, t|e_m|, t|e_n|,
      v_f^2 + omega_f^2, |du/dt|^2, and the smooth penalties exp(-margin/scale) of the
      boundary, FOV, leader and obstacle margins (PENALTY_SCALES);
    peaks [2]: max |v_f|, |omega_f|; settle [2]: t_k + T_c of the last ok instant with
      |e_s| > beta_s_inf (s; raw: ``as_dict`` / ``metrics.settling_times`` turn "still
      outside at the last ok instant" into inf);
    final_error [2]: e at the last ok instant (px); n_ok: number of ok instants.
    """
    mins: Array
    ints: Array
    peaks: Array
    settle: Array
    final_error: Array
    n_ok: Array
    # with SimConfig.event_time only (else None): where in its last period the margin of a
    # failed scenario's event crossed 0, in (0, 1] (linear interpolation of that margin over
    # its scale between the last ok instant and the event instant; 1 for another event)
    event_frac: Array = None

    def rms_error(self, control_period: float):
        """[..., 2] RMS of (e_m, e_n) over the ok instants (px); nan with none (metrics.rms_error)."""
        return rms_error(self.ints, self.n_ok, control_period)

    def as_dict(self, control_period, units: bool = False) -> dict:
        """Every metric by name: {name: array [...]} (``metrics.named``; names and units in
        ``metrics.METRICS``), or {name: (array, unit)} with ``units=True``.
        control_period: T_c (s), a scalar or one per scenario [...]."""
        from . import metrics
        d = metrics.named(self, control_period)
        return metrics.with_units(d) if units else d

    def get(self, name: str):
        if name in MIN_KEYS:
            return self.mins[..., MIN_KEYS.index(name)]
        if name in INT_KEYS:
            return self.ints[..., INT_KEYS.index(name)]
        raise KeyError(f"unknown metric {name!r}; have {MIN_KEYS + INT_KEYS}")


class Truth(NamedTuple):
    x_pf: Array
    m: Array
    n: Array
    d_lf: Array
    lidar: Lidar | None


def _sense(st: SimState, sc: Scenario, cfg: SimConfig, key):
    """Read the sensors from the true state: (Observation for the controller, Truth)."""
    L, F = st.leader, st.follower
    x_pf, y_pf = body_frame(L.x, L.y, F.x, F.y, F.c, F.s)
    x_pf, y_pf = materialize(x_pf), materialize(y_pf)
    # training mode: a feature behind the camera is projected from just in front of it
    depth = jnp.maximum(x_pf, TRAIN_DEPTH_MIN) if cfg.training else x_pf
    m, n = map(materialize, project(depth, y_pf, sc.robots.h, sc.camera))
    d_lf = jnp.sqrt((L.x - F.x) ** 2 + (L.y - F.y) ** 2)
    cos_lf = L.c * F.c + L.s * F.s
    sin_lf = L.s * F.c - L.c * F.s
    li = None
    if sc.n_obstacles > 0:
        li = lidar(L.x, L.y, F.x, F.y, L.c, L.s, sc.obstacles, cfg.line0 == "segment")
    truth = Truth(x_pf, m, n, d_lf, li)
    om, on, oli = m, n, li
    if cfg.noise:
        k1, k2, k3 = jax.random.split(key, 3)
        nz = sc.noise
        pix = jax.random.normal(k1, (2,), m.dtype) * nz.pixel
        om, on = m + pix[0], n + pix[1]
        dth = jax.random.normal(k2, (), m.dtype) * nz.theta_lf
        cos_lf, sin_lf = rotate(cos_lf, sin_lf, jnp.cos(dth), jnp.sin(dth))
        if li is not None:
            r = jax.random.normal(k3, (2,) + li.d.shape, m.dtype) * nz.lidar
            oli = li.replace(d=li.d + r[0], r_jf=li.r_jf + r[1])
    return Observation(om, on, cos_lf, sin_lf, oli), truth


def _margins(tr: Truth, beta, sc: Scenario):
    """Signed margins (positive = safe) of every event at one instant."""
    bd, rb = sc.boundary, sc.robots
    e_m, e_n = tr.m - bd.m_d, tr.n - bd.n_d
    big = jnp.asarray(jnp.inf, tr.m.dtype)
    if beta is not None:
        mb = jnp.minimum(jnp.minimum(e_m - beta[0], beta[1] - e_m),
                         jnp.minimum(e_n - beta[2], beta[3] - e_n))
    else:
        mb = big
    mf = jnp.minimum(jnp.minimum(tr.m - bd.m_min, bd.m_max - tr.m),
                     jnp.minimum(tr.n - bd.n_min, bd.n_max - tr.n))
    ml = tr.d_lf - rb.r_l - rb.r_f
    if tr.lidar is not None:
        li = tr.lidar
        inside = lambda lam, d: jnp.where((lam > 0) & (lam < 1), d, jnp.inf)
        if vectorised(li.d.shape[-1]):
            mo, mocc = jnp.min(li.r_jf - rb.r_f), jnp.min(inside(li.lam, li.d))
        else:
            mo = mocc = big
            for j in range(li.d.shape[-1]):  # unrolled: see obstacles.activate
                mo = jnp.minimum(mo, li.r_jf[j] - rb.r_f)
                mocc = jnp.minimum(mocc, inside(li.lam[j], li.d[j]))
    else:
        mo = mocc = big
    return tuple(map(materialize, (mb, mf, ml, mo, mocc)))


def _collision(L: Pose, F: Pose, sc: Scenario):
    """COLLISION_LEADER or COLLISION_OBSTACLE where the discs overlap at these poses (squared
    distances: no sqrt), else 0; design §6's order."""
    rb = sc.robots
    dx, dy = L.x - F.x, L.y - F.y
    code = jnp.where(dx * dx + dy * dy < (rb.r_l + rb.r_f) ** 2, COLLISION_LEADER, 0)
    N = sc.n_obstacles
    if N == 0:
        return code.astype(jnp.int32)
    c, r = sc.obstacles.centers, sc.obstacles.radii
    inside = lambda cx, cy, r_: (cx - F.x) ** 2 + (cy - F.y) ** 2 < (r_ + rb.r_f) ** 2
    if vectorised(N):
        hit = jnp.any(inside(c[:, 0], c[:, 1], r))
    else:
        hit = inside(c[0, 0], c[0, 1], r[0])
        for j in range(1, N):
            hit = hit | inside(c[j, 0], c[j, 1], r[j])
    return jnp.where(code != 0, code, jnp.where(hit, COLLISION_OBSTACLE, 0)).astype(jnp.int32)


def _event(tr: Truth, margins):
    """First event code at this instant (0 = none), checked in design §6's order."""
    mb, mf, ml, mo, mocc = margins
    conds = [tr.x_pf <= 0, mf < 0, ~(mb > 0), ml < 0, mo < 0, mocc <= 0]
    code = jnp.asarray(0, jnp.int32)
    for c, val in reversed(list(zip(conds, range(1, 7)))):
        code = jnp.where(c, val, code)
    return code


def _beta_of(internal):
    return getattr(internal, "beta", None)


def _where(c, a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.where(c, x, y), a, b)


def _materialize_floats(tree):
    return jax.tree_util.tree_map(
        lambda x: materialize(x) if jnp.issubdtype(x.dtype, jnp.inexact) else x, tree)


def _all_finite(tree):
    # One elementwise test of the sum: it is non-finite iff some term is (inf - inf
    # is nan). Per-leaf isfinite + all() reductions cost ~5x the whole step on CPU.
    total = sum(jnp.sum(x) for x in jax.tree_util.tree_leaves(tree)
                if jnp.issubdtype(x.dtype, jnp.inexact))
    return jnp.isfinite(total)


def controller_rates(controller, obs, internal, sc: Scenario, cfg: SimConfig):
    """(v_f, omega_f, d internal/dt, aux) of a controller at one instant, for the
    continuous-time mode: its ``rates`` method, or for a controller without internal
    state (an empty pytree, e.g. baselines.ClassicalIBVS) its ``control`` with a zero rate."""
    if hasattr(controller, "rates"):
        return controller.rates(obs, internal, sc, cfg)
    if jax.tree_util.tree_leaves(internal):
        raise ValueError(f"sim.continuous = true needs the controller's rates(obs, internal, scenario, config) "
                         f"(the time derivative of its internal state); {type(controller).__name__} has none")
    v, w, new, aux = controller.control(obs, internal, sc, cfg)
    return v, w, new, aux


def _rk4_closed_loop(st: SimState, stage1, bad, t_k, sc: Scenario, cfg: SimConfig, controller, ref):
    """One RK4 step of length dt of the continuous-time closed loop (design §5): leader,
    follower and the controller's internal state advance jointly, the sensors are read
    and the law (controller_rates) evaluated at every stage.

    stage1: (v_f, omega_f, internal rate) at t_k (already clipped; zero where ``bad``).
    An event (design §6), a non-finite value or a command beyond CONTROL_RANGE at stage
    2, 3 or 4 is returned as the step's event code (0 = none); the caller then ends the
    scenario at t_k. A bad stage feeds the controller ``ref`` (no NaN in gradients).

    Returns (leader Pose, follower Pose, internal state at t_k + dt, event code).
    """
    rb, dt = sc.robots, cfg.dt
    L0, F0, z0 = st.leader, st.follower, st.ctrl
    tmap = jax.tree_util.tree_map
    v, w, zr = stage1
    zr = tmap(lambda r: jnp.where(bad, 0.0, r), zr)
    vl, wl = leader_inputs(sc.leader, t_k)
    k1 = (pose_rate(L0, vl, wl), pose_rate(F0, v, w), zr)

    def stage(carry, xs):
        # stage i = 2, 3, 4: the state base + h k_{i-1}, the law there, k_i; the weighted
        # sum k1 + 2 k2 + 2 k3 + k4 accumulates in the carry. (A scan over the three stages
        # traces the sensing and the law once instead of three times: less to compile.)
        (kL, kF, kz), acc, ev = carry
        h, weight = xs
        Lp, Fp = pose_stage(L0, *kL, h), pose_stage(F0, *kF, h)
        zp = tmap(lambda a, r: a + h * r, z0, kz)
        obs, tr = _sense(st.replace(leader=Lp, follower=Fp), sc, cfg, None)
        code = _event(tr, _margins(tr, _beta_of(zp), sc))
        sbad = bad | (code != 0) | (ev != 0)
        obs_c = _materialize_floats(_where(sbad, ref[0], obs))
        v, w, zr, _ = controller_rates(controller, obs_c, _where(sbad, ref[1], zp), sc, cfg)
        v, w, zr = _materialize_floats((v, w, zr))
        in_range = (jnp.abs(v) <= CONTROL_RANGE[0]) & (jnp.abs(w) <= CONTROL_RANGE[1])
        code = jnp.where(code != 0, code, jnp.where(_all_finite((v, w, zr)),
                                                    jnp.where(in_range, 0, CONTROL_RANGE_CODE), NONFINITE))
        ev = jnp.where(ev != 0, ev, jnp.where(bad, 0, code))
        ok = ~bad & (ev == 0)
        v = jnp.where(ok, jnp.clip(v, -rb.v_max, rb.v_max), 0.0)
        w = jnp.where(ok, jnp.clip(w, -rb.omega_max, rb.omega_max), 0.0)
        zr = tmap(lambda r: jnp.where(ok, r, 0.0), zr)
        vl, wl = leader_inputs(sc.leader, t_k + h)
        k = (pose_rate(Lp, vl, wl), pose_rate(Fp, v, w), zr)
        acc = tmap(lambda a, b: a + weight * b, acc, k)
        return (k, acc, ev), None

    dtype = t_k.dtype
    xs = (jnp.asarray([0.5 * dt, 0.5 * dt, dt], dtype), jnp.asarray([2.0, 2.0, 1.0], dtype))
    (_, (sL, sF, sz), ev), _ = jax.lax.scan(stage, (k1, k1, jnp.asarray(0, jnp.int32)), xs)
    newL, newF = rk4_combine(L0, sL, dt), rk4_combine(F0, sF, dt)
    new_z = tmap(lambda a, r: a + dt / 6.0 * r, z0, sz)
    return newL, newF, new_z, ev


def init_state(sc: Scenario, cfg: SimConfig, controller=DEFAULT_CONTROLLER, key=None) -> SimState:
    """The state at t = 0 (jit/vmap-able; validation is ``validate_scenario``)."""
    dt = sc.robots.h.dtype
    if key is None:
        key = jnp.zeros((2,), jnp.uint32)
    elif jnp.issubdtype(jnp.asarray(key).dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    return SimState(
        leader=pose_from_array(sc.robots.leader0), follower=pose_from_array(sc.robots.follower0),
        ctrl=controller.init(sc), k=jnp.asarray(0, jnp.int32), status=jnp.asarray(OK, jnp.int32),
        event_time=jnp.asarray(jnp.nan, dt), v_prev=jnp.zeros((), dt), w_prev=jnp.zeros((), dt),
        queue=jnp.zeros((cfg.delay, 2), dt), key=jnp.asarray(key, jnp.uint32))


def init_running(dtype, event_time: bool = False) -> dict:
    """The scan's running-metric carry: separate [] / [2] arrays (a [B, 12] carry with a
    short minor axis costs far more per step on CPU); ``to_running`` stacks them.
    ``event_time`` (SimConfig.event_time) adds the five normalised margins of the last
    instant and the event's fraction of its period."""
    z = jnp.zeros((), dtype)
    run = {f"min_{k}": jnp.asarray(jnp.inf, dtype) for k in MIN_KEYS}
    run.update({k: z for k in INT_KEYS})
    run.update(peak_v=z, peak_w=z, settle_m=z, settle_n=z, final_m=z, final_n=z,
               n_ok=jnp.asarray(0, jnp.int32))
    if event_time:
        run.update({f"prev_{k}": jnp.asarray(PENALTY_CAP, dtype) for k in MIN_KEYS})
        run["event_frac"] = jnp.ones((), dtype)
    return run


def to_running(run: dict) -> Running:
    st = lambda ks: jnp.stack([run[k] for k in ks], axis=-1)
    return Running(mins=st([f"min_{k}" for k in MIN_KEYS]), ints=st(INT_KEYS),
                   peaks=st(["peak_v", "peak_w"]), settle=st(["settle_m", "settle_n"]),
                   final_error=st(["final_m", "final_n"]), n_ok=run["n_ok"], event_frac=run.get("event_frac"))


# the event code of each margin's crossing, in MARGIN_NAMES order
_MARGIN_EVENT = (BOUNDARY, FOV, COLLISION_LEADER, COLLISION_OBSTACLE, OCCLUSION)


def _event_fraction(run, margins, ev, fail, k):
    """(event fraction, new previous margins): for a scenario failing at this instant by a
    margin event, where in (t_{k-1}, t_k] that margin (over its MARGIN_SCALES scale) crossed
    0, by linear interpolation; 1 for any other event."""
    frac = jnp.ones((), margins[0].dtype)
    prev = {}
    for name, m_, s_, code in zip(MIN_KEYS, margins, MARGIN_SCALES, _MARGIN_EVENT):
        x = jnp.where(jnp.isfinite(m_), m_, PENALTY_CAP * s_) / s_
        mp = run[f"prev_{name}"]
        crossed = fail & (ev == code) & (x <= 0) & (mp > 0) & (k > 0)
        f = mp / jnp.where(crossed, mp - x, 1.0)
        frac = jnp.where(crossed, jnp.clip(f, 1e-3, 1.0), frac)
        prev[f"prev_{name}"] = x
    return frac, prev


def step(st: SimState, run: dict, sc: Scenario, cfg: SimConfig, controller, ref):
    """One control instant k -> k+1. ``run`` is the running-metric carry
    (``init_running``); ``ref`` = (obs0, internal0), the valid observation and internal
    state at t = 0 fed to the controller in place of a failed one's.

    Returns (state, running carry, record) with the record of instant k.
    """
    T = cfg.control_period
    t_k = st.k.astype(sc.robots.h.dtype) * T
    if cfg.noise:
        key, sub = jax.random.split(jax.random.wrap_key_data(st.key))
        new_key = jax.random.key_data(key)
    else:
        sub, new_key = None, st.key
    obs, tr = _sense(st, sc, cfg, sub)
    margins = _margins(tr, _beta_of(st.ctrl), sc)
    active = st.k < cfg.n_control
    # training mode: every active instant is integrated (an event is only recorded), and the
    # total law is evaluated on the scenario's own observation
    # (a scenario that went non-finite stays frozen: its status is then NONFINITE)
    alive = active & (st.status != NONFINITE) if cfg.training else (st.status == OK) & active
    ev = _event(tr, margins)
    bad = ~alive if cfg.training else ~alive | (ev != 0)
    obs_c = _materialize_floats(_where(bad, ref[0], obs))
    int_c = _where(bad, ref[1], st.ctrl)
    if cfg.continuous:   # new_int is the rate of the internal state at t_k (RK4 stage 1)
        v, w, new_int, aux = controller_rates(controller, obs_c, int_c, sc, cfg)
    else:
        v, w, new_int, aux = controller.control(obs_c, int_c, sc, cfg)
    v, w, new_int = _materialize_floats((v, w, new_int))
    # A finite but absurd command (near det G = 0 the law asks for 1e16 m/s) would make
    # the RK4 step overflow; it is an event of its own, before anything is integrated.
    in_range = (jnp.abs(v) <= CONTROL_RANGE[0]) & (jnp.abs(w) <= CONTROL_RANGE[1])
    ev = jnp.where(ev != 0, ev, jnp.where(_all_finite((v, w, new_int)),
                                          jnp.where(in_range, 0, CONTROL_RANGE_CODE), NONFINITE))
    rb = sc.robots
    if cfg.training:   # only a non-finite value stops the integration; commands clipped to the range
        go = alive & _all_finite((v, w, new_int))
        v = jnp.clip(v, -TRAIN_COMMAND_MAX[0], TRAIN_COMMAND_MAX[0])
        w = jnp.clip(w, -TRAIN_COMMAND_MAX[1], TRAIN_COMMAND_MAX[1])
    else:
        go = alive & (ev == 0)
    # Failed or frozen scenarios integrate u = 0 (so nothing non-finite is ever computed).
    v = jnp.where(go, jnp.clip(v, -rb.v_max, rb.v_max), 0.0)
    w = jnp.where(go, jnp.clip(w, -rb.omega_max, rb.omega_max), 0.0)
    if cfg.delay > 0:
        va, wa = st.queue[0, 0], st.queue[0, 1]
        queue = jnp.concatenate([st.queue[1:], jnp.stack([v, w])[None]], axis=0)
    else:
        va, wa, queue = v, w, st.queue

    S, dt = cfg.substeps, cfg.dt
    i0 = st.k * S

    def sub(j, poses):
        Lp, Fp = poses[:2]
        tau = (i0 + j).astype(t_k.dtype) * dt
        Lp, Fp = rk4_leader(Lp, sc.leader, tau, dt), rk4_held(Fp, va, wa, dt)
        if len(poses) == 2:
            return Lp, Fp
        # a collision at an integration step inside the period (the last one is the next
        # instant's state, checked there with every event): design §6
        hit = poses[2]
        return Lp, Fp, jnp.where((hit == 0) & (j < S - 1), _collision(Lp, Fp, sc), hit)

    if cfg.continuous:
        newL, newF, new_int, ev_stage = _rk4_closed_loop(st, (va, wa, new_int), ~go, t_k, sc, cfg, controller, ref)
        ev = jnp.where(ev != 0, ev, ev_stage)
        go = alive & (ev == 0)
        ev = jnp.where(go & ~_all_finite(new_int), NONFINITE, ev)
    elif S == 1:
        newL, newF = sub(0, (st.leader, st.follower))
    else:
        newL, newF, hit = jax.lax.fori_loop(0, S, sub, (st.leader, st.follower, jnp.asarray(0, jnp.int32)))
        ev = jnp.where(go & (hit != 0), hit, ev)
    # The integrated state is checked too (the leader's: a schedule too fast for dt): the
    # scenario ends as nonfinite at t_k and keeps its last finite state, instead of carrying
    # inf/nan into the next instant.
    ev = jnp.where(go & ~_all_finite((newF, newL)), NONFINITE, ev)
    if cfg.training:   # the first event is recorded; the state goes on while it is finite
        go = go & _all_finite((newF, newL))
        fail = alive & (((st.status == OK) & (ev != 0)) | ~go)
        ev = jnp.where(go, ev, NONFINITE)
    else:
        fail = alive & (ev != 0)
        go = alive & (ev == 0)

    status = jnp.where(fail, ev, st.status)
    new = SimState(
        leader=_where(go, newL, st.leader), follower=_where(go, newF, st.follower),
        ctrl=_where(go, new_int, st.ctrl), k=st.k + 1, status=status,
        event_time=jnp.where(fail, t_k, st.event_time),
        v_prev=jnp.where(go, va, st.v_prev), w_prev=jnp.where(go, wa, st.w_prev), queue=jnp.where(go, queue, st.queue),
        key=new_key)
    if cfg.training:
        # values go on after the first event, derivatives do not: the unfrozen law past an
        # event is unstable (its gradient grows ~1e25 in 0.1 s, design §8), so the state after the event and what is accumulated from it are constants
        new = _where(status == OK, new, jax.lax.stop_gradient(new))

    # Running metrics over ok instants (the record of an event instant is excluded).
    # Mask with where, not "* g": at an event instant e or a margin may be huge or
    # inf (e.g. behind the camera), and inf * 0 = nan would poison the integrals.
    bd = sc.boundary
    e_m, e_n = tr.m - bd.m_d, tr.n - bd.n_d
    mb, mf, ml, mo, mocc = margins
    am, an = jnp.where(go, jnp.abs(e_m), 0.0), jnp.where(go, jnp.abs(e_n), 0.0)
    dv, dw = (va - st.v_prev) / T, (wa - st.w_prev) / T
    gz = lambda x: jnp.where(go, x, 0.0)
    incr = {"ise_m": am * am, "ise_n": an * an, "iae_m": am, "iae_n": an, "itae_m": t_k * am,
            "itae_n": t_k * an, "effort": gz(va * va + wa * wa), "rate": gz(dv * dv + dw * dw)}
    for key, m_, s_ in zip(("pen_boundary", "pen_fov", "pen_leader", "pen_obstacle"), (mb, mf, ml, mo), PENALTY_SCALES):
        m_ = jnp.minimum(jnp.where(go, m_, PENALTY_CAP * s_), PENALTY_CAP * s_)
        if cfg.training:
            m_ = jnp.maximum(m_, -TRAIN_PEN_FLOOR * s_)
        incr[key] = gz(jnp.exp(-m_ / s_))
    if cfg.training:
        pre = (st.status == OK) & (ev == 0)
        incr = {k: jnp.where(pre, v, jax.lax.stop_gradient(v)) for k, v in incr.items()}
    new_run = {k: run[k] + T * v for k, v in incr.items()}
    for key, m_ in zip(MIN_KEYS, margins):
        new_run[f"min_{key}"] = jnp.where(go, jnp.minimum(run[f"min_{key}"], m_), run[f"min_{key}"])
    new_run["peak_v"] = jnp.maximum(run["peak_v"], gz(jnp.abs(va)))
    new_run["peak_w"] = jnp.maximum(run["peak_w"], gz(jnp.abs(wa)))
    new_run["settle_m"] = jnp.where(go & (am > bd.beta_inf_m), t_k + T, run["settle_m"])
    new_run["settle_n"] = jnp.where(go & (an > bd.beta_inf_n), t_k + T, run["settle_n"])
    new_run["final_m"] = jnp.where(go, e_m, run["final_m"])
    new_run["final_n"] = jnp.where(go, e_n, run["final_n"])
    new_run["n_ok"] = run["n_ok"] + go.astype(jnp.int32)
    if cfg.event_time:
        # the zero crossing of the event's margin between t_{k-1} (> 0) and t_k (<= 0):
        # t_{k-1} + frac T_c, a differentiable event time (design §8)
        frac, prev = _event_fraction(run, margins, ev, fail, st.k)
        new_run["event_frac"] = jnp.where(fail, frac, run["event_frac"])
        new_run.update({k_: jnp.where(go, v_, run[k_]) for k_, v_ in prev.items()})
    run = new_run
    e = jnp.stack([e_m, e_n])

    rec = {"t": t_k, "leader": jnp.stack([st.leader.x, st.leader.y, st.leader.th]),
           "follower": jnp.stack([st.follower.x, st.follower.y, st.follower.th]),
           "pixel": jnp.stack([tr.m, tr.n]), "error": e, "control": jnp.stack([va, wa]), "status": status,
           # the scenario's own internal state (a failed one's controller was fed ``ref``)
           **{k_: getattr(st.ctrl, k_, aux[k_]) for k_ in ("beta", "h_hat", "vartheta_hat")},
           "f": jnp.where(bad, 0.0, aux["f"]), "sel": jnp.where(bad, -1, aux["sel"])}
    return new, run, rec


def final_instant(st: SimState, sc: Scenario, cfg: SimConfig) -> dict:
    """The last state of a rollout as one record row (the record itself holds the instants
    t_k, k < K, so the state at t = T is only here).

    For an ok scenario it is the state at t = K T_c = duration; for one that had an event
    the frozen state at the event instant (``event_time``). Keys (leading batch axes of
    ``st`` kept): t [] (s), leader, follower [3] (x, y (m), theta (rad)), pixel, error [2]
    (px, true pixel of the final pose), beta [4] (px; nan for a law without boundaries),
    h_hat [] (m), vartheta_hat [] (1/s), status [].
    """
    L, F = st.leader, st.follower
    x_pf, y_pf = body_frame(L.x, L.y, F.x, F.y, F.c, F.s)
    m, n = project(x_pf, y_pf, sc.robots.h, sc.camera)
    bd = sc.boundary
    T = jnp.asarray(cfg.duration, L.x.dtype)
    nan = jnp.full_like(L.x, jnp.nan)
    c = st.ctrl
    betas = c.betas if hasattr(c, "betas") else (nan,) * 4
    return {"t": jnp.where(st.status == OK, T, st.event_time),
            "leader": jnp.stack([L.x, L.y, L.th], axis=-1), "follower": jnp.stack([F.x, F.y, F.th], axis=-1),
            "pixel": jnp.stack([m, n], axis=-1), "error": jnp.stack([m - bd.m_d, n - bd.n_d], axis=-1),
            "beta": jnp.stack(betas, axis=-1), "h_hat": getattr(c, "h_hat", nan),
            "vartheta_hat": getattr(c, "vartheta_hat", nan), "status": st.status}


def _cast(sc: Scenario, dtype) -> Scenario:
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), sc)


def _check_dtype(cfg: SimConfig):
    if cfg.dtype == "float64" and not jax.config.jax_enable_x64:
        raise ValueError('sim.dtype = "float64" needs 64-bit JAX: call '
                         'jax.config.update("jax_enable_x64", True) first, or use dtype="float32"')


def block_size(cfg: SimConfig) -> int:
    """Instants per scan block: record_every, or 100 in metrics-only mode."""
    return cfg.record_every if cfg.record_every > 0 else min(100, cfg.n_control)


def rollout(sc: Scenario, cfg: SimConfig, controller=DEFAULT_CONTROLLER, key=None, progress=None):
    """Simulate ONE scenario (vmap outside for a batch).

    Returns (final SimState, Running metrics, record) where the record is a dict of
    arrays with a leading time axis of ceil(K / record_every) instants (None when
    record_every = 0): t [R], leader [R,3], follower [R,3] (x, y, theta), pixel [R,2]
    (m, n), error [R,2], beta [R,4], control [R,2] (v_f, omega_f applied from t_k),
    h_hat [R], vartheta_hat [R], f [R,2] (f1, f2), sel [R,2] (selected obstacles, -1
    none), status [R] (after the check at t_k). Row r is the instant t = r * record_every
    * T_c; the last row is an instant before t = T (the state at t = T is the final
    SimState, as a row: ``final_instant``). With ``cfg.continuous`` an instant is one RK4
    step dt (= T_c) of the continuous-time loop (design §5).

    progress: None, or a reporter factory ``progress(K, T_c) -> report``, called once when
    the rollout is traced; ``report(k)`` runs on the host (``jax.debug.callback``) on about
    200 blocks with the instants done (``ftibvs_jax.study.progress.instants_callback``; the
    public API passes it for ``SimConfig.progress``). Static under jit.
    """
    _check_dtype(cfg)
    dtype = jnp.dtype(cfg.dtype)
    sc = _cast(sc, dtype)
    # a controller's own float parameters follow the simulation dtype too
    controller = jax.tree_util.tree_map(
        lambda x: jnp.asarray(x, dtype) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating) else x, controller)
    st0 = init_state(sc, cfg, controller, key)
    obs0, _ = _sense(st0, sc, cfg.replace(noise=False), None)
    ref = (obs0, st0.ctrl)
    B = block_size(cfg)
    n_blocks = math.ceil(cfg.n_control / B)

    keep = cfg.record_every > 0
    report = progress(cfg.n_control, cfg.control_period) if progress is not None else None

    def inner(c, _):
        s2, r2, rec = step(*c, sc, cfg, controller, ref)
        return (s2, r2), (rec if keep else None)

    # progress: a host callback on about 200 blocks of the run (a callback per block cost
    # 9x the rollout with record_every = 1), chosen by the block index, which the scan
    # carries as its unbatched input so that under vmap the cond stays a cond
    every = max(1, n_blocks // 200)

    def block(carry, i):
        # One scan per block traces ``step`` once (compile time matters for grad);
        # the block's record is its first instant's.
        carry, recs = jax.lax.scan(inner, carry, None, length=B)
        if report is not None:
            k = carry[0].k
            jax.lax.cond((i % every == 0) | (i == n_blocks - 1), lambda: jax.debug.callback(report, k), lambda: None)
        return carry, (jax.tree_util.tree_map(lambda x: x[0], recs) if keep else None)

    if cfg.checkpoint:
        block = jax.checkpoint(block)
    xs = jnp.arange(n_blocks) if report is not None else None     # the default program is unchanged
    (st, run), recs = jax.lax.scan(block, (st0, init_running(dtype, cfg.event_time)), xs, length=n_blocks)
    return st, to_running(run), recs
