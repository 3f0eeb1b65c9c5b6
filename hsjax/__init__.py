"""hsjax: random packings of hard spheres by Metropolis Monte Carlo under gravity, in JAX.

Importing hsjax changes no JAX setting. To run an ensemble on every CPU core, call
``hsjax.use_cores()`` right after the imports, before any JAX computation (the ``hsjax`` command
does it by itself; see :mod:`hsjax.devices`).
"""

__version__ = "0.1.0"

from .devices import usable_cores, use_cores  # noqa: E402 (after the version, which modules import)

__all__ = ["__version__", "use_cores", "usable_cores"]
