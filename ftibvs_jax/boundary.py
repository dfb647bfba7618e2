"""Constrained boundary functions: mu (18)-(21), projection (17),(22), bounds (31)."""
from __future__ import annotations

import jax.numpy as jnp

from ._math import where
from .obstacles import Activation
from .params import Boundary, Gains


def bounds31(bd: Boundary):
    """Eq. (31): (lower[4], upper[4]) for (beta_mL, beta_mH, beta_nL, beta_nH), px.

    The lower bounds are positive numbers; the admissible interval of beta_* is
    (-lower - eps, upper + eps).
    """
    eps = bd.epsilon
    lower = jnp.stack([bd.m_d - bd.m_min - eps,
                       bd.m_d - bd.m_min - 2.0 * bd.beta_inf_m - eps,
                       bd.n_d - bd.n_min - eps,
                       bd.n_d - bd.n_min - 2.0 * bd.beta_inf_n - eps])
    upper = jnp.stack([bd.m_max - bd.m_d - 2.0 * bd.beta_inf_m - eps,
                       bd.m_max - bd.m_d - eps,
                       bd.n_max - bd.n_d - 2.0 * bd.beta_inf_n - eps,
                       bd.n_max - bd.n_d - eps])
    return lower, upper


def mu(beta, act: Activation, gn: Gains, bd: Boundary):
    """Eqs. (18)-(21): the nominal rates mu_* (px/s), a tuple of 4 scalars."""
    obst_m = gn.k1 * (act.T2 - act.T1)
    obst_n = -gn.k2 * (1.0 - act.f12) * (act.f1 + act.f2)
    return (-gn.kappa_m * (beta[0] + bd.beta_inf_m) + obst_m,
            -gn.kappa_m * (beta[1] - bd.beta_inf_m) + obst_m,
            -gn.kappa_n * (beta[2] + bd.beta_inf_n) + obst_n,
            -gn.kappa_n * (beta[3] - bd.beta_inf_n) + obst_n)


def project_rate(beta, mu_, bd: Boundary):
    """Eqs. (17),(22): the Lipschitz projection of mu_* keeping beta_* in (-lower-eps, upper+eps)."""
    lower, upper = bounds31(bd)
    eps = bd.epsilon
    out = []
    for i in range(4):
        b, m, lo, up = beta[i], mu_[i], lower[i], upper[i]
        p = (b - up) * (b + lo) / (eps * eps + eps * (up + lo))
        keep = (p <= 0) | (b * m <= 0)
        out.append(where(keep, m, (1.0 - p) * m))
    return tuple(out)
