"""Public entry points: validated, jitted once, single scenario or a batch."""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .config import SimConfig
from .params import Scenario
from .sim import DEFAULT_CONTROLLER, STATUS_NAMES, Running, SimState, rollout
from .validation import validate_batch, validate_scenario


@dataclasses.dataclass
class Result:
    """Output of ``simulate``/``simulate_batch`` (NumPy arrays; a batch adds a leading axis).

    final: the SimState after the last instant; metrics: the Running metrics;
    record: dict of [.., R, ...] arrays (see ``rollout``) or None; status: int code(s);
    event_time: time (s) of the first event, nan if none.
    """
    final: SimState
    metrics: Running
    record: dict | None
    status: Any
    event_time: Any

    @property
    def status_name(self):
        s = np.asarray(self.status)
        return STATUS_NAMES[int(s)] if s.ndim == 0 else [STATUS_NAMES[int(x)] for x in s.ravel()]


# The controller is a pytree argument (traced parameters, static switches).
_single = jax.jit(rollout, static_argnames=("cfg",))


def _batched_fn(sc, cfg, controller, keys):
    return jax.vmap(lambda s, k: rollout(s, cfg, controller, k))(sc, keys)


_batched = jax.jit(_batched_fn, static_argnames=("cfg",))


def _to_result(out) -> Result:
    st, run, rec = jax.device_get(out)
    rec = None if rec is None else {k: np.asarray(v) for k, v in rec.items()}
    return Result(final=st, metrics=run, record=rec, status=np.asarray(st.status),
                  event_time=np.asarray(st.event_time))


def simulate(sc: Scenario, cfg: SimConfig, controller=DEFAULT_CONTROLLER, key=None,
             validate: bool = True) -> Result:
    """Validate and simulate one scenario (leaves without a batch axis)."""
    if validate:
        validate_scenario(sc, cfg, controller)
    return _to_result(_single(sc, cfg, controller, key))


def stack(scenarios: list[Scenario]) -> Scenario:
    """Stack scenarios (same obstacle and segment counts) into one batched Scenario."""
    shapes = {jax.tree_util.tree_structure(s) for s in scenarios}
    if len(shapes) != 1:
        raise ValueError("scenarios in a batch must have the same structure")
    for leaf_shapes in zip(*(jax.tree_util.tree_leaves(s) for s in scenarios)):
        if len({np.shape(x) for x in leaf_shapes}) != 1:
            raise ValueError("scenarios in a batch must have the same obstacle count and leader "
                             f"segment count (leaf shapes {sorted({np.shape(x) for x in leaf_shapes})})")
    return jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *scenarios)


def batch_size(sc: Scenario) -> int:
    return int(np.shape(sc.robots.h)[0])


def simulate_batch(sc: Scenario, cfg: SimConfig, controller=DEFAULT_CONTROLLER, keys=None,
                   validate: bool = True) -> Result:
    """Simulate a batched Scenario (every leaf has a leading batch axis B) in one call."""
    B = batch_size(sc)
    if validate:
        validate_batch(sc, cfg)
    if keys is None:
        keys = jnp.zeros((B, 2), jnp.uint32)
    return _to_result(_batched(sc, cfg, controller, keys))
