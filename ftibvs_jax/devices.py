"""Every CPU core by default (issue 22).

XLA:CPU gives a process one device, and a jitted scan runs on one thread of it: a batch on
one device uses one core. ``import ftibvs_jax`` therefore asks JAX for one CPU device per
core this process may use (``jax_num_cpu_devices``), and ``simulate_batch`` splits its batch
over the local devices. That can only happen before JAX starts its backend; it is skipped,
leaving JAX's choice alone, when

- the backend is already running (a JAX computation ran before ``import ftibvs_jax``);
- the user chose already: ``jax_num_cpu_devices`` set, or
  ``--xla_force_host_platform_device_count`` in ``XLA_FLAGS``;
- ``FTIBVS_CPU_DEVICES`` is set: ``FTIBVS_CPU_DEVICES=1`` keeps one device, N asks for N.

``use_cpu_cores(n)`` does the same by hand (before any JAX computation). Only the CPU
backend is affected: on a GPU host the GPUs are the devices.
"""
from __future__ import annotations

import os

import jax


def cpu_cores() -> int:
    """The cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:      # not Linux
        return os.cpu_count() or 1


def _backend_started() -> bool:
    try:
        from jax._src import xla_bridge
        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):    # a JAX without the probe: assume it started
        return True


def use_cpu_cores(n: int | None = None) -> int:
    """Ask JAX for ``n`` CPU devices (default: ``cpu_cores()``); returns the count asked
    for, or 0 when the backend already runs (then nothing changes: call this, or set
    ``FTIBVS_CPU_DEVICES``, before the first JAX computation)."""
    n = cpu_cores() if n is None else n
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"use_cpu_cores: n must be an integer >= 1 (devices), got {n!r}")
    if _backend_started():
        return 0
    jax.config.update("jax_num_cpu_devices", n)
    return n


def default_at_import() -> int:
    """What ``import ftibvs_jax`` does: nothing if ``XLA_FLAGS`` sets the device count, else
    ``FTIBVS_CPU_DEVICES`` if set, else every core unless ``jax_num_cpu_devices`` was set.
    Returns the count asked for (0: none)."""
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return 0
    env = os.environ.get("FTIBVS_CPU_DEVICES", "").strip()
    if env:
        try:
            n = int(env)
        except ValueError:
            raise ValueError(f"FTIBVS_CPU_DEVICES must be an integer >= 1 (CPU devices), got {env!r}") from None
        return use_cpu_cores(n)
    if jax.config.jax_num_cpu_devices != -1:
        return 0
    return use_cpu_cores()
