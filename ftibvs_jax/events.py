"""One instant of a scenario: its state, what the sensors read, the signed margins and the
first event (design §6); the status codes, the control range and the training-mode limits.

The lowest floor of the rollout: ``step`` (one control instant), ``running`` (the metrics)
and ``sim`` (the scan) build on it. The XLA:CPU rules that shape this code are in the
docstring of ``ftibvs_jax.step``.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ._math import materialize, rotate, where
from ._types import Array, pytree_dataclass
from .camera import body_frame, project
from .config import SimConfig
from .controller import Observation
from .kinematics import Pose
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
        inside = lambda lam, d: where((lam > 0) & (lam < 1), d, jnp.inf)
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
    code = where(dx * dx + dy * dy < (rb.r_l + rb.r_f) ** 2, COLLISION_LEADER, 0)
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
    return where(code != 0, code, where(hit, COLLISION_OBSTACLE, 0)).astype(jnp.int32)


def _event(tr: Truth, margins):
    """First event code at this instant (0 = none), checked in design §6's order."""
    mb, mf, ml, mo, mocc = margins
    conds = [tr.x_pf <= 0, mf < 0, ~(mb > 0), ml < 0, mo < 0, mocc <= 0]
    code = jnp.asarray(0, jnp.int32)
    for c, val in reversed(list(zip(conds, range(1, 7)))):
        code = where(c, val, code)
    return code
