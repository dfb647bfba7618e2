"""Independent float64 NumPy reference of the fixed-time IBVS controller (FTIBVSC).

Paper: S.-L. Dai, J. Liang, K. Lu, X. Jin, "Adaptive Image-Based Moving-Target Tracking Control
of Wheeled Mobile Robots With Visibility Maintenance and Obstacle Avoidance", IEEE TCST 2024.
Equation numbers below are the paper's. Conventions, discretisation and events follow
docs/design.md §4-7.

This module is a test oracle: it is written for clarity, one scenario at a time, in plain
float64. ``BatchStepper`` is a second, vectorised code path (a batch axis B, NumPy masks)
for throughput benchmarks and for cross-checking the scalar path.

Units: metres, radians, seconds; pixels for the image. Poses are (x, y, theta).
Boundary vector order everywhere: beta = (beta_mL, beta_mH, beta_nL, beta_nH).
"""

from __future__ import annotations

import bisect
import copy
import math
import os
import tomllib
from pathlib import Path

import numpy as np

SCENARIO_DIR = Path(__file__).resolve().parents[2] / "ftibvs_jax" / "scenarios"

# Status codes (design §6). Checks 1..6 are made in this order; the first that holds wins.
OK, BEHIND, FOV, BOUNDARY, COLLISION_LEADER, COLLISION_OBSTACLE, OCCLUSION, NONFINITE = range(8)
STATUS_NAMES = {
    OK: "ok",
    BEHIND: "behind",
    FOV: "fov",
    BOUNDARY: "boundary",
    COLLISION_LEADER: "collision_leader",
    COLLISION_OBSTACLE: "collision_obstacle",
    OCCLUSION: "occlusion",
    NONFINITE: "nonfinite",
}

BETA_KEYS = ("mL", "mH", "nL", "nH")

_CAMERA_KEYS = ("a_m", "a_n", "m0", "n0")
_ROBOT_SCALARS = ("r_l", "r_f", "h", "h_hat0", "vartheta_hat0")
_BOUNDARY_SCALARS = (
    "m_d", "n_d", "m_min", "m_max", "n_min", "n_max", "beta_inf_m", "beta_inf_n",
    "epsilon", "delta11", "delta12", "delta21", "delta22", "delta_d",
)
_GAIN_SCALARS = ("gamma1", "sigma1", "gamma2", "sigma2", "kappa_m", "kappa_n", "kappa_p", "k1", "k2")


# ----------------------------------------------------------------------------------------------
# Loading
# ----------------------------------------------------------------------------------------------
def _resolve_path(path_or_name) -> Path:
    s = str(path_or_name)
    p = Path(s)
    if p.suffix != ".toml" and os.sep not in s and not p.exists():
        p = SCENARIO_DIR / f"{s}.toml"
    return p


def _floats(seq):
    return [float(x) for x in seq]


def load(path_or_name) -> dict:
    """Parse a scenario TOML file (or a bare name such as "case2") into a plain nested dict.

    A dict may be passed instead; it is deep-copied and normalised the same way.
    Defaults filled: [camera_model] = [camera]; sim.control_period = sim.dt;
    sim.selection = "window"; sim.line0 = "line"; robots.h_hat0 = 0.2; robots.vartheta_hat0 = 0;
    empty [obstacles]. All numbers become Python floats (float64).
    """
    if isinstance(path_or_name, dict):
        raw = copy.deepcopy(path_or_name)
    else:
        with open(_resolve_path(path_or_name), "rb") as fh:
            raw = tomllib.load(fh)

    sc = raw
    sim = sc.setdefault("sim", {})
    sim["dt"] = float(sim["dt"])
    sim["control_period"] = float(sim.get("control_period", sim["dt"]))
    if "duration" in sim:
        sim["duration"] = float(sim["duration"])
    sim.setdefault("selection", "window")
    sim.setdefault("line0", "line")
    sim.setdefault("dtype", "float64")
    if sim["selection"] not in ("window", "strict"):
        raise ValueError(f"sim.selection must be 'window' or 'strict', got {sim['selection']!r}")
    if sim["line0"] not in ("line", "segment"):
        raise ValueError(f"sim.line0 must be 'line' or 'segment', got {sim['line0']!r}")

    sc["camera"] = {k: float(sc["camera"][k]) for k in _CAMERA_KEYS}
    if "camera_model" in sc:
        sc["camera_model"] = {k: float(sc["camera_model"].get(k, sc["camera"][k])) for k in _CAMERA_KEYS}
    else:
        sc["camera_model"] = dict(sc["camera"])

    rob = sc["robots"]
    rob.setdefault("h_hat0", 0.2)
    rob.setdefault("vartheta_hat0", 0.0)
    for k in _ROBOT_SCALARS:
        rob[k] = float(rob[k])
    rob["leader0"] = _floats(rob["leader0"])
    rob["follower0"] = _floats(rob["follower0"])

    lead = sc["leader"]
    lead["t"] = _floats(lead["t"])
    lead["v"] = _floats(lead["v"])
    lead["omega"] = _floats(lead["omega"])
    if not (len(lead["t"]) == len(lead["v"]) == len(lead["omega"]) >= 1):
        raise ValueError("leader.t, leader.v, leader.omega must have the same length >= 1")
    if any(b < a for a, b in zip(lead["t"], lead["t"][1:])):
        raise ValueError("leader.t must be non-decreasing")

    obs = sc.setdefault("obstacles", {})
    obs["centers"] = [_floats(c) for c in obs.get("centers", [])]
    obs["radii"] = _floats(obs.get("radii", []))
    if len(obs["centers"]) != len(obs["radii"]):
        raise ValueError("obstacles.centers and obstacles.radii must have the same length")

    bnd = sc["boundary"]
    for k in _BOUNDARY_SCALARS:
        bnd[k] = float(bnd[k])
    bnd["beta0"] = _floats(bnd["beta0"])

    gains = sc["gains"]
    for k in _GAIN_SCALARS:
        gains[k] = float(gains[k])
    gains["K1"] = _floats(gains["K1"])
    gains["K2"] = _floats(gains["K2"])
    return sc


