"""The one validator module: typed scalar checks shared by the SimConfig, the scenario files
and every study config. A bad value is a ValueError naming the key and the allowed range.

- ``real``, ``integer``, ``boolean``: a value converted to float / int / bool (the SimConfig
  and scenario fields; ranges formatted ``%g``);
- ``number``: a number returned as given, with open or closed bounds and a note (the study
  configs and the design command);
- ``choice``: one of a set of strings (e.g. the falsification's ``search.method``).

Booleans and strings are never numbers (TOML ``true`` or ``"1.5"``). Imports nothing of the
project (docs/design.md §2: the floor under the model and the toolbox).
"""
from __future__ import annotations

import math

import numpy as np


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
    if lo is not None and hi is not None:
        rng = f"in {'(' if lo_open else '['}{lo:g}, {hi:g}]"
    elif lo is not None:
        rng = f"{'>' if lo_open else '>='} {lo:g}"
    else:
        rng = "" if hi is None else f"<= {hi:g}"
    if not math.isfinite(x) or (lo is not None and (x <= lo if lo_open else x < lo)) or (
            hi is not None and x > hi):
        raise ValueError(f"{name} must be a finite number {rng}{u}, got {short(v)}".replace("  ", " "))
    return x


def integer(name: str, v, lo=None, hi=None, what: str = "") -> int:
    """``v`` as an int (bool, float and str refused), or a ValueError naming ``name``."""
    w = f" ({what})" if what else ""
    ok = (not is_bool(v) and hasattr(v, "__index__") and getattr(v, "ndim", 0) == 0)
    x = v.__index__() if ok else None
    if not ok or (lo is not None and x < lo) or (hi is not None and x > hi):
        rng = (f" >= {lo}" if lo is not None else "") + (f" and <= {hi}" if hi is not None else "")
        raise ValueError(f"{name} must be an integer{rng}{w}, got {short(v)}")
    return x


def boolean(name: str, v) -> bool:
    """``v`` as a bool: only true/false (a TOML string "false" or the number 1 is refused)."""
    if not is_bool(v):
        raise ValueError(f"{name} must be true or false (a boolean, not a string or number), got {short(v)}")
    return bool(v)


def number(where: str, v, lo=None, hi=None, integer: bool = False, strict: bool = False,
           strict_hi: bool = False, note: str = ""):
    """``v`` if it is a finite number (an integer if ``integer``; booleans and strings are
    not numbers) within [lo, hi] (open where ``strict``/``strict_hi``); else ValueError
    naming ``where`` and the allowed range."""
    kind = "an integer" if integer else "a finite number"
    rng = []
    if lo is not None:
        rng.append(f"{'>' if strict else '>='} {lo}")
    if hi is not None:
        rng.append(f"{'<' if strict_hi else '<='} {hi}")
    want = f"{kind}{' ' + ' and '.join(rng) if rng else ''}{note}"
    ok = (not is_bool(v) and isinstance(v, (int, float, np.integer, np.floating)) and math.isfinite(v)
          and (not integer or isinstance(v, (int, np.integer))))
    if ok and lo is not None:
        ok = v > lo if strict else v >= lo
    if ok and hi is not None:
        ok = v < hi if strict_hi else v <= hi
    if not ok:
        raise ValueError(f"{where} must be {want}, got {v!r}")
    return v


def choice(where: str, v, allowed, note: str = "") -> str:
    """``v`` if it is one of the strings ``allowed``; else ValueError naming ``where`` and them."""
    if not isinstance(v, str) or v not in allowed:
        raise ValueError(f"{where} must be one of {list(allowed)}{note}, got {short(v)}")
    return v
