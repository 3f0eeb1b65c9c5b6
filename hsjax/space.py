"""Slab geometry: the one place where coordinates are wrapped and images are taken.

hsjax's container is a box ``[0, Lx] x [0, Ly] x [0, H]`` with z vertical. Each axis is either
periodic (coordinates wrap, pair displacements take the minimum image) or bounded by hard walls
(no wrapping, no images). The default is a *slab*: periodic in x and y, a hard floor at z = 0 and
a free top (``H`` only bounds the initial insertion). A fully periodic box is the bulk case.

The public pair is jax-md's ``(displacement_fn, shift_fn)`` contract, built on
``jax_md.space.periodic_displacement`` for the periodic components, so that ``jax_md.space.metric``,
``map_product`` and friends work on it. The Monte Carlo kernels use the two equivalent
*branch-free* forms :func:`wrap_kernel` and :func:`minimum_image_kernel`, which multiply by a
per-axis side that is zero on non-periodic axes; on CPU that keeps every operation a fused vector
operation (a scalar extracted from a vector costs a separate kernel launch and an array copy
inside ``lax.scan``). ``tests/test_space.py`` pins the kernel forms to the jax-md forms.

Coordinates on a periodic axis live in ``[0, L]``: ``x - L * floor(x / L)`` can round to exactly
``L`` in floating point for ``x`` just below zero. Both ends are the same point of the torus, and
every distance is taken by minimum image, so this is harmless and documented rather than clamped.
"""

from __future__ import annotations

from typing import Callable, Sequence, Tuple

import jax.numpy as jnp
import numpy as np

__all__ = [
    "slab",
    "periodic_sides",
    "wrap_kernel",
    "minimum_image_kernel",
    "minimum_image_numpy",
    "wrap_numpy",
]

DisplacementFn = Callable[..., jnp.ndarray]
ShiftFn = Callable[..., jnp.ndarray]


def periodic_sides(box: Sequence[float], periodic: Sequence[bool], dtype=jnp.float32):
    """Per-axis period and inverse period, zero on non-periodic axes.

    Args:
        box: (3,) box lengths ``(Lx, Ly, H)`` [length].
        periodic: three booleans.
        dtype: float dtype of the result.

    Returns:
        ``(side, inverse_side)``: two (3,) arrays; ``side[a] = L_a`` and ``inverse_side[a] =
        1 / L_a`` on periodic axes, both 0 elsewhere.
    """
    mask = jnp.asarray(np.asarray(periodic, dtype=bool))
    box = jnp.asarray(box, dtype=dtype)
    side = jnp.where(mask, box, jnp.zeros_like(box))
    inverse_side = jnp.where(mask, 1.0 / jnp.where(mask, box, jnp.ones_like(box)), 0.0).astype(dtype)
    return side, inverse_side


def wrap_kernel(position, side, inverse_side):
    """Wrap positions into the primary cell on periodic axes (branch-free).

    Args:
        position: (..., 3) positions [length].
        side, inverse_side: (3,) from :func:`periodic_sides` (broadcastable to ``position``).

    Returns:
        (..., 3) positions; unchanged on non-periodic axes (there ``side = inverse_side = 0``).
    """
    wrapped = position - side * jnp.floor(position * inverse_side)
    # x * (1/L) can round up to exactly 1 for x just below L, giving a tiny negative result.
    return jnp.where(wrapped < 0, wrapped + side, wrapped)


def minimum_image_kernel(displacement, side, inverse_side):
    """Minimum-image displacement on periodic axes, raw displacement elsewhere (branch-free)."""
    return displacement - side * jnp.round(displacement * inverse_side)


def slab(box: Sequence[float], periodic: Sequence[bool] = (True, True, False)) -> Tuple[
    DisplacementFn, ShiftFn
]:
    """jax-md style ``(displacement_fn, shift_fn)`` for a box periodic on a subset of axes.

    Args:
        box: (3,) box lengths ``(Lx, Ly, H)`` [length].
        periodic: which axes wrap; the default is the slab (x, y periodic, z open).

    Returns:
        ``displacement_fn(Ra, Rb) -> (3,)`` minimum-image ``Ra - Rb`` on periodic axes, and
        ``shift_fn(R, dR) -> (3,)`` that moves and wraps on periodic axes only.

    Example:
        >>> displacement, shift = slab([3.0, 3.0, 5.0])
        >>> displacement(jnp.array([0.1, 0.1, 4.9]), jnp.array([2.9, 0.1, 0.1]))  # z not wrapped
    """
    # Imported here, not at module level: ``import jax_md`` runs its package __init__, which
    # loads its neural-network and rigid-body modules (10-15 s on this 2-core CPU, several
    # times the cost of importing jax). The kernels use the equivalent branch-free forms below,
    # so a pour never needs it; tests/test_space.py pins those forms to this pair.
    from jax_md import space as jmd_space

    mask = jnp.asarray(np.asarray(periodic, dtype=bool))
    box = jnp.asarray(box)
    safe_side = jnp.where(mask, box, jnp.ones_like(box))

    def displacement_fn(Ra, Rb, **unused_kwargs):
        dR = jmd_space.pairwise_displacement(Ra, Rb)
        return jnp.where(mask, jmd_space.periodic_displacement(safe_side, dR), dR)

    def shift_fn(R, dR, **unused_kwargs):
        moved = R + dR
        return jnp.where(mask, jnp.mod(moved, safe_side), moved)

    return displacement_fn, shift_fn


def minimum_image_numpy(displacement: np.ndarray, box, periodic) -> np.ndarray:
    """NumPy minimum image (host-side analysis, insertion and reference checks)."""
    displacement = np.array(displacement, dtype=np.float64, copy=True)
    for axis in range(3):
        if periodic[axis]:
            length = float(box[axis])
            displacement[..., axis] -= length * np.round(displacement[..., axis] / length)
    return displacement


def wrap_numpy(position: np.ndarray, box, periodic) -> np.ndarray:
    """NumPy wrap into the primary cell on periodic axes."""
    position = np.array(position, copy=True)
    for axis in range(3):
        if periodic[axis]:
            length = float(box[axis])
            position[..., axis] -= length * np.floor(position[..., axis] / length)
    return position