def _as_scenario(sc):
    if isinstance(sc, dict) and "camera_model" in sc and isinstance(sc.get("sim"), dict):
        return sc
    return load(sc)


# ----------------------------------------------------------------------------------------------
# Camera: projection (5)-(7) and pixel-velocity model (8)
# ----------------------------------------------------------------------------------------------
def project(sc, leader_pose, follower_pose, camera_key="camera"):
    """Feature pixel (m, n) and its body-frame coordinates (x_pf, y_pf), eqs. (5)-(7).

    Returns (m, n, x_pf, y_pf) as floats (px, px, m, m). h_c never enters.
    """
    cam = sc[camera_key]
    h = sc["robots"]["h"]
    xl, yl, _ = (float(v) for v in leader_pose)
    xf, yf, thf = (float(v) for v in follower_pose)
    dx, dy = xl - xf, yl - yf
    x_pf = math.cos(thf) * dx + math.sin(thf) * dy
    y_pf = -math.sin(thf) * dx + math.cos(thf) * dy
    with np.errstate(all="ignore"):
        xp = np.float64(x_pf)
        m = cam["m0"] - cam["a_m"] * y_pf / xp
        n = cam["n0"] - cam["a_n"] * h / xp
    return float(m), float(n), float(x_pf), float(y_pf)


def pixel_rate(sc, leader_pose, follower_pose, v_f, w_f, v_l):
    """Pixel velocity (m_dot, n_dot) by eq. (8) with the TRUE feature height h and [camera]."""
    cam = sc["camera"]
    h = sc["robots"]["h"]
    a_m, m0, a_n, n0 = cam["a_m"], cam["m0"], cam["a_n"], cam["n0"]
    m, n, _, _ = project(sc, leader_pose, follower_pose, "camera")
    p = (m - m0) / a_m
    q = (n - n0) / a_n
    th_lf = float(leader_pose[2]) - float(follower_pose[2])
    m_dot = (q / h) * (m0 - m) * v_f + (a_m + (m - m0) * p) * w_f \
        + (q * v_l / h) * (a_m * math.sin(th_lf) + (m - m0) * math.cos(th_lf))
    n_dot = (q / h) * (n0 - n) * v_f + (n - n0) * p * w_f \
        + (q * v_l / h) * ((n - n0) * math.cos(th_lf))
    return float(m_dot), float(n_dot)


# ----------------------------------------------------------------------------------------------
# Bounds (31), smooth step (27)-(28)
# ----------------------------------------------------------------------------------------------
def bounds31(sc) -> dict:
    """Constant bounds of the boundary functions, eq. (31). Lower bounds are positive numbers;
    beta_* is admissible in (-lower - eps, upper + eps)."""
    b = sc["boundary"]
    eps = b["epsilon"]
    m_d, n_d = b["m_d"], b["n_d"]
    bim, bin_ = b["beta_inf_m"], b["beta_inf_n"]
    return {
        "lower_mL": m_d - b["m_min"] - eps,
        "upper_mL": b["m_max"] - m_d - 2.0 * bim - eps,
        "lower_mH": m_d - b["m_min"] - 2.0 * bim - eps,
        "upper_mH": b["m_max"] - m_d - eps,
        "lower_nL": n_d - b["n_min"] - eps,
        "upper_nL": b["n_max"] - n_d - 2.0 * bin_ - eps,
        "lower_nH": n_d - b["n_min"] - 2.0 * bin_ - eps,
        "upper_nH": b["n_max"] - n_d - eps,
    }


def _bounds_arrays(sc):
    bd = bounds31(sc)
    lower = np.array([bd["lower_" + k] for k in BETA_KEYS])
    upper = np.array([bd["upper_" + k] for k in BETA_KEYS])
    return lower, upper


def g(x):
    """Eq. (28): g(x) = exp(-1/x) for x > 0, else 0."""
    x = float(x)
    if x > 0.0:
        return math.exp(-1.0 / x)
    return 0.0


def f(x, a, b):
    """Eq. (27): smooth step, 0 for x <= a, 1 for x >= a + b."""
    ga = g(x - a)
    gb = g(b - x + a)
    return ga / (ga + gb)


# ----------------------------------------------------------------------------------------------
# Obstacles: Line 0 geometry, selection, rho, activations (23)-(28)
# ----------------------------------------------------------------------------------------------
def _lateral(th_l, P):
    """C(P) = -sin(th_l) P_x + cos(th_l) P_y (Lines 1-4 are parallel to the leader heading)."""
    return -math.sin(th_l) * P[0] + math.cos(th_l) * P[1]


