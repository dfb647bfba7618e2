"""One vocabulary for the running metrics of a rollout: named margins, named numbers with
units, one RMS, and the normalised / soft-min margins the studies optimise.

Every table of the project (``summary.json``, a sweep's ``results.csv``, the tuning
results, the falsification summaries) names its numbers from here, so a metric is
changed in one place.

Margins (design §6; positive = safe), in ``MARGIN_NAMES`` order, which is the order of
``Running.mins`` and of the margins ``sim`` computes at each instant:

  boundary   min_s min(e_s - beta_sL, beta_sH - e_s) (px): distance to the tube (14)
  fov        distance of the pixel to the box (10) (px)
  leader     d_lf - r_l - r_f (m): leader clearance
  obstacle   min_j r_jf - r_f (m): obstacle clearance
  occlusion  min d_j over the obstacles with 0 < lam_j < 1 (m): Line 0 clearance

``named(run, control_period)`` maps a ``Running`` (any leading batch shape) to
{name: array} with the units of ``UNITS`` (``with_units`` pairs each with its unit);
``aggregate`` reduces a batch of named numbers to one row (``REDUCTION``).

Settling times ``settle_m``, ``settle_n`` (s): t_k + T_c of the last ok instant t_k at
which |e_s| > beta_s_inf, so 0 when the error was always inside beta_s_inf, and a time
up to the end of the run when it entered for good. When |e_s| > beta_s_inf still holds at
the LAST ok instant the error never settled and the value is ``inf`` (so it sorts as the
worst, and a batch mean is inf); with no ok instant at all (an event at t = 0) it is
``nan``. In ``summary.json`` (no inf in JSON) both are null, and ``settled`` says which. Pure array code (NumPy or JAX arrays); this module
imports nothing from the simulator, so ``sim`` can import its constants.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

MARGIN_NAMES = ("boundary", "fov", "leader", "obstacle", "occlusion")
MARGIN_UNITS = ("px", "px", "m", "m", "m")
# Scales that normalise each margin (px, px, m, m, m): the smooth penalties
# exp(-margin / scale) of ``sim.step`` use the first four; occlusion is scaled as the obstacles.
MARGIN_SCALES = (5.0, 10.0, 0.1, 0.1, 0.1)
PENALTY_SCALES = MARGIN_SCALES[:4]
PENALTY_NAMES = tuple(f"pen_{k}" for k in MARGIN_NAMES[:4])
# A margin normalised by its scale is capped here (and so is the exponent of a penalty:
# exp(-50) ~ 2e-22 is "far from the event"); also the value of an absent margin (inf).
PENALTY_CAP = 50.0

INT_KEYS = ("ise_m", "ise_n", "iae_m", "iae_n", "itae_m", "itae_n", "effort", "rate") + PENALTY_NAMES
INT_UNITS = ("px^2 s", "px^2 s", "px s", "px s", "px s^2", "px s^2", "(m/s)^2 s", "(m/s^2)^2 s",
             "s", "s", "s", "s")


@dataclasses.dataclass(frozen=True)
class Metric:
    """One named number of a rollout: its name, unit, meaning, and how a batch reduces it."""
    name: str
    unit: str
    meaning: str
    reduce: str = "mean"          # "mean", "min", "max" or "mean_abs" over scenarios


METRICS = (
    *(Metric(f"min_{k}", u, f"minimum over the ok instants of the {k} margin", "min")
      for k, u in zip(MARGIN_NAMES, MARGIN_UNITS)),
    *(Metric(k, u, f"integral over the ok instants ({k})") for k, u in zip(INT_KEYS, INT_UNITS)),
    Metric("rms_error_m", "px", "RMS of e_m over the ok instants (nan with none)"),
    Metric("rms_error_n", "px", "RMS of e_n over the ok instants (nan with none)"),
    Metric("final_error_m", "px", "e_m at the last ok instant", "mean_abs"),
    Metric("final_error_n", "px", "e_n at the last ok instant", "mean_abs"),
    Metric("settle_m", "s", "settling time of e_m: the end of the last ok instant with |e_m| > beta_m_inf "
           "(0: always inside; inf: outside at the last ok instant, never settled; nan: no ok instant)"),
    Metric("settle_n", "s", "settling time of e_n, as settle_m with beta_n_inf"),
    Metric("peak_v", "m/s", "max |v_f|", "max"),
    Metric("peak_omega", "rad/s", "max |omega_f|", "max"),
    Metric("ok_time", "s", "time simulated before the first event (n_ok T_c)"),
    Metric("barrier", "1", "soft log-barrier of the normalised minimum margins (metrics.barrier)"),
)
UNITS = {m.name: m.unit for m in METRICS}
REDUCTION = {m.name: m.reduce for m in METRICS}
NAMES = tuple(m.name for m in METRICS)


def _xp(x):
    return jnp if isinstance(x, jax.Array) else np


def rms_error(ints, n_ok, control_period):
    """[..., 2] RMS of (e_m, e_n) over the ok instants (px): sqrt(ISE / (n_ok T_c)); nan
    where n_ok = 0. ``ints`` [..., len(INT_KEYS)], ``n_ok`` [...], ``control_period`` (s,
    a scalar or [...]). The one RMS of the project, always evaluated by XLA (NumPy inputs
    too), so every table gets the same bits (XLA's and NumPy's sqrt(a / b) differ by 1 ulp)."""
    ise = jnp.asarray(ints)[..., [INT_KEYS.index("ise_m"), INT_KEYS.index("ise_n")]]
    span = (jnp.asarray(n_ok) * control_period)[..., None]
    return jnp.where(span > 0, jnp.sqrt(ise / jnp.where(span > 0, span, 1.0)), jnp.nan)


def position(name: str) -> tuple:
    """(field, index) of a running metric in its stored array: ("mins", i) for a margin
    minimum (a ``MARGIN_NAMES`` name, bare or as ``min_<margin>``), ("ints", i) for an
    integral (``INT_KEYS``). The one place that maps a name to a position (KeyError else)."""
    bare = name[4:] if name.startswith("min_") else name
    if bare in MARGIN_NAMES:
        return "mins", MARGIN_NAMES.index(bare)
    if name in INT_KEYS:
        return "ints", INT_KEYS.index(name)
    raise KeyError(f"unknown running metric {name!r}; have {MARGIN_NAMES + INT_KEYS}")


def column(values, name: str):
    """One running metric by name, any leading batch shape, NumPy or JAX as given.

    values: a ``Running`` (``Running.get`` calls this), a mapping with ``"mins"`` and/or
    ``"ints"`` arrays (a sweep's chunk file, an npz archive, the tuning objective's info),
    or the stored array itself ([..., 5] ``mins`` or [..., 12] ``ints``). Every reader
    outside this module goes through here, so no one indexes ``mins`` / ``ints`` by
    position (tests/test_named_metrics.py)."""
    field, i = position(name)
    if isinstance(values, Mapping):
        arr = values[field]
    elif hasattr(values, field):
        arr = getattr(values, field)
    else:
        arr = values
        n = len(MARGIN_NAMES if field == "mins" else INT_KEYS)
        if np.ndim(arr) < 1 or np.shape(arr)[-1] != n:
            raise ValueError(f"{name!r} is read from a [..., {n}] {field} array; got shape {np.shape(arr)}")
    return arr[..., i]


def margin(run, name: str):
    """One margin of a Running (``name`` of MARGIN_NAMES), any batch shape."""
    return column(run, name)


def named(run, control_period) -> dict:
    """{name: array [...]} of every metric of ``Running`` ``run`` (see ``METRICS``).

    control_period: T_c (s), a scalar or one per scenario [...]. NumPy in, NumPy out
    (float64); JAX in, JAX out.
    """
    xp = _xp(run.ints)
    f = (lambda x: x) if xp is jnp else (lambda x: np.asarray(x, np.float64))
    ints, mins = f(run.ints), f(run.mins)
    n_ok = run.n_ok if xp is jnp else np.asarray(run.n_ok, np.int64)
    rms = rms_error(ints, n_ok, control_period)
    rms = rms if xp is jnp else np.asarray(rms, np.float64)
    out = {f"min_{k}": mins[..., i] for i, k in enumerate(MARGIN_NAMES)}
    out.update({k: ints[..., i] for i, k in enumerate(INT_KEYS)})
    peaks, settle, fe = f(run.peaks), f(run.settle), f(run.final_error)
    settle = settling_times(settle, n_ok, control_period)
    out.update(rms_error_m=rms[..., 0], rms_error_n=rms[..., 1],
               final_error_m=fe[..., 0], final_error_n=fe[..., 1],
               settle_m=settle[..., 0], settle_n=settle[..., 1],
               peak_v=peaks[..., 0], peak_omega=peaks[..., 1], ok_time=f(n_ok * control_period),
               barrier=f(barrier(run)))
    return out


def settling_times(settle, n_ok, control_period):
    """[..., 2] settling times (s) from the raw ``Running.settle`` (t_k + T_c of the last ok
    instant outside beta_inf): inf where that instant is the last ok one (never settled:
    settle = n_ok T_c), nan where n_ok = 0. Post-processing only (the scan is unchanged)."""
    xp = _xp(settle)
    n = xp.asarray(n_ok)
    T = xp.asarray(control_period) * xp.ones(xp.shape(n))
    # settle is a multiple of T_c (computed in the run's dtype): half a period of slack
    never = settle > ((n - 0.5) * T)[..., None]
    out = xp.where(never, xp.inf, settle)
    return xp.where((n == 0)[..., None], xp.nan, out)


def with_units(values: dict) -> dict:
    """{name: (value, unit)} of named numbers (``named``'s output; units from ``UNITS``,
    "" for a name without one)."""
    return {k: (v, UNITS.get(k, "")) for k, v in values.items()}


def aggregate(values: dict) -> dict:
    """One row of floats from a batch of named numbers {name: [B]} (``REDUCTION``: margins
    by their minimum, peaks by their maximum, final errors by the mean of |e|, the rest by
    the mean over the scenarios where it is defined (not nan); a settling time is inf
    as soon as one scenario never settled)."""
    out = {}
    for k, v in values.items():
        v = np.asarray(v, np.float64).reshape(-1)
        how = REDUCTION.get(k, "mean")
        if v.size == 0:
            out[k] = math.nan
        elif how == "min":
            out[k] = float(np.min(v))
        elif how == "max":
            out[k] = float(np.max(v))
        elif how == "mean_abs":
            out[k] = float(np.mean(np.abs(v)))
        else:
            d = v[~np.isnan(v)]
            out[k] = float(np.mean(d)) if d.size else math.nan
    return out


def normalised_margins(run):
    """[..., 5] margins divided by ``MARGIN_SCALES`` (MARGIN_NAMES order), capped at
    ``PENALTY_CAP``; an absent margin (inf: no obstacle) is the cap. Finite always, and so
    is its gradient (double where)."""
    return _normalised(run.mins)


def _normalised(mins):
    """[..., 5] raw margin minima over ``MARGIN_SCALES``, capped at ``PENALTY_CAP`` (inf: the cap)."""
    xp = _xp(mins)
    x = mins / xp.asarray(MARGIN_SCALES, mins.dtype)
    fin = xp.isfinite(x)
    return xp.minimum(xp.where(fin, xp.where(fin, x, 0.0), PENALTY_CAP), PENALTY_CAP)


def window_margins(run):
    """[..., W, 5] the time-local margins of a run with ``SimConfig.margin_windows`` = W:
    each window's margin minima (``Running.windows``) normalised and capped as
    ``normalised_margins`` (a window without ok instants, or an absent margin: the cap)."""
    if run.windows is None:
        raise ValueError("the run carries no window margins: set sim.margin_windows > 0 (time windows)")
    return _normalised(run.windows)


def time_softmin_margins(run, control_period):
    """[..., 5] soft-min over time of each normalised margin: -log(pen_k / T_ok) for the
    four penalised margins (pen_k = int exp(-margin_k / scale_k) dt over the T_ok s before
    any event), the hard minimum for occlusion (it has no penalty); capped at PENALTY_CAP."""
    T_ok = jnp.maximum(run.n_ok, 1).astype(run.ints.dtype) * control_period
    pens = jnp.stack([column(run, k) for k in PENALTY_NAMES], -1)
    s = -jnp.log(jnp.maximum(pens, 1e-300) / T_ok[..., None])
    occ = column(run, "occlusion")
    occ_n = jnp.where(jnp.isfinite(occ), jnp.where(jnp.isfinite(occ), occ, 0.0) / MARGIN_SCALES[4], PENALTY_CAP)
    return jnp.minimum(jnp.concatenate([s, occ_n[..., None]], -1), PENALTY_CAP)


def softmin(x, tau: float, axis: int = -1):
    """Smooth minimum -tau log sum exp(-x / tau) along ``axis`` (<= min x; -> min as tau -> 0)."""
    return -tau * jax.nn.logsumexp(-x / tau, axis=axis)


def worst_margin(run, status):
    """Exact worst normalised margin min_k min_t margin_k / scale_k (NumPy [...]; 0 for a
    failed scenario, status != 0)."""
    m = np.min(np.asarray(normalised_margins(jax.tree_util.tree_map(np.asarray, run))), axis=-1)
    return np.where(np.asarray(status) != 0, 0.0, m)


BARRIER_X0 = 0.1     # offset of the soft barrier: phi(0) = -log(1 - e^-0.1) = 2.35, |phi'| <= 9.5


def barrier(run, x0: float = BARRIER_X0):
    """[...] soft log-barrier of a rollout's margins (design §8): sum_k phi(x_k),
    phi(x) = -log(1 - exp(-(x + x0))), over the five normalised minimum margins x_k
    (``normalised_margins``; x = 0 for every margin of a scenario with no ok instant).

    phi is smooth, decreasing and convex on x >= 0: ~ -log(x + x0) near 0, ~ exp(-x) far
    away (exp(-50) for an absent margin). It grows as a margin's minimum over time nears
    0, before the event, and is largest (sum 5 phi(0) = 11.8) at it; a scenario failing
    at a margin event keeps the minimum of its last ok instant, within one control
    period of 0, so failing and just missing cost about the same (no jump at the event).
    Events that are not margins (behind, nonfinite, control_range) are not in it."""
    xp = _xp(run.mins)
    x = xp.where((xp.asarray(run.n_ok) > 0)[..., None], xp.maximum(normalised_margins(run), 0.0), 0.0)
    return -xp.sum(xp.log(-xp.expm1(-(x + x0))), axis=-1)

