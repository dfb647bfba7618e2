"""Shared test helpers: build the JAX scenario from the reference's dict, so a variant
is applied identically to both implementations."""
import copy

import numpy as np

import ftibvs_jax as fj
from ftibvs_jax.params import scenario_from_dict
from tests.reference import ftibvs_ref as R

TABLES = ("camera", "camera_model", "robots", "leader", "obstacles", "boundary", "gains", "noise")


def variant(name, **changes):
    """Reference dict of a shipped scenario with dotted-key changes, e.g. {"gains.k1": 0.0}."""
    d = copy.deepcopy(R.load(name))
    for key, val in changes.items():
        table, leaf = key.replace("__", ".").split(".")
        d[table][leaf] = val
    return d


def to_jax(d):
    """(Scenario, SimConfig) from a reference dict."""
    tables = {t: d[t] for t in TABLES if t in d}
    if "obstacles" in tables and len(tables["obstacles"]["radii"]) == 0:
        tables["obstacles"] = {"centers": np.zeros((0, 2)), "radii": np.zeros((0,))}
    sim = {k: v for k, v in d["sim"].items() if k in fj.SimConfig.__dataclass_fields__}
    return scenario_from_dict(tables), fj.SimConfig(**sim)


def rel_err(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def sub_jaxprs(eqn):
    """The jaxprs nested in one equation's parameters (scan and cond bodies, jit, checkpoint)."""
    for v in eqn.params.values():
        for sub in (v if isinstance(v, (tuple, list)) else (v,)):
            inner = getattr(sub, "jaxpr", sub)
            if hasattr(inner, "eqns"):
                yield inner


def all_eqns(jaxpr):
    """Every equation of a jaxpr and of the jaxprs nested in it, depth first."""
    for e in jaxpr.eqns:
        yield e
        for inner in sub_jaxprs(e):
            yield from all_eqns(inner)