def obstacle_terms(sc, leader_pose, follower_pose) -> dict:
    """Per-obstacle LiDAR quantities and the selected left (O1) / right (O2) obstacle terms.

    Returns per-obstacle arrays lam[N], d[N], r_jf[N], r[N], left[N] (bool), and the selected
    quantities f1, f2, f12, rho1, rho2, d1, r1, d2, r2, lam1, lam2, T1, T2, idx1, idx2.
    For a side with no selected obstacle: idx = -1, f = 0, T = 0, and rho, d, r, lam = nan.
    T_j = f_j exp(kappa_p rho_j) / (d_j r_j), exactly 0 where f_j == 0.
    """
    rob, bnd, gains = sc["robots"], sc["boundary"], sc["gains"]
    r_f = rob["r_f"]
    P_l = np.array([float(leader_pose[0]), float(leader_pose[1])])
    P_f = np.array([float(follower_pose[0]), float(follower_pose[1])])
    th_l = float(leader_pose[2])
    centers = np.asarray(sc["obstacles"]["centers"], dtype=np.float64).reshape(-1, 2)
    radii = np.asarray(sc["obstacles"]["radii"], dtype=np.float64).reshape(-1)
    N = radii.shape[0]

    lam = np.zeros(N)
    d = np.zeros(N)
    r_jf = np.zeros(N)
    left = np.zeros(N, dtype=bool)
    u = P_f - P_l  # Line 0: P(lam) = P_l + lam (P_f - P_l) = lam P_f + (1 - lam) P_l
    L2 = float(u @ u)
    with np.errstate(all="ignore"):
        for j in range(N):
            c = centers[j]
            w = c - P_l
            lam[j] = float(w @ u) / np.float64(L2)
            if sc["sim"]["line0"] == "segment":
                lam_c = min(max(lam[j], 0.0), 1.0)
                foot = P_l + lam_c * u
                dist = math.hypot(c[0] - foot[0], c[1] - foot[1])
            else:
                dist = abs(u[0] * w[1] - u[1] * w[0]) / np.float64(math.sqrt(L2))
            d[j] = dist - radii[j]
            r_jf[j] = math.hypot(P_f[0] - c[0], P_f[1] - c[1]) - radii[j]
            a_vec = P_l - P_f
            b_vec = c - P_f
            left[j] = (a_vec[0] * b_vec[1] - a_vec[1] * b_vec[0]) > 0.0
    r = r_jf - r_f  # eq. (23)

    d11, d12, d21, d22 = bnd["delta11"], bnd["delta12"], bnd["delta21"], bnd["delta22"]
    if sc["sim"]["selection"] == "window":
        cand1 = [left[j] and (-d11 < lam[j] < 1.0 + d12) for j in range(N)]
        cand2 = [(not left[j]) and (-d21 < lam[j] < 1.0 + d22) for j in range(N)]
    else:  # "strict": the literal text, 0 < lam < 1
        cand1 = [left[j] and (0.0 < lam[j] < 1.0) for j in range(N)]
        cand2 = [(not left[j]) and (0.0 < lam[j] < 1.0) for j in range(N)]

    def least_d(cand):
        best = -1
        for j in range(N):
            if cand[j] and (best < 0 or d[j] < d[best]):
                best = j
        return best

    idx1, idx2 = least_d(cand1), least_d(cand2)
    kp = gains["kappa_p"]
    C_f = _lateral(th_l, P_f)

    out = {"lam": lam, "d": d, "r_jf": r_jf, "r": r, "left": left, "idx1": idx1, "idx2": idx2}
    nan = float("nan")
    for side, idx in ((1, idx1), (2, idx2)):
        if idx < 0:
            out.update({f"f{side}": 0.0, f"rho{side}": nan, f"d{side}": nan, f"r{side}": nan,
                        f"lam{side}": nan, f"T{side}": 0.0})
            continue
        lam_s = float(lam[idx])
        C_c = _lateral(th_l, centers[idx])
        if side == 1:
            f_s = f(lam_s, -d11, d11) - f(lam_s, 1.0, d12)                 # (24)
            rho = (C_f + r_f) - (C_c - radii[idx])                           # rho_1 = C3 - C1
        else:
            f_s = f(lam_s, -d21, d21) - f(lam_s, 1.0, d22)                 # (25)
            rho = (C_c + radii[idx]) - (C_f - r_f)                           # rho_2 = C2 - C4
        if f_s == 0.0:
            T = 0.0  # masked: never 0 * inf
        else:
            with np.errstate(all="ignore"):
                T = float(f_s * np.exp(kp * rho) / (np.float64(d[idx]) * r[idx]))
        out.update({f"f{side}": float(f_s), f"rho{side}": float(rho), f"d{side}": float(d[idx]),
                    f"r{side}": float(r[idx]), f"lam{side}": lam_s, f"T{side}": T})
    f1, f2 = out["f1"], out["f2"]
    dd = bnd["delta_d"]
    out["f12"] = f(f1 - f2, 0.0, dd) + f(f2 - f1, 0.0, dd)            # (26)
    return out


# ----------------------------------------------------------------------------------------------
# Boundary functions: mu (18)-(21), projection (17), (22)
# ----------------------------------------------------------------------------------------------
def mu(sc, beta, ot) -> np.ndarray:
    """mu_* of eqs. (18)-(21), order (mL, mH, nL, nH)."""
    b, gn = sc["boundary"], sc["gains"]
    km, kn, k1, k2 = gn["kappa_m"], gn["kappa_n"], gn["k1"], gn["k2"]
    bim, bin_ = b["beta_inf_m"], b["beta_inf_n"]
    b_mL, b_mH, b_nL, b_nH = (float(x) for x in beta)
    T1, T2 = ot["T1"], ot["T2"]
    f1, f2, f12 = ot["f1"], ot["f2"], ot["f12"]
    with np.errstate(all="ignore"):
        turn = k1 * (np.float64(T2) - T1)
        close = k2 * (1.0 - f12) * (f1 + f2)
        return np.array([
            -km * (b_mL + bim) + turn,
            -km * (b_mH - bim) + turn,
            -kn * (b_nL + bin_) - close,
            -kn * (b_nH - bin_) - close,
        ], dtype=np.float64)


def beta_dot(sc, beta, mu_vec) -> np.ndarray:
    """Projected boundary rates, eq. (17) with p of eq. (22); first matching case wins."""
    lower, upper = _bounds_arrays(sc)
    eps = sc["boundary"]["epsilon"]
    out = np.zeros(4)
    with np.errstate(all="ignore"):
        for i in range(4):
            b_i = float(beta[i])
            m_i = np.float64(mu_vec[i])
            p = (b_i - upper[i]) * (b_i + lower[i]) / (eps ** 2 + eps * (upper[i] + lower[i]))
            if p <= 0.0:
                out[i] = m_i
            elif p >= 0.0 and b_i * m_i <= 0.0:
                out[i] = m_i
            else:
                out[i] = (1.0 - p) * m_i
    return out


