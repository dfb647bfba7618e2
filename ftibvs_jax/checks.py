"""The one validator module: typed scalar checks shared by the SimConfig, the scenario files
and every study config. A bad value is a ValueError naming the key and the allowed range.

- ``real``, ``integer``, ``boolean``: a value converted to float / int / bool (the SimConfig
  and scenario fields; ranges formatted ``%g``);
- ``number``: a number returned as given, with open or closed bounds and a note (the study
  configs and the design command);
- ``seed``: an integer seed in [0, 2**32 - 1] (what jax.random.key, NumPy and pycma accept);
- ``table``, ``choice``, ``text``, ``numbers``, ``array``: a TOML table (with its allowed keys), one
  string of a list, a string, a list of finite numbers, a number or regular nested list of numbers;
- ``depth``: refuses nesting deeper than ``MAX_DEPTH`` (iteratively, before anything
  recurses into the value).

Booleans and strings are never numbers (TOML ``true`` or ``"1.5"``). Imports nothing of the
project (docs/design.md §2: the floor under the model and the toolbox).
"""
from __future__ import annotations

import math

import numpy as np

MAX_DEPTH = 12   # the deepest config value is 6 levels (a [vary] choice of [N, 2] centres in a tuning [train])
SEED_MAX = 2 ** 32 - 1


def short(v, n: int = 60) -> str:
    r = repr(v)
    return r if len(r) <= n else r[: n - 3] + "..."


def is_bool(v) -> bool:
    return isinstance(v, (bool, np.bool_))


def real(name: str, v, lo=None, hi=None, lo_open=False, unit: str = "") -> float:
    """``v`` as a finite float, or a ValueError naming ``name`` and the allowed range.

    Booleans and strings are refused (TOML ``true`` or ``"1.5"`` is not a number);
    ints and NumPy scalars are accepted and returned as float.
    """
    u = f" ({unit})" if unit else ""
    x = math.nan
    if not is_bool(v) and not isinstance(v, (str, bytes)) and getattr(v, "ndim", 0) == 0:
        try:
            x = float(v)
        except (TypeError, ValueError, OverflowError):
            pass
        if isinstance(v, (int, np.integer)) and math.isfinite(x) and int(x) != v:
            x = math.nan          # an integer beyond 2^53 would silently become another number
    if lo is not None and hi is not None:
        rng = f"in {'(' if lo_open else '['}{lo:g}, {hi:g}]"
    elif lo is not None:
        rng = f"{'>' if lo_open else '>='} {lo:g}"
    else:
        rng = "" if hi is None else f"<= {hi:g}"
    if not math.isfinite(x) or (lo is not None and (x <= lo if lo_open else x < lo)) or (
            hi is not None and x > hi):
        raise ValueError(f"{name} must be a finite number{' ' + rng if rng else ''}{u}, got {short(v)}")
    return x


def _int(x: int) -> str:
    """2**32 as "2^32", 2**32 - 1 as "2^32 - 1", others as they are."""
    k = int(x).bit_length()
    return f"2^{k - 1}" if x >= 2 ** 16 and x == 2 ** (k - 1) else f"2^{k} - 1" if x >= 2 ** 16 and x == 2 ** k - 1 \
        else str(x)


def integer(name: str, v, lo=None, hi=None, what: str = "") -> int:
    """``v`` as an int (bool, float and str refused), or a ValueError naming ``name``."""
    w = f" ({what})" if what else ""
    ok = (not is_bool(v) and hasattr(v, "__index__") and getattr(v, "ndim", 0) == 0)
    x = v.__index__() if ok else None
    if not ok or (lo is not None and x < lo) or (hi is not None and x > hi):
        if lo is not None and hi is not None:
            rng = f" in [{_int(lo)}, {_int(hi)}]"
        else:
            rng = (f" >= {lo}" if lo is not None else "") + (f" <= {_int(hi)}" if hi is not None else "")
        raise ValueError(f"{name} must be an integer{rng}{w}, got {short(v)}")
    return x


def boolean(name: str, v) -> bool:
    """``v`` as a bool: only true/false (a TOML string "false" or the number 1 is refused)."""
    if not is_bool(v):
        raise ValueError(f"{name} must be true or false (a boolean, not a string or number), got {short(v)}")
    return bool(v)


def number(where: str, v, lo=None, hi=None, integer: bool = False, strict: bool = False,
           strict_hi: bool = False, note: str = "", unit: str = ""):
    """``v`` if it is a finite number (an integer if ``integer``; booleans and strings are
    not numbers) within [lo, hi] (open where ``strict``/``strict_hi``); else ValueError
    naming ``where`` and the allowed range."""
    kind = "an integer" if integer else "a finite number"
    rng = []
    if lo is not None:
        rng.append(f"{'>' if strict else '>='} {lo}")
    if hi is not None:
        rng.append(f"{'<' if strict_hi else '<='} {hi}")
    want = f"{kind}{' ' + ' and '.join(rng) if rng else ''}{f' ({unit})' if unit else ''}{note}"
    ok = not is_bool(v) and isinstance(v, (int, np.integer) if integer else (int, float, np.integer, np.floating))
    if ok and not integer:
        try:                       # 10**400 is an int no float holds
            ok = math.isfinite(float(v))
        except OverflowError:
            ok = False
    if ok and lo is not None:
        ok = v > lo if strict else v >= lo
    if ok and hi is not None:
        ok = v < hi if strict_hi else v <= hi
    if not ok:
        raise ValueError(f"{where} must be {want}, got {short(v)}")
    return v


