"""numba ``prange`` implementation of the closed-loop step: the speed peer of issue 10.

The same step as the project's exact law (Dai et al., IEEE TCST 2024, Secs. II-III; docs/design.md
§4-6), written independently from the paper, docs/design.md and the NumPy reference
(tests/reference/ftibvs_ref.py): no clamps, no smoothing. Per scenario and control instant t_k:

  sense    camera projection (5)-(7); Line 0 geometry of the N obstacles (lambda_j, d_j, r_jf,
           r_j (23), side), window (or strict) selection of O1/O2, rho_1, rho_2, activations
           (24)-(28); mu (18)-(21); projection (17), (22) with the bounds (31);
  events   behind, fov (10), boundary (14), collision_leader (4), collision_obstacle,
           occlusion, in this order (design §6); the first event freezes the scenario;
  control  eta (32), G, H, xi (33), control (36), adaptive law (37), observer (38) as printed;
  advance  RK4 of both unicycles (1)-(3) with (v_f, w_f) held over T_c, T_c/dt substeps, the
           leader's piecewise-constant schedule read at the RK4 stage times; explicit Euler for
           beta, h_hat, vartheta_hat; a non-finite control, rate or new state is the event
           "nonfinite" (the state stays at t_k);
  metrics  over the ok instants (those whose step was applied): ISE of e_m and e_n
           (sum of T_c e^2, px^2 s), the minima of the leader clearance d_lf - r_l - r_f (m),
           the obstacle clearance min_j r_jf - r_f (m), the boundary margin
           min(e_m - beta_mL, beta_mH - e_m, e_n - beta_nL, beta_nH - e_n) (px), and n_ok.

Layout: a struct of arrays. ``Batch.state`` is [12, B] (rows named in STATE), ``Batch.params``
[len(PARAMS), B]: every parameter is per scenario (rows named in PARAMS; the bounds (31) are
derived from them inside the kernel, so editing a row is safe). Obstacles [B, N, 3] (c_x, c_y,
r_O); the leader schedule [B, M] (times float64, padded with +inf; v, omega in the dtype).
All arithmetic is in the dtype of the arrays (float32 or float64); only the schedule's stage
times and the event time are float64 (k and the schedule are exact there). The kernel runs the
time loop inside the ``prange`` over scenarios, so each scenario's state stays in registers and
a frozen scenario costs nothing. Rounding differs from the reference only where an exact identity
saves a sin/cos: cos, sin of theta_l - theta_f by the angle difference, the RK4 stage headings by
rotations by dt/2 omega (the follower's each instant, the leader's kept per omega value), so an
instant costs three sin/cos pairs instead of seven; the state stays within 1e-11 of the
reference over 1500 instants (tests/test_numba_step.py).

numba is optional (``pip install .[bench]``): it is imported inside the functions only.

    PYTHONPATH=. python benchmarks/numba_step.py --sizes 4096 --steps 400 --threads 2
"""
from __future__ import annotations

import argparse
import copy
import os
import time
import tomllib
from pathlib import Path

import numpy as np

SCENARIO_DIR = Path(__file__).resolve().parents[1] / "ftibvs_jax" / "scenarios"

OK, BEHIND, FOV, BOUNDARY, COLLISION_LEADER, COLLISION_OBSTACLE, OCCLUSION, NONFINITE = range(8)
STATUS_NAMES = ("ok", "behind", "fov", "boundary", "collision_leader", "collision_obstacle",
                "occlusion", "nonfinite")

STATE = ("x_l", "y_l", "theta_l", "x_f", "y_f", "theta_f",
         "beta_mL", "beta_mH", "beta_nL", "beta_nH", "h_hat", "vartheta_hat")
PARAMS = (
    "a_m", "a_n", "m0", "n0",                        # [camera]: the plant's projection (6)
    "model_a_m", "model_a_n", "model_m0", "model_n0",  # [camera_model]: p, q, G, H of (8), (33)
    "r_l", "r_f", "h",
    "m_d", "n_d", "m_min", "m_max", "n_min", "n_max", "beta_inf_m", "beta_inf_n", "epsilon",
    "delta11", "delta12", "delta21", "delta22", "delta_d",
    "K1_m", "K1_n", "K2_m", "K2_n", "gamma1", "sigma1", "gamma2", "sigma2",
    "kappa_m", "kappa_n", "kappa_p", "k1", "k2",
)
FLAGS = ("strict", "segment")     # int8 rows: selection == "strict", line0 == "segment"
METRICS = ("ise_m", "ise_n", "min_leader_clearance", "min_obstacle_clearance",
           "min_boundary_margin")

