"""Obstacle geometry of Sec. II-B, the left/right selection and activations (23)-(28)."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ._math import materialize, safe_div, smooth_step, where
from ._types import Array, pytree_dataclass
from .params import Boundary, Obstacles


@pytree_dataclass
class Lidar:
    """Per-obstacle readings, each [N] (what the LiDAR and Line 0 give).

    lam: line parameter of the foot point on Line 0 (0 at the leader, 1 at the follower);
    d: clearance of Line 0 (or the segment) from the obstacle's edge (m), d_j;
    r_jf: clearance of the follower's centre from the obstacle's edge (m);
    left: 1.0 where the obstacle is on the left of Line 0 (facing the leader), else 0.0;
    lateral: C(c_j) - C(P_f), lateral offset along the leader's left normal (m);
    radius: r_Oj (m);
    offset: signed distance of the centre c_j from Line 0 (m), > 0 on the left (``left``
      is offset > 0); read only by the soft selection (XLA removes it otherwise).
    """
    lam: Array
    d: Array
    r_jf: Array
    left: Array
    lateral: Array
    radius: Array
    offset: Array


@pytree_dataclass
class Activation:
    """The two selected obstacles' terms: f1, f2, f12 of (24)-(26), the masked
    T_j = f_j exp(kappa_p rho_j) / (d_j r_j) of (18)-(19), rho1, rho2 (m), and
    the selected indices idx1, idx2 (-1 when none)."""
    f1: Array
    f2: Array
    f12: Array
    T1: Array
    T2: Array
    rho1: Array
    rho2: Array
    idx1: Array
    idx2: Array


# Obstacle fields of up to UNROLL_MAX obstacles are evaluated one obstacle at a time on
# scalars (unrolled: the fastest form on XLA:CPU, step.py's rule 1); larger ones as [N]
# vectors with reductions over the obstacle axis, so that the program, and its compile
# time, do not grow with N (issue 22; ``benchmarks/bench_obstacles.py``). Both forms
# compute the same values (tests/test_core_obstacles_vector.py).
UNROLL_MAX = 8


def vectorised(n: int) -> bool:
    """Whether a field of ``n`` obstacles takes the vector form (static)."""
    return n > UNROLL_MAX


def lidar(xl, yl, xf, yf, cl, sl, obs: Obstacles, segment: bool = False) -> Lidar:
    """Geometry of every obstacle relative to Line 0 P(lam) = lam P_f + (1 - lam) P_l.

    Args: leader/follower positions (m), (cl, sl) = (cos, sin) theta_l, obstacles
    ([N, 2] centres, [N] radii); ``segment`` (static) measures d_j to the segment.
    """
    ux, uy = xf - xl, yf - yl                      # P_f - P_l
    L2 = ux * ux + uy * uy
    inv_L = safe_div(1.0, jnp.sqrt(L2))
    inv_L2 = safe_div(1.0, L2)
    if vectorised(obs.radii.shape[-1]):
        return Lidar(radius=obs.radii, **_readings(obs.centers[:, 0], obs.centers[:, 1], obs.radii,
                                                   xl, yl, xf, yf, cl, sl, ux, uy, inv_L, inv_L2, segment))
    cols = {k: [] for k in ("lam", "d", "r_jf", "left", "lateral", "offset")}
    # One obstacle at a time on scalars, stacked once at the end: every value is then
    # read at one index only (see the XLA:CPU rule in step.py), and a consumer's
    # ``li.d[j]`` folds to the j-th scalar (slice of a concatenate).
    for j in range(obs.radii.shape[-1]):
        r = _readings(obs.centers[j, 0], obs.centers[j, 1], obs.radii[j], xl, yl, xf, yf, cl, sl,
                      ux, uy, inv_L, inv_L2, segment)
        for k, v in r.items():
            cols[k].append(v)
    st = {k: jnp.stack(v) for k, v in cols.items()}
    return Lidar(radius=obs.radii, **st)


def _readings(cx, cy, rad, xl, yl, xf, yf, cl, sl, ux, uy, inv_L, inv_L2, segment):
    """The readings of obstacle(s) (cx, cy, rad): scalars, or [N] vectors."""
    wx, wy = cx - xl, cy - yl                      # c - P_l
    lam = (wx * ux + wy * uy) * inv_L2
    if segment:
        lc = jnp.clip(lam, 0.0, 1.0)
        px, py = wx - lc * ux, wy - lc * uy
        dist = jnp.sqrt(px * px + py * py)
    else:
        dist = jnp.abs(ux * wy - uy * wx) * inv_L
    fx, fy = cx - xf, cy - yf                      # c - P_f
    # cross(P_l - P_f, c - P_f) > 0  <=>  left of Line 0 looking from R_f to R_l.
    # (astype, not where(.., 1.0, 0.0): Python floats would be float64 under x64)
    cross = (-ux) * fy - (-uy) * fx
    # C(P) = -sin(th_l) P_x + cos(th_l) P_y, differences only (rotation invariant).
    return {"lam": lam, "d": dist - rad, "r_jf": jnp.sqrt(fx * fx + fy * fy) - rad,
            "left": (cross > 0).astype(lam.dtype), "lateral": -sl * fx + cl * fy, "offset": cross * inv_L}


_KEYS = ("lam", "d", "r_jf", "lateral", "radius")     # the readings a selection picks


# Training mode (SimConfig.training): d_j and r_j of the T_j terms are at least this (m),
# so that a collision in an unfrozen rollout does not divide by zero.
TRAIN_GAP_MIN = 0.02


def activate(li: Lidar, r_f, bd: Boundary, kappa_p, selection: str = "window",
             tau: float = 0.0, floor: float = 0.0, straight_through: bool = False) -> Activation:
    """Select O1 (left) and O2 (right) and evaluate (23)-(26) and the T_j terms.

    Rule "window": candidates on each side have a non-zero ramp,
    -delta_s1 < lam < 1 + delta_s2; "strict": 0 < lam < 1. The candidate with the
    least d_j is selected; with none, f_j = 0 and T_j = 0 (never 0 * inf).

    ``tau`` (m, static): 0 is the paper's hard argmin above. ``tau > 0`` is the
    differentiable surrogate's soft selection (``soft_select``, design §8; window rule
    only): the selected readings and f_j are softmin-weighted averages over the side's
    candidates, tending to the hard choice as tau -> 0. ``straight_through`` (static, with
    tau > 0): the values are the hard selection's and the derivatives the soft one's,
    soft + stop_gradient(hard - soft). ``floor`` (m, static; training mode) > 0 floors
    d_j and r_j in the T_j terms.
    """
    N = li.d.shape[-1]
    if tau > 0.0:
        order = None if vectorised(N) else soft_order(li.d, tau)
        f1, b1, idx1 = soft_select(li, True, bd.delta11, bd.delta12, tau, order)
        f2, b2, idx2 = soft_select(li, False, bd.delta21, bd.delta22, tau, order)
        soft = _terms(f1, b1, idx1, f2, b2, idx2, r_f, bd, kappa_p, floor)
        if not straight_through:
            return soft
        hard = activate(li, r_f, bd, kappa_p, selection, 0.0, floor)
        st = lambda s_, h_: s_ + jax.lax.stop_gradient(h_ - s_) if jnp.issubdtype(s_.dtype, jnp.inexact) else h_
        return jax.tree_util.tree_map(st, soft, hard)

    def side(is_side, d1, d2):
        if selection == "window":
            cand = (li.lam > -d1) & (li.lam < 1.0 + d2)
        else:
            cand = (li.lam > 0.0) & (li.lam < 1.0)
        cand = cand & is_side
        if vectorised(N):
            return _side_vector(li, cand, d1, d2)
        # argmin of d over the candidates, unrolled over the (static, small) obstacle
        # axis: strict "<" keeps the lowest index on ties. Reductions over that short
        # axis each cost a separate kernel on CPU; this chain fuses with its neighbours.
        best = {"d": jnp.asarray(jnp.inf, li.d.dtype)}
        idx, any_ = jnp.asarray(-1, jnp.int32), jnp.asarray(False)
        keys = _KEYS
        for k in keys[:1] + keys[2:]:
            best[k] = jnp.zeros((), li.d.dtype)
        for j in range(N):
            better = cand[j] & (li.d[j] < best["d"])
            for k in keys:
                best[k] = where(better, getattr(li, k)[j], best[k])
            idx = where(better, j, idx)
            any_ = any_ | cand[j]
        best = {k: materialize(v) for k, v in best.items()}     # read by f, rho and T
        f = smooth_step(best["lam"], -d1, d1) - smooth_step(best["lam"], 1.0, d2)
        return where(any_, f, 0.0), best, idx

    f1, b1, idx1 = side(li.left > 0.5, bd.delta11, bd.delta12)
    f2, b2, idx2 = side(li.left <= 0.5, bd.delta21, bd.delta22)
    return _terms(f1, b1, idx1, f2, b2, idx2, r_f, bd, kappa_p, floor)


def _side_vector(li: Lidar, cand, d1, d2):
    """``activate``'s side selection over [N] vectors (a field of more than UNROLL_MAX):
    the least d_j among the candidates (argmin keeps the lowest index on ties, as the
    unrolled chain's strict "<" does), its readings indexed at it."""
    # two plain min-reductions, not argmin: XLA:CPU emits a variadic (value, index)
    # reduction as scalar code, ~a quarter of a 32-obstacle step (benchmarks/targets.py)
    dm = where(cand, li.d, jnp.inf)
    dmin = jnp.min(dm)
    hit = dmin < jnp.inf
    iota = jnp.arange(li.d.shape[-1], dtype=jnp.int32)
    j = jnp.min(where(dm == dmin, iota, li.d.shape[-1]))
    # the readings at j, indexed (a gather computes obstacle j's readings alone), not a
    # one-hot sum over N (five more reductions, each recomputing every obstacle's readings)
    jc = jnp.minimum(j, li.d.shape[-1] - 1)
    best = {k: materialize(where(hit, getattr(li, k)[jc], 0.0)) for k in _KEYS}
    best["d"] = where(hit, best["d"], jnp.inf)
    f = smooth_step(best["lam"], -d1, d1) - smooth_step(best["lam"], 1.0, d2)
    return where(jnp.any(cand), f, 0.0), best, where(hit, j, -1).astype(jnp.int32)


def _terms(f1, b1, idx1, f2, b2, idx2, r_f, bd, kappa_p, floor=0.0):
    """(23)-(26) and T_j from each side's ramp f_j and selected readings b_j (dicts of _KEYS)."""
    # (23) r_j = r_jf - r_f; rho_1 = (C(P_f)+r_f) - (C(c1)-r_O1); rho_2 = (C(c2)+r_O2) - (C(P_f)-r_f).
    rho1 = r_f + b1["radius"] - b1["lateral"]
    rho2 = b2["lateral"] + b2["radius"] + r_f
    T1 = _term(f1, kappa_p, rho1, b1["d"], b1["r_jf"] - r_f, floor)
    T2 = _term(f2, kappa_p, rho2, b2["d"], b2["r_jf"] - r_f, floor)
    f12 = smooth_step(f1 - f2, 0.0, bd.delta_d) + smooth_step(f2 - f1, 0.0, bd.delta_d)
    m = materialize
    return Activation(f1=m(f1), f2=m(f2), f12=m(f12), T1=m(T1), T2=m(T2), rho1=rho1, rho2=rho2,
                      idx1=idx1, idx2=idx2)


# Length (m) that sets how fast the window's edges sharpen with tau (soft_select).
RAMP_LENGTH = 1.0


def soft_order(d, tau: float):
    """{(j, k): sigmoid((d_j - d_k) / tau)} for j != k, the soft "d_k < d_j" (both sides
    share it; each entry computed directly, so a complement is never 1 - 1)."""
    N = d.shape[-1]
    out = {}
    for j in range(N):
        for k in range(j + 1, N):
            x = (d[j] - d[k]) / tau
            out[j, k], out[k, j] = materialize(jax.nn.sigmoid(x)), materialize(jax.nn.sigmoid(-x))
    return out


def soft_select(li: Lidar, left: bool, d1, d2, tau: float, order=None):
    """Soft selection of one side's obstacle (the surrogate, design §8): (f, readings, idx).

    The hard rule picks, among the side's candidates, the one with the least d_j. Its
    soft version gives obstacle j the weight

        P_j = i_j prod_{k != j} (1 - i_k sigmoid((d_j - d_k) / tau)),

    the probability that j comes first in a soft ordering by d_j when each obstacle is a
    candidate with probability i_j = s_j u_j: s_j = sigmoid(+-offset_j / tau) is its
    membership of this side (+ left, - right; offset_j its signed distance from Line 0,
    m), u_j = sigmoid((lam_j + delta_s1) / (delta_s1 c)) sigmoid((1 + delta_s2 - lam_j) /
    (delta_s2 c)), c = tau / RAMP_LENGTH, its membership of the window. An obstacle that
    is not a candidate (i_k ~ 0) leaves the others' weights alone, whatever its d_k. The
    side's ramp is f = sum_j P_j a_j, a_j = f(lam_j, -delta_s1, delta_s1) - f(lam_j, 1,
    delta_s2) the window ramp (27) of obstacle j, and each reading of _KEYS (lam, d_j,
    r_jf, C(c_j), r_Oj; so r_j and rho_j of (23) too) is its average with the weights
    P_j / sum_k P_k. As tau -> 0, i_j -> [on this side and in the window], the sigmoid
    -> [d_k < d_j] and P is one-hot on the least d_j: the hard rule. idx (for the record)
    is the largest weight's index, -1 where sum P < 1/2 (no candidate, roughly).

    Numerics: log P_j is formed from log-sigmoids and from 1 - i_k o_jk = o_kj + o_jk (1 -
    i_k) (both terms computed directly, floored at the dtype's tiny), and the averaging
    weights are a softmax of log P: far from every candidate (P ~ 1e-200) neither a value
    nor a gradient overflows (a plain P / sum P has a 1 / (sum P)^2 in its derivative).
    """
    N = li.d.shape[-1]
    if vectorised(N):
        return _soft_select_vector(li, left, d1, d2, tau)
    order = soft_order(li.d, tau) if order is None else order
    c = tau / RAMP_LENGTH
    tiny = jnp.finfo(li.d.dtype).tiny
    ramp, lg_inc, co_inc = [], [], []
    for j in range(N):
        lam = li.lam[j]
        a = smooth_step(lam, -d1, d1) - smooth_step(lam, 1.0, d2)
        x = li.offset[j] / tau
        # log of: side membership, and the window -d1 < lam < 1 + d2 with smoothed edges
        lg = (jax.nn.log_sigmoid(x if left else -x) + jax.nn.log_sigmoid((lam + d1) / (d1 * c))
              + jax.nn.log_sigmoid((1.0 + d2 - lam) / (d2 * c)))
        ramp.append(materialize(a))
        lg_inc.append(materialize(lg))
        co_inc.append(materialize(-jnp.expm1(lg)))           # 1 - i_j, accurate near i_j = 1
    lg_P = []
    for j in range(N):
        lp = lg_inc[j]
        for k in range(N):
            if k != j:
                lp = lp + jnp.log(jnp.maximum(order[k, j] + order[j, k] * co_inc[k], tiny))
        lg_P.append(materialize(lp))
    top = lg_P[0]
    idx = jnp.asarray(0, jnp.int32)
    for j in range(1, N):
        better = lg_P[j] > top
        top = where(better, lg_P[j], top)
        idx = where(better, j, idx)
    P = [materialize(jnp.exp(lp)) for lp in lg_P]
    idx = where(sum(P) > 0.5, idx, -1)
    # softmax of log P, shifted by its maximum (stop_gradient: the shift cancels): sum >= 1
    e = [jnp.exp(lp - jax.lax.stop_gradient(top)) for lp in lg_P]
    inv_s = materialize(1.0 / sum(e))
    w = [e[j] * inv_s for j in range(N)]
    best = {k: materialize(sum(w[j] * getattr(li, k)[j] for j in range(N))) for k in _KEYS}
    f = sum(P[j] * ramp[j] for j in range(N))
    return f, best, idx


def _soft_select_vector(li: Lidar, left: bool, d1, d2, tau: float):
    """``soft_select`` over [N] vectors and the [N, N] soft order (more than UNROLL_MAX)."""
    c = tau / RAMP_LENGTH
    tiny = jnp.finfo(li.d.dtype).tiny
    lam = li.lam
    ramp = smooth_step(lam, -d1, d1) - smooth_step(lam, 1.0, d2)
    x = li.offset / tau
    lg_inc = (jax.nn.log_sigmoid(x if left else -x) + jax.nn.log_sigmoid((lam + d1) / (d1 * c))
              + jax.nn.log_sigmoid((1.0 + d2 - lam) / (d2 * c)))
    co_inc = -jnp.expm1(lg_inc)
    D = (li.d[:, None] - li.d[None, :]) / tau           # D[j, k]: order[j, k] = sigmoid(D[j, k])
    T = jnp.log(jnp.maximum(jax.nn.sigmoid(-D) + jax.nn.sigmoid(D) * co_inc[None, :], tiny))
    N = lam.shape[-1]
    lg_P = lg_inc + jnp.sum(where(jnp.eye(N, dtype=bool), 0.0, T), axis=-1)
    top = jnp.max(lg_P)
    P = jnp.exp(lg_P)
    idx = where(jnp.sum(P) > 0.5, jnp.argmax(lg_P), -1).astype(jnp.int32)
    e = jnp.exp(lg_P - jax.lax.stop_gradient(top))
    w = e / jnp.sum(e)
    best = {k: materialize(jnp.sum(w * getattr(li, k))) for k in _KEYS}
    return jnp.sum(P * ramp), best, idx


def _term(f, kappa_p, rho, d, r, floor=0.0):
    """f exp(kappa_p rho) / (d r), exactly 0 where f = 0 (double where); d, r floored at
    ``floor`` (static) when it is > 0."""
    if floor > 0.0:
        d, r = jnp.maximum(d, floor), jnp.maximum(r, floor)
    on = f != 0
    return where(on, f * jnp.exp(where(on, kappa_p * rho, 0.0)) * safe_div(1.0, d * r), 0.0)


def no_obstacle(dtype) -> Activation:
    """The Activation of an empty obstacle field (N = 0 is static)."""
    z = jnp.zeros((), dtype)
    m1 = jnp.asarray(-1, jnp.int32)
    return Activation(f1=z, f2=z, f12=z, T1=z, T2=z, rho1=z, rho2=z, idx1=m1, idx2=m1)
