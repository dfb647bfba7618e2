"""Other controllers behind the same interface as the FTIBVSC (controller.py).

- ``ClassicalIBVS``: the textbook proportional IBVS law (Hutchinson, Hager and Corke,
  1996, the paper's ref. [1]; Chaumette and Hutchinson's "visual servo control"
  tutorials): impose e_dot = -lambda e through the image Jacobian of eq. (8),
  [m_dot, n_dot] = J(m, n, h) [v_f, omega_f], inverted with an assumed feature height
  and no knowledge of the leader's motion (the v_l term of (8) is dropped). No
  constraints, no obstacle terms, no adaptation.
- Ablations of the FTIBVSC (``ABLATIONS``): no height adaptation (h_hat frozen at
  h_hat(0)), no velocity observer (vartheta_hat = 0), no obstacle terms (k1 = k2 = 0 in
  (18)-(21)), and asymptotic linear gains (sig(eta)^{3/2}, sig(eta)^{1/2} -> eta).
- The SNGC of the paper's ref. [19] is not given in the paper (only its gains k1 = -0.1,
  k2 = 2), so it cannot be implemented from this text and is deliberately not shipped.
"""
from __future__ import annotations

import jax.numpy as jnp

from ._math import safe_div
from ._types import Array, pytree_dataclass, static_field
from .camera import pq
from .controller import FTIBVSC


@pytree_dataclass
class ClassicalIBVS:
    """Proportional IBVS: [v_f, omega_f] = J^{-1} (-lam * e), J from eq. (8) with v_l = 0.

    lam: [2] gains on (e_m, e_n) (1/s); h_assumed: the feature height used in J (m).
    Internal state: none. The record's beta/eta are nan (this law has no boundaries).
    """
    lam: Array
    h_assumed: Array
    name: str = static_field(default="ibvs")

    def init(self, sc):
        return ()

    def control(self, obs, st, sc, cfg):
        cam, bd = sc.camera_model, sc.boundary
        m, n = obs.m, obs.n
        e_m, e_n = m - bd.m_d, n - bd.n_d
        p, q = pq(m, n, cam)
        h = self.h_assumed
        J00, J01 = q / h * (cam.m0 - m), cam.a_m + (m - cam.m0) * p
        J10, J11 = q / h * (cam.n0 - n), (n - cam.n0) * p
        r0, r1 = -self.lam[0] * e_m, -self.lam[1] * e_n
        inv = safe_div(1.0, J00 * J11 - J01 * J10)
        v = (J11 * r0 - J01 * r1) * inv
        w = (J00 * r1 - J10 * r0) * inv
        nan = jnp.full((4,), jnp.nan, m.dtype)
        aux = {"beta": nan, "mu": nan, "eta": nan[:2], "f": jnp.zeros((2,), m.dtype),
               "sel": jnp.full((2,), -1, jnp.int32), "h_hat": jnp.asarray(h, m.dtype),
               "vartheta_hat": jnp.zeros((), m.dtype)}
        return v, w, (), aux


ABLATIONS = {
    "ftibvsc": FTIBVSC(),
    "no_adaptation": FTIBVSC(freeze_h=True, name="no_adaptation"),
    "no_observer": FTIBVSC(no_observer=True, name="no_observer"),
    "no_obstacles": FTIBVSC(no_obstacles=True, name="no_obstacles"),
    "linear": FTIBVSC(linear=True, name="linear"),
}


def ibvs(lam=(0.5, 0.5), h_assumed=0.2) -> ClassicalIBVS:
    """The classical IBVS baseline with its default gains (lam in 1/s, h_assumed in m)."""
    return ClassicalIBVS(lam=jnp.asarray(lam, float), h_assumed=jnp.asarray(h_assumed, float))


def controllers() -> dict:
    """Every shipped controller by name (the FTIBVSC, its ablations, the classical IBVS)."""
    return {**ABLATIONS, "ibvs": ibvs()}


def get(name: str):
    table = controllers()
    if name not in table:
        raise ValueError(f"unknown controller {name!r}; allowed: {', '.join(table)}")
    return table[name]
