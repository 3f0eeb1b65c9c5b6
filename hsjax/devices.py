"""How many CPU devices JAX runs with: one per usable core, so an ensemble uses every core.

JAX's CPU backend exposes a single device unless it is told otherwise before it starts (the
first JAX computation starts it). One CPU device runs one chunk of sweeps on one core, so an
ensemble of B members would use one core however many the machine has. With C CPU devices the
job runner (:mod:`hsjax.jobs`) splits the members over them (:func:`hsjax.parallel.split_ensemble`),
C cores work at once, and every member stays bit-identical to the one-device run.

* The ``hsjax`` command sets the device count to the usable cores (:func:`usable_cores`) before
  JAX starts, unless ``--cores N`` or the environment variable ``HSJAX_CORES=N`` says otherwise,
  or the environment already fixes a count (``JAX_NUM_CPU_DEVICES``, or ``XLA_FLAGS`` with
  ``--xla_force_host_platform_device_count``): the user's own setting wins (:func:`cli_cores`).
* ``import hsjax`` changes no JAX setting (a notebook may have chosen its own). From Python,
  call :func:`use_cores` once, right after the imports and before any JAX computation::

      import hsjax
      hsjax.use_cores()        # one CPU device per usable core (or use_cores(2))

The count is JAX's official option ``jax_num_cpu_devices`` (jax >= 0.4.34); it must be set
before the backend starts, so :func:`use_cores` raises a clear error if the backend is already
running with another count. It only concerns the CPU backend: on a GPU the devices are the
GPUs, and the job runner splits over them the same way.
"""

from __future__ import annotations

import os
from typing import Optional

__all__ = ["usable_cores", "use_cores", "cli_cores", "CORES_VARIABLE"]

#: The environment variable the ``hsjax`` command reads for its CPU device count.
CORES_VARIABLE = "HSJAX_CORES"

_FORCE_FLAG = "--xla_force_host_platform_device_count"


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity; the CPU count where the OS has none)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


def _check_count(name: str, n) -> int:
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 2**31 - 1:
        raise ValueError(f"{name}: expected an integer in [1, 2**31 - 1] (CPU devices, normally the "
                         f"usable cores: {usable_cores()} here), got {n!r}")
    return int(n)


def _cpu_device_count() -> int:
    import jax

    return len(jax.devices("cpu"))


def use_cores(n: Optional[int] = None) -> int:
    """Run JAX's CPU backend with ``n`` devices (default :func:`usable_cores`), one per core.

    Call it before any JAX computation (the first one starts the backend with its device count).
    Calling it again with the count the backend already has is harmless.

    Args:
        n: CPU devices, an integer >= 1 (more than the usable cores only splits the same cores
            further); None: one per usable core.

    Returns:
        the CPU device count.

    Raises:
        ValueError: ``n`` is not an integer >= 1.
        RuntimeError: JAX's backend is already running with another CPU device count.
    """
    n = usable_cores() if n is None else _check_count("n", n)
    import jax

    try:
        jax.config.update("jax_num_cpu_devices", n)  # refused once the backend runs, unless unchanged
    except RuntimeError:
        current = _cpu_device_count()
        if current != n:
            raise RuntimeError(
                f"use_cores: JAX's CPU backend is already running with {current} device(s) and cannot be "
                f"given {n}; call hsjax.use_cores() right after the imports, before any JAX computation "
                "(or restart the Python kernel)") from None
    return n


def _environment_count() -> Optional[str]:
    """What in the environment already fixes the CPU device count (None: nothing)."""
    import jax

    if jax.config.jax_num_cpu_devices != -1:  # JAX_NUM_CPU_DEVICES, or a jax.config.update
        return "jax_num_cpu_devices"
    if _FORCE_FLAG in os.environ.get("XLA_FLAGS", ""):
        return "XLA_FLAGS"
    return None


def cli_cores(cores: Optional[int] = None) -> Optional[int]:
    """The ``hsjax`` command's device count: ``cores`` (``--cores``), else ``HSJAX_CORES``, else
    every usable core unless the environment already fixes a count.

    An explicit count (flag or variable) is applied with :func:`use_cores` and is an error where it
    cannot be. The default never is: it leaves a count the environment chose, or a backend
    already running (``hsjax.cli.main`` called from a program that has computed), as it is.

    Returns:
        the count set, or None where the default left JAX's as it was.

    Raises:
        ValueError: a bad ``--cores`` / ``HSJAX_CORES``, or one the running backend cannot take.
    """
    name = "--cores"
    if cores is None and os.environ.get(CORES_VARIABLE, "").strip():
        name, text = CORES_VARIABLE, os.environ[CORES_VARIABLE].strip()
        try:
            cores = int(text)
        except ValueError:
            raise ValueError(f"{CORES_VARIABLE}: expected an integer in [1, 2**31 - 1] (CPU devices), "
                             f"got {text!r}") from None
    if cores is not None:
        cores = _check_count(name, cores)
        try:
            return use_cores(cores)
        except RuntimeError as exc:
            raise ValueError(f"{name}: {exc}") from None
    if _environment_count() is not None:
        return None
    try:
        return use_cores()
    except RuntimeError:  # the backend runs already (an in-process call): keep its devices
        return None
