"""Random streams of the sweeps: keys and per-scenario random numbers.

Randomness (STYLE 6): ``key`` is an int seed, a new-style ``jax.random.key`` or raw key
data (uint32[2]). Each path gets its own key ``fold_in(key, crc32(path))``
(``path_key``), so adding or removing one path leaves the draws of the others unchanged,
and each scenario i its own key ``fold_in(path key, i)`` (sampler version 2,
``SAMPLER_VERSION``): the values of scenario i depend on the seed and i only, never on n
or on which other scenarios are drawn with it, so a sweep is sampled chunk by chunk in
bounded memory, a larger n keeps the first n scenarios, and drawing scenarios [a, b) alone
equals drawing [0, n) and slicing. Uniform bits come from ``jax.random.bits`` and are
turned into float64 in NumPy, so the sampled values are the same with and without
``jax_enable_x64``. (``sweeps.sampling`` re-exports these names.)
"""
from __future__ import annotations

import functools
import zlib

import jax
import jax.numpy as jnp
import numpy as np


def as_key(key) -> jax.Array:
    """An int seed, a typed key or raw key data (uint32[2]) -> a typed jax.random key."""
    if isinstance(key, (int, np.integer)):
        return jax.random.key(int(key))
    key = jax.numpy.asarray(key) if not isinstance(key, jax.Array) else key
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        return key
    return jax.random.wrap_key_data(jax.numpy.asarray(key, jax.numpy.uint32))


def path_key(key, name: str) -> jax.Array:
    """The key of one path (or named stream): fold_in(key, crc32(name))."""
    return jax.random.fold_in(as_key(key), zlib.crc32(name.encode()) & 0x7FFFFFFF)


SAMPLER_VERSION = 2      # 2: one key per scenario (fold_in(path key, i)); part of the sweep hash
MAX_ROWS = 2 ** 32       # scenario indices are folded in as uint32


@functools.lru_cache(maxsize=None)
def _row_bits_fn(k: int):
    def one(kd, i):
        return jax.random.bits(jax.random.fold_in(jax.random.wrap_key_data(kd), i), (k,), jnp.uint32)
    return jax.jit(jax.vmap(one, in_axes=(None, 0)))


def row_bits(key, rows, k: int) -> np.ndarray:
    """uint32 [R, k]: k random words of each scenario index in ``rows`` [R], from the
    scenario's own key fold_in(key, i)."""
    rows = np.asarray(rows, np.int64).reshape(-1)
    if rows.size == 0:
        return np.zeros((0, k), np.uint32)
    kd = jax.random.key_data(as_key(key))
    # pad to a power of two (>= 64): one compile per bucket, not per batch size
    R = rows.size
    P = max(64, 1 << (R - 1).bit_length())
    padded = np.zeros(P, np.uint32)
    padded[:R] = rows
    return np.asarray(_row_bits_fn(int(k))(kd, jnp.asarray(padded)))[:R]


def _bits_to_unit(bits: np.ndarray, S: int) -> np.ndarray:
    b = bits.astype(np.uint64)
    hi, lo = b[:, :S] >> np.uint64(5), b[:, S:2 * S] >> np.uint64(6)  # 27 + 26 bits
    return (hi.astype(np.float64) * 67108864.0 + lo.astype(np.float64)) / 9007199254740992.0


def uniform01(key, rows, shape=()) -> np.ndarray:
    """float64 U[0, 1) [R, *shape] with 53 random bits per value (independent of
    jax_enable_x64) for the scenario indices ``rows`` [R] (or range(rows) for an int)."""
    rows = np.arange(rows) if np.ndim(rows) == 0 else np.asarray(rows)
    S = int(np.prod(shape, dtype=np.int64))
    return _bits_to_unit(row_bits(key, rows, 2 * S), S).reshape((rows.size,) + tuple(shape))


def normal01(key, rows, shape=()) -> np.ndarray:
    """float64 standard normals [R, *shape] (Box-Muller on two ``uniform01`` streams)."""
    rows = np.arange(rows) if np.ndim(rows) == 0 else np.asarray(rows)
    S = int(np.prod(shape, dtype=np.int64))
    bits = row_bits(key, rows, 4 * S)
    u1 = 1.0 - _bits_to_unit(bits[:, :2 * S], S)  # (0, 1]
    u2 = _bits_to_unit(bits[:, 2 * S:], S)
    return (np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)).reshape((rows.size,) + tuple(shape))