# ----------------------------------------------------------------------------------------------
# Controller: (32), (33), (36)-(38)
# ----------------------------------------------------------------------------------------------
def _sig(x, a):
    return math.copysign(abs(x) ** a, x) if x != 0.0 else 0.0


def controller(sc, leader_pose, follower_pose, beta, h_hat, vartheta_hat) -> dict:
    """FTIBVSC control (36), adaptive law (37), observer (38) and boundary rates (17).

    The pixel (m, n) is measured with the plant's [camera]; p, q, G, H use [camera_model].
    theta_lf = th_l - th_f (true). LiDAR quantities from the true poses.
    Returns a dict with v_f, w_f, h_hat_dot, vartheta_hat_dot, beta_dot[4], mu[4], eta[2],
    e[2], m, n, G[2,2], H[2], Gamma[2], xi[2] (and p, q, theta_lf, obstacle terms "ot").
    """
    bnd, gn = sc["boundary"], sc["gains"]
    cm = sc["camera_model"]
    a_m, m0, a_n, n0 = cm["a_m"], cm["m0"], cm["a_n"], cm["n0"]
    beta = np.asarray(beta, dtype=np.float64)
    h_hat = float(h_hat)
    vartheta_hat = float(vartheta_hat)

    m, n, _, _ = project(sc, leader_pose, follower_pose, "camera")
    e_m, e_n = m - bnd["m_d"], n - bnd["n_d"]                                # (11)
    ot = obstacle_terms(sc, leader_pose, follower_pose)
    mu_vec = mu(sc, beta, ot)
    bdot = beta_dot(sc, beta, mu_vec)

    with np.errstate(all="ignore"):
        b_mL, b_mH, b_nL, b_nH = (np.float64(x) for x in beta)
        eta_m = float(np.log((e_m - b_mL) / (b_mH - e_m)))                  # (32)
        eta_n = float(np.log((e_n - b_nL) / (b_nH - e_n)))
        deta_m_de = float(1.0 / (e_m - b_mL) + 1.0 / (b_mH - e_m))
        deta_n_de = float(1.0 / (e_n - b_nL) + 1.0 / (b_nH - e_n))
        deta_m_dL = float(-1.0 / (e_m - b_mL))
        deta_m_dH = float(-1.0 / (b_mH - e_m))
        deta_n_dL = float(-1.0 / (e_n - b_nL))
        deta_n_dH = float(-1.0 / (b_nH - e_n))

        xi = np.array([deta_m_dL * bdot[0] + deta_m_dH * bdot[1],
                       deta_n_dL * bdot[2] + deta_n_dH * bdot[3]])

        p = (m - m0) / a_m
        q = (n - n0) / a_n
        th_lf = float(leader_pose[2]) - float(follower_pose[2])
        G = np.array([
            [deta_m_de * q * (m0 - m), deta_m_de * (a_m + (m - m0) * p)],
            [deta_n_de * q * (n0 - n), deta_n_de * (n - n0) * p],
        ])
        H = np.array([
            deta_m_de * (a_m * math.sin(th_lf) + (m - m0) * math.cos(th_lf)),
            deta_n_de * (n - n0) * math.cos(th_lf),
        ])
        eta = np.array([eta_m, eta_n])
        K1 = np.diag(gn["K1"])
        K2 = np.diag(gn["K2"])
        sig32 = np.array([_sig(x, 1.5) if np.isfinite(x) else np.nan for x in eta])
        sig12 = np.array([_sig(x, 0.5) if np.isfinite(x) else np.nan for x in eta])
        Gamma = -K1 @ sig32 - K2 @ sig12 - q * vartheta_hat * H - xi

        try:
            if not (np.all(np.isfinite(G)) and np.all(np.isfinite(Gamma))):
                raise np.linalg.LinAlgError("non-finite G or Gamma")
            Ginv_Gamma = np.linalg.solve(G, Gamma)
        except np.linalg.LinAlgError:
            Ginv_Gamma = np.array([np.nan, np.nan])

        u = np.diag([h_hat, 1.0]) @ Ginv_Gamma                                 # (36)
        h_hat_dot = -gn["gamma1"] * float(eta @ (G @ np.diag([1.0, 0.0]) @ Ginv_Gamma)) \
            - gn["sigma1"] * h_hat ** 3                                        # (37)
        vartheta_hat_dot = gn["gamma2"] * float(eta @ (q * H)) - vartheta_hat \
            - gn["sigma2"] * vartheta_hat ** 3                                 # (38), as printed

    return {
        "v_f": float(u[0]), "w_f": float(u[1]),
        "h_hat_dot": float(h_hat_dot), "vartheta_hat_dot": float(vartheta_hat_dot),
        "beta_dot": bdot, "mu": mu_vec, "eta": eta, "e": np.array([e_m, e_n]),
        "m": m, "n": n, "G": G, "H": H, "Gamma": Gamma, "xi": xi,
        "p": p, "q": q, "theta_lf": th_lf, "ot": ot,
    }


# ----------------------------------------------------------------------------------------------
# Kinematics (1)-(3), RK4
# ----------------------------------------------------------------------------------------------
def _unicycle_rhs(pose, v, w):
    return np.array([v * math.cos(pose[2]), v * math.sin(pose[2]), w])


def rk4_unicycle_step(pose, v, w, dt):
    """One classical RK4 step of the unicycle (1)-(3) with inputs (v, w) held over dt."""
    s = np.asarray(pose, dtype=np.float64)
    k1 = _unicycle_rhs(s, v, w)
    k2 = _unicycle_rhs(s + 0.5 * dt * k1, v, w)
    k3 = _unicycle_rhs(s + 0.5 * dt * k2, v, w)
    k4 = _unicycle_rhs(s + dt * k3, v, w)
    return s + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def leader_inputs(sc, tau):
    """(v_l, omega_l) of the piecewise-constant schedule: segment i for t[i] <= tau < t[i+1]."""
    lead = sc["leader"]
    i = bisect.bisect_right(lead["t"], float(tau)) - 1
    i = max(i, 0)
    return lead["v"][i], lead["omega"][i]


