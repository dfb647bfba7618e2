"""The leader's closed-form path and Assumption 1 of the paper: the leader's path keeps a
clearance from every obstacle, and obstacles are far enough apart for R_f to pass between
them. One check with one set of reason codes, used by the sweeps' random obstacle fields
and by the falsification search (vectorised NumPy, float64)."""
from __future__ import annotations

import numpy as np

LEADER_CLEARANCE = "assumption1_leader_clearance"
OBSTACLE_SEPARATION = "assumption1_obstacle_separation"
REASONS = (LEADER_CLEARANCE, OBSTACLE_SEPARATION)


def leader_path(leader0, t, v, omega, duration: float, step: float = 0.05):
    """Leader poses sampled every ``step`` s on [0, duration].

    Args: leader0 [B, 3]; t, v, omega [B, S] (the schedule); duration (s).
    Returns (times [M], x [B, M], y [B, M], theta [B, M]), exact arcs between samples
    (the segment active at the start of a sample interval holds over it, so a switch
    inside an interval is off by at most v * step).
    """
    times = np.arange(0.0, duration + 0.5 * step, step)
    B = leader0.shape[0]
    seg = np.sum(times[None, :, None] >= t[:, None, :], axis=2) - 1          # [B, M]
    seg = np.clip(seg, 0, t.shape[1] - 1)
    vv = np.take_along_axis(v, seg, 1)[:, :-1]
    ww = np.take_along_axis(omega, seg, 1)[:, :-1]
    th0 = leader0[:, 2:3] + np.concatenate([np.zeros((B, 1)), np.cumsum(ww * step, 1)], 1)
    a, b = th0[:, :-1], th0[:, 1:]
    small = np.abs(ww) < 1e-9
    wsafe = np.where(small, 1.0, ww)
    dxs = np.where(small, vv * step * np.cos(a), vv / wsafe * (np.sin(b) - np.sin(a)))
    dys = np.where(small, vv * step * np.sin(a), -vv / wsafe * (np.cos(b) - np.cos(a)))
    x = leader0[:, 0:1] + np.concatenate([np.zeros((B, 1)), np.cumsum(dxs, 1)], 1)
    y = leader0[:, 1:2] + np.concatenate([np.zeros((B, 1)), np.cumsum(dys, 1)], 1)
    return times, x, y, th0


def assumption1(centers, radii, path_x, path_y, r_l, r_f, clearance: float, separation=None) -> np.ndarray:
    """Reason codes [B] ("" = Assumption 1 holds) of B obstacle layouts.

    Args:
      centers [B, N, 2], radii [B, N] (m): the obstacles; path_x, path_y [B, M] (m): the
        leader's path (``leader_path``); r_l, r_f [B] (m): the safe radii.
      clearance (m): least |c_j - p(t)| - r_Oj - r_l over the path and every obstacle
        (``LEADER_CLEARANCE`` otherwise).
      separation (m): least edge-to-edge distance between two obstacles; None: 2 r_f, so
        R_f passes between any two (``OBSTACLE_SEPARATION`` otherwise, checked only where
        the clearance holds).
    """
    C, R = np.asarray(centers, np.float64), np.asarray(radii, np.float64)
    B, N = R.shape
    why = np.full(B, "", dtype=object)
    if N == 0:
        return why
    dmin = np.full((B, N), np.inf)
    for a in range(0, path_x.shape[1], 256):
        dx = C[:, :, 0, None] - path_x[:, None, a:a + 256]
        dy = C[:, :, 1, None] - path_y[:, None, a:a + 256]
        dmin = np.minimum(dmin, np.sqrt(dx * dx + dy * dy).min(axis=2))
    ok1 = (dmin - R - np.asarray(r_l)[:, None] >= clearance).all(axis=1)
    why[~ok1] = LEADER_CLEARANCE
    if N > 1:
        dd = np.hypot(C[:, :, None, 0] - C[:, None, :, 0], C[:, :, None, 1] - C[:, None, :, 1]) \
            - R[:, :, None] - R[:, None, :]
        dd[:, np.arange(N), np.arange(N)] = np.inf
        need = 2.0 * np.asarray(r_f) if separation is None else np.full(B, float(separation))
        why[(why == "") & ~(dd.min(axis=(1, 2)) >= need)] = OBSTACLE_SEPARATION
    return why