def seed(where: str, v) -> int:
    """An integer seed in [0, 2**32 - 1] (booleans, floats and strings refused)."""
    return integer(where, v, lo=0, hi=SEED_MAX, what="a seed: jax.random.key, NumPy and pycma take 32 bits")


def depth(where: str, v, limit: int = MAX_DEPTH):
    """``v`` if no list or table in it is nested more than ``limit`` levels deep, else a
    ValueError naming the deepest path reached. Iterative: a 5,000-deep array is refused
    before anything recurses into it (json, numpy, the TOML writer would hit RecursionError)."""
    stack = [(v, 0, ())]
    while stack:
        x, d, path = stack.pop()
        if isinstance(x, dict):
            items = x.items()
        elif isinstance(x, (list, tuple)):
            items = enumerate(x)
        else:
            continue
        if d >= limit:
            name = (where + "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in path)).lstrip(".")
            raise ValueError(f"{name}: lists or tables nested more than {limit} levels deep; no config "
                             f"field takes that (a number, a list of numbers or a table)")
        stack.extend((y, d + 1, path + (k,)) for k, y in items)
    return v


def _kind(v) -> str:
    if isinstance(v, list):
        return f"a list {short(v)}"
    if isinstance(v, dict):
        return f"a table {short(v)}"
    return f"{short(v)} ({type(v).__name__})"


def table(where: str, v, allowed=None) -> dict:
    """``v`` if it is a table (dict) whose keys are all in ``allowed`` (None: any), else a
    ValueError naming ``[where]`` (``sim = 5``, ``train.sim = "fast"``, a list of tables)."""
    if not isinstance(v, dict):
        raise ValueError(f"[{where}] must be a table ({{key = value, ...}} or a [{where}] section), "
                         f"got {_kind(v)}")
    if allowed is not None:
        bad = sorted(map(str, set(v) - set(allowed)))
        if bad:
            raise ValueError(f"unknown key(s) {bad} in [{where}]; allowed: {sorted(allowed)}")
    return v


def choice(where: str, v, allowed) -> str:
    """``v`` if it is one of the strings ``allowed``; else a ValueError listing them."""
    if not isinstance(v, str) or v not in allowed:
        a = list(allowed)
        one = f"{a[0]!r} or {a[1]!r}" if len(a) == 2 else f"one of {a}"
        raise ValueError(f"{where} must be {one}, got {_kind(v)}")
    return v


def text(where: str, v) -> str:
    """``v`` if it is a string."""
    if not isinstance(v, str):
        raise ValueError(f"{where} must be a string, got {_kind(v)}")
    return v


def numbers(where: str, v, n: int | None = None, lo=None, hi=None, strict: bool = False,
            unit: str = "", min_len: int = 1) -> list:
    """``v`` as a list of finite floats (each in [lo, hi], (lo, hi] where ``strict``), of
    length ``n`` if given; a scalar, a string element or a boolean is a ValueError."""
    u = f" ({unit})" if unit else ""
    want = f"a list of {n if n is not None else f'>= {min_len}'} finite numbers{u}"
    if not isinstance(v, (list, tuple)) or (n is not None and len(v) != n) or len(v) < min_len:
        raise ValueError(f"{where} must be {want}, got {_kind(v)}")
    return [float(number(f"{where}[{i}]", x, lo=lo, hi=hi, strict=strict, unit=unit)) for i, x in enumerate(v)]


def array(where: str, v, dtype=np.float64, unit: str = "") -> np.ndarray:
    """A number, a regular nested list of numbers or a numeric array, as an array of
    ``dtype``; booleans, strings, tables, ragged lists and deep nesting are a ValueError
    naming ``where`` (np.asarray alone reads ``true`` as 1.0 and ``"1.5"`` as 1.5)."""
    u = f" ({unit})" if unit else ""
    if isinstance(v, np.ndarray) or hasattr(v, "__jax_array__") or type(v).__module__.startswith("jax"):
        kind = np.dtype(getattr(v, "dtype", np.float64)).kind
        if kind not in "iuf":
            raise ValueError(f"{where} must be numeric{u}, got an array of dtype {v.dtype}")
        return np.asarray(v, dtype=dtype)
    depth(where, v)
    stack = [v]
    while stack:
        x = stack.pop()
        if isinstance(x, (list, tuple)):
            stack.extend(x)
        elif is_bool(x) or not isinstance(x, (int, float, np.integer, np.floating)):
            raise ValueError(f"{where} must be numeric{u} (a number or a list of numbers, not a boolean, "
                             f"string or table), got {short(v)}")
    try:
        return np.asarray(v, dtype=dtype)
    except OverflowError:
        raise ValueError(f"{where}: a number is too large for {np.dtype(dtype).name}, got {short(v)}") from None
    except (TypeError, ValueError):
        raise ValueError(f"{where} must be a regular (non-ragged) list of numbers{u}, got {short(v)}") from None

