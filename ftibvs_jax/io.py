"""Output files of one run: trajectory.npz, summary.json, scenario.toml (written atomically),
and any run or study as a pandas DataFrame (``to_frame``).

``summary`` names every number from ``ftibvs_jax.metrics`` (the vocabulary every table of
the project uses): ``min_margins`` keyed by ``metrics.MARGIN_NAMES``, ``integrals`` by
``metrics.INT_KEYS``. ``write_run`` adds the seed and the provenance record
(``study.provenance``: versions, backend, git commit, the full configuration).

``to_frame(source)`` reads a ``Result``, a record, a run folder, a ``ftibvs reproduce``
folder, a sweep folder (``results.npz``), a tuning or a falsification folder into a
DataFrame whose columns are named as in ``metrics.METRICS``. pandas is an optional
dependency (``pip install ftibvs-jax[tables]``); nothing else here needs it.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from . import metrics
from .params import scenario_to_dict
from .scenarios import dump
from .sim import STATUS_NAMES, Running
from .study.files import atomic_json, atomic_savez
from .study.provenance import provenance

TRAJECTORY_KEYS = ("t", "leader", "follower", "pixel", "error", "beta", "control", "h_hat",
                   "vartheta_hat", "f", "sel", "status")


def save_npz(path, arrays: dict) -> None:
    """``np.savez`` of ``arrays`` to ``path`` atomically."""
    atomic_savez(path, **arrays)


def save_json(path, obj) -> None:
    """JSON of ``obj`` (arrays as lists) to ``path`` atomically."""
    atomic_json(path, obj)


def json_number(x):
    """A float for JSON: None for inf / nan (JSON has neither)."""
    v = float(np.asarray(x))
    return v if math.isfinite(v) else None


def summary(res, cfg, meta=None, wall_time=None) -> dict:
    """A JSON-able summary of one Result: status, first event, metrics by name (units in
    ``metrics.UNITS``), the final instant (``sim.final_instant``: the state at t = duration,
    which the trajectory's rows t_k < duration do not hold)."""
    st = int(np.asarray(res.status))
    m = res.metrics
    v = metrics.named(m, cfg.control_period)    # JAX arrays: computed in the run's dtype
    n = json_number
    out = {
        "scenario": (meta or {}).get("name"),
        "status": STATUS_NAMES[st],
        "event": None if st == 0 else {"cause": STATUS_NAMES[st], "time": n(res.event_time)},
        "min_margins": {k: n(v[f"min_{k}"]) for k in metrics.MARGIN_NAMES},
        "integrals": {k: n(v[k]) for k in metrics.INT_KEYS},
        "final_error": [n(v["final_error_m"]), n(v["final_error_n"])],
        "rms_error": [n(v["rms_error_m"]), n(v["rms_error_n"])],
        "peak_v": n(v["peak_v"]), "peak_omega": n(v["peak_omega"]),
        "settling_time": [n(v["settle_m"]), n(v["settle_n"])],
        "settled": [_settled(v["settle_m"]), _settled(v["settle_n"])],
        "ok_instants": int(np.asarray(m.n_ok)),
        "config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
    }
    fin = getattr(res, "final_instant", None)
    if fin is not None:   # the state at t = duration (or at the event): the record stops before it
        out["final_instant"] = {k: (int(v) if k == "status" else n(v) if np.ndim(v) == 0 else [n(x) for x in v])
                                for k, v in fin.items()}
    if wall_time is not None:
        out["wall_time_s"] = round(wall_time, 3)
    return out


def _settled(x):
    """True: settled (a finite settling time); False: never settled (inf); None: no ok instant."""
    v = float(np.asarray(x))
    return None if math.isnan(v) else bool(math.isfinite(v))


def write_run(out_dir, res, sc, cfg, meta=None, wall_time=None, seed=None, extra=None) -> dict:
    """trajectory.npz + summary.json + scenario.toml in ``out_dir``; returns the summary.

    seed: the noise seed of the run (None: the default key); extra: more JSON-able fields
    for the summary (e.g. the gain file applied). The summary gets ``seed`` and
    ``provenance`` (``study.provenance`` with the full configuration: the SimConfig, every
    scenario table and the metadata).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if res.record is not None:
        save_npz(out / "trajectory.npz", {k: res.record[k] for k in TRAJECTORY_KEYS})
    s = summary(res, cfg, meta, wall_time)
    s["seed"] = seed
    s.update(extra or {})
    full = {"meta": dict(meta or {}), "sim": s["config"], **scenario_to_dict(sc)}
    s["provenance"] = provenance(config=full, seeds={"noise": seed})
    save_json(out / "summary.json", s)
    dump(out / "scenario.toml", sc, cfg.replace(progress=False), {k: v for k, v in (meta or {}).items()})
    return s


# --------------------------------------------------------------------------------------
# tables (pandas, optional)
# --------------------------------------------------------------------------------------
# column names of the [T, k] record arrays in a trajectory frame
RECORD_COLUMNS = {
    "leader": ("leader_x", "leader_y", "leader_theta"), "follower": ("follower_x", "follower_y", "follower_theta"),
    "pixel": ("m", "n"), "error": ("e_m", "e_n"), "beta": ("beta_mL", "beta_mH", "beta_nL", "beta_nH"),
    "control": ("v_f", "omega_f"), "f": ("f1", "f2"), "sel": ("sel_left", "sel_right"),
}


def pandas():
    """The pandas module, or an ImportError saying how to install it."""
    try:
        import pandas as pd
    except ImportError:
        raise ImportError("tables need pandas, an optional dependency of ftibvs-jax: "
                          "pip install 'ftibvs-jax[tables]' (or pip install pandas)") from None
    return pd


def metrics_table(res) -> dict:
    """{column: [B] array} of a Result (single: B = 1): ``status``, ``status_name``,
    ``event_time`` and every metric of ``metrics.METRICS``."""
    if res.config is None:
        raise ValueError("this Result has no config (not made by simulate / simulate_batch)")
    st = np.atleast_1d(np.asarray(res.status)).astype(np.int64)
    named = {k: np.atleast_1d(np.asarray(v, np.float64)) for k, v in res.named().items()}
    return {"status": st, "status_name": np.asarray([STATUS_NAMES[int(x)] for x in st], dtype=object),
            "event_time": np.atleast_1d(np.asarray(res.event_time, np.float64)), **named}


def record_table(record: dict) -> dict:
    """{column: [T] array} of a record / trajectory.npz of ONE scenario: ``t``, then the
    [T, k] arrays split into named columns (``RECORD_COLUMNS``)."""
    out = {}
    for k, v in record.items():
        v = np.asarray(v)
        if v.ndim == 1:
            out[k] = v
        elif v.ndim == 2 and k in RECORD_COLUMNS and v.shape[1] == len(RECORD_COLUMNS[k]):
            out.update({c: v[:, j] for j, c in enumerate(RECORD_COLUMNS[k])})
        elif v.ndim == 2:
            out.update({f"{k}_{j}": v[:, j] for j in range(v.shape[1])})
        else:
            raise ValueError(f"record[{k!r}] has shape {v.shape}: a trajectory table takes one scenario "
                             f"(pick one of a batch with record[k][i])")
    return out


def summary_row(s: dict) -> dict:
    """One flat row of a ``summary.json`` dict, named as ``metrics.METRICS`` (null margins,
    i.e. absent ones, become inf; a null settling time is inf when ``settled`` is false)."""
    inf = math.inf
    f = lambda x, absent=math.nan: absent if x is None else float(x)
    row = {"scenario": s.get("scenario"), "status": s["status"],
           "event_time": math.nan if s.get("event") is None else f(s["event"]["time"])}
    row.update({f"min_{k}": f(v, inf) for k, v in s["min_margins"].items()})
    row.update({k: f(v) for k, v in s["integrals"].items()})
    settled = s.get("settled", [None, None])
    for j, ch in enumerate("mn"):
        row[f"rms_error_{ch}"] = f(s["rms_error"][j])
        row[f"final_error_{ch}"] = f(s["final_error"][j])
        row[f"settle_{ch}"] = f(s["settling_time"][j], inf if settled[j] is False else math.nan)
    row.update(peak_v=f(s["peak_v"]), peak_omega=f(s["peak_omega"]), ok_instants=s.get("ok_instants"),
               seed=s.get("seed"), wall_time_s=s.get("wall_time_s"))
    return row


def _read_json(p: Path):
    import json
    return json.loads(p.read_text(encoding="utf-8"))


def _folder_table(p: Path, what: str):
    """{column: list/array} of a results folder, by what it holds."""
    if what == "trajectory":
        if not (p / "trajectory.npz").exists():
            raise ValueError(f"{p}: no trajectory.npz (written by ftibvs simulate / reproduce)")
        with np.load(p / "trajectory.npz") as z:
            return record_table({k: z[k] for k in z.files})
    if (p / "results.npz").exists():                          # a sweep
        with np.load(p / "results.npz") as z:
            return {k: z[k] for k in z.files}
    if (p / "summary.json").exists() and "status" in (s := _read_json(p / "summary.json")):
        return {k: [v] for k, v in summary_row(s).items()}      # one run (simulate)
    if (p / "results.json").exists():                         # a tuning run: set x gain set
        rows = []
        for set_name, by in _read_json(p / "results.json")["tables"].items():
            for label, r in by.items():
                rows.append({"set": set_name, "gains": label,
                             **{k: v for k, v in r.items() if k != "failures"},
                             "failures": ", ".join(f"{k} {v}" for k, v in r.get("failures", {}).items())})
        return rows
    if (p / "compare.json").exists():                         # ftibvs compare
        return _read_json(p / "compare.json")
    if (p / "failures.csv").exists():                         # a falsification run
        return pandas().read_csv(p / "failures.csv")
    subs = sorted(q for q in p.iterdir() if q.is_dir() and ((q / "summary.json").exists() or (q / "results.npz").exists()))
    if subs:                                                  # reproduce / compare_controllers: one block per run
        pd = pandas()
        parts = []
        for q in subs:
            d = pd.DataFrame(_folder_table(q, what))
            d.insert(0, "run", q.name)
            parts.append(d)
        return pd.concat(parts, ignore_index=True)
    raise ValueError(f"{p}: not a results folder (no summary.json, results.npz, results.json, compare.json or "
                     f"failures.csv, nor sub-folders holding them)")


# older column names of some tables (``ftibvs compare`` folders) -> the metrics.METRICS names
LEGACY_NAMES = {"rms_m": "rms_error_m", "rms_n": "rms_error_n", "final_m": "final_error_m",
                "final_n": "final_error_n"}


def _status_names(col) -> list | None:
    """The status names of a column of codes or names (None: not a status column)."""
    out = []
    for x in col:
        if isinstance(x, str) and x in STATUS_NAMES:
            out.append(x)
        elif isinstance(x, (int, np.integer, float, np.floating)) and not isinstance(x, (bool, np.bool_)) \
                and float(x).is_integer() and 0 <= int(x) < len(STATUS_NAMES):
            out.append(STATUS_NAMES[int(x)])
        else:
            return None
    return out


def _numeric(col) -> bool:
    """An object column of numbers and None only (None becomes NaN)."""
    seen = False
    for x in col:
        if x is None or (isinstance(x, float) and math.isnan(x)):
            continue
        if isinstance(x, (bool, np.bool_, str)) or not isinstance(x, (int, float, np.integer, np.floating)):
            return False
        seen = True
    return seen or len(col) > 0


def normalise_frame(df):
    """One vocabulary in every metrics table: the ``metrics.METRICS`` names (``LEGACY_NAMES``
    renamed), ``status`` a pandas Categorical over ``STATUS_NAMES`` (its code: ``status_code``,
    int64, equal to ``df.status.cat.codes``; no separate ``status_name``), and NaN rather
    than None (an object column of numbers and None becomes float64)."""
    pd = pandas()
    df = df.rename(columns={k: v for k, v in LEGACY_NAMES.items() if k in df.columns and v not in df.columns})
    for k in df.columns:
        if df[k].dtype == object and _numeric(df[k].tolist()):
            df[k] = pd.to_numeric(df[k].map(lambda x: np.nan if x is None else x), errors="coerce").astype(np.float64)
    if "status" in df.columns and not isinstance(df["status"].dtype, pd.CategoricalDtype):
        names = _status_names(df["status"].tolist())
        if names is not None:
            at = list(df.columns).index("status")
            df = df.drop(columns=[c for c in ("status", "status_name", "status_code") if c in df.columns])
            cat = pd.Categorical(names, categories=list(STATUS_NAMES))
            df.insert(min(at, len(df.columns)), "status", cat)
            df.insert(min(at, len(df.columns)) + 1, "status_code", np.asarray(cat.codes, np.int64))
    return df


def _is_result(x) -> bool:
    """A ``Result`` of simulate / simulate_batch (told by its fields: the public API sits
    above this module and imports it)."""
    return all(hasattr(x, k) for k in ("final", "metrics", "record", "status", "event_time", "config"))


def to_frame(source, what: str = "metrics", control_period=None):
    """A pandas DataFrame of a run or a study.

    Args:
      source: a ``Result`` (one row per scenario), a ``Running`` (give
        ``control_period``), a record dict or ``{column: array}`` table, or a path: a run
        folder of ``ftibvs simulate`` (one row from summary.json), a ``ftibvs reproduce``
        folder (one row per run, column ``run``), a sweep folder (its results table, one
        row per scenario; a controller comparison: column ``run`` = controller), a tuning
        folder (one row per scenario set and gain set), a ``ftibvs compare`` folder, a
        falsification folder (its failures), a ``trajectory.npz``, ``summary.json`` or
        ``.csv`` file.
      what: ``"metrics"`` or ``"trajectory"`` (one row per recorded instant: a single
        Result, a run folder or trajectory.npz).
      control_period: T_c (s) for a bare ``Running``.
    Columns are the names of ``metrics.METRICS`` (units in ``metrics.UNITS``), plus
    ``status`` (a pandas Categorical over ``fj.STATUS_NAMES``, the same in run, compare and
    sweep tables), ``status_code`` (its int64 code, ``status.cat.codes``), ``event_time``
    (float64, NaN without an event) and the parameter columns of a sweep
    (``normalise_frame``: one dtype per column, NaN rather than None).
    ``settle_*`` is inf for "never settled", nan for "no ok instant" (``metrics``).
    Raises ImportError (how to install pandas) without pandas; ValueError for a source it
    cannot read.
    """
    pd = pandas()
    if what not in ("metrics", "trajectory"):
        raise ValueError(f"what must be 'metrics' or 'trajectory', got {what!r}")
    if _is_result(source):
        if what == "trajectory":
            if source.record is None:
                raise ValueError("this Result has no record (record_every = 0): simulate with record_every >= 1")
            return pd.DataFrame(record_table(source.record))
        return normalise_frame(pd.DataFrame(metrics_table(source)))
    if isinstance(source, Running):
        if control_period is None:
            raise ValueError("to_frame of a Running needs control_period (T_c, s)")
        named = source.as_dict(control_period)
        return normalise_frame(pd.DataFrame({k: np.atleast_1d(np.asarray(v, np.float64)) for k, v in named.items()}))
    if isinstance(source, dict):
        if what == "trajectory" or ("t" in source and "error" in source):
            return pd.DataFrame(record_table(source))
        return normalise_frame(pd.DataFrame({k: np.asarray(v) for k, v in source.items()}))
    if not isinstance(source, (str, Path)):
        raise ValueError(f"to_frame takes a Result, a Running, a dict or a path, got {type(source).__name__}")
    p = Path(source)
    if not p.exists():
        raise ValueError(f"{p}: no such file or folder")
    if p.is_dir():
        t = _folder_table(p, what)
        t = t if isinstance(t, pd.DataFrame) else pd.DataFrame(t)
        return t if what == "trajectory" else normalise_frame(t)
    if p.suffix == ".npz":
        with np.load(p) as z:
            d = {k: z[k] for k in z.files}
        return pd.DataFrame(record_table(d)) if "error" in d else normalise_frame(pd.DataFrame(d))
    if p.suffix == ".csv":
        return normalise_frame(pd.read_csv(p))
    if p.suffix == ".json":
        s = _read_json(p)
        if isinstance(s, dict) and "status" in s and "min_margins" in s:
            return normalise_frame(pd.DataFrame([summary_row(s)]))
        return normalise_frame(pd.DataFrame(s))
    raise ValueError(f"{p}: to_frame reads folders and .npz, .csv or .json files")