_DTYPES = ("float32", "float64")


# ----------------------------------------------------------------------------------------------
# Scenario files (read with tomllib; the package is not imported)
# ----------------------------------------------------------------------------------------------
def _read_scenario(scenario):
    """Scenario dict from a shipped name ("case2"), a TOML path, or a dict (deep-copied)."""
    if isinstance(scenario, dict):
        return copy.deepcopy(scenario)
    p = Path(str(scenario))
    if p.suffix != ".toml":
        p = SCENARIO_DIR / f"{scenario}.toml"
    if not p.is_file():
        raise ValueError(f"scenario: no file {p} (give a shipped name, a .toml path or a dict)")
    with open(p, "rb") as fh:
        return tomllib.load(fh)


def _get(d, path, default=None):
    table, key = path.split(".")
    if table not in d or (key not in d[table] and default is None):
        raise ValueError(f"scenario: missing key {path}")
    return d[table].get(key, default)


def _param_values(d):
    """{PARAMS name: float} of one scenario dict."""
    cam = {k: float(_get(d, f"camera.{k}")) for k in ("a_m", "a_n", "m0", "n0")}
    model = dict(cam)
    model.update({k: float(v) for k, v in d.get("camera_model", {}).items() if k in cam})
    out = dict(cam)
    out.update({f"model_{k}": v for k, v in model.items()})
    for k in ("r_l", "r_f", "h"):
        out[k] = float(_get(d, f"robots.{k}"))
    for k in ("m_d", "n_d", "m_min", "m_max", "n_min", "n_max", "beta_inf_m", "beta_inf_n",
              "epsilon", "delta11", "delta12", "delta21", "delta22", "delta_d"):
        out[k] = float(_get(d, f"boundary.{k}"))
    for k in ("K1", "K2"):
        v = _get(d, f"gains.{k}")
        if len(v) != 2:
            raise ValueError(f"gains.{k} must have 2 entries (the diagonal), got {len(v)}")
    out["K1_m"], out["K1_n"] = (float(x) for x in _get(d, "gains.K1"))
    out["K2_m"], out["K2_n"] = (float(x) for x in _get(d, "gains.K2"))
    for k in ("gamma1", "sigma1", "gamma2", "sigma2", "kappa_m", "kappa_n", "kappa_p", "k1", "k2"):
        out[k] = float(_get(d, f"gains.{k}"))
    if out["epsilon"] <= 0.0:
        raise ValueError(f"boundary.epsilon must be > 0, got {out['epsilon']}")
    for k in ("delta11", "delta12", "delta21", "delta22", "delta_d"):
        if out[k] <= 0.0:
            raise ValueError(f"boundary.{k} must be > 0 (a ramp width of (24)-(27)), got {out[k]}")
    return out