def rk4_leader_step(sc, pose, tau, dt):
    """RK4 step of the leader from time tau; the schedule is read at tau, tau+dt/2, tau+dt."""
    s = np.asarray(pose, dtype=np.float64)
    v1, w1 = leader_inputs(sc, tau)
    v2, w2 = leader_inputs(sc, tau + 0.5 * dt)
    v4, w4 = leader_inputs(sc, tau + dt)
    k1 = _unicycle_rhs(s, v1, w1)
    k2 = _unicycle_rhs(s + 0.5 * dt * k1, v2, w2)
    k3 = _unicycle_rhs(s + 0.5 * dt * k2, v2, w2)
    k4 = _unicycle_rhs(s + dt * k3, v4, w4)
    return s + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


# ----------------------------------------------------------------------------------------------
# Events (design §6) and simulation (design §5)
# ----------------------------------------------------------------------------------------------
def check_events(sc, leader_pose, follower_pose, beta) -> int:
    """Status code 0..6 for the state (checks 1..6 in order; the first that holds wins)."""
    bnd, rob = sc["boundary"], sc["robots"]
    m, n, x_pf, _ = project(sc, leader_pose, follower_pose, "camera")
    if x_pf <= 0.0:
        return BEHIND
    if not (bnd["m_min"] <= m <= bnd["m_max"] and bnd["n_min"] <= n <= bnd["n_max"]):
        return FOV
    e_m, e_n = m - bnd["m_d"], n - bnd["n_d"]
    if not (beta[0] < e_m < beta[1] and beta[2] < e_n < beta[3]):
        return BOUNDARY
    d_lf = math.hypot(float(leader_pose[0]) - float(follower_pose[0]),
                      float(leader_pose[1]) - float(follower_pose[1]))
    if d_lf < rob["r_l"] + rob["r_f"]:
        return COLLISION_LEADER
    ot = obstacle_terms(sc, leader_pose, follower_pose)
    if np.any(ot["r_jf"] < rob["r_f"]):
        return COLLISION_OBSTACLE
    if np.any((ot["d"] <= 0.0) & (ot["lam"] > 0.0) & (ot["lam"] < 1.0)):
        return OCCLUSION
    return OK


def simulate(sc, duration=None, dt=None, control_period=None) -> dict:
    """Closed loop of design §5-6 for one scenario.

    Returns arrays over the K control instants: t[K], leader[K,3], follower[K,3], pixel[K,2],
    error[K,2], beta[K,4], control[K,2], h_hat[K], vartheta_hat[K], status[K]; plus
    final_leader[3], final_follower[3], final_beta[4], final_h_hat, final_vartheta_hat
    (the state at t_K = K T_c), event_status (int) and event_time (s, nan if none).
    """
    sc = _as_scenario(sc)
    sim = sc["sim"]
    duration = float(sim["duration"] if duration is None else duration)
    dt = float(sim["dt"] if dt is None else dt)
    T_c = float(sim["control_period"] if control_period is None else control_period)
    S = int(round(T_c / dt))
    K = int(round(duration / T_c))
    if S < 1:
        raise ValueError("control_period must be a positive multiple of dt")
    bnd = sc["boundary"]

    L = np.array(sc["robots"]["leader0"], dtype=np.float64)
    F = np.array(sc["robots"]["follower0"], dtype=np.float64)
    beta = np.array(bnd["beta0"], dtype=np.float64)
    h_hat = float(sc["robots"]["h_hat0"])
    vth = float(sc["robots"]["vartheta_hat0"])

    rec = {
        "t": np.zeros(K), "leader": np.zeros((K, 3)), "follower": np.zeros((K, 3)),
        "pixel": np.zeros((K, 2)), "error": np.zeros((K, 2)), "beta": np.zeros((K, 4)),
        "control": np.zeros((K, 2)), "h_hat": np.zeros(K), "vartheta_hat": np.zeros(K),
        "status": np.zeros(K, dtype=np.int64),
    }
    status = OK
    event_time = float("nan")
    for k in range(K):
        t_k = float(k) * T_c
        m, n, _, _ = project(sc, L, F, "camera")
        rec["t"][k] = t_k
        rec["leader"][k] = L
        rec["follower"][k] = F
        rec["pixel"][k] = (m, n)
        rec["error"][k] = (m - bnd["m_d"], n - bnd["n_d"])
        rec["beta"][k] = beta
        rec["h_hat"][k] = h_hat
        rec["vartheta_hat"][k] = vth
        if status == OK:
            code = check_events(sc, L, F, beta)
            if code != OK:
                status, event_time = code, t_k
            else:
                ctl = controller(sc, L, F, beta, h_hat, vth)
                v_f, w_f = ctl["v_f"], ctl["w_f"]
                with np.errstate(all="ignore"):
                    L_new, F_new = L.copy(), F.copy()
                    for j in range(S):
                        tau = float(k * S + j) * dt
                        L_new = rk4_leader_step(sc, L_new, tau, dt)
                        F_new = rk4_unicycle_step(F_new, v_f, w_f, dt)
                    beta_new = beta + T_c * ctl["beta_dot"]
                    h_new = h_hat + T_c * ctl["h_hat_dot"]
                    vth_new = vth + T_c * ctl["vartheta_hat_dot"]
                values = np.concatenate([
                    [v_f, w_f, ctl["h_hat_dot"], ctl["vartheta_hat_dot"], h_new, vth_new],
                    ctl["beta_dot"], L_new, F_new, beta_new,
                ])
                if not np.all(np.isfinite(values)):
                    status, event_time = NONFINITE, t_k
                else:
                    rec["control"][k] = (v_f, w_f)
                    L, F, beta, h_hat, vth = L_new, F_new, beta_new, h_new, vth_new
        rec["status"][k] = status

    rec.update({
        "final_leader": L.copy(), "final_follower": F.copy(), "final_beta": beta.copy(),
        "final_h_hat": h_hat, "final_vartheta_hat": vth,
        "event_status": int(status), "event_time": event_time,
        "K": K, "S": S, "dt": dt, "control_period": T_c,
    })
    return rec


