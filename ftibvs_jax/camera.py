"""Pinhole camera: projection (5)-(7) and the pixel-velocity model (8)."""
from __future__ import annotations

from ._math import safe_div
from .params import Camera


def body_frame(xl, yl, xf, yf, cf, sf):
    """Eq. (5): the feature's planar coordinates (x_pf, y_pf) in the follower frame (m)."""
    dx, dy = xl - xf, yl - yf
    return cf * dx + sf * dy, -sf * dx + cf * dy


def project(x_pf, y_pf, h, cam: Camera):
    """Eq. (7): pixel (m, n) of the feature at height h (m) above the optical centre.

    m = m0 - a_m y_pf / x_pf, n = n0 - a_n h / x_pf (h_c never enters). Only
    meaningful for x_pf > 0 (in front of the camera); x_pf = 0 gives (m0, n0)
    instead of inf (flagged "behind" by the events).
    """
    inv = safe_div(1.0, x_pf)
    return cam.m0 - cam.a_m * y_pf * inv, cam.n0 - cam.a_n * h * inv


def pq(m, n, cam: Camera):
    """p = (m - m0)/a_m = -y_pf/x_pf and q = (n - n0)/a_n = -h/x_pf (after (8))."""
    return (m - cam.m0) / cam.a_m, (n - cam.n0) / cam.a_n


def pixel_rate(m, n, v_f, w_f, v_l, cos_lf, sin_lf, h, cam: Camera):
    """Eq. (8): (m_dot, n_dot) in px/s from the pixel, the inputs and theta_lf."""
    p, q = pq(m, n, cam)
    md = q / h * (cam.m0 - m) * v_f + (cam.a_m + (m - cam.m0) * p) * w_f \
        + q * v_l / h * (cam.a_m * sin_lf + (m - cam.m0) * cos_lf)
    nd = q / h * (cam.n0 - n) * v_f + (n - cam.n0) * p * w_f \
        + q * v_l / h * (n - cam.n0) * cos_lf
    return md, nd