# --------------------------------------------------------------------------------------
# Assumption 1 of any scenario: the leader's exact path over the horizon
# --------------------------------------------------------------------------------------
MODES = ("refuse", "drop", "flag")
CLEARANCE = 0.0           # m, default least clearance of the leader's disc to an obstacle edge
_ARC_SAMPLE = 0.2         # rad, heading turned per chord of the sampled path (separation test)


def _arc_end(x, y, th, v, w, T):
    """Pose after T s of constant (v, w) from (x, y, th) (exact; straight where |w T| is tiny)."""
    th1 = th + w * T
    straight = np.abs(w * T) < 1e-9
    ws = np.where(straight, 1.0, w)
    x1 = np.where(straight, x + v * T * np.cos(th), x + v / ws * (np.sin(th1) - np.sin(th)))
    y1 = np.where(straight, y + v * T * np.sin(th), y - v / ws * (np.cos(th1) - np.cos(th)))
    return x1, y1, th1


def path_segments(leader0, t, v, omega, duration: float):
    """The leader's path as S exact pieces (arcs or straight segments) on [0, duration].

    Args: leader0 [B, 3]; t, v, omega [B, S] (the schedule, t[:, 0] = 0); duration (s).
    Returns (x, y, th, T) [B, S]: the pose at the start of each piece and its length in
    time (pieces starting after ``duration`` have T = 0 and sit at the pose at ``duration``).
    """
    l0 = np.asarray(leader0, np.float64)
    t = np.minimum(np.asarray(t, np.float64), float(duration))
    v, w = np.asarray(v, np.float64), np.asarray(omega, np.float64)
    T = np.maximum(np.diff(np.concatenate([t, np.full((t.shape[0], 1), float(duration))], 1), axis=1), 0.0)
    xs, ys, ths = [l0[:, 0]], [l0[:, 1]], [l0[:, 2]]
    for k in range(t.shape[1] - 1):
        x1, y1, th1 = _arc_end(xs[-1], ys[-1], ths[-1], v[:, k], w[:, k], T[:, k])
        xs.append(x1)
        ys.append(y1)
        ths.append(th1)
    return np.stack(xs, 1), np.stack(ys, 1), np.stack(ths, 1), T


def path_distance(cx, cy, x, y, th, v, w, T, t0):
    """Exact least distance (m) from the points (cx, cy) [B, N] to each path piece and when.

    Args: pieces [B, S] (``path_segments``: start pose, inputs v, w, length T, start time t0).
    Returns (d [B, N, S], time [B, N, S] of the closest point, s).
    """
    q = lambda a: a[:, None, :]                       # pieces -> [B, 1, S]
    px, py = cx[:, :, None], cy[:, :, None]           # points -> [B, N, 1]
    x, y, th, v, w, T, t0 = map(q, (x, y, th, v, w, T, t0))
    x1, y1, _ = _arc_end(x, y, th, v, w, T)
    d0, d1 = np.hypot(px - x, py - y), np.hypot(px - x1, py - y1)
    d = np.minimum(d0, d1)
    tm = np.where(d0 <= d1, t0, t0 + T)
    straight = np.abs(w * T) < 1e-9
    # straight: projection on the chord
    ex, ey = x1 - x, y1 - y
    L2 = ex * ex + ey * ey
    s = np.clip(((px - x) * ex + (py - y) * ey) / np.where(L2 > 0, L2, 1.0), 0.0, 1.0)
    ds = np.hypot(px - x - s * ex, py - y - s * ey)
    # arc: centre of rotation c, radius rho; the position angle turns by w t from phi0
    ws = np.where(straight, 1.0, w)
    r = v / ws
    ccx, ccy = x - r * np.sin(th), y + r * np.cos(th)
    phi0 = np.arctan2(y - ccy, x - ccx)
    psi = np.arctan2(py - ccy, px - ccx)
    delta = np.mod((psi - phi0) * np.sign(ws), 2.0 * np.pi)
    inside = delta <= np.abs(w) * T
    da = np.abs(np.hypot(px - ccx, py - ccy) - np.abs(r))
    ta = t0 + delta / np.where(w != 0, np.abs(ws), 1.0)
    d_in = np.where(straight, ds, np.where(inside, da, np.inf))
    t_in = np.where(straight, t0 + s * T, ta)
    better = d_in < d
    return np.where(better, d_in, d), np.where(better, t_in, tm)


