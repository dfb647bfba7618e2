"""Property tests of the study config loaders (issue 24): random edits of every shipped
sweep spec, tuning config and falsification config (a value, list or table replaced by a
boolean, a string, a number as text, inf, nan, a negative or huge integer, a 5,000-deep
array, a table or a list; a key deleted; an unknown key added) give a ValueError naming
the edited field, or a config that loads; never another exception.

Loader level only: no sampling and no rollout (the falsification loader's feasibility
sampling, a batched physics check, is stubbed out)."""
from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import falsify.config
import sweeps.spec
import tuning.config

ROOT = Path(__file__).resolve().parents[1]
KINDS = {"spec": (sweeps.spec.load_spec, sorted((ROOT / "sweeps/specs").glob("*.toml"))),
         "tune": (tuning.config.load_config, sorted((ROOT / "tuning/configs").glob("*.toml"))),
         "falsify": (falsify.config.load_config, sorted((ROOT / "falsify/configs").glob("*.toml")))}
DOCS = {k: [tomllib.loads(p.read_text()) for p in files] for k, (_, files) in KINDS.items()}
DEEP = 1.0
for _ in range(5000):
    DEEP = [DEEP]
HOSTILE = [True, False, "0.25", "fast", "", math.inf, -math.inf, math.nan, -1, -0.5, 0, 2 ** 70, 10 ** 400, 4.0,
           DEEP, [DEEP], {"x": 1}, {}, [], [1.0, "2"], [True, 1.0], [math.inf, 1.0], 1e308]
CHECK = settings(max_examples=40, deadline=None, database=None,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def nodes(d, path=()):
    """Every (path, value) below the document."""
    items = d.items() if isinstance(d, dict) else enumerate(d) if isinstance(d, list) else ()
    for k, v in items:
        yield path + (k,)
        yield from nodes(v, path + (k,))


def at(d, path):
    for p in path:
        d = d[p]
    return d


@pytest.fixture(autouse=True)
def no_feasibility(monkeypatch):
    monkeypatch.setattr(falsify.config, "feasibility", lambda prob: 1.0)


@st.composite
def edits(draw, kind):
    doc = copy.deepcopy(draw(st.sampled_from(DOCS[kind])))
    path = draw(st.sampled_from(list(nodes(doc))))
    how = draw(st.sampled_from(["replace"] * 4 + ["delete", "unknown_key"]))
    parent = at(doc, path[:-1])
    if how == "delete":
        del parent[path[-1]]
    elif how == "unknown_key" and isinstance(parent, dict):
        parent["bogus_key"] = 1.0
    else:
        parent[path[-1]] = draw(st.sampled_from(HOSTILE))
    return doc, path


@pytest.mark.parametrize("kind", sorted(KINDS))
@CHECK
@given(data=st.data())
def test_random_edits_give_a_named_value_error_or_a_valid_config(kind, data):
    doc, path = data.draw(edits(kind))
    try:
        KINDS[kind][0](doc)
    except ValueError as exc:
        msg = str(exc)
        names = [str(p) for p in path if isinstance(p, str)] + ["bogus_key"]
        assert any(n in msg for n in names), f"{path}: {msg}"
        assert "\n" not in msg, msg
