"""The running metrics of a rollout: ``Running`` (what a rollout returns), the scan's carry
(``init_running``, ``to_running``), its update at one control instant (``accumulate``) and
the differentiable event time (``SimConfig.event_time``, design §8).

The order of ``Running.mins`` and ``Running.ints`` is ``metrics.MARGIN_NAMES`` and
``metrics.INT_KEYS``; read them by name (``Running.get``, ``metrics.column``).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ._math import where
from ._types import Array, pytree_dataclass
from .config import SimConfig
from .events import BOUNDARY, COLLISION_LEADER, COLLISION_OBSTACLE, FOV, OCCLUSION, OK, TRAIN_PEN_FLOOR
from .metrics import (INT_KEYS, MARGIN_NAMES as MIN_KEYS, MARGIN_SCALES, PENALTY_CAP, PENALTY_NAMES,
                      PENALTY_SCALES, column, named, rms_error, with_units)
from .params import Scenario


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
    # with SimConfig.margin_windows = W > 0 only (else None): [..., W, 5] minima of the five
    # margins (MARGIN_NAMES order, raw units as ``mins``) over the ok instants of each of W
    # equal time windows (instant k in window floor(k W / K)); inf where a window has none
    windows: Array = None

    def rms_error(self, control_period: float):
        """[..., 2] RMS of (e_m, e_n) over the ok instants (px); nan with none (metrics.rms_error)."""
        return rms_error(self.ints, self.n_ok, control_period)

    def as_dict(self, control_period, units: bool = False) -> dict:
        """Every metric by name: {name: array [...]} (``metrics.named``; names and units in
        ``metrics.METRICS``), or {name: (array, unit)} with ``units=True``.
        control_period: T_c (s), a scalar or one per scenario [...]."""
        d = named(self, control_period)
        return with_units(d) if units else d

    def get(self, name: str):
        """One running metric by name, any batch shape: a margin minimum (``MARGIN_NAMES``,
        bare or as ``min_<margin>``) or an integral (``INT_KEYS``); ``metrics.column``."""
        return column(self, name)


def init_running(dtype, event_time: bool = False, windows: int = 0) -> dict:
    """The scan's running-metric carry: separate [] / [2] arrays (a [B, 12] carry with a
    short minor axis costs far more per step on CPU); ``to_running`` stacks them.
    ``event_time`` (SimConfig.event_time) adds the five normalised margins of the last
    instant and the event's fraction of its period; ``windows`` W > 0
    (SimConfig.margin_windows) the [W, 5] window minima of the margins."""
    z = jnp.zeros((), dtype)
    run = {f"min_{k}": jnp.asarray(jnp.inf, dtype) for k in MIN_KEYS}
    run.update({k: z for k in INT_KEYS})
    run.update(peak_v=z, peak_w=z, settle_m=z, settle_n=z, final_m=z, final_n=z,
               n_ok=jnp.asarray(0, jnp.int32))
    if event_time:
        run.update({f"prev_{k}": jnp.asarray(PENALTY_CAP, dtype) for k in MIN_KEYS})
        run["event_frac"] = jnp.ones((), dtype)
    if windows:
        run["windows"] = jnp.full((windows, len(MIN_KEYS)), jnp.inf, dtype)
    return run


def to_running(run: dict) -> Running:
    st = lambda ks: jnp.stack([run[k] for k in ks], axis=-1)
    return Running(mins=st([f"min_{k}" for k in MIN_KEYS]), ints=st(INT_KEYS),
                   peaks=st(["peak_v", "peak_w"]), settle=st(["settle_m", "settle_n"]),
                   final_error=st(["final_m", "final_n"]), n_ok=run["n_ok"], event_frac=run.get("event_frac"),
                   windows=run.get("windows"))


# the event code of each margin's crossing, in MARGIN_NAMES order
_MARGIN_EVENT = (BOUNDARY, FOV, COLLISION_LEADER, COLLISION_OBSTACLE, OCCLUSION)


def _event_fraction(run, margins, ev, fail, k):
    """(event fraction, new previous margins): for a scenario failing at this instant by a
    margin event, where in (t_{k-1}, t_k] that margin (over its MARGIN_SCALES scale) crossed
    0, by linear interpolation; 1 for any other event."""
    frac = jnp.ones((), margins[0].dtype)
    prev = {}
    for name, m_, s_, code in zip(MIN_KEYS, margins, MARGIN_SCALES, _MARGIN_EVENT):
        x = where(jnp.isfinite(m_), m_, PENALTY_CAP * s_) / s_
        mp = run[f"prev_{name}"]
        crossed = fail & (ev == code) & (x <= 0) & (mp > 0) & (k > 0)
        f = mp / where(crossed, mp - x, 1.0)
        frac = where(crossed, jnp.clip(f, 1e-3, 1.0), frac)
        prev[f"prev_{name}"] = x
    return frac, prev


def accumulate(run: dict, st, margins, e_m, e_n, va, wa, go, ev, fail, t_k, sc: Scenario, cfg: SimConfig) -> dict:
    """The running-metric carry after control instant k (``step``): ``run`` advanced by the
    instant's errors e_m, e_n (px), margins (MARGIN_NAMES order), applied controls va, wa,
    where ``go`` (the scenario is ok and integrated over the period); ``st`` is the state at
    t_k, ``ev`` the instant's event code and ``fail`` whether the scenario fails at it.

    Running metrics over ok instants (the record of an event instant is excluded).
    Mask with where, not "* g": at an event instant e or a margin may be huge or
    inf (e.g. behind the camera), and inf * 0 = nan would poison the integrals."""
    T = cfg.control_period
    bd = sc.boundary
    mb, mf, ml, mo, mocc = margins
    am, an = where(go, jnp.abs(e_m), 0.0), where(go, jnp.abs(e_n), 0.0)
    dv, dw = (va - st.v_prev) / T, (wa - st.w_prev) / T
    gz = lambda x: where(go, x, 0.0)
    incr = {"ise_m": am * am, "ise_n": an * an, "iae_m": am, "iae_n": an, "itae_m": t_k * am,
            "itae_n": t_k * an, "effort": gz(va * va + wa * wa), "rate": gz(dv * dv + dw * dw)}
    for key, m_, s_ in zip(PENALTY_NAMES, (mb, mf, ml, mo), PENALTY_SCALES):
        m_ = jnp.minimum(where(go, m_, PENALTY_CAP * s_), PENALTY_CAP * s_)
        if cfg.training:
            m_ = jnp.maximum(m_, -TRAIN_PEN_FLOOR * s_)
        incr[key] = gz(jnp.exp(-m_ / s_))
    if cfg.training:
        pre = (st.status == OK) & (ev == 0)
        incr = {k: where(pre, v, jax.lax.stop_gradient(v)) for k, v in incr.items()}
    new_run = {k: run[k] + T * v for k, v in incr.items()}
    for key, m_ in zip(MIN_KEYS, margins):
        new_run[f"min_{key}"] = where(go, jnp.minimum(run[f"min_{key}"], m_), run[f"min_{key}"])
    new_run["peak_v"] = jnp.maximum(run["peak_v"], gz(jnp.abs(va)))
    new_run["peak_w"] = jnp.maximum(run["peak_w"], gz(jnp.abs(wa)))
    new_run["settle_m"] = where(go & (am > bd.beta_inf_m), t_k + T, run["settle_m"])
    new_run["settle_n"] = where(go & (an > bd.beta_inf_n), t_k + T, run["settle_n"])
    new_run["final_m"] = where(go, e_m, run["final_m"])
    new_run["final_n"] = where(go, e_n, run["final_n"])
    new_run["n_ok"] = run["n_ok"] + go.astype(jnp.int32)
    if cfg.event_time:
        # the zero crossing of the event's margin between t_{k-1} (> 0) and t_k (<= 0):
        # t_{k-1} + frac T_c, a differentiable event time (design §8)
        frac, prev = _event_fraction(run, margins, ev, fail, st.k)
        new_run["event_frac"] = where(fail, frac, run["event_frac"])
        new_run.update({k_: where(go, v_, run[k_]) for k_, v_ in prev.items()})
    if cfg.margin_windows:
        # the time-local margins: instant k's margins enter window floor(k W / K)
        W = cfg.margin_windows
        w = jnp.minimum(st.k * W // cfg.n_control, W - 1)
        hit = go & (jnp.arange(W) == w)
        win = run["windows"]
        new_run["windows"] = where(hit[:, None], jnp.minimum(win, jnp.stack(margins)[None, :]), win)
    return new_run