def _path_points(x, y, th, v, w, T):
    """[B, P] positions sampled along every piece (chords turning at most ``_ARC_SAMPLE``)."""
    K = int(np.clip(np.ceil(np.max(np.abs(w) * T, initial=0.0) / _ARC_SAMPLE), 1, 512))
    f = np.linspace(0.0, 1.0, K + 1)
    px, py, _ = _arc_end(x[..., None], y[..., None], th[..., None], v[..., None], w[..., None], T[..., None] * f)
    return px.reshape(x.shape[0], -1), py.reshape(x.shape[0], -1)


def _crossed(px, py, C, todo):
    """[B, N, N] bool: the polyline (px, py) [B, P] crosses the segment between obstacle
    centres i and j (the leader passes between them); tested only where ``todo`` [B, N, N]."""
    B, N = C.shape[:2]
    ax, ay, bx, by = px[:, :-1], py[:, :-1], px[:, 1:], py[:, 1:]         # chords [B, P-1]
    out = np.zeros((B, N, N), bool)

    def orient(ox, oy, ux, uy, qx, qy):
        return (ux - ox) * (qy - oy) - (uy - oy) * (qx - ox)
    for i in range(N):
        for j in range(i + 1, N):
            b = np.flatnonzero(todo[:, i, j])
            if not b.size:
                continue
            cx, cy = C[b, i, 0:1], C[b, i, 1:2]
            dx, dy = C[b, j, 0:1], C[b, j, 1:2]
            Ax, Ay, Bx, By = ax[b], ay[b], bx[b], by[b]
            o1, o2 = orient(cx, cy, dx, dy, Ax, Ay), orient(cx, cy, dx, dy, Bx, By)
            o3, o4 = orient(Ax, Ay, Bx, By, cx, cy), orient(Ax, Ay, Bx, By, dx, dy)
            hit = ((o1 * o2) <= 0) & ((o3 * o4) <= 0) & ~((o1 == 0) & (o2 == 0))
            out[b, i, j] = out[b, j, i] = hit.any(axis=1)
    return out


class Check:
    """Assumption 1 of B scenarios (``check``): ``reason`` [B] ("" = holds, else
    ``LEADER_CLEARANCE`` / ``OBSTACLE_SEPARATION``); ``clearance`` [B] the least clearance
    (m) of the leader's disc to an obstacle edge along the path, ``obstacle`` [B] which
    obstacle (-1: none), ``time`` [B] when (s); ``gap`` [B] the least edge-to-edge gap (m)
    of two obstacles the leader passes between, where narrower than required (inf: none),
    ``pair`` [B, 2] which (-1: none); ``need_clearance``
    [B], ``need_gap`` [B] what is required (m); ``centers``, ``radii`` the obstacles."""

    def __init__(self, **kw):
        self.__dict__.update(kw)

    @property
    def ok(self) -> np.ndarray:
        return self.reason == ""

    def message(self, i: int, what: str = "scenario") -> str:
        """One line: which obstacle, the clearance (or gap) found and the one required."""
        i = int(i)
        if self.reason[i] == LEADER_CLEARANCE:
            j = int(self.obstacle[i])
            c = float(self.clearance[i])
            (cx, cy), r = self.centers[i, j], float(self.radii[i, j])
            where = f"{-c:.3g} m inside" if c < 0 else f"{c:.3g} m from"
            return (f"{what}: Assumption 1 fails ({LEADER_CLEARANCE}): the leader's path passes {where} obstacle {j} "
                    f"(centre ({cx:.4g}, {cy:.4g}) m, radius {r:.4g} m) at t = {float(self.time[i]):.3g} s: clearance "
                    f"of the leader's disc (r_l) to the obstacle's edge {c:.3g} m, required >= "
                    f"{float(self.need_clearance[i]):.3g} m")
        if self.reason[i] == OBSTACLE_SEPARATION:
            a, b = (int(k) for k in self.pair[i])
            return (f"{what}: Assumption 1 fails ({OBSTACLE_SEPARATION}): the leader passes between obstacles {a} "
                    f"and {b}, whose edges are {float(self.gap[i]):.3g} m apart, required >= "
                    f"{float(self.need_gap[i]):.3g} m (2 r_f: room for the follower)")
        return f"{what}: Assumption 1 holds"


