"""Parameterisation of the tunable gains: a flat unconstrained vector theta <-> Gains.

Positivity by a log (gain = exp(z)) or softplus (gain = log(1 + exp(z))) map; optional
box bounds [low, high] on a gain are enforced by projecting z onto the image of the
box after every optimiser update (projected gradient; the same box is given to
CMA-ES), so the map stays smooth and the bounds are exact.

Names (paper symbols, eqs. (18)-(21), (36)-(38)): K1, K2 (both diagonal entries, 2
components each) or one entry "K1[0]" (m channel) / "K1[1]" (n channel), gamma1,
sigma1, gamma2, sigma2, kappa_m, kappa_n, kappa_p, k1, k2.
"""
from __future__ import annotations

import dataclasses
import math
import re

import jax.numpy as jnp
import numpy as np

import ftibvs_jax as fj

GAIN_SIZES = {"K1": 2, "K2": 2, "gamma1": 1, "sigma1": 1, "gamma2": 1, "sigma2": 1,
              "kappa_m": 1, "kappa_n": 1, "kappa_p": 1, "k1": 1, "k2": 1}
TRANSFORMS = ("log", "softplus")
_NAME_RE = re.compile(r"^([A-Za-z0-9_]+)(?:\[([01])\])?$")


def _softplus_inv(x):
    # log(expm1(x)) written so large x does not overflow
    return x + math.log(-math.expm1(-x))


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """Which gains are tuned and how (static, hashable).

    entries: tuple of (gain, index or None) per component of theta (index picks a
      diagonal entry of K1/K2); names: the component names ("K1[0]", "gamma1", ...);
    transform: "log" or "softplus"; low, high: per-component box bounds in gain units
      (0 / inf = none).
    """
    entries: tuple
    names: tuple
    transform: str = "log"
    low: tuple = ()
    high: tuple = ()

    @property
    def size(self) -> int:
        return len(self.entries)

    # -- maps between gain values and z ---------------------------------------------
    def z_of(self, value):
        v = np.asarray(value, np.float64)
        if self.transform == "log":
            return np.log(v)
        return np.vectorize(_softplus_inv)(v)

    def value_of(self, z):
        """Gain values of the unconstrained z (jnp, differentiable)."""
        if self.transform == "log":
            return jnp.exp(z)
        return jnp.logaddexp(z, 0.0)

    def z_bounds(self):
        """(zlo, zhi) float64 [P]: the box in z (-inf/inf where unbounded)."""
        lo = np.array([self.z_of(l) if l > 0 else -np.inf for l in self.low], np.float64)
        hi = np.array([self.z_of(h) if np.isfinite(h) else np.inf for h in self.high], np.float64)
        return lo, hi

    def project(self, z):
        lo, hi = self.z_bounds()
        return jnp.clip(z, lo, hi)

    def theta0(self, gains: fj.Gains) -> np.ndarray:
        """z of the current values of the tuned gains in ``gains`` (unbatched)."""
        return np.array([self.z_of(self._get(gains, g, i)) for g, i in self.entries], np.float64)

    @staticmethod
    def _get(gains, g, i):
        v = np.asarray(getattr(gains, g), np.float64)
        return float(v if i is None else v[i])

    def gains_of(self, z, base: fj.Gains) -> fj.Gains:
        """Gains with the tuned components set from z (jnp [P]); the rest from ``base``."""
        val = self.value_of(z)
        d = {}
        for k, (g, i) in enumerate(self.entries):
            cur = d.get(g, jnp.asarray(getattr(base, g), val.dtype))
            d[g] = val[k] if i is None else cur.at[i].set(val[k])
        return base.replace(**d)

    def values(self, z) -> dict:
        """{component name: gain value} of z (NumPy floats)."""
        v = np.asarray(self.value_of(jnp.asarray(z)))
        return {n: float(x) for n, x in zip(self.names, v)}


def make_spec(tune, base: fj.Gains, transform: str = "log", bounds: dict | None = None) -> ParamSpec:
    """Build and check a ParamSpec.

    Args:
      tune: list of names (see the module docstring); "K1" tunes both entries.
      base: the initial Gains (unbatched): every tuned value must be > 0 and inside its box.
      transform: "log" | "softplus".
      bounds: {name: [low, high]} in gain units (a whole "K1" bound applies to both entries).
    Raises ValueError naming the problem (unknown or repeated name, bad transform, a box
    that is empty, not positive or excludes the initial value).
    """
    if transform not in TRANSFORMS:
        raise ValueError(f"params.transform must be one of {TRANSFORMS}, got {transform!r}")
    if isinstance(tune, str) or not tune:
        raise ValueError(f"params.tune must be a non-empty list of gain names from {sorted(GAIN_SIZES)}, got {tune!r}")
    bounds = dict(bounds or {})
    entries, names = [], []
    for name in tune:
        mt = _NAME_RE.match(str(name))
        if not mt or mt.group(1) not in GAIN_SIZES or (mt.group(2) is not None and GAIN_SIZES[mt.group(1)] == 1):
            raise ValueError(f"unknown tunable parameter {name!r}; allowed: {sorted(GAIN_SIZES)} "
                             f"(K1[0], K1[1], K2[0], K2[1] for one diagonal entry)")
        g = mt.group(1)
        idx = [None] if GAIN_SIZES[g] == 1 else ([int(mt.group(2))] if mt.group(2) is not None else [0, 1])
        for i in idx:
            nm = g if i is None else f"{g}[{i}]"
            if nm in names:
                raise ValueError(f"tunable parameter {nm!r} is listed twice in params.tune")
            entries.append((g, i))
            names.append(nm)
    for b in bounds:
        mt = _NAME_RE.match(str(b))
        covered = [n for n in names if n == b or (mt and mt.group(2) is None and n.startswith(b + "["))]
        if not covered:
            raise ValueError(f"params.bounds has {b!r}, which is not a tuned parameter (tuned: {names})")
    low, high = [], []
    for nm, (g, i) in zip(names, entries):
        lohi = bounds.get(nm, bounds.get(g, None))
        lo, hi = (0.0, math.inf) if lohi is None else lohi
        try:
            lo, hi = float(lo), float(hi)
        except (TypeError, ValueError):
            raise ValueError(f"params.bounds.{nm} must be [low, high] numbers, got {lohi!r}") from None
        v0 = ParamSpec._get(base, g, i)
        if not v0 > 0:
            raise ValueError(f"initial value of {nm} is {v0}, must be > 0 for the {transform} parameterisation")
        if not (0 <= lo < hi):
            raise ValueError(f"params.bounds.{nm} = [{lo}, {hi}] must satisfy 0 <= low < high")
        if not (lo <= v0 <= hi):
            raise ValueError(f"params.bounds.{nm} = [{lo}, {hi}] excludes the initial value {nm} = {v0}")
        low.append(lo)
        high.append(hi)
    return ParamSpec(tuple(entries), tuple(names), transform, tuple(low), tuple(high))


def gains_toml(gains: fj.Gains) -> str:
    """The [gains] table of a scenario TOML for these (unbatched) gains."""
    lines = ["[gains]"]
    for k in GAIN_SIZES:
        v = np.asarray(getattr(gains, k), np.float64)
        lines.append(f"{k} = {v.tolist()!r}" if v.ndim else f"{k} = {float(v)!r}")
    return "\n".join(lines) + "\n"