# ----------------------------------------------------------------------------------------------
# Vectorised batch stepper (second, independent code path; for benchmarks and cross-checks)
# ----------------------------------------------------------------------------------------------
def _g_vec(x):
    pos = x > 0.0
    return np.where(pos, np.exp(-1.0 / np.where(pos, x, 1.0)), 0.0)


def _f_vec(x, a, b):
    ga = _g_vec(x - a)
    gb = _g_vec(b - x + a)
    return ga / (ga + gb)


class BatchStepper:
    """Vectorised closed loop over a batch of scenarios (axis B), same law/events/selection.

    All scenarios must share dt, control_period and the obstacle count N. The leader
    schedules may differ in length (padded). step() advances one control instant for all.
    State attributes: leader[B,3], follower[B,3], beta[B,4], h_hat[B], vartheta_hat[B],
    status[B] (int), event_time[B], control[B,2] (last applied), k (instants done), t.
    G^{-1} Gamma is computed in closed form (Cramer) here, unlike the scalar path.
    """

    def __init__(self, scenarios):
        scs = [_as_scenario(s) for s in scenarios]
        if not scs:
            raise ValueError("BatchStepper needs at least one scenario")
        self.scenarios = scs
        self.dt = scs[0]["sim"]["dt"]
        self.T_c = scs[0]["sim"]["control_period"]
        self.N = len(scs[0]["obstacles"]["radii"])
        for s in scs:
            if s["sim"]["dt"] != self.dt or s["sim"]["control_period"] != self.T_c:
                raise ValueError("all scenarios must share sim.dt and sim.control_period")
            if len(s["obstacles"]["radii"]) != self.N:
                raise ValueError("all scenarios must have the same number of obstacles")
        self.S = int(round(self.T_c / self.dt))
        B = self.B = len(scs)

        def col(sec, key):
            return np.array([s[sec][key] for s in scs], dtype=np.float64)

        for key in _CAMERA_KEYS:
            setattr(self, "cam_" + key, col("camera", key))
            setattr(self, "mod_" + key, col("camera_model", key))
        for key in ("r_l", "r_f", "h"):
            setattr(self, key, col("robots", key))
        for key in _BOUNDARY_SCALARS:
            setattr(self, key, col("boundary", key))
        for key in _GAIN_SCALARS:
            setattr(self, key, col("gains", key))
        self.K1 = np.array([s["gains"]["K1"] for s in scs], dtype=np.float64)
        self.K2 = np.array([s["gains"]["K2"] for s in scs], dtype=np.float64)
        bl = [_bounds_arrays(s) for s in scs]
        self.lower = np.array([b[0] for b in bl])
        self.upper = np.array([b[1] for b in bl])
        self.window = np.array([s["sim"]["selection"] == "window" for s in scs])
        self.segment = np.array([s["sim"]["line0"] == "segment" for s in scs])
        self.centers = np.array([s["obstacles"]["centers"] for s in scs], dtype=np.float64).reshape(B, self.N, 2)
        self.radii = np.array([s["obstacles"]["radii"] for s in scs], dtype=np.float64).reshape(B, self.N)
        self.cx = np.ascontiguousarray(self.centers[..., 0])
        self.cy = np.ascontiguousarray(self.centers[..., 1])
        self.all_window, self.all_strict = bool(self.window.all()), bool((~self.window).all())
        self.all_segment, self.all_line = bool(self.segment.all()), bool((~self.segment).all())

        M = max(len(s["leader"]["t"]) for s in scs)
        self.sched_t = np.full((B, M), np.inf)
        self.sched_v = np.zeros((B, M))
        self.sched_w = np.zeros((B, M))
        for b, s in enumerate(scs):
            lt = s["leader"]
            n_seg = len(lt["t"])
            self.sched_t[b, :n_seg] = lt["t"]
            self.sched_v[b, :n_seg] = lt["v"]
            self.sched_w[b, :n_seg] = lt["omega"]
            self.sched_v[b, n_seg:] = lt["v"][-1]
            self.sched_w[b, n_seg:] = lt["omega"][-1]

        self.leader = np.array([s["robots"]["leader0"] for s in scs], dtype=np.float64)
        self.follower = np.array([s["robots"]["follower0"] for s in scs], dtype=np.float64)
        self.beta = np.array([s["boundary"]["beta0"] for s in scs], dtype=np.float64)
        self.h_hat = col("robots", "h_hat0")
        self.vartheta_hat = col("robots", "vartheta_hat0")
        self.status = np.zeros(B, dtype=np.int64)
        self.event_time = np.full(B, np.nan)
        self.control = np.zeros((B, 2))
        self.k = 0

    @property
    def t(self):
        return float(self.k) * self.T_c

    # -- sensors -------------------------------------------------------------------------------
    def _project(self, L, F):
        dx = L[:, 0] - F[:, 0]
        dy = L[:, 1] - F[:, 1]
        c, s = np.cos(F[:, 2]), np.sin(F[:, 2])
        x_pf = c * dx + s * dy
        y_pf = -s * dx + c * dy
        m = self.cam_m0 - self.cam_a_m * y_pf / x_pf
        n = self.cam_n0 - self.cam_a_n * self.h / x_pf
        return m, n, x_pf

    def _obstacles(self, L, F):
        B, N = self.B, self.N
        cx, cy, rO = self.cx, self.cy, self.radii           # [B,N]
        xl, yl = L[:, 0:1], L[:, 1:2]                       # [B,1]
        xf, yf = F[:, 0:1], F[:, 1:2]
        ux, uy = xf - xl, yf - yl                           # Line 0 direction P_f - P_l
        wx, wy = cx - xl, cy - yl
        L2 = ux * ux + uy * uy
        lam = (wx * ux + wy * uy) / L2                      # [B,N]
        if self.all_line:
            dist = np.abs(ux * wy - uy * wx) / np.sqrt(L2)
        else:
            lam_c = np.clip(lam, 0.0, 1.0)
            dist_seg = np.hypot(cx - (xl + lam_c * ux), cy - (yl + lam_c * uy))
            if self.all_segment:
                dist = dist_seg
            else:
                dist_line = np.abs(ux * wy - uy * wx) / np.sqrt(L2)
                dist = np.where(self.segment[:, None], dist_seg, dist_line)
        d = dist - rO
        r_jf = np.hypot(xf - cx, yf - cy) - rO
        r = r_jf - self.r_f[:, None]
        # left iff cross(P_l - P_f, c - P_f) > 0
        left = ((-ux) * (cy - yf) - (-uy) * (cx - xf)) > 0.0

        strict = (lam > 0.0) & (lam < 1.0)
        if self.all_strict:
            in1 = in2 = strict
        else:
            in1 = (lam > -self.delta11[:, None]) & (lam < 1.0 + self.delta12[:, None])
            in2 = (lam > -self.delta21[:, None]) & (lam < 1.0 + self.delta22[:, None])
            if not self.all_window:
                win = self.window[:, None]
                in1 = np.where(win, in1, strict)
                in2 = np.where(win, in2, strict)
        cand1 = left & in1
        cand2 = (~left) & in2

        res = {"lam": lam, "d": d, "r_jf": r_jf, "r": r, "left": left}
        if N == 0:
            zeros = np.zeros(B)
            f1 = f2 = T1 = T2 = zeros
            res["idx1"] = res["idx2"] = np.full(B, -1)
        else:
            rows = np.arange(B)
            th_l = L[:, 2]
            sl, cl = np.sin(th_l), np.cos(th_l)
            C_f = -sl * F[:, 0] + cl * F[:, 1]              # lateral coordinate C(P_f)
            out = []
            for side, cand, da, db in ((1, cand1, self.delta11, self.delta12),
                                       (2, cand2, self.delta21, self.delta22)):
                has = cand.any(axis=1)
                idx = np.argmin(np.where(cand, d, np.inf), axis=1)
                lam_s = lam[rows, idx]
                C_c = -sl * cx[rows, idx] + cl * cy[rows, idx]
                rO_s = rO[rows, idx]
                if side == 1:
                    rho = (C_f + self.r_f) - (C_c - rO_s)
                else:
                    rho = (C_c + rO_s) - (C_f - self.r_f)
                f_s = np.where(has, _f_vec(lam_s, -da, da) - _f_vec(lam_s, 1.0, db), 0.0)
                active = f_s != 0.0
                T = np.where(active, f_s * np.exp(self.kappa_p * rho) / (d[rows, idx] * r[rows, idx]), 0.0)
                out.append((f_s, T, np.where(has, idx, -1)))
            (f1, T1, res["idx1"]), (f2, T2, res["idx2"]) = out
        f12 = _f_vec(f1 - f2, 0.0, self.delta_d) + _f_vec(f2 - f1, 0.0, self.delta_d)
        res.update({"f1": f1, "f2": f2, "f12": f12, "T1": T1, "T2": T2})
        return res

    def _events(self, L, F, m, n, x_pf, ob):
        e_m = m - self.m_d
        e_n = n - self.n_d
        behind = x_pf <= 0.0
        fov = ~((self.m_min <= m) & (m <= self.m_max) & (self.n_min <= n) & (n <= self.n_max))
        bnd = ~((self.beta[:, 0] < e_m) & (e_m < self.beta[:, 1])
                & (self.beta[:, 2] < e_n) & (e_n < self.beta[:, 3]))
        d_lf = np.hypot(L[:, 0] - F[:, 0], L[:, 1] - F[:, 1])
        coll_l = d_lf < self.r_l + self.r_f
        coll_o = np.any(ob["r_jf"] < self.r_f[:, None], axis=1)
        occl = np.any((ob["d"] <= 0.0) & (ob["lam"] > 0.0) & (ob["lam"] < 1.0), axis=1)
        return np.select([behind, fov, bnd, coll_l, coll_o, occl],
                         [BEHIND, FOV, BOUNDARY, COLLISION_LEADER, COLLISION_OBSTACLE, OCCLUSION],
                         default=OK)

    # -- law -----------------------------------------------------------------------------------
    def _law(self, L, F, m, n, ob):
        beta = self.beta
        T1, T2, f1, f2, f12 = ob["T1"], ob["T2"], ob["f1"], ob["f2"], ob["f12"]
        turn = self.k1 * (T2 - T1)
        close = self.k2 * (1.0 - f12) * (f1 + f2)
        mu_v = np.stack([
            -self.kappa_m * (beta[:, 0] + self.beta_inf_m) + turn,
            -self.kappa_m * (beta[:, 1] - self.beta_inf_m) + turn,
            -self.kappa_n * (beta[:, 2] + self.beta_inf_n) - close,
            -self.kappa_n * (beta[:, 3] - self.beta_inf_n) - close,
        ], axis=1)
        eps = self.epsilon[:, None]
        p = (beta - self.upper) * (beta + self.lower) / (eps ** 2 + eps * (self.upper + self.lower))
        bdot = np.where(p <= 0.0, mu_v,
                        np.where((p >= 0.0) & (beta * mu_v <= 0.0), mu_v, (1.0 - p) * mu_v))

        e_m = m - self.m_d
        e_n = n - self.n_d
        lo_m, hi_m = e_m - beta[:, 0], beta[:, 1] - e_m
        lo_n, hi_n = e_n - beta[:, 2], beta[:, 3] - e_n
        eta_m = np.log(lo_m / hi_m)
        eta_n = np.log(lo_n / hi_n)
        dm = 1.0 / lo_m + 1.0 / hi_m
        dn = 1.0 / lo_n + 1.0 / hi_n
        xi_m = -bdot[:, 0] / lo_m - bdot[:, 1] / hi_m
        xi_n = -bdot[:, 2] / lo_n - bdot[:, 3] / hi_n

        a_m, m0, a_n, n0 = self.mod_a_m, self.mod_m0, self.mod_a_n, self.mod_n0
        pp = (m - m0) / a_m
        q = (n - n0) / a_n
        th_lf = L[:, 2] - F[:, 2]
        G00 = dm * q * (m0 - m)
        G01 = dm * (a_m + (m - m0) * pp)
        G10 = dn * q * (n0 - n)
        G11 = dn * (n - n0) * pp
        H0 = dm * (a_m * np.sin(th_lf) + (m - m0) * np.cos(th_lf))
        H1 = dn * (n - n0) * np.cos(th_lf)

        def sig(x, a):
            return np.sign(x) * np.abs(x) ** a

        Gam0 = -self.K1[:, 0] * sig(eta_m, 1.5) - self.K2[:, 0] * sig(eta_m, 0.5) - q * self.vartheta_hat * H0 - xi_m
        Gam1 = -self.K1[:, 1] * sig(eta_n, 1.5) - self.K2[:, 1] * sig(eta_n, 0.5) - q * self.vartheta_hat * H1 - xi_n
        det = G00 * G11 - G01 * G10
        u0 = (G11 * Gam0 - G01 * Gam1) / det
        u1 = (-G10 * Gam0 + G00 * Gam1) / det
        v_f = self.h_hat * u0
        w_f = u1
        h_dot = -self.gamma1 * (eta_m * G00 * u0 + eta_n * G10 * u0) - self.sigma1 * self.h_hat ** 3
        vth_dot = self.gamma2 * q * (eta_m * H0 + eta_n * H1) - self.vartheta_hat \
            - self.sigma2 * self.vartheta_hat ** 3
        return v_f, w_f, h_dot, vth_dot, bdot

    # -- integration ---------------------------------------------------------------------------
    def _leader_inputs(self, tau):
        idx = np.sum(self.sched_t <= tau, axis=1) - 1
        idx = np.maximum(idx, 0)
        rows = np.arange(self.B)
        return self.sched_v[rows, idx], self.sched_w[rows, idx]

    @staticmethod
    def _rhs(P, v, w):
        return np.stack([v * np.cos(P[:, 2]), v * np.sin(P[:, 2]), w], axis=1)

    def _rk4(self, P, vw1, vw2, vw4, dt):
        k1 = self._rhs(P, *vw1)
        k2 = self._rhs(P + 0.5 * dt * k1, *vw2)
        k3 = self._rhs(P + 0.5 * dt * k2, *vw2)
        k4 = self._rhs(P + dt * k3, *vw4)
        return P + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    def step(self):
        """Advance every scenario by one control instant; returns the applied control [B,2]."""
        with np.errstate(all="ignore"):
            L, F = self.leader, self.follower
            m, n, x_pf = self._project(L, F)
            ob = self._obstacles(L, F)
            code = self._events(L, F, m, n, x_pf, ob)
            alive = self.status == OK
            v_f, w_f, h_dot, vth_dot, bdot = self._law(L, F, m, n, ob)

            dt = self.dt
            L_new, F_new = L.copy(), F.copy()
            vw_f = (v_f, w_f)
            for j in range(self.S):
                tau = float(self.k * self.S + j) * dt
                L_new = self._rk4(L_new, self._leader_inputs(tau), self._leader_inputs(tau + 0.5 * dt),
                                  self._leader_inputs(tau + dt), dt)
                F_new = self._rk4(F_new, vw_f, vw_f, vw_f, dt)
            beta_new = self.beta + self.T_c * bdot
            h_new = self.h_hat + self.T_c * h_dot
            vth_new = self.vartheta_hat + self.T_c * vth_dot

            finite = (np.isfinite(v_f) & np.isfinite(w_f) & np.isfinite(h_dot) & np.isfinite(vth_dot)
                      & np.all(np.isfinite(bdot), axis=1) & np.all(np.isfinite(L_new), axis=1)
                      & np.all(np.isfinite(F_new), axis=1) & np.all(np.isfinite(beta_new), axis=1)
                      & np.isfinite(h_new) & np.isfinite(vth_new))
            new_code = np.where(code != OK, code, np.where(finite, OK, NONFINITE))
            event_now = alive & (new_code != OK)
            go = alive & (new_code == OK)

            t_k = float(self.k) * self.T_c
            self.status = np.where(event_now, new_code, self.status)
            self.event_time = np.where(event_now, t_k, self.event_time)
            self.control = np.where(go[:, None], np.stack([v_f, w_f], axis=1), 0.0)
            self.leader = np.where(go[:, None], L_new, L)
            self.follower = np.where(go[:, None], F_new, F)
            self.beta = np.where(go[:, None], beta_new, self.beta)
            self.h_hat = np.where(go, h_new, self.h_hat)
            self.vartheta_hat = np.where(go, vth_new, self.vartheta_hat)
            self.k += 1
        return self.control

    def run(self, K, record=False):
        """Advance K control instants. With record=True return per-instant arrays [K,B,...]
        (state at t_k, control applied from it, status after the check at t_k)."""
        if not record:
            for _ in range(K):
                self.step()
            return None
        rec = {key: [] for key in ("t", "leader", "follower", "beta", "h_hat", "vartheta_hat",
                                   "control", "status")}
        for _ in range(K):
            rec["t"].append(self.t)
            rec["leader"].append(self.leader.copy())
            rec["follower"].append(self.follower.copy())
            rec["beta"].append(self.beta.copy())
            rec["h_hat"].append(self.h_hat.copy())
            rec["vartheta_hat"].append(self.vartheta_hat.copy())
            self.step()
            rec["control"].append(self.control.copy())
            rec["status"].append(self.status.copy())
        return {key: np.array(v) for key, v in rec.items()}