class Batch:
    """State, parameters and running metrics of B scenarios (struct of arrays, one dtype).

    Attributes: state [12, B], params [len(PARAMS), B], flags [2, B] int8, obstacles [B, N, 3]
    (c_x m, c_y m, r_O m), sched_t [B, M] float64 (s, +inf padded), sched_v, sched_w [B, M]
    (m/s, rad/s), status [B] int32, event_time [B] float64 (s, nan while ok), metrics [5, B],
    n_ok [B] int64, k (instants done, shared), dt and control_period (s, shared), substeps.
    ``batch["x_f"]`` is the row view of any STATE, PARAMS, FLAGS or METRICS name.
    """

    def __init__(self, scenarios, dtype):
        dtype = _check_dtype(dtype)
        if not scenarios:
            raise ValueError("Batch needs at least one scenario")
        ds = [_read_scenario(s) for s in scenarios]
        for d in ds:
            s = d.get("sim", {})
            for key, off in (("noise", False), ("delay", 0), ("smooth_sig", 0.0)):
                if s.get(key, off) != off:
                    raise ValueError(f"sim.{key} = {s[key]!r} is not implemented by numba_step "
                                     f"(the exact, noise-free law); use {off!r}")
        B = len(ds)
        sim = ds[0].get("sim", {})
        dt = float(sim.get("dt", 0.0))
        tc = float(sim.get("control_period", dt))
        if not dt > 0.0:
            raise ValueError(f"sim.dt must be > 0, got {dt}")
        S = int(round(tc / dt))
        if S < 1 or abs(S * dt - tc) > 1e-9 * tc:
            raise ValueError(f"sim.control_period must be a positive multiple of sim.dt, got {tc} and {dt}")
        for d in ds[1:]:
            s2 = d.get("sim", {})
            if float(s2.get("dt", 0.0)) != dt or float(s2.get("control_period", s2.get("dt", 0.0))) != tc:
                raise ValueError("sim.dt and sim.control_period must be the same for every scenario")
        self.dtype, self.B, self.dt, self.control_period, self.substeps = dtype, B, dt, tc, S
        self.k = 0

        self.params = np.empty((len(PARAMS), B), dtype)
        self.flags = np.zeros((len(FLAGS), B), np.int8)
        self.state = np.empty((len(STATE), B), dtype)
        n_obs = {len(d.get("obstacles", {}).get("radii", [])) for d in ds}
        if len(n_obs) != 1:
            raise ValueError(f"obstacles.radii: every scenario needs the same count, got {sorted(n_obs)}")
        N = n_obs.pop()
        self.obstacles = np.zeros((B, N, 3), dtype)
        M = max(len(_get(d, "leader.t")) for d in ds)
        self.sched_t = np.full((B, M), np.inf)
        self.sched_v = np.zeros((B, M), dtype)
        self.sched_w = np.zeros((B, M), dtype)
        for b, d in enumerate(ds):
            pv = _param_values(d)
            self.params[:, b] = [pv[k] for k in PARAMS]
            s = d.get("sim", {})
            sel, line0 = s.get("selection", "window"), s.get("line0", "line")
            if sel not in ("window", "strict"):
                raise ValueError(f"sim.selection must be 'window' or 'strict', got {sel!r}")
            if line0 not in ("line", "segment"):
                raise ValueError(f"sim.line0 must be 'line' or 'segment', got {line0!r}")
            self.flags[:, b] = (sel == "strict", line0 == "segment")
            rob = d["robots"]
            lead0 = [float(x) for x in _get(d, "robots.leader0")]
            fol0 = [float(x) for x in _get(d, "robots.follower0")]
            beta0 = [float(x) for x in _get(d, "boundary.beta0")]
            if len(lead0) != 3 or len(fol0) != 3 or len(beta0) != 4:
                raise ValueError("robots.leader0/follower0 need 3 entries and boundary.beta0 4")
            self.state[:, b] = lead0 + fol0 + beta0 + [float(rob.get("h_hat0", 0.2)),
                                                      float(rob.get("vartheta_hat0", 0.0))]
            obs = d.get("obstacles", {})
            centers = np.asarray(obs.get("centers", []), np.float64).reshape(-1, 2)
            radii = np.asarray(obs.get("radii", []), np.float64).reshape(-1)
            if centers.shape[0] != radii.shape[0]:
                raise ValueError("obstacles.centers and obstacles.radii must have the same length")
            self.obstacles[b, :, :2] = centers
            self.obstacles[b, :, 2] = radii
            lt, lv, lw = (np.asarray(_get(d, f"leader.{k}"), np.float64) for k in ("t", "v", "omega"))
            if not (len(lt) == len(lv) == len(lw) >= 1):
                raise ValueError("leader.t, leader.v, leader.omega must have the same length >= 1")
            if np.any(np.diff(lt) < 0) or not np.all(np.isfinite(lt)):
                raise ValueError("leader.t must be finite and non-decreasing (s)")
            n = len(lt)
            self.sched_t[b, :n] = lt
            self.sched_v[b, :n], self.sched_v[b, n:] = lv, lv[-1]
            self.sched_w[b, :n], self.sched_w[b, n:] = lw, lw[-1]
        self.status = np.zeros(B, np.int32)
        self.event_time = np.full(B, np.nan)
        self.metrics = np.zeros((len(METRICS), B), dtype)
        self.metrics[2:] = np.inf
        self.n_ok = np.zeros(B, np.int64)

    def __getitem__(self, name):
        for names, arr in ((STATE, self.state), (PARAMS, self.params), (FLAGS, self.flags),
                           (METRICS, self.metrics)):
            if name in names:
                return arr[names.index(name)]
        raise KeyError(f"{name!r} is not a STATE, PARAMS, FLAGS or METRICS name")

    def result(self):
        """Metrics dict (copies): METRICS [B], n_ok [B], status [B], event_time [B] (s)."""
        out = {name: self.metrics[i].copy() for i, name in enumerate(METRICS)}
        out.update(n_ok=self.n_ok.copy(), status=self.status.copy(), event_time=self.event_time.copy())
        return out


