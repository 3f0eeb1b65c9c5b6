"""The random numbers of a sweep: visiting orders, trial displacements, acceptance uniforms.

Every draw comes from a counter-based stream (:mod:`hsjax.rng`): the member's (or the ensemble's
order) key, the sweep index and a stream tag. A sweep's numbers therefore depend on nothing but
those, so a resumed, re-chunked or sharded run draws exactly the same ones. Floats are made from
integer bits with exact arithmetic (open intervals: never -1, +1 or log 0).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import rng as rng_lib

__all__ = ["uniform_symmetric", "cube_uniform", "log_uniform", "rounded", "visiting_order", "trial_draws",
           "sweep_randomness", "ensemble_randomness"]


def uniform_symmetric(bits, dtype):
    """Map uint32 bits to a float uniform in the open interval (-1, 1)."""
    if dtype == jnp.float64:
        return (bits.astype(jnp.float64) + 0.5) * (2.0**-31) - 1.0
    # 23 bits: k + 1/2 over 2^23, minus 1; exact in float32 and never +-1.
    return (jax.lax.shift_right_logical(bits, jnp.uint32(9)).astype(jnp.float32) + 0.5) * (2.0**-22) - 1.0


def cube_uniform(key, n, dtype):
    """(n, 3) uniform in the open cube (-1, 1)^3.

    float32: 21 bits per component from two uint32 words per point (the resolution, 2^-20 of the
    move, is finer than float32 spacing of the coordinates themselves); float64: 32 bits each.
    """
    if dtype == jnp.float64:
        return uniform_symmetric(rng_lib.bits(key, (n, 3)), dtype)
    words = rng_lib.bits(key, (n, 2))
    a, b = words[:, 0], words[:, 1]
    shift = jnp.uint32(11)
    x = jax.lax.shift_right_logical(a, shift)
    y = jax.lax.shift_right_logical(b, shift)
    z = jax.lax.shift_left(a & jnp.uint32(0x7FF), jnp.uint32(10)) | (b & jnp.uint32(0x3FF))
    k = jnp.stack([x, y, z], axis=1).astype(jnp.float32)
    return (k + 0.5) * (2.0**-20) - 1.0


def log_uniform(bits, dtype):
    """log of a uniform in (0, 1) (never log 0)."""
    if dtype == jnp.float64:
        u = (bits.astype(jnp.float64) + 0.5) * (2.0**-32)
    else:
        u = (jax.lax.shift_right_logical(bits, jnp.uint32(8)).astype(jnp.float32) + 0.5) * (2.0**-24)
    return jnp.log(u)


def rounded(values, sweep):
    """``values``, as stored floats whatever consumes them.

    XLA:CPU contracts a multiply feeding an add into one fused multiply-add when both land in the
    same fusion, which rounds once instead of twice: ``r + (delta * xi)`` would then depend on how
    a kernel happens to be fused. Passing the product through an integer XOR with a zero that the
    compiler cannot prove (``min(sweep, 0)``; the sweep counter is never negative) ends the
    float expression, so every kernel adds the same rounded displacement. Costs one integer op
    per element.
    """
    int_type = jnp.uint64 if values.dtype == jnp.float64 else jnp.uint32
    zero = jnp.minimum(jnp.asarray(sweep), 0).astype(int_type)
    bits = jax.lax.bitcast_convert_type(values, int_type) ^ zero
    return jax.lax.bitcast_convert_type(bits, values.dtype)


def visiting_order(scene, order_key, sweep):
    """(N,) int32 uniform random permutation of one sweep (shared by an ensemble's members)."""
    return rng_lib.permutation(rng_lib.stream(order_key, sweep, rng_lib.STREAM_ORDER), scene.num_spheres)


def trial_draws(scene, member_key, sweep, max_move):
    """``(displacement (N, 3) [length], log_u (N,))`` of one member's sequential sweep.

    ``displacement[t]`` is the trial move of the t-th visited sphere; ``log_u`` is zeros when the
    scene draws no acceptance randomness (athermal, or no gravity).
    """
    n = scene.num_spheres
    dtype = scene.float_dtype
    displacement = jnp.asarray(max_move, dtype) * cube_uniform(
        rng_lib.stream(member_key, sweep, rng_lib.STREAM_TRIAL), n, dtype)
    displacement = rounded(displacement, sweep)
    if scene.thermal and scene.has_gravity:
        abits = rng_lib.bits(rng_lib.stream(member_key, sweep, rng_lib.STREAM_ACCEPT), (n,))
        log_u = log_uniform(abits, dtype)
    else:
        log_u = jnp.zeros((n,), dtype)
    return displacement, log_u


def sweep_randomness(scene, order_key, member_key, sweep, max_move):
    """Random numbers of one sequential sweep of one member: ``(order, displacement, log_u)``."""
    return (visiting_order(scene, order_key, sweep),) + trial_draws(scene, member_key, sweep, max_move)


def ensemble_randomness(scene, order_key, member_keys, sweep, max_move):
    """Random numbers of one sequential sweep of B members sharing a visiting order:
    ``(order (N,), displacement (B, N, 3) [length], log_u (B, N))``.

    A pure function of ``(keys, sweep, max_move (B,))``: ``jax.vmap`` over sweeps draws several
    sweeps' numbers at once (bit for bit the same), which :mod:`hsjax.run` does for small systems,
    whose sweeps are otherwise dominated by the per-sweep cost of drawing them.
    """
    order = visiting_order(scene, order_key, sweep)
    displacement, log_u = jax.vmap(lambda k, m: trial_draws(scene, k, sweep, m))(member_keys, max_move)
    return order, displacement, log_u
