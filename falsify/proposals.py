"""The proposal families of the CE importance sampler (``falsify.estimate``): densities on
the unit cube u in (0, 1)^D, their samplers and their weighted fits (pure NumPy).

Proposal: a *defensive* mixture q(u) = alpha + (1 - alpha) prod_i Beta(u_i; a_i, b_i),
alpha = ``defensive`` (default 0.1): the uniform component bounds every weight by
p0 / q <= 1 / alpha. The Beta family lives on the box itself and keeps a non-vanishing
density at a face for b_i <= 1 (a_i <= 1), where rare failure sets of a box often lie; its
CE update is the weighted Beta MLE (``ce_fit``: Newton on the digamma equations).
Measured on a corner set of probability 1e-3 (tests/test_rare.py's toy), a logit-normal
(Gaussian in logit coordinates, closed-form fit, same defensive mixture) was tried first:
its density vanishes at the faces, so the far corner of the set carried rare large weights,
and all five seeds' estimates came out low (0.80-0.92e-3, two of five 95 % intervals
missing 1e-3); the Beta proposal covered 1e-3 in all five.

``family`` (``--proposal``) picks the parametric part: "beta" (the product of Betas above),
"gauss" (``GaussProposal``: a full-covariance normal in the cube's coordinates, not
truncated: a draw outside the cube has p0 = 0, weight 0 and costs no rollout) or "mix" (the
default, ``MixProposal``: half of each, both fitted to the same elites). Measured: the Beta
product cannot align with a thin failure sheet oblique to the axes (case2_edge: 11-65
effective failures, intervals up to 10x wider), the normal misses a corner set
(case2_rare: 0.03-0.08 % against 0.25 %), the mixture does both (docs/results.md).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

U_EPS = 1e-12          # samples are kept in [U_EPS, 1 - U_EPS] (finite log u, log(1 - u))
AB_MIN, AB_MAX = 0.1, 1e4   # the range of a fitted Beta parameter (a degenerate elite set)
GAUSS_SD_MIN = 1e-3         # the floor of a fitted normal's standard deviation (cube units)
FAMILIES = ("beta", "gauss", "mix")


@dataclasses.dataclass(frozen=True)
class Proposal:
    """q(u) = alpha + (1 - alpha) prod_i Beta(u_i; a_i, b_i) on (0, 1)^D; ``a = None``: p0."""
    a: np.ndarray | None
    b: np.ndarray | None
    alpha: float

    def sample(self, n: int, dim: int, rng: np.random.Generator) -> np.ndarray:
        U = rng.random((n, dim))
        if self.a is not None:
            k = rng.random(n) >= self.alpha
            U[k] = rng.beta(self.a, self.b, size=(int(k.sum()), dim))
        return np.clip(U, U_EPS, 1.0 - U_EPS)

    def density(self, U: np.ndarray) -> np.ndarray:
        """q(U) [N]."""
        U = np.atleast_2d(U)
        if self.a is None:
            return np.ones(len(U))
        return self.alpha + (1.0 - self.alpha) * beta_density(U, self.a, self.b)

    def weights(self, U: np.ndarray) -> np.ndarray:
        """The importance weights p0(U) / q(U) (p0 = 1 on the cube)."""
        return 1.0 / self.density(U)

    def to_dict(self) -> dict:
        return {"a": None if self.a is None else self.a.tolist(),
                "b": None if self.b is None else self.b.tolist(), "alpha": self.alpha}


@dataclasses.dataclass(frozen=True)
class GaussProposal:
    """q(u) = alpha 1[u in cube] + (1 - alpha) N(u; mu, cov) on R^D (``family = "gauss"``):
    a full-covariance normal in the cube's own coordinates, NOT truncated: a draw outside
    the cube has p0 = 0, weight 0 and is not simulated (no rollout), so q needs no
    normalisation over the cube and p0 / q <= 1 / alpha still. Unlike the product of Betas
    it can align with a failure set that is a thin sheet oblique to the box's axes (the
    end of case2_edge's FOV slope, which follows the Assumption-3 edge across theta_0 and y_0)."""
    mu: np.ndarray
    cov: np.ndarray
    alpha: float

    def sample(self, n: int, dim: int, rng: np.random.Generator) -> np.ndarray:
        U = rng.random((n, dim))
        k = rng.random(n) >= self.alpha
        U[k] = rng.multivariate_normal(self.mu, self.cov, size=int(k.sum()), method="cholesky")
        return U

    def density(self, U: np.ndarray) -> np.ndarray:
        U = np.atleast_2d(U)
        return inside(U) * self.alpha + (1.0 - self.alpha) * gauss_density(U, self.mu, self.cov)

    def weights(self, U: np.ndarray) -> np.ndarray:
        """p0 / q: 1 / q inside the cube, 0 outside."""
        U = np.atleast_2d(U)
        return np.where(inside(U), 1.0 / self.density(U), 0.0)

    def to_dict(self) -> dict:
        return {"family": "gauss", "mu": self.mu.tolist(), "cov": self.cov.tolist(), "alpha": self.alpha}


