"""The sequential kernel of an ensemble: B members sharing each sweep's visiting order.

A ``lax.scan`` over the N visits; each step reads the visited sphere of every member from a flat
batch-minor array (element (sphere i, axis c, member b) at ``(3 i + c) B + b``: one contiguous
slice for all members), gathers its K listed neighbours in blocks of :data:`GATHER_BLOCK`, applies
the rules of :mod:`hsjax.rules` and writes the sphere back. With a Verlet list the compacted
kernel (:mod:`hsjax.compacted`, member after member) runs instead; this one serves the list-free
(all pairs) case and is the one-trial-per-step form the compacted kernel is checked against, bit
for bit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import rules, space
from .state import SweepParams

__all__ = ["GATHER_BLOCK", "ensemble_core"]

GATHER_BLOCK = 32
# No early exit: XLA:CPU copies the carried position array into a conditional's operands on every
# step, so every trial runs the same straight-line code (the measurements: docs/speed.md).



def ensemble_core(scene, order, displacement, log_u, positions, active, neighbours, diameters,
                  weights, params: SweepParams):
    """Batch-minor sequential sweep of B members sharing one visiting order.

    Args (B members, N spheres, K neighbours):
        order: (N,) int32; displacement: (B, N, 3); log_u: (B, N); positions: (B, N, 3);
        active: (B, N) bool; neighbours: (B, N, K) int32; diameters, weights: (B, N);
        params: SweepParams with (B,) leaves.

    Returns:
        new positions (B, N, 3) and accepted counts (B,).
    """
    batch, n, _ = positions.shape
    dtype = positions.dtype
    side, inverse_side = space.periodic_sides(scene.box, scene.periodic, dtype)
    side, inverse_side = side[:, None], inverse_side[:, None]
    any_periodic = any(scene.periodic)
    # Flat batch-minor layout: element (sphere i, axis c, member b) at (3 i + c) * B + b. Gathers
    # from a 1-D array with computed indices are XLA:CPU's fast path; row gathers are not.
    # The padding row N is NaN: every comparison with NaN is False, so padding never overlaps.
    flat = jnp.concatenate([positions, jnp.full((batch, 1, 3), jnp.nan, dtype)], axis=1)
    flat = jnp.transpose(flat, (1, 2, 0)).reshape(3 * (n + 1), batch)
    member = jnp.arange(batch, dtype=jnp.int32)
    axis3 = jnp.arange(3, dtype=jnp.int32)
    num_neighbours = neighbours.shape[-1]

    # Per-sphere tables stay in sphere order and are read with dynamic_slice inside the loop
    # (contiguous rows: cheap); a row gather by `order` outside the loop costs more than the sweep.
    nbr_t = jnp.transpose(neighbours, (1, 2, 0))  # (N, K, B)
    # The step turns a row of K neighbour ids into the 3 K flat coordinate indices itself: a
    # precomputed (N, 3 K, B) index table cost a pass over 3x the memory every sweep and, at
    # N = 64 000, cache misses on a 36 MB table read in random order.
    tables = dict(nbr=nbr_t, act=jnp.transpose(active) & ~params.frozen[None, :])  # (N, B)
    xs = dict(i=order, du=jnp.transpose(displacement, (1, 2, 0)))  # du indexed by step
    if scene.thermal and scene.has_gravity:
        xs["threshold"] = -params.temperature[None, :] * jnp.transpose(log_u)  # (N, B) >= 0
    poly = not scene.monodisperse
    if poly:
        diam_flat = jnp.concatenate([jnp.transpose(diameters), jnp.zeros((1, batch), dtype)]).reshape(-1)
        tables["d_i"] = jnp.transpose(diameters)
    if scene.has_gravity:
        tables["w_i"] = jnp.transpose(weights) * params.gravity_strength[None, :]
    all_pairs = num_neighbours == 0
    if all_pairs:
        # Capacity 0 means "no list: test every slot" (see overlaps_all_pairs). Tables over the
        # N slots plus the NaN padding row, batch-minor like ``flat``.
        del tables["nbr"]
        present = jnp.concatenate([jnp.transpose(active), jnp.zeros((1, batch), bool)])  # (N + 1, B)
        diam_all = jnp.concatenate([jnp.transpose(diameters), jnp.zeros((1, batch), dtype)])
        slot_ids = jnp.arange(n + 1, dtype=jnp.int32)
    contact2 = None if poly else rules.contact_squared(diameters[0, 0].astype(dtype), dtype)
    bounds = None
    if not poly:
        bounds = rules.wall_bounds(scene, 0.5 * diameters[0, 0], dtype)
        if bounds is not None:
            bounds = (bounds[0][:, None], bounds[1][:, None])  # (3, 1)
    ez = jnp.asarray([0.0, 0.0, 1.0], dtype)[:, None]
    # With one member the batch axis is squeezed away: (3, 1)-shaped arrays cost about twice as
    # much per trial on CPU as (3,)-shaped ones. Every expression below broadcasts either way.
    tail = (batch,) if batch > 1 else ()
    if batch == 1:
        squeeze = lambda a: a.reshape(a.shape[:-1])  # noqa: E731
        flat, side, inverse_side, ez = map(squeeze, (flat, side, inverse_side, ez))
        tables = {k: squeeze(v) for k, v in tables.items()}
        if all_pairs:
            present, diam_all = squeeze(present), squeeze(diam_all)
        xs = {k: (squeeze(v) if k != "i" else v) for k, v in xs.items()}
        if bounds is not None:
            bounds = (squeeze(bounds[0]), squeeze(bounds[1]))
    # the separations are (k, 3) + tail: the sides broadcast along the leading neighbour axis
    periodic_sides = (side[None], inverse_side[None]) if any_periodic else None

    def body(carry, x):
        flat, accepted = carry
        i = x["i"]
        x = dict(x, **{name: jax.lax.dynamic_index_in_dim(table, i, keepdims=False)
                       for name, table in tables.items()})
        old = jax.lax.dynamic_slice_in_dim(flat, 3 * i, 3, axis=0)  # (3,) + tail
        trial = old + x["du"]
        if any_periodic:
            trial = space.wrap_kernel(trial, side, inverse_side)
        def overlaps_all_pairs(trial):
            # No list: the trial is tested against every slot. The padding row is NaN, inactive
            # slots are masked by `present` and the sphere itself by its index. Dense,
            # gather-free vector work that never needs a rebuild (neighbours.auto_all_pairs
            # says when it beats the list).
            others = flat.reshape((n + 1, 3) + tail)
            close = rules.inside_contact(  # (N + 1,) + tail
                trial[None], others, coordinate_axis=1, periodic_sides=periodic_sides,
                contact=0.5 * (x["d_i"][None] + diam_all) if poly else None, mono_contact2=contact2)
            not_self = (slot_ids != i).reshape((n + 1,) + (1,) * len(tail))
            return jnp.any(close & present & not_self, axis=0)

        def overlaps(trial):
            if all_pairs:
                return overlaps_all_pairs(trial)
            # Neighbours in blocks of at most GATHER_BLOCK: XLA:CPU's gather fusion is several
            # times slower per element beyond about 100 gathered elements.
            overlap = jnp.zeros(tail, bool)
            flat_1d = flat.reshape(-1)
            for lo_k in range(0, num_neighbours, GATHER_BLOCK):
                hi_k = min(num_neighbours, lo_k + GATHER_BLOCK)
                ids = x["nbr"][lo_k:hi_k]  # (k,) + tail
                index = 3 * ids[:, None] + axis3.reshape((1, 3) + (1,) * len(tail))
                if batch > 1:
                    index = index * batch + member
                others = flat_1d[index]  # (k, 3) + tail
                contact = None
                if poly:
                    d_j = diam_flat[ids * batch + member if batch > 1 else ids]
                    contact = 0.5 * (x["d_i"][None] + d_j)
                overlap |= jnp.any(rules.inside_contact(  # (k,) + tail
                    trial[None], others, coordinate_axis=1, periodic_sides=periodic_sides, contact=contact,
                    mono_contact2=contact2), axis=0)
            return overlap

        uphill = None
        if scene.has_gravity:
            # Kept as a (3, B) vector op: extracting the z component as a scalar splits the fusion.
            d_energy = (trial - old) * ez * x["w_i"][None]
            if scene.thermal:
                uphill = jnp.any((d_energy > 0) & (d_energy >= x["threshold"][None]), axis=0)
            else:
                uphill = jnp.any(d_energy > 0, axis=0)
        overlap = overlaps(trial)
        ok = ~overlap & x["act"]
        if poly:
            b = rules.wall_bounds(scene, 0.5 * x["d_i"], dtype)
            if b is not None:
                lo, hi = jnp.moveaxis(b[0], -1, 0), jnp.moveaxis(b[1], -1, 0)  # (3,) + tail
                ok &= ~jnp.any((trial < lo) | (trial > hi), axis=0)
        elif bounds is not None:
            ok &= ~jnp.any((trial < bounds[0]) | (trial > bounds[1]), axis=0)
        if uphill is not None:
            ok &= ~uphill
        new = jnp.where(ok[None], trial, old)
        flat = jax.lax.dynamic_update_slice_in_dim(flat, new, 3 * i, axis=0)
        return (flat, accepted + ok.astype(jnp.int32)), None

    (flat, accepted), _ = jax.lax.scan(body, (flat, jnp.zeros(tail, jnp.int32)), xs)
    new_positions = jnp.transpose(flat[: 3 * n].reshape(n, 3, batch), (2, 0, 1))
    accepted = accepted.reshape(batch)
    return new_positions, accepted
