"""hsjax: random packings of hard spheres by Metropolis Monte Carlo under gravity, in JAX."""

__version__ = "0.1.0"
