r"""The compacted sequential sweep of one packing: own-move tests first, neighbours for survivors.

In one sequential sweep every sphere is visited exactly once, so when sphere ``i`` is visited its
position is still the one it had when the sweep began. Everything a trial's fate depends on
except its neighbours is therefore known before the sweep runs: the trial position ``wrap(r_i +
delta xi)``, the floor / ceiling / side-wall tests and, under gravity, the Metropolis energy test
(``dU = g w_i (z_i' - z_i)``, against ``-T* log u`` or, athermal, ``dU > 0``). This kernel

1. evaluates those tests for all N visits at once (vector code, the same float operations as the
   one-trial-per-step kernel of :mod:`hsjax.metropolis`, so the same bits),
2. keeps the visits that pass, in visiting order (a stable compaction), and
3. loops over those survivors only, testing each against its listed neighbours at their current
   positions and writing it back when none overlaps.

In an athermal pour about half of all trials are uphill and never reach step 3. The trajectory
is bit-identical to the one-trial-per-step kernel and to the O(N^2) reference sweep
(``tests/test_compacted.py``, ``tests/test_metropolis.py``).

It runs for every packing with a Verlet list: :func:`compacted_ensemble` takes an ensemble's
members one after another (``lax.map``), each over its own survivors, since members that share a
visiting order still have different survivors. The list-free kernel has no gather to save.
Measured against the lockstep kernel of :mod:`hsjax.sequential`: ``experiments/profile_kernels.py``
(``--members B``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import space
from .rules import contact_squared, inside_contact, own_move_tests

__all__ = ["GATHER_BLOCK", "survivors", "compacted_sweep", "compacted_ensemble"]

#: Neighbours gathered per block (XLA:CPU's gather fusion slows per element past ~100 elements).
GATHER_BLOCK = 32


def survivors(scene, order, displacement, log_u, positions, active, diameters, weights, params):
    """Steps 1 and 2 of the compacted sweep of ONE packing: the own-move tests of every visit,
    then the visits that pass them, in visiting order.

    Args: as :func:`compacted_sweep` (no list needed).

    Returns:
        ``(count () int32, sphere (N,) int32, target (N, 3) [length])``: the first ``count`` slots
        hold the surviving visits' spheres and trial positions (the rest is never read).
    """
    n = positions.shape[0]
    dtype = positions.dtype
    side, inverse_side = space.periodic_sides(scene.box, scene.periodic, dtype)

    # 1. Own-move tests of every visit (positions are those of the sweep's start).
    old = positions[order]
    trial = old + displacement
    if any(scene.periodic):
        trial = space.wrap_kernel(trial, side, inverse_side)
    threshold = None
    if scene.thermal and scene.has_gravity:
        threshold = -params.temperature * log_u
    passes = own_move_tests(scene, old, trial, diameters[order], weights[order], threshold,
                            params.gravity_strength)
    passes &= active[order] & ~params.frozen

    # 2. Stable compaction of the survivors (slots past the count are never read).
    count = jnp.sum(passes, dtype=jnp.int32)
    slot = jnp.where(passes, jnp.cumsum(passes, dtype=jnp.int32) - 1, n)  # n: dropped
    sphere = jnp.full((n,), n, jnp.int32).at[slot].set(order.astype(jnp.int32), mode="drop")
    target = jnp.zeros((n, 3), dtype).at[slot].set(trial, mode="drop")
    return count, sphere, target


def compacted_sweep(scene, order, displacement, log_u, positions, active, neighbours, diameters,
                    weights, params):
    """One sequential sweep of ONE packing through its Verlet list.

    Args (N spheres, K neighbours):
        order: (N,) int32 visiting order; displacement: (N, 3) trial move of the t-th visit
            [length]; log_u: (N,) log of the acceptance uniforms (zeros when not drawn);
        positions: (N, 3); active: (N,) bool; neighbours: (N, K) int32 (padding N);
        diameters, weights: (N,); params: :class:`~hsjax.state.SweepParams` with scalar leaves.

    Returns:
        ``(new positions (N, 3), accepted () int32)``.
    """
    n = positions.shape[0]
    dtype = positions.dtype
    num_neighbours = neighbours.shape[-1]
    if num_neighbours == 0:
        raise ValueError("compacted_sweep: needs a Verlet list (capacity K >= 1); the list-free "
                         "kernel is sequential.ensemble_core")
    side, inverse_side = space.periodic_sides(scene.box, scene.periodic, dtype)
    any_periodic = any(scene.periodic)
    poly = not scene.monodisperse
    count, sphere, target = survivors(scene, order, displacement, log_u, positions, active, diameters,
                                      weights, params)

    # Coordinates as rows x, y, z (3, N + 1), the padding column N NaN (its distance test is
    # False): a block's neighbours are then three runs gathered from contiguous rows, which
    # XLA:CPU does faster than 3 x 32 scattered scalars of (N, 3) storage (docs/speed.md).
    coords = jnp.concatenate([positions.T, jnp.full((3, 1), jnp.nan, dtype)], axis=1)
    nbr_pad = jnp.concatenate([neighbours, jnp.full((1, num_neighbours), n, jnp.int32)])
    contact2 = None
    if poly:
        diam_pad = jnp.concatenate([diameters.astype(dtype), jnp.zeros((1,), dtype)])
    else:
        contact2 = contact_squared(diameters[0].astype(dtype), dtype)

    periodic_sides = (side[:, None], inverse_side[:, None]) if any_periodic else None

    def close(a, b, d_a, d_b):
        """(M,) bool: centre a (3, 1) strictly closer than contact to each of b (3, M)."""
        return inside_contact(a, b, coordinate_axis=0, periodic_sides=periodic_sides,
                              contact=0.5 * (d_a + d_b) if poly else None, mono_contact2=contact2)

    # 3. Neighbour tests of the survivors, one per loop step.
    def body(s, carry):
        coords, accepted = carry
        i = sphere[s]
        t = target[s][:, None]
        row = jax.lax.dynamic_index_in_dim(nbr_pad, i, keepdims=False)
        d_i = diam_pad[i] if poly else None
        overlap = jnp.zeros((), bool)
        for lo_k in range(0, num_neighbours, GATHER_BLOCK):
            nb = row[lo_k:lo_k + GATHER_BLOCK]
            overlap |= jnp.any(close(t, coords[:, nb], d_i, diam_pad[nb] if poly else None))
        ok = ~overlap
        current = jax.lax.dynamic_slice_in_dim(coords, i, 1, axis=1)
        coords = jax.lax.dynamic_update_slice_in_dim(coords, jnp.where(ok, t, current), i, axis=1)
        return coords, accepted + ok.astype(jnp.int32)

    coords, accepted = jax.lax.fori_loop(0, count, body, (coords, jnp.zeros((), jnp.int32)))
    return coords[:, :n].T, accepted


def compacted_ensemble(scene, order, displacement, log_u, positions, active, neighbours, diameters, weights,
                       params):
    """One sequential sweep of B packings sharing a visiting order, each through its own list.

    The one-packing kernel member after member (``lax.map``; B = 1 calls it directly): each member
    loops over its own survivors, where the batch-minor kernel steps all members in lockstep over
    every visit. Bit for bit the same as :func:`hsjax.sequential.ensemble_core` on the same inputs.

    Args (B members, N spheres, K neighbours): order (N,); displacement (B, N, 3) [length];
    log_u (B, N); positions (B, N, 3); active (B, N); neighbours (B, N, K); diameters, weights
    (B, N); params: :class:`~hsjax.state.SweepParams` with (B,) leaves.

    Returns:
        ``(new positions (B, N, 3), accepted (B,) int32)``.
    """
    if positions.shape[0] == 1:
        one = jax.tree_util.tree_map(lambda v: v[0], params)
        new, accepted = compacted_sweep(scene, order, displacement[0], log_u[0], positions[0], active[0],
                                        neighbours[0], diameters[0], weights[0], one)
        return new[None], accepted[None]

    def member(args):
        disp, lu, pos, act, nbr, d, w, par = args
        return compacted_sweep(scene, order, disp, lu, pos, act, nbr, d, w, par)

    return jax.lax.map(member, (displacement, log_u, positions, active, neighbours, diameters, weights, params))