def _distinct(key):
    """(first, inverse) of the distinct rows of ``key`` [B, M] (float64), or None where
    every row is distinct. Rows are grouped by a random projection (one sort of B numbers:
    ``np.unique(axis=0)`` cost half the check) and the grouping is kept only if every row
    equals its group's first bit for bit (NaN, -0.0 and hash collisions fall back)."""
    if key.shape[0] < 2:
        return None
    h = key @ np.random.default_rng(0).standard_normal(key.shape[1])
    _, first, inv = np.unique(h, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    if first.size == key.shape[0] or not np.array_equal(key.view(np.int64), key[first][inv].view(np.int64)):
        return None
    return first, inv


def check(leader0, t, v, omega, centers, radii, r_l, r_f, duration: float, clearance: float = CLEARANCE,
          separation=None, pairs: str = "path") -> Check:
    """Assumption 1 of B scenarios along the leader's exact path over [0, duration].

    Args: leader0 [B, 3]; t, v, omega [B, S]; centers [B, N, 2], radii [B, N]; r_l, r_f
      [B] (m); clearance (m): least |c_j - p(t)| - r_Oj - r_l; separation (m): least
      edge gap of two obstacles (None: 2 r_f); pairs: ``"path"`` checks the pairs the
      leader passes between (its path crosses the segment joining their centres, the
      paper's wording), ``"all"`` every pair (random fields, ``assumption1``).
    Vectorised NumPy: B x N x S distances plus B x pairs x chords crossings (10,000
    scenarios of Case II take well under a second), computed once per distinct geometry:
    a batch that varies only gains, feature height, noise or calibration shares one path
    and one field.
    """
    C, R = np.asarray(centers, np.float64), np.asarray(radii, np.float64)
    l0 = np.asarray(leader0, np.float64)
    B, N = R.shape
    r_l = np.broadcast_to(np.asarray(r_l, np.float64), (B,))
    r_f = np.broadcast_to(np.asarray(r_f, np.float64), (B,))
    t, v, omega = (np.asarray(a, np.float64) for a in (t, v, omega))
    same = _distinct(np.concatenate([a.reshape(B, -1) for a in (l0, t, v, omega, C, R, r_l, r_f)], 1))
    if same is not None:
        first, inv = same
        sub = check(l0[first], t[first], v[first], omega[first], C[first], R[first], r_l[first], r_f[first],
                    duration, clearance, separation, pairs)
        return Check(**{k: val[inv] for k, val in sub.__dict__.items()})
    need_c = np.full(B, float(clearance))
    need_g = 2.0 * r_f if separation is None else np.full(B, float(separation))
    why = np.full(B, "", dtype=object)
    out = dict(reason=why, clearance=np.full(B, np.inf), obstacle=np.full(B, -1), time=np.full(B, np.nan),
               gap=np.full(B, np.inf), pair=np.full((B, 2), -1), need_clearance=need_c, need_gap=need_g,
               centers=C, radii=R)
    if N == 0 or B == 0:
        return Check(**out)
    x, y, th, T = path_segments(l0, t, v, omega, duration)
    v, w = np.asarray(v, np.float64), np.asarray(omega, np.float64)
    d, tm = path_distance(C[..., 0], C[..., 1], x, y, th, v, w, T, np.minimum(t, float(duration)))
    k = d.argmin(axis=2)
    dmin = np.take_along_axis(d, k[..., None], 2)[..., 0]
    tmin = np.take_along_axis(tm, k[..., None], 2)[..., 0]
    cl = dmin - R - r_l[:, None]                                            # [B, N]
    j = cl.argmin(axis=1)
    rows = np.arange(B)
    out.update(clearance=cl[rows, j], obstacle=j, time=tmin[rows, j])
    why[~(cl[rows, j] >= need_c - 1e-9)] = LEADER_CLEARANCE
    if N > 1:
        dd = np.hypot(C[:, :, None, 0] - C[:, None, :, 0], C[:, :, None, 1] - C[:, None, :, 1]) \
            - R[:, :, None] - R[:, None, :]
        dd[:, np.arange(N), np.arange(N)] = np.inf
        if pairs == "path":
            todo = dd < need_g[:, None, None] - 1e-9          # only a too-narrow gap matters
            if todo.any():
                px, py = _path_points(x, y, th, v, w, T)
                dd = np.where(_crossed(px, py, C, todo), dd, np.inf)
            else:
                dd = np.full_like(dd, np.inf)
        elif pairs != "all":
            raise ValueError(f"pairs must be 'path' or 'all', got {pairs!r}")
        flat = dd.reshape(B, -1).argmin(axis=1)
        gap = dd.reshape(B, -1)[rows, flat]
        pair = np.where(np.isfinite(gap)[:, None], np.stack([flat // N, flat % N], 1), -1)
        out.update(gap=gap, pair=pair)
        why[(why == "") & ~(gap >= need_g - 1e-9)] = OBSTACLE_SEPARATION
    return Check(**out)


def check_mode(mode, where: str = "assumption1", allowed=MODES) -> str:
    """The checked action of an ``assumption1`` option (a ValueError names the choices)."""
    if mode not in allowed:
        raise ValueError(f"{where} must be one of {', '.join(repr(m) for m in allowed)} (what to do with a "
                         f"scenario whose leader path breaks Assumption 1), got {mode!r}")
    return mode


def check_scenario(sc, duration: float, **kw) -> Check:
    """``check`` of a Scenario (leaves without or with a leading batch axis; NumPy)."""
    a = lambda x: np.asarray(x, np.float64)
    l0 = a(sc.robots.leader0)
    one = l0.ndim == 1
    f = (lambda x: a(x)[None]) if one else a
    return check(f(sc.robots.leader0), f(sc.leader.t), f(sc.leader.v), f(sc.leader.omega), f(sc.obstacles.centers),
                 f(sc.obstacles.radii), np.atleast_1d(a(sc.robots.r_l)), np.atleast_1d(a(sc.robots.r_f)),
                 duration, **kw)


def check_leaves(leaves: dict, duration: float, **kw) -> Check:
    """``check`` of the leaves {(table, leaf): [B, ...]} of a batch (the sweeps' samples)."""
    L = lambda t, k: leaves[(t, k)]
    return check(L("robots", "leader0"), L("leader", "t"), L("leader", "v"), L("leader", "omega"),
                 L("obstacles", "centers"), L("obstacles", "radii"), L("robots", "r_l"), L("robots", "r_f"),
                 duration, **kw)


def refuse(chk: Check, names=None, hint: str = "") -> None:
    """ValueError naming the first scenario that breaks Assumption 1 (and how many do)."""
    bad = np.flatnonzero(~chk.ok)
    if bad.size:
        i = int(bad[0])
        what = (names[i] if names is not None else f"scenario {i}") if chk.reason.size > 1 or names else "scenario"
        more = f" ({bad.size} of {chk.reason.size} scenarios break it)" if chk.reason.size > 1 else ""
        raise ValueError(chk.message(i, str(what)) + more + (f"; {hint}" if hint else ""))