@dataclasses.dataclass(frozen=True)
class MixProposal:
    """q = alpha 1[cube] + (1 - alpha) (Beta part + normal part) / 2 (``family = "mix"``):
    both parametric parts fitted to the same elites, so neither the box's geometry (a face
    set, where the Beta product fits; an oblique sheet, where the normal does) needs to be
    known beforehand; each part keeps half its efficiency (p0 / q <= 2 / ((1 - alpha) q_part))."""
    beta: Proposal
    gauss: GaussProposal
    alpha: float

    def sample(self, n: int, dim: int, rng: np.random.Generator) -> np.ndarray:
        U = rng.random((n, dim))
        c = rng.random(n)
        kb = (c >= self.alpha) & (c < self.alpha + (1 - self.alpha) / 2)
        kg = c >= self.alpha + (1 - self.alpha) / 2
        U[kb] = np.clip(rng.beta(self.beta.a, self.beta.b, size=(int(kb.sum()), dim)), U_EPS, 1 - U_EPS)
        U[kg] = rng.multivariate_normal(self.gauss.mu, self.gauss.cov, size=int(kg.sum()), method="cholesky")
        return U

    def density(self, U: np.ndarray) -> np.ndarray:
        U = np.atleast_2d(U)
        k = inside(U)
        pb = np.zeros(len(U))
        pb[k] = beta_density(np.clip(U[k], U_EPS, 1 - U_EPS), self.beta.a, self.beta.b)
        return k * self.alpha + (1 - self.alpha) / 2 * (pb + gauss_density(U, self.gauss.mu, self.gauss.cov))

    def weights(self, U: np.ndarray) -> np.ndarray:
        U = np.atleast_2d(U)
        return np.where(inside(U), 1.0 / self.density(U), 0.0)

    def to_dict(self) -> dict:
        return {"family": "mix", "beta": self.beta.to_dict(), "gauss": self.gauss.to_dict(), "alpha": self.alpha}


def inside(U: np.ndarray) -> np.ndarray:
    """[N] bool: the rows of U inside the open unit cube (p0 > 0)."""
    return np.all((U > 0.0) & (U < 1.0), axis=1)


def gauss_density(U: np.ndarray, mu, cov) -> np.ndarray:
    """N(U; mu, cov) [N] for U [N, D]."""
    L = np.linalg.cholesky(cov)
    r = np.linalg.solve(L, (U - mu).T)
    logdet = 2.0 * np.sum(np.log(np.diag(L)))
    return np.exp(-0.5 * np.sum(r * r, axis=0) - 0.5 * (len(mu) * math.log(2 * math.pi) + logdet))


def gauss_fit(U: np.ndarray, w: np.ndarray, floor: float = GAUSS_SD_MIN):
    """Weighted MLE (mu [D], cov [D, D]) of a normal to the points U [n, D], weights w [n];
    the covariance floored at ``floor``^2 I (a degenerate elite set)."""
    w = np.asarray(w, np.float64) / np.sum(w)
    mu = w @ U
    d = U - mu
    cov = (d * w[:, None]).T @ d + floor ** 2 * np.eye(U.shape[1])
    return mu, cov


def _betaln(a, b):
    return np.array([math.lgamma(x) + math.lgamma(y) - math.lgamma(x + y) for x, y in zip(a, b)])


