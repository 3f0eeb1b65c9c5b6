"""Shared fixtures. Float64 reference checks enable x64 locally (``x64`` fixture).

The tests run with an explicit CPU device count, one unless ``HSJAX_TEST_DEVICES`` says otherwise,
whatever the environment's ``XLA_FLAGS`` / ``JAX_NUM_CPU_DEVICES``: the job runner splits the
members over every device, so the count must not depend on the machine (the results never do;
``tests/test_cores.py`` checks that with two devices in subprocesses). In-process calls of
``hsjax.cli.main`` keep this count (the command's default applies only before JAX starts).
"""

import os

import jax
import numpy as np
import pytest

jax.config.update("jax_num_cpu_devices", int(os.environ.get("HSJAX_TEST_DEVICES", "1")))


@pytest.fixture
def x64():
    """Run the test body with 64-bit JAX enabled (restored afterwards)."""
    previous = jax.config.read("jax_enable_x64")
    jax.config.update("jax_enable_x64", True)
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", previous)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