def _check_dtype(dtype):
    try:
        dt = np.dtype(dtype)
    except TypeError:
        dt = None
    if dt is None or dt.name not in _DTYPES:
        raise ValueError(f"dtype must be one of {_DTYPES}, got {dtype!r}")
    return dt


def make_batch(B, dtype=np.float64, scenario="case2"):
    """Batch of B copies of a scenario (shipped name, TOML path or dict) in float32 or float64."""
    B = int(B)
    if B < 1:
        raise ValueError(f"B must be >= 1, got {B}")
    one = Batch([_read_scenario(scenario)], dtype)
    for name in ("params", "flags", "state", "metrics"):               # [rows, B]
        setattr(one, name, np.repeat(getattr(one, name), B, axis=1))
    for name in ("obstacles", "sched_t", "sched_v", "sched_w", "status", "event_time", "n_ok"):
        setattr(one, name, np.repeat(getattr(one, name), B, axis=0))   # [B, ...]
    one.B = B
    return one


def batch_from_scenarios(scenarios, dtype=np.float64):
    """Batch of different scenarios (names, paths or dicts; same dt, T_c and obstacle count)."""
    return Batch(list(scenarios), dtype)


# ----------------------------------------------------------------------------------------------
# Kernel
# ----------------------------------------------------------------------------------------------
_KERNELS = {}


