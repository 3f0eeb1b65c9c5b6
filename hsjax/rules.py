"""The rules a trial move must pass, written once for every kernel.

A trial ``r_i' = r_i + delta xi`` of sphere ``i`` (Park 1990's move; docs/method.md) is accepted
when it

* stays inside every wall: floor ``z' >= r_i``, an optional ceiling ``z' <= h - r_i``, optional
  side walls on non-periodic axes (touching a wall is allowed);
* passes the Metropolis energy test under gravity, ``dU = g w_i (z' - z)`` with
  ``w_i = m_i / (m_ref d_ref)``: accepted when ``dU <= 0`` or ``dU < -T* log u`` (athermal:
  ``dU <= 0`` only), computed without division or exponentials so that ``T* = 0`` is exact;
* overlaps no other sphere: every centre distance ``>= (d_i + d_j) / 2``, tested with a margin
  of a few rounding errors (:func:`contact_squared`) so that a configuration the kernel accepts
  holds no overlap when its stored coordinates are checked exactly (in float64).

The first two involve only the moving sphere (:func:`own_move_tests`); the third its neighbours
(:func:`inside_contact`).
"""

from __future__ import annotations

import jax.numpy as jnp

from . import space

__all__ = ["CONTACT_MARGIN", "contact_squared", "inside_contact", "wall_bounds", "own_move_tests"]

#: Relative margin on the squared contact distance, per float type. Accepting a pair whose
#: computed ``fl(r^2) >= fl(sigma^2)`` guarantees only ``r / sigma - 1 >= -(16 u + (sqrt(3)/2)
#: ulp(L) / sigma)`` in exact arithmetic of the same stored coordinates (u the unit roundoff, L the
#: longest periodic side; the proof is in tests/test_hard_cases.py): a 16-member float32 thesis
#: pour ended with one pair 2.4e-8 d inside contact, counted as an overlap by the float64 check.
#: The margin, 2^-18 on r^2 in float32 (about 2e-6 d on r), covers that bound for the thesis
#: scenes (L / sigma = 10: 1.0e-6 + 0.7e-6 on r), so their accepted pairs never overlap when
#: checked exactly; in a box hundreds of diameters wide the ulp(L) term grows past it (the hard
#: cases bound it). Two spheres closer than the margin count as touching and the move is refused.
CONTACT_MARGIN = {"float32": 2.0**-18, "float64": 2.0**-44}


def contact_squared(contact, dtype):
    """``contact^2 (1 + margin)``: the squared distance below which two centres overlap, for a
    kernel computing in ``dtype`` (exactly representable factor; see :data:`CONTACT_MARGIN`)."""
    factor = 1.0 + CONTACT_MARGIN[jnp.dtype(dtype).name]
    return contact * contact * jnp.asarray(factor, dtype)


def inside_contact(trial, others, *, coordinate_axis, periodic_sides=None, contact=None, mono_contact2=None):
    """Bool array: True where a centre of ``others`` lies strictly inside contact of ``trial``.

    The overlap test of every kernel: the minimum-image separation, its squared length summed
    over the coordinate axis, compared with :func:`contact_squared`. Written once so that every
    kernel rounds the same way (the kernels are checked bit for bit against each other).

    Args:
        trial: the moving centre, broadcastable against ``others`` [length].
        others: the neighbours' centres, the coordinates along ``coordinate_axis`` [length].
        coordinate_axis: the axis of ``others - trial`` that holds x, y, z.
        periodic_sides: ``(side, inverse_side)`` of the periodic axes, shaped to broadcast against
            the separation (:func:`hsjax.space.minimum_image_kernel`); None: no periodic axis.
        contact: per-pair contact distance ``(d_i + d_j) / 2`` (polydisperse scenes), shaped like
            the result; or None with ``mono_contact2``, the one squared contact of a monodisperse
            scene (``contact_squared(d, dtype)``, computed once by the caller).
    """
    dr = others - trial
    if periodic_sides is not None:
        dr = space.minimum_image_kernel(dr, *periodic_sides)
    r2 = jnp.sum(dr * dr, axis=coordinate_axis)
    if contact is not None:
        return r2 < contact_squared(contact, dr.dtype)
    return r2 < mono_contact2


def wall_bounds(scene, radius, dtype):
    """Lower/upper bounds of a centre of the given radius, each ``radius.shape + (3,)``; ``None``
    when the scene has no wall at all (fully periodic bulk)."""
    lo_axes = [(not scene.periodic[0]), (not scene.periodic[1]), scene.has_floor]
    hi_axes = [(not scene.periodic[0]), (not scene.periodic[1]), scene.has_ceiling]
    if not any(lo_axes) and not any(hi_axes):
        return None
    box = scene.box.astype(dtype)
    top = jnp.stack([box[0], box[1], scene.ceiling_height.astype(dtype)])
    r = radius[..., None]
    lo = jnp.where(jnp.asarray(lo_axes), r, -jnp.inf).astype(dtype)
    hi = jnp.where(jnp.asarray(hi_axes), top - r, jnp.inf).astype(dtype)
    return lo, hi


def own_move_tests(scene, old, trial, diameters, weights, threshold, gravity_strength):
    """The tests of a trial that involve no other sphere, for any leading shape.

    Args:
        old, trial: (..., 3) position before and trial position [length].
        diameters, weights: (...) the moving sphere's diameter and ``m_i / (m_ref d_ref)``.
        threshold: (...) ``-T* log u`` (thermal scenes under gravity), else ignored.
        gravity_strength: () multiplier of g.

    Returns:
        (...) bool: True where the trial stays inside every wall and passes the energy test.
    """
    dtype = trial.dtype
    ok = jnp.ones(trial.shape[:-1], bool)
    bounds = wall_bounds(scene, 0.5 * diameters.astype(dtype), dtype)
    if bounds is not None:
        ok &= ~jnp.any((trial < bounds[0]) | (trial > bounds[1]), axis=-1)
    if scene.has_gravity:
        # (z' - z) * 1 * w: the factor 1 is the z row of the ensemble kernel's (3,) e_z product,
        # kept so the two kernels round identically.
        d_energy = (trial[..., 2] - old[..., 2]) * jnp.asarray(1.0, dtype) * (weights * gravity_strength)
        if scene.thermal:
            ok &= ~((d_energy > 0) & (d_energy >= threshold))
        else:
            ok &= ~(d_energy > 0)
    return ok
