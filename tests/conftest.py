"""Shared fixtures. Float64 reference checks enable x64 locally (``x64`` fixture)."""


import jax
import numpy as np
import pytest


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