def _build(dtype):
    """The njit(parallel=True) kernel for one dtype; constants are typed in that dtype."""
    from numba import njit, prange

    ft = np.dtype(dtype).type
    Z, ONE, HALF, TWO, SIX = ft(0.0), ft(1.0), ft(0.5), ft(2.0), ft(6.0)
    CUT = ft(0.05)              # exp(-1/0.05) = 2e-9 is a normal number in float32 and float64
    INF = ft(np.inf)
    NAN = ft(np.nan)
    jit = dict(fastmath=False, cache=False)

    @njit(**jit)
    def g(x):
        """(28): exp(-1/x) for x > 0, else 0."""
        if x > Z:
            return np.exp(-ONE / x)
        return Z

    @njit(**jit)
    def f(x, a, b):
        """(27): g(x-a) / (g(x-a) + g(b-x+a)). Where one g is 0 and the other is a normal
        number the quotient is exactly 0 or 1, and its exp is skipped."""
        u = x - a
        w = b - x + a
        if u <= Z and w > CUT:
            return Z
        if w <= Z and u > CUT:
            return ONE
        ga = g(u)
        gb = g(w)
        return ga / (ga + gb)

    @njit(**jit)
    def side(j, lam, da, db, kp, rho, d, r):
        """Activation f_j = f(lam, -da, da) - f(lam, 1, db) of the selected obstacle j (-1: none)
        and its term T_j = f_j exp(kp rho_j) / (d_j r_j), exactly 0 where f_j = 0."""
        if j < 0:
            return Z, Z
        fj = f(lam, -da, da) - f(lam, ONE, db)
        if fj == Z:
            return Z, Z
        return fj, fj * np.exp(kp * rho) / (d * r)

    @njit(**jit)
    def seg(st, b, M, i, tau):
        """Segment of the leader schedule at tau, moving forward from segment i."""
        while i + 1 < M and st[b, i + 1] <= tau:
            i += 1
        return i

    @njit(**jit)
    def rk4(x, y, th, c0, s0, v1, w1, v2, w2, v4, w4, ca1, sa1, ca2, sa2, dt6):
        """Classical RK4 of (1)-(3); inputs (v1,w1) at stage 1, (v2,w2) at 2-3, (v4,w4) at 4.

        The right-hand side depends on the heading only: c0, s0 = cos, sin of th, and the stage
        headings th + dt/2 w1, th + dt/2 w2, th + dt w2 are reached by rotations by a_i = dt/2 w_i
        (ca_i, sa_i = cos, sin of a_i): the same angles, with no further sin/cos.
        """
        k1x, k1y = v1 * c0, v1 * s0
        c2, s2 = c0 * ca1 - s0 * sa1, s0 * ca1 + c0 * sa1
        if ca2 == ca1 and sa2 == sa1:
            c3, s3 = c2, s2
        else:
            c3, s3 = c0 * ca2 - s0 * sa2, s0 * ca2 + c0 * sa2
        c4, s4 = c3 * ca2 - s3 * sa2, s3 * ca2 + c3 * sa2
        k2x, k2y = v2 * c2, v2 * s2
        k3x, k3y = v2 * c3, v2 * s3
        k4x, k4y = v4 * c4, v4 * s4
        xn = x + dt6 * (k1x + TWO * k2x + TWO * k3x + k4x)
        yn = y + dt6 * (k1y + TWO * k2y + TWO * k3y + k4y)
        thn = th + dt6 * (w1 + TWO * w2 + TWO * w2 + w4)
        return xn, yn, thn

    @njit(**jit)
    def proj(b_i, m_i, lo, up, den):
        """(17) with p of (22): mu unless beta is beyond its bound and mu pushes outward."""
        p = (b_i - up) * (b_i + lo) / den
        if p <= Z:
            return m_i
        if p >= Z and b_i * m_i <= Z:
            return m_i
        return (ONE - p) * m_i

    @njit(**jit)
    def sig_pair(x):
        """sig(x)^{3/2}, sig(x)^{1/2} (sgn(x)|x|^a; 0 at 0)."""
        r = np.sqrt(np.abs(x))
        if x > Z:
            return x * r, r
        if x < Z:
            return x * r, -r
        return x * r, x     # x = 0 (or nan): 0 (nan) for both

    @njit(**jit)
    def scenario(b, X, P, FL, obs, st, sv, sw, status, event_time, MT, n_ok,
                 k0, K, S, dt64, tc64, dt, tc):
        """K control instants of scenario b (state, metrics, status written back)."""
        N = obs.shape[1]
        M = st.shape[1]
        hdt = HALF * dt
        dt6 = dt / SIX
        xl, yl, thl, xf, yf, thf = X[0, b], X[1, b], X[2, b], X[3, b], X[4, b], X[5, b]
        bmL, bmH, bnL, bnH, hh, vt = X[6, b], X[7, b], X[8, b], X[9, b], X[10, b], X[11, b]
        # rows in the order of PARAMS
        a_m, a_n, m0, n0, ma_m = P[0, b], P[1, b], P[2, b], P[3, b], P[4, b]
        ma_n, mm0, mn0, r_l, r_f = P[5, b], P[6, b], P[7, b], P[8, b], P[9, b]
        h, m_d, n_d, m_min, m_max = P[10, b], P[11, b], P[12, b], P[13, b], P[14, b]
        n_min, n_max, bim, bin_, eps = P[15, b], P[16, b], P[17, b], P[18, b], P[19, b]
        d11, d12, d21, d22, dd = P[20, b], P[21, b], P[22, b], P[23, b], P[24, b]
        K1m, K1n, K2m, K2n, g1 = P[25, b], P[26, b], P[27, b], P[28, b], P[29, b]
        s1, g2, s2, km, kn = P[30, b], P[31, b], P[32, b], P[33, b], P[34, b]
        kp, k1, k2 = P[35, b], P[36, b], P[37, b]
        strict = FL[0, b] != 0
        segment = FL[1, b] != 0
        # bounds (31): lower bounds are positive numbers; admissible (-lower-eps, upper+eps)
        lo_mL = m_d - m_min - eps
        up_mL = m_max - m_d - TWO * bim - eps
        lo_mH = m_d - m_min - TWO * bim - eps
        up_mH = m_max - m_d - eps
        lo_nL = n_d - n_min - eps
        up_nL = n_max - n_d - TWO * bin_ - eps
        lo_nH = n_d - n_min - TWO * bin_ - eps
        up_nH = n_max - n_d - eps
        e2 = eps * eps
        den_mL = e2 + eps * (up_mL + lo_mL)
        den_mH = e2 + eps * (up_mH + lo_mH)
        den_nL = e2 + eps * (up_nL + lo_nL)
        den_nH = e2 + eps * (up_nH + lo_nH)
        rlf = r_l + r_f
        ise_m, ise_n = MT[0, b], MT[1, b]
        min_l, min_o, min_b = MT[2, b], MT[3, b], MT[4, b]
        nok = n_ok[b]
        ptr = seg(st, b, M, 0, np.float64(k0 * S) * dt64)
        wl_c, cal, sal = NAN, NAN, NAN
        for i in range(K):
            k = k0 + i
            # ---- sense: projection (5)-(7) with the plant's camera
            cf, sf = np.cos(thf), np.sin(thf)
            cl, sl = np.cos(thl), np.sin(thl)
            dx, dy = xl - xf, yl - yf
            x_pf = cf * dx + sf * dy
            y_pf = -sf * dx + cf * dy
            m = m0 - a_m * y_pf / x_pf
            n = n0 - a_n * h / x_pf
            e_m, e_n = m - m_d, n - n_d
            code = 0
            if x_pf <= Z:
                code = BEHIND
            elif not (m_min <= m and m <= m_max and n_min <= n and n <= n_max):
                code = FOV
            elif not (bmL < e_m and e_m < bmH and bnL < e_n and e_n < bnH):
                code = BOUNDARY
            d_lf = np.sqrt(dx * dx + dy * dy)
            if code == 0 and d_lf < rlf:
                code = COLLISION_LEADER
            # ---- Line 0 geometry, selection, activations (23)-(28)
            ux, uy = xf - xl, yf - yl
            L2 = ux * ux + uy * uy
            Lr = d_lf                           # |P_f - P_l|
            C_f = -sl * xf + cl * yf
            min_rjf = INF
            hit_o = False
            occl = False
            j1 = -1
            j2 = -1
            dbest1 = Z
            dbest2 = Z
            lam1 = Z
            lam2 = Z
            rr1 = Z
            rr2 = Z
            rho1 = Z
            rho2 = Z
            for j in range(N):
                cx, cy, rO = obs[b, j, 0], obs[b, j, 1], obs[b, j, 2]
                wx, wy = cx - xl, cy - yl
                lam = (wx * ux + wy * uy) / L2
                if segment:
                    lc = lam if lam > Z else Z
                    lc = lc if lc < ONE else ONE
                    ex, ey = cx - (xl + lc * ux), cy - (yl + lc * uy)
                    dist = np.sqrt(ex * ex + ey * ey)
                else:
                    dist = np.abs(ux * wy - uy * wx) / Lr
                d_j = dist - rO
                fx, fy = xf - cx, yf - cy
                rjf = np.sqrt(fx * fx + fy * fy) - rO
                if rjf < r_f:
                    hit_o = True
                if rjf < min_rjf:
                    min_rjf = rjf
                inside = lam > Z and lam < ONE
                if d_j <= Z and inside:
                    occl = True
                left = ((-ux) * (cy - yf) - (-uy) * (cx - xf)) > Z
                if left:
                    cand = inside if strict else (lam > -d11 and lam < ONE + d12)
                    if cand and (j1 < 0 or d_j < dbest1):
                        j1, dbest1, lam1, rr1 = j, d_j, lam, rjf - r_f
                        rho1 = (C_f + r_f) - ((-sl * cx + cl * cy) - rO)     # C3 - C1
                else:
                    cand = inside if strict else (lam > -d21 and lam < ONE + d22)
                    if cand and (j2 < 0 or d_j < dbest2):
                        j2, dbest2, lam2, rr2 = j, d_j, lam, rjf - r_f
                        rho2 = ((-sl * cx + cl * cy) + rO) - (C_f - r_f)     # C2 - C4
            if code == 0 and hit_o:
                code = COLLISION_OBSTACLE
            if code == 0 and occl:
                code = OCCLUSION
            if code != 0:
                status[b] = code
                event_time[b] = np.float64(k) * tc64
                break
            f1, T1 = side(j1, lam1, d11, d12, kp, rho1, dbest1, rr1)        # (24)
            f2, T2 = side(j2, lam2, d21, d22, kp, rho2, dbest2, rr2)        # (25)
            if f1 == Z and f2 == Z:
                f12 = Z                                                   # f(0, 0, dd) = 0
            else:
                f12 = f(f1 - f2, Z, dd) + f(f2 - f1, Z, dd)               # (26)
            # ---- mu (18)-(21) and the projection (17), (22)
            turn = k1 * (T2 - T1)
            close = k2 * (ONE - f12) * (f1 + f2)
            bd0 = proj(bmL, -km * (bmL + bim) + turn, lo_mL, up_mL, den_mL)
            bd1 = proj(bmH, -km * (bmH - bim) + turn, lo_mH, up_mH, den_mH)
            bd2 = proj(bnL, -kn * (bnL + bin_) - close, lo_nL, up_nL, den_nL)
            bd3 = proj(bnH, -kn * (bnH - bin_) - close, lo_nH, up_nH, den_nH)
            # ---- control (32), (33), (36)-(38)
            lo_m, hi_m = e_m - bmL, bmH - e_m
            lo_n, hi_n = e_n - bnL, bnH - e_n
            eta_m = np.log(lo_m / hi_m)
            eta_n = np.log(lo_n / hi_n)
            dm = ONE / lo_m + ONE / hi_m          # d eta / d e; d eta / d beta_L,H are -1/lo, -1/hi
            dn = ONE / lo_n + ONE / hi_n
            xi_m = -bd0 / lo_m - bd1 / hi_m
            xi_n = -bd2 / lo_n - bd3 / hi_n
            pp = (m - mm0) / ma_m
            q = (n - mn0) / ma_n
            clf = cl * cf + sl * sf             # cos, sin of theta_lf = theta_l - theta_f
            slf = sl * cf - cl * sf
            G00 = dm * q * (mm0 - m)
            G01 = dm * (ma_m + (m - mm0) * pp)
            G10 = dn * q * (mn0 - n)
            G11 = dn * (n - mn0) * pp
            H0 = dm * (ma_m * slf + (m - mm0) * clf)
            H1 = dn * (n - mn0) * clf
            s15m, s05m = sig_pair(eta_m)
            s15n, s05n = sig_pair(eta_n)
            Gam0 = -K1m * s15m - K2m * s05m - q * vt * H0 - xi_m
            Gam1 = -K1n * s15n - K2n * s05n - q * vt * H1 - xi_n
            det = G00 * G11 - G01 * G10
            u0 = (G11 * Gam0 - G01 * Gam1) / det
            u1 = (-G10 * Gam0 + G00 * Gam1) / det
            v_f = hh * u0
            w_f = u1
            h_dot = -g1 * (eta_m * G00 * u0 + eta_n * G10 * u0) - s1 * (hh * hh * hh)
            vt_dot = g2 * q * (eta_m * H0 + eta_n * H1) - vt - s2 * (vt * vt * vt)
            # ---- advance: RK4 with held inputs, T_c/dt substeps; Euler over T_c
            nxl, nyl, nthl = xl, yl, thl
            nxf, nyf, nthf = xf, yf, thf
            caf, saf = np.cos(hdt * w_f), np.sin(hdt * w_f)
            for jj in range(S):
                tau = np.float64(k * S + jj) * dt64
                ptr = seg(st, b, M, ptr, tau)
                i2 = seg(st, b, M, ptr, tau + 0.5 * dt64)
                i4 = seg(st, b, M, i2, tau + dt64)
                if jj == 0:
                    c0l, s0l, c0f, s0f = cl, sl, cf, sf
                else:
                    c0l, s0l = np.cos(nthl), np.sin(nthl)
                    c0f, s0f = np.cos(nthf), np.sin(nthf)
                w1, w2 = sw[b, ptr], sw[b, i2]
                if w1 != wl_c:          # the leader's half-step rotation, kept per omega value
                    wl_c, cal, sal = w1, np.cos(hdt * w1), np.sin(hdt * w1)
                if w2 == w1:
                    ca2, sa2 = cal, sal
                else:
                    ca2, sa2 = np.cos(hdt * w2), np.sin(hdt * w2)
                nxl, nyl, nthl = rk4(nxl, nyl, nthl, c0l, s0l, sv[b, ptr], w1, sv[b, i2], w2,
                                     sv[b, i4], sw[b, i4], cal, sal, ca2, sa2, dt6)
                nxf, nyf, nthf = rk4(nxf, nyf, nthf, c0f, s0f, v_f, w_f, v_f, w_f, v_f, w_f,
                                     caf, saf, caf, saf, dt6)
            nbmL, nbmH = bmL + tc * bd0, bmH + tc * bd1
            nbnL, nbnH = bnL + tc * bd2, bnH + tc * bd3
            nhh = hh + tc * h_dot
            nvt = vt + tc * vt_dot
            # finite iff the sum of value*0 is 0 (inf*0 and nan give nan); no overflow
            zs = (v_f * Z + w_f * Z + h_dot * Z + vt_dot * Z + bd0 * Z + bd1 * Z + bd2 * Z
                  + bd3 * Z + nxl * Z + nyl * Z + nthl * Z + nxf * Z + nyf * Z + nthf * Z
                  + nbmL * Z + nbmH * Z + nbnL * Z + nbnH * Z + nhh * Z + nvt * Z)
            if not (zs == Z):
                status[b] = NONFINITE
                event_time[b] = np.float64(k) * tc64
                break
            # ---- running metrics of the ok instant t_k
            ise_m += tc * (e_m * e_m)
            ise_n += tc * (e_n * e_n)
            cl_l = d_lf - r_l - r_f
            if cl_l < min_l:
                min_l = cl_l
            cl_o = min_rjf - r_f
            if cl_o < min_o:
                min_o = cl_o
            mb = min(min(lo_m, hi_m), min(lo_n, hi_n))
            if mb < min_b:
                min_b = mb
            nok += 1
            xl, yl, thl, xf, yf, thf = nxl, nyl, nthl, nxf, nyf, nthf
            bmL, bmH, bnL, bnH, hh, vt = nbmL, nbmH, nbnL, nbnH, nhh, nvt
        X[0, b], X[1, b], X[2, b] = xl, yl, thl
        X[3, b], X[4, b], X[5, b] = xf, yf, thf
        X[6, b], X[7, b], X[8, b], X[9, b] = bmL, bmH, bnL, bnH
        X[10, b], X[11, b] = hh, vt
        MT[0, b], MT[1, b] = ise_m, ise_n
        MT[2, b], MT[3, b], MT[4, b] = min_l, min_o, min_b
        n_ok[b] = nok


    @njit(parallel=True, **jit)
    def kernel(X, P, FL, obs, st, sv, sw, status, event_time, MT, n_ok,
               k0, K, S, dt64, tc64, dt, tc):
        for b in prange(X.shape[1]):
            if status[b] == 0:
                # int64 index: the parfor body sees b as uint64, which would compile scenario twice
                scenario(np.int64(b), X, P, FL, obs, st, sv, sw, status, event_time, MT, n_ok,
                         k0, K, S, dt64, tc64, dt, tc)

    return kernel


