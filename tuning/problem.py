"""The tuning problem a config defines: ``build_problem(config)`` samples the training and
held-out scenario batches (the sweeps' spec language, ``sweeps.load_spec``) and fixes the
objective's normalisers."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

import ftibvs_jax as fj

from .config import TuneConfig, load_config
from .objective import Objective, compute_scales, loss_fn, make_weights
from .params import make_spec

@dataclasses.dataclass
class ScenarioSet:
    """A batch of scenarios for the objective: batched Scenario [B], noise keys [B, 2],
    the SimConfig (record_every = 0), the sampled parameter table and the sampler report."""
    batch: fj.Scenario
    keys: np.ndarray
    cfg: fj.SimConfig
    table: dict
    report: dict
    controller: object

    @property
    def n(self) -> int:
        return int(np.shape(self.batch.robots.h)[0])


def _assumption1(batch, cfg, mode: str, names) -> tuple[np.ndarray, dict]:
    """Assumption 1 of a set along each leader path (``ftibvs_jax.assumption1``): the rows
    to keep and the report entry; "refuse" raises naming the first scenario that breaks it."""
    from ftibvs_jax import assumption1 as a1
    a1.check_mode(mode)
    chk = a1.check_scenario(batch, cfg.duration)
    if mode == "refuse":
        a1.refuse(chk, names=names, hint='set assumption1 = "drop" or "flag" in the set\'s table to keep going')
    keep = chk.ok if mode == "drop" else np.ones(chk.ok.shape, bool)
    why = chk.reason.astype(str)
    rep = {"mode": mode, "broken": int((~chk.ok).sum()),
           "by_reason": {r: int(np.sum(why == r)) for r in a1.REASONS if np.any(why == r)},
           "dropped": int((~keep).sum()), "flagged": np.flatnonzero(~chk.ok).tolist() if mode == "flag" else []}
    if not keep.any():
        raise ValueError(f"every one of the {keep.size} scenarios of the set breaks Assumption 1 "
                         f"({chk.message(0, str(names[0]))}); nothing left to tune on")
    return keep, rep


def build_set(t: dict, default_seed: int = 0) -> ScenarioSet:
    """Scenario set from a [train]/[heldout] table: a sweep spec (sweeps.spec) or a fixed list.

    ``assumption1`` (in the table): what to do with scenarios whose leader path breaks
    Assumption 1: a fixed list refuses them by default, a sampled set drops them (the
    report's ``assumption1`` counts them); "flag" keeps them."""
    sim = dict(t.get("sim", {}))
    sim.setdefault("checkpoint", True)
    sim["record_every"] = 0
    if "scenarios" in t:
        scs, cfgs = [], []
        for s in t["scenarios"]:
            sc, c, _ = fj.load(s)
            fj.validate_scenario(sc, c)
            scs.append(sc)
            cfgs.append(c)
        try:
            cfg = cfgs[0].replace(**sim)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"[sim]: {exc}") from None
        batch = fj.stack(scs)
        keep, rep = _assumption1(batch, cfg, t.get("assumption1", "refuse"), [str(s) for s in t["scenarios"]])
        batch = jax.tree_util.tree_map(lambda x: np.asarray(x)[keep], batch)
        n = int(keep.sum())
        return ScenarioSet(batch, np.zeros((n, 2), np.uint32), cfg, {"scenario": np.flatnonzero(keep)},
                           {"n": n, "fixed": [s for s, k in zip(t["scenarios"], keep) if k], "assumption1": rep},
                           fj.FTIBVSC())
    from sweeps.build import build_sweep      # the sweeps' spec language, shared (docs/design.md §2)
    from sweeps.spec import load_spec
    d = dict(t)
    d.setdefault("name", "tune")
    d["sim"] = {k: v for k, v in sim.items() if k != "record_every"}
    d.setdefault("seed", default_seed)
    spec = load_spec(d)
    sw = build_sweep(spec)
    if len(sw.configs) != 1:
        raise ValueError(f"a tuning scenario set must have one static SimConfig (no [control] "
                         f"variation); this one has {len(sw.configs)}")
    cfg = sw.configs[0].replace(checkpoint=sim["checkpoint"])
    keep, rep = _assumption1(sw.scenarios, cfg, spec.assumption1 or "drop",
                             [f"scenario {i} of the set" for i in range(len(sw.keys))])
    batch = jax.tree_util.tree_map(lambda x: np.asarray(x)[keep], sw.scenarios)
    params = {k: np.asarray(v)[keep] for k, v in sw.params.items()}
    return ScenarioSet(batch, np.asarray(sw.keys)[keep], cfg, params, {**sw.report, "assumption1": rep},
                       sw.controller)


@dataclasses.dataclass(frozen=True)
class Problem:
    """Everything a tuning run optimises: objective, initial z, base gains, the training
    and held-out sets, the fixed normalisers and the controller (explicit: passed to the
    objective as an argument, never part of a cache key)."""
    config: TuneConfig
    obj: Objective
    theta0: np.ndarray
    base_gains: fj.Gains
    train: ScenarioSet
    heldout: ScenarioSet | None
    scales: np.ndarray
    controller: object

    def args(self, which: str = "train"):
        """(base gains, batch, scales, keys, controller): the arguments of the objective's
        loss after theta, on the training or held-out set."""
        s = self.train if which == "train" else self.heldout
        dtype = jnp.dtype(self.obj.cfg.dtype)
        return (jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), self.base_gains),
                jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), s.batch),
                jnp.asarray(self.scales, dtype), jnp.asarray(s.keys), self.controller)

    def loss(self, theta, which="train"):
        """(loss, info) of z = theta on the training or held-out set (jitted)."""
        return loss_fn(self.obj)(jnp.asarray(theta, jnp.dtype(self.obj.cfg.dtype)), *self.args(which))


def build_problem(config) -> Problem:
    """Sample the scenario sets and set the normalisers of the objective."""
    config = load_config(config)
    t = config.section("train")
    train_set = build_set(t, 0)
    held = None
    if "heldout" in config.raw or "scenarios" not in t:
        h = config.section("heldout")
        if "scenarios" not in h:
            base = {k: v for k, v in t.items() if k not in ("n", "seed", "scenarios")}
            base.update(h)
            base.setdefault("seed", int(t.get("seed", 0)) + 1000)
            h = base
        held = build_set(h, 1000)
        if held.cfg != train_set.cfg:
            raise ValueError("[heldout] must use the same [sim] settings as [train]")
    base_gains = jax.tree_util.tree_map(lambda x: np.asarray(x)[0], train_set.batch.gains)
    pr = config.raw["params"]
    spec = make_spec(pr["tune"], base_gains, pr.get("transform", "log"), pr.get("bounds"))
    ob = dict(config.raw["objective"])
    normalise = ob.pop("normalise", True)
    obj = Objective(train_set.cfg, spec, make_weights(ob, normalise))
    theta0 = spec.theta0(base_gains)
    dtype = jnp.dtype(obj.cfg.dtype)
    cast = lambda t: jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), t)
    scales = compute_scales(obj, theta0, cast(base_gains), cast(train_set.batch), jnp.asarray(train_set.keys),
                            train_set.controller)
    return Problem(config, obj, theta0, base_gains, train_set, held, scales, train_set.controller)