def beta_density(U: np.ndarray, a, b) -> np.ndarray:
    """prod_i Beta(u_i; a_i, b_i) for U [N, D]."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    logd = (a - 1) * np.log(U) + (b - 1) * np.log1p(-U) - _betaln(a, b)
    return np.exp(np.sum(logd, axis=1))


def digamma(x):
    """psi(x) for x > 0 (NumPy; recurrence to x >= 10, then the asymptotic series)."""
    x = np.asarray(x, np.float64).copy()
    acc = np.zeros_like(x)
    while np.any(x < 10):
        lo = x < 10
        acc[lo] -= 1.0 / x[lo]
        x[lo] += 1.0
    r = 1.0 / (x * x)
    return acc + np.log(x) - 0.5 / x - r * (1 / 12 - r * (1 / 120 - r * (1 / 252 - r / 240)))


def trigamma(x):
    """psi'(x) for x > 0 (NumPy)."""
    x = np.asarray(x, np.float64).copy()
    acc = np.zeros_like(x)
    while np.any(x < 10):
        lo = x < 10
        acc[lo] += 1.0 / x[lo] ** 2
        x[lo] += 1.0
    r = 1.0 / (x * x)
    return acc + 1 / x + r / 2 + r / x * (1 / 6 - r * (1 / 30 - r * (1 / 42 - r / 30)))


def ce_fit(U: np.ndarray, w: np.ndarray, lo: float = AB_MIN, hi: float = AB_MAX, iters: int = 60):
    """Weighted MLE (a, b) [D] of a product of Beta laws to the points U [n, D], weights w [n]:
    Newton on psi(a) - psi(a + b) = E_w log u, psi(b) - psi(a + b) = E_w log(1 - u), from the
    moment estimate; a, b kept in [lo, hi]."""
    w = np.asarray(w, np.float64) / np.sum(w)
    L1, L2 = w @ np.log(U), w @ np.log1p(-U)
    mu = w @ U
    var = np.maximum(w @ (U - mu) ** 2, 1e-12)
    c = np.maximum(mu * (1 - mu) / var - 1, 1e-3)
    a, b = np.clip(mu * c, lo, hi), np.clip((1 - mu) * c, lo, hi)
    for _ in range(iters):
        g1 = digamma(a) - digamma(a + b) - L1
        g2 = digamma(b) - digamma(a + b) - L2
        t, ta, tb = trigamma(a + b), trigamma(a), trigamma(b)
        det = (ta - t) * (tb - t) - t * t
        da = ((tb - t) * g1 + t * g2) / det
        db = (t * g1 + (ta - t) * g2) / det
        step = 1.0
        while True:                              # keep a, b positive
            an, bn = a - step * da, b - step * db
            if np.all(an > 0) and np.all(bn > 0):
                break
            step *= 0.5
        a, b = np.clip(an, lo, hi), np.clip(bn, lo, hi)
        if np.max(np.abs(step * da) / a + np.abs(step * db) / b) < 1e-10:
            break
    return a, b


def refit(family, U, w, q, smoothing, defensive):
    """The next proposal of ``family`` fitted to the elites U (weights w), smoothed toward q."""
    if family == "mix":
        qb, qg = (q.beta, q.gauss) if isinstance(q, MixProposal) else (None, None)
        return MixProposal(refit("beta", U, w, qb, smoothing, defensive),
                           refit("gauss", U, w, qg, smoothing, defensive), defensive)
    if family == "gauss":
        mu, cov = gauss_fit(U, w)
        if isinstance(q, GaussProposal) and smoothing < 1.0:
            mu = smoothing * mu + (1 - smoothing) * q.mu
            cov = smoothing * cov + (1 - smoothing) * q.cov
        return GaussProposal(mu, cov, defensive)
    a, b = ce_fit(np.clip(U, U_EPS, 1 - U_EPS), w)
    if isinstance(q, Proposal) and q.a is not None and smoothing < 1.0:
        a = smoothing * a + (1 - smoothing) * q.a
        b = smoothing * b + (1 - smoothing) * q.b
    return Proposal(a, b, defensive)