def compiled(dtype=np.float64):
    """The kernel for dtype, compiled and run once on a one-scenario batch (warm-up)."""
    name = _check_dtype(dtype).name
    if name not in _KERNELS:
        kern = _build(name)
        _KERNELS[name] = kern
        run(make_batch(1, name), 1)
    return _KERNELS[name]


def run(batch, K):
    """Advance every scenario of ``batch`` by K control instants in place; returns its metrics
    (Batch.result()). Scenarios whose status is not ok stay frozen."""
    K = int(K)
    if K < 0:
        raise ValueError(f"K must be >= 0, got {K}")
    name = batch.dtype.name
    if name not in _KERNELS:
        _KERNELS[name] = _build(name)
    ft = batch.dtype.type
    _KERNELS[name](batch.state, batch.params, batch.flags, batch.obstacles, batch.sched_t,
                   batch.sched_v, batch.sched_w, batch.status, batch.event_time, batch.metrics,
                   batch.n_ok, batch.k, K, batch.substeps, float(batch.dt),
                   float(batch.control_period), ft(batch.dt), ft(batch.control_period))
    batch.k += K
    return batch.result()


# ----------------------------------------------------------------------------------------------
# Throughput (a small script; bench_rollout.py compares it with the project)
# ----------------------------------------------------------------------------------------------
def throughput(B, dtype, steps, rounds=3, scenario="case2"):
    """Best of `rounds` runs of `steps` instants on B copies: (wall M scenario-steps/s,
    M scenario-steps per CPU-second of this process). On a shared machine the second says
    what the work costs; the first what this run got."""
    compiled(dtype)
    wall = cpu = 0.0
    for _ in range(rounds):
        batch = make_batch(B, dtype, scenario)
        t0, c0 = time.perf_counter(), time.process_time()
        run(batch, steps)
        t1, c1 = time.perf_counter(), time.process_time()
        wall = max(wall, B * steps / (t1 - t0) / 1e6)
        cpu = max(cpu, B * steps / (c1 - c0) / 1e6)
    return wall, cpu


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[4096])
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--dtypes", nargs="+", default=list(_DTYPES), choices=_DTYPES)
    ap.add_argument("--scenario", default="case2")
    a = ap.parse_args(argv)
    import numba
    numba.set_num_threads(a.threads)
    print(f"numba {numba.__version__}, {a.threads} threads, scenario {a.scenario}, {a.steps} instants")
    for name in a.dtypes:
        t0 = time.perf_counter()
        compiled(name)
        print(f"{name}: compile + warm-up {time.perf_counter() - t0:.1f} s")
        for B in a.sizes:
            wall, cpu = throughput(B, name, a.steps, a.rounds, a.scenario)
            print(f"{name} B={B}: {wall:.2f} M scenario-steps/s wall, {cpu:.2f} per CPU-second")


if __name__ == "__main__":
    main()
