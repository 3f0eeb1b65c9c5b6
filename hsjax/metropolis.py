r"""Hard-sphere Metropolis sweeps under gravity: the sequential and the checkerboard strategy.

The move (Park 1990, Sec. 3.2; docs/method.md). Sphere ``i`` proposes ``r_i' = r_i + delta * xi`` with
``xi`` uniform in the cube ``(-1, 1)^3`` (a symmetric proposal). The trial is rejected when it
overlaps another sphere (centre distance ``< (d_i + d_j)/2``, strictly: touching is allowed) or
leaves the allowed region (floor ``z >= r_i``, optional ceiling, optional side walls; touching a
wall is allowed). Otherwise it is accepted with the Metropolis probability
``min(1, exp(-dU / T*))``, ``dU = g (m_i/m_ref) (z_i' - z_i) / d_ref``. The test is computed
without division and without exponentials, so that ``T* = 0`` and ``T* -> 0`` are exact:

    accept  <=>  dU <= 0  or  dU < -T* log(u),   u uniform in (0, 1).

With ``T* = 0`` this is "accept iff dU <= 0", the thesis's ``beta = 1e30`` rule, and an athermal
scene does not draw ``u`` at all. Each single-sphere update satisfies detailed balance with respect
to ``exp(-U / T*)`` restricted to non-overlapping configurations, so any state-independent
visiting order leaves that distribution invariant.

Strategies.

* ``sequential``: one trial per sphere per sweep, in a fresh uniform random permutation each sweep
  (the thesis's pass, without its "last label always last" quirk). It is a ``lax.scan`` over the
  N spheres whose body checks the trial against the sphere's Verlet neighbours. In an ensemble the
  members share the visiting order of each sweep (drawn from the ensemble's order key), and each
  member has its own displacements and acceptance draws. Each member's chain is exactly the
  thesis's algorithm; members are independent given the sequence of orders. Sharing the order
  lets the ensemble kernel address every member's sphere ``i`` with one contiguous slice of a
  batch-minor array, about 3x faster on CPU than a per-member order (a scatter). Set
  ``independent_orders=True`` in :func:`ensemble_sweep` for fully independent members.
* ``checkerboard``: the box is cut into cells of side ``>= d_max`` (an even number on periodic
  axes), the grid is shifted by a random vector each sweep, and the cells are coloured by the
  parities of their indices (8 colours). Colours are visited in a random order; within one colour
  every cell moves one of its spheres at a time, in parallel across cells, each sphere of the cell
  once, in random order. A trial that leaves its cell is rejected, so same-colour cells (one full
  cell apart) never interact and the parallel moves are exactly sequential moves. Each sphere gets
  one trial per sweep. This is HOOMD-blue's HPMC scheme; it parallelises over cells (GPU).

The simple O(N^2) reference :func:`reference_sweep` (NumPy, float64, all pairs, no neighbour list)
consumes the same random numbers as :func:`sequential_sweep`; the tests check the two produce the
same trajectory.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import neighbours as nbr_lib
from . import rng as rng_lib
from . import space
from .scene import check_allocation
from .state import (
    ERROR_CELL_OVERFLOW,
    ERROR_MAX_MOVE,
    ERROR_NONFINITE,
    PackingState,
    SweepInfo,
    SweepParams,
    default_params,
)

__all__ = [
    "Sampler",
    "metropolis",
    "init",
    "ensemble_init",
    "sweep_randomness",
    "ensemble_randomness",
    "sequential_sweep",
    "checkerboard_sweep",
    "ensemble_sweep",
    "maybe_rebuild",
    "reference_sweep",
    "potential_energy",
    "member_arrays",
]


GATHER_BLOCK = 32
# No early exit: a lax.cond that skips the neighbour gather of a rejected uphill move (B = 1)
# was measured 2.7-5x *slower* per trial at N = 1000 and 16 000 (XLA:CPU copies the carried
# position array into the conditional's operands on every step), so every trial runs the same
# straight-line code (experiments/profile_sweep.py).


class Sampler(NamedTuple):
    """A pair of pure functions for one packing (blackjax style).

    ``init(rng_key, scene, positions, active=None, spec=None) -> PackingState``;
    ``step(rng_key, state, params=None, order_key=None) -> (PackingState, SweepInfo)``.
    """

    init: callable
    step: callable


# ----------------------------------------------------------------------------- per-member data
def member_arrays(scene, batch: int, diameters=None, masses=None):
    """Per-member diameters and gravity weights ``m_i / (m_ref d_ref)``, each (B, N).

    ``diameters``/``masses`` may be (N,) or (B, N) to give members different sizes (padded scans).
    """
    dtype = scene.float_dtype
    d = scene.diameters if diameters is None else jnp.asarray(diameters, dtype)
    m = scene.masses if masses is None else jnp.asarray(masses, dtype)
    d = jnp.broadcast_to(d, (batch, scene.num_spheres)).astype(dtype)
    m = jnp.broadcast_to(m, (batch, scene.num_spheres)).astype(dtype)
    return d, m / scene.reference_diameter.astype(dtype)


def potential_energy(scene, positions, active, weights, gravity_strength):
    """``U / (m_ref g d_ref)`` of one packing: ``g sum_i w_i z_i`` over active spheres."""
    if not scene.has_gravity:
        return jnp.zeros(positions.shape[:-2], positions.dtype)
    z = positions[..., 2]
    return gravity_strength * jnp.sum(jnp.where(active, weights * z, 0.0), axis=-1)


# ----------------------------------------------------------------------------- randomness
def _uniform_symmetric(bits, dtype):
    """Map uint32 bits to a float uniform in the open interval (-1, 1)."""
    if dtype == jnp.float64:
        return (bits.astype(jnp.float64) + 0.5) * (2.0**-31) - 1.0
    # 23 bits: k + 1/2 over 2^23, minus 1; exact in float32 and never +-1.
    return (jax.lax.shift_right_logical(bits, jnp.uint32(9)).astype(jnp.float32) + 0.5) * (2.0**-22) - 1.0


def _cube_uniform(key, n, dtype):
    """(n, 3) uniform in the open cube (-1, 1)^3.

    float32: 21 bits per component from two uint32 words per point (the resolution, 2^-20 of the
    move, is finer than float32 spacing of the coordinates themselves); float64: 32 bits each.
    """
    if dtype == jnp.float64:
        return _uniform_symmetric(jax.random.bits(key, (n, 3), jnp.uint32), dtype)
    words = jax.random.bits(key, (n, 2), jnp.uint32)
    a, b = words[:, 0], words[:, 1]
    shift = jnp.uint32(11)
    x = jax.lax.shift_right_logical(a, shift)
    y = jax.lax.shift_right_logical(b, shift)
    z = jax.lax.shift_left(a & jnp.uint32(0x7FF), jnp.uint32(10)) | (b & jnp.uint32(0x3FF))
    k = jnp.stack([x, y, z], axis=1).astype(jnp.float32)
    return (k + 0.5) * (2.0**-20) - 1.0


def _log_uniform(bits, dtype):
    """log of a uniform in (0, 1) (never log 0)."""
    if dtype == jnp.float64:
        u = (bits.astype(jnp.float64) + 0.5) * (2.0**-32)
    else:
        u = (jax.lax.shift_right_logical(bits, jnp.uint32(8)).astype(jnp.float32) + 0.5) * (2.0**-24)
    return jnp.log(u)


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
    displacement = jnp.asarray(max_move, dtype) * _cube_uniform(
        rng_lib.stream(member_key, sweep, rng_lib.STREAM_TRIAL), n, dtype)
    if scene.thermal and scene.has_gravity:
        abits = jax.random.bits(rng_lib.stream(member_key, sweep, rng_lib.STREAM_ACCEPT), (n,), jnp.uint32)
        log_u = _log_uniform(abits, dtype)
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


def _wall_bounds(scene, radius, dtype):
    """Lower/upper bounds of a centre with the given radius, shape radius.shape + (3,).

    Returns ``None`` when the scene has no wall at all (fully periodic bulk)."""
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


# ----------------------------------------------------------------------------- sequential kernel
def _sequential_core(scene, order, displacement, log_u, positions, active, neighbours, diameters,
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
    contact2 = None if poly else (diameters[0, 0] ** 2).astype(dtype)
    bounds = None
    if not poly:
        bounds = _wall_bounds(scene, 0.5 * diameters[0, 0], dtype)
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
            dr = others - trial[None]
            if any_periodic:
                dr = space.minimum_image_kernel(dr, side[None], inverse_side[None])
            r2 = jnp.sum(dr * dr, axis=1)  # (N + 1,) + tail
            if poly:
                contact = 0.5 * (x["d_i"][None] + diam_all)
                close = r2 < contact * contact
            else:
                close = r2 < contact2
            not_self = (slot_ids != i).reshape((n + 1,) + (1,) * len(tail))
            return jnp.any(close & present & not_self, axis=0)

        def overlaps(trial):
            if all_pairs:
                return overlaps_all_pairs(trial)
            # Neighbours in blocks of at most GATHER_BLOCK: XLA:CPU's gather fusion is several
            # times slower per element beyond about 100 gathered elements (measured: 0.62 ms per
            # 1000 trials at K = 32, 2.3 ms at K = 40).
            overlap = jnp.zeros(tail, bool)
            flat_1d = flat.reshape(-1)
            for lo_k in range(0, num_neighbours, GATHER_BLOCK):
                hi_k = min(num_neighbours, lo_k + GATHER_BLOCK)
                ids = x["nbr"][lo_k:hi_k]  # (k,) + tail
                index = 3 * ids[:, None] + axis3.reshape((1, 3) + (1,) * len(tail))
                if batch > 1:
                    index = index * batch + member
                others = flat_1d[index]  # (k, 3) + tail
                dr = others - trial[None]
                if any_periodic:
                    dr = space.minimum_image_kernel(dr, side[None], inverse_side[None])
                r2 = jnp.sum(dr * dr, axis=1)  # (k, B)
                if poly:
                    d_j = diam_flat[ids * batch + member if batch > 1 else ids]
                    contact = 0.5 * (x["d_i"][None] + d_j)
                    overlap |= jnp.any(r2 < contact * contact, axis=0)
                else:
                    overlap |= jnp.any(r2 < contact2, axis=0)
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
            b = _wall_bounds(scene, 0.5 * x["d_i"], dtype)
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


def _apply_lift(scene, state: PackingState, params: SweepParams):
    """Rigid upward translation (shake); the reference positions move with it (pair distances and
    hence the Verlet list are unchanged by a rigid translation)."""
    if not scene.has_floor:
        return state
    lift = jnp.where(params.frozen, 0.0, params.lift)
    shift = jnp.zeros(state.positions.shape[:-2] + (1, 3), state.positions.dtype)
    shift = shift.at[..., 0, 2].set(lift)
    active = state.active[..., None]
    return state._replace(
        positions=jnp.where(active, state.positions + shift, state.positions),
        reference_positions=jnp.where(active, state.reference_positions + shift,
                                      state.reference_positions),
    )


def _info(scene, old_state, new_positions, active, weights, accepted, params, rebuilt):
    dtype = new_positions.dtype
    attempted = jnp.where(params.frozen, 0, jnp.sum(active.astype(jnp.int32), axis=-1))
    z = new_positions[..., 2]
    big = jnp.asarray(jnp.finfo(dtype).max, dtype)
    return SweepInfo(
        accepted=accepted,
        attempted=attempted.astype(jnp.int32),
        potential_energy=potential_energy(scene, new_positions, active, weights, params.gravity_strength),
        z_min=jnp.min(jnp.where(active, z, big), axis=-1),
        z_max=jnp.max(jnp.where(active, z, -big), axis=-1),
        rebuilt=rebuilt,
    )


def _finish(state, new_positions, sweep_increment=1):
    finite = jnp.all(jnp.isfinite(new_positions), axis=(-1, -2))
    error = state.error | jnp.where(finite, 0, ERROR_NONFINITE).astype(jnp.int32)
    return state._replace(positions=new_positions, sweep=state.sweep + sweep_increment, error=error)


def sequential_sweep(scene, order_key, member_keys, state: PackingState, params: SweepParams,
                     diameters, weights, rebuilt=None, randomness=None):
    """One sequential sweep of B members sharing a visiting order (batched state, leading B).

    The neighbour list must be valid for this sweep (see :func:`maybe_rebuild`).

    Args:
        scene: the scene; order_key: the ensemble's order key; member_keys: (B,) keys.
        state: batched :class:`PackingState`; params: :class:`SweepParams` with (B,) leaves.
        diameters, weights: (B, N) from :func:`member_arrays`.
        rebuilt: optional (B,) bool to report in the info.
        randomness: optional ``ensemble_randomness(scene, order_key, member_keys, state.sweep[0],
            params.max_move)``, drawn ahead by the caller (default: drawn here).
    """
    state = _apply_lift(scene, state, params)
    if randomness is None:
        randomness = ensemble_randomness(scene, order_key, member_keys, state.sweep[0], params.max_move)
    order, displacement, log_u = randomness
    new_positions, accepted = _sequential_core(scene, order, displacement, log_u, state.positions,
                                               state.active, state.neighbours, diameters, weights,
                                               params)
    if rebuilt is None:
        rebuilt = jnp.zeros(accepted.shape, bool)
    info = _info(scene, state, new_positions, state.active, weights, accepted, params, rebuilt)
    return _finish(state, new_positions), info


# ----------------------------------------------------------------------------- checkerboard kernel
class CheckerboardSpec(NamedTuple):
    """Static shape of the checkerboard cell table: spheres per cell."""

    cell_capacity: int


def checkerboard_capacity(scene, positions) -> int:
    """Host estimate of the spheres per checkerboard cell (with margin)."""
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, scene.num_spheres, 3)
    grid = scene.cell_grid
    box = np.asarray(scene.box, np.float64)
    height = scene.insertion_height
    extent = np.array([box[0], box[1], box[2] if scene.periodic[2] else height])
    side = extent / np.asarray(grid)
    worst = 1
    for member in pos:
        c = np.floor(space.wrap_numpy(member, box, scene.periodic) / side).astype(np.int64)
        c = np.clip(c, 0, np.asarray(grid) - 1)
        flat = (c[:, 0] * grid[1] + c[:, 1]) * grid[2] + c[:, 2]
        worst = max(worst, int(np.bincount(flat).max()))
    d_min = float(np.min(np.asarray(scene.diameters)))
    dense = 0.74 * float(np.prod(side)) / (math.pi / 6.0 * d_min**3)
    capacity = int(min(scene.num_spheres, math.ceil(max(1.5 * worst, dense)) + 1))
    # Every member holds a (cells + 1, capacity) int32 table and the sweep scans 8 x capacity
    # colour steps over a (cells / 8) row of cells: refuse what cannot fit before compiling.
    cells = math.prod(grid) + 1
    check_allocation("cell_grid", 4.0 * len(pos) * cells * capacity * 2,
                     f"the checkerboard has {cells - 1} cells ({grid[0]} x {grid[1]} x {grid[2]}) of "
                     f"{capacity} slots for {len(pos)} member(s); use strategy 'sequential', fewer "
                     f"members, or a larger diameter")
    return capacity


def _colour_tables(grid):
    """(8, M) cell ids of each colour (padding = num_cells) and M."""
    ids = np.arange(grid[0] * grid[1] * grid[2]).reshape(grid)
    cx, cy, cz = np.meshgrid(*(np.arange(g) for g in grid), indexing="ij")
    colour = (cx % 2) * 4 + (cy % 2) * 2 + (cz % 2)
    tables = [ids[colour == c] for c in range(8)]
    width = max(1, max(len(t) for t in tables))
    out = np.full((8, width), ids.size, dtype=np.int32)
    for c, t in enumerate(tables):
        out[c, : len(t)] = t
    return out, width


def checkerboard_sweep_one(scene, cell_capacity: int, member_key, state: PackingState,
                           params: SweepParams, diameters, weights):
    """One checkerboard sweep of ONE packing (vmap it for ensembles).

    Args:
        scene: the scene; cell_capacity: static spheres per cell.
        member_key: this member's key; state: unbatched PackingState; params: scalar leaves.
        diameters, weights: (N,).

    Returns:
        ``(new_positions (N, 3), accepted (), cell_overflow_error ())``.
    """
    n = scene.num_spheres
    dtype = state.positions.dtype
    grid = scene.cell_grid
    num_cells = grid[0] * grid[1] * grid[2]
    sweep = state.sweep
    box = scene.box.astype(dtype)
    height = box[2]
    if scene.has_ceiling:
        height = jnp.minimum(height, scene.ceiling_height.astype(dtype))
    extent = jnp.stack([box[0], box[1], height])
    width = extent / jnp.asarray(grid, dtype)
    side, inverse_side = space.periodic_sides(scene.box, scene.periodic, dtype)
    periodic = jnp.asarray(scene.periodic)
    grid_arr = jnp.asarray(grid, jnp.int32)

    shift = width * jax.random.uniform(rng_lib.stream(member_key, sweep, rng_lib.STREAM_SHIFT), (3,), dtype)
    colour_order = jax.random.permutation(rng_lib.stream(member_key, sweep, rng_lib.STREAM_COLOUR), 8)
    displacement = params.max_move.astype(dtype) * _cube_uniform(
        rng_lib.stream(member_key, sweep, rng_lib.STREAM_TRIAL), n, dtype)
    if scene.thermal and scene.has_gravity:
        abits = jax.random.bits(rng_lib.stream(member_key, sweep, rng_lib.STREAM_ACCEPT), (n,), jnp.uint32)
        threshold = -params.temperature * _log_uniform(abits, dtype)
    tie = jax.random.bits(rng_lib.stream(member_key, sweep, rng_lib.STREAM_CELL_ORDER), (n,), jnp.uint32)

    def cell_coords(x):
        shifted = x - shift
        c = jnp.floor(space.wrap_kernel(shifted, side, inverse_side) / width).astype(jnp.int32)
        return jnp.where(periodic, jnp.mod(c, grid_arr), jnp.clip(c, 0, grid_arr - 1))

    def cell_id(c):
        return (c[..., 0] * grid[1] + c[..., 1]) * grid[2] + c[..., 2]

    active = state.active & ~params.frozen
    coords = cell_coords(state.positions)
    cells = jnp.where(active, cell_id(coords), num_cells)
    # Sort by (cell, random tie) -> random order of the spheres inside each cell.
    order = jnp.lexsort((tie, cells))
    sorted_cells = cells[order]
    first = jnp.searchsorted(sorted_cells, jnp.arange(num_cells + 1, dtype=jnp.int32))
    rank = jnp.arange(n, dtype=jnp.int32) - first[jnp.minimum(sorted_cells, num_cells)]
    table = jnp.full((num_cells + 1, cell_capacity), n, dtype=jnp.int32)
    table = table.at[sorted_cells, rank].set(order.astype(jnp.int32), mode="drop")
    per_cell = first[1:] - first[:-1]
    error = jnp.where(jnp.any(per_cell > cell_capacity), ERROR_CELL_OVERFLOW, 0).astype(jnp.int32)

    colour_cells_np, width_m = _colour_tables(grid)
    colour_cells = jnp.asarray(colour_cells_np)
    steps_colour = jnp.repeat(colour_order.astype(jnp.int32), cell_capacity)
    steps_slot = jnp.tile(jnp.arange(cell_capacity, dtype=jnp.int32), 8)

    poly = not scene.monodisperse
    radius = 0.5 * diameters.astype(dtype)
    bounds = _wall_bounds(scene, radius, dtype)  # (N, 3) each or None
    contact_mono = (diameters[0] ** 2).astype(dtype)
    diam_pad = jnp.concatenate([diameters.astype(dtype), jnp.zeros((1,), dtype)])
    flat0 = jnp.concatenate([state.positions, jnp.full((1, 3), jnp.nan, dtype)]).reshape(-1)
    nbrs = state.neighbours
    axis3 = jnp.arange(3, dtype=jnp.int32)
    w = weights.astype(dtype) * params.gravity_strength
    ez = jnp.asarray([0.0, 0.0, 1.0], dtype)

    def body(carry, x):
        flat, accepted = carry
        colour, slot = x
        cells_now = colour_cells[colour]  # (M,)
        sphere = table[cells_now, slot]  # (M,), n = empty
        valid = sphere < n
        safe = jnp.minimum(sphere, n - 1)
        own = 3 * sphere[:, None] + axis3[None, :]
        old = flat[own]  # (M, 3)
        trial = old + displacement[safe]
        trial = space.wrap_kernel(trial, side, inverse_side)
        same_cell = jnp.all(cell_coords(trial) == cell_coords(jnp.where(valid[:, None], old, 0.0)), axis=1)
        nb = nbrs[safe]  # (M, K)
        others = flat[3 * nb[..., None] + axis3]  # (M, K, 3)
        dr = space.minimum_image_kernel(others - trial[:, None, :], side, inverse_side)
        r2 = jnp.sum(dr * dr, axis=-1)
        if poly:
            contact = 0.5 * (diameters[safe][:, None] + diam_pad[nb])
            overlap = jnp.any(r2 < contact * contact, axis=1)
        else:
            overlap = jnp.any(r2 < contact_mono, axis=1)
        ok = valid & same_cell & ~overlap & active[safe]
        if bounds is not None:
            ok &= ~jnp.any((trial < bounds[0][safe]) | (trial > bounds[1][safe]), axis=1)
        if scene.has_gravity:
            d_energy = (trial - old) * ez * w[safe][:, None]
            if scene.thermal:
                uphill = (d_energy > 0) & (d_energy >= threshold[safe][:, None])
            else:
                uphill = d_energy > 0
            ok &= ~jnp.any(uphill, axis=1)
        new = jnp.where(ok[:, None], trial, old)
        target = jnp.where(valid[:, None], own, 3 * (n + 1))  # out of range -> dropped
        flat = flat.at[target].set(new, mode="drop", unique_indices=True)
        return (flat, accepted + jnp.sum(ok, dtype=jnp.int32)), None

    (flat, accepted), _ = jax.lax.scan(body, (flat0, jnp.zeros((), jnp.int32)), (steps_colour, steps_slot))
    return flat[: 3 * n].reshape(n, 3), accepted, error


def checkerboard_sweep(scene, cell_capacity, member_keys, state, params, diameters, weights,
                       rebuilt=None):
    """Checkerboard sweep of B members (vmapped single-packing kernel)."""
    state = _apply_lift(scene, state, params)
    new_positions, accepted, error = jax.vmap(
        lambda k, s, p, d, w: checkerboard_sweep_one(scene, cell_capacity, k, s, p, d, w)
    )(member_keys, state, params, diameters, weights)
    if rebuilt is None:
        rebuilt = jnp.zeros(accepted.shape, bool)
    info = _info(scene, state, new_positions, state.active, weights, accepted, params, rebuilt)
    state = _finish(state, new_positions)
    return state._replace(error=state.error | error), info


# ----------------------------------------------------------------------------- neighbour upkeep
def maybe_rebuild(scene, spec: nbr_lib.NeighbourSpec, state: PackingState, params: SweepParams,
                  diameters=None):
    """Rebuild the Verlet list of each member that needs it, before a sweep.

    A ``lax.cond`` whose predicate is batched runs both branches (it becomes a select), so the
    members are visited by a ``lax.scan`` with a scalar ``cond`` each: only members whose list may
    miss a contact pay for a build. The whole scan sits behind one more scalar ``cond`` on "any
    member", so sweeps without rebuilds pay nothing. Rebuilding never changes a trajectory.
    """
    if spec.capacity == 0:
        # All pairs: no list to keep valid, and no skin limits delta.
        return state, jnp.zeros(state.sweep.shape, bool)
    if diameters is None:
        diameters = jnp.broadcast_to(scene.diameters, state.active.shape)
    need = jax.vmap(lambda s, m, d: nbr_lib.needs_rebuild(scene, s.positions, s.reference_positions,
                                                           s.active, m, d))(state, params.max_move, diameters)
    # A delta the member's skin cannot cover would leave even a fresh list invalid during the
    # sweep: flag it (the driver raises) instead of risking a missed contact.
    too_large = jax.vmap(lambda a, m, d: nbr_lib.move_too_large(scene, a, m, d))(
        state.active, params.max_move, diameters) & ~params.frozen
    state = state._replace(error=state.error | jnp.where(too_large, ERROR_MAX_MOVE, 0).astype(jnp.int32))

    def rebuild_one(member):
        st, d = member
        neighbours, error = nbr_lib.build(scene, st.positions, st.active, spec, d)
        return st._replace(neighbours=neighbours, reference_positions=st.positions, error=st.error | error)

    def visit(carry, member):
        st, d, flag = member
        return carry, jax.lax.cond(flag, rebuild_one, lambda m: m[0], (st, d))

    def rebuild_some(st):
        return jax.lax.scan(visit, None, (st, diameters, need))[1]

    state = jax.lax.cond(jnp.any(need), rebuild_some, lambda st: st, state)
    return state, need


def ensemble_sweep(scene, spec, order_key, member_keys, state, params, diameters, weights, *,
                   cell_capacity: int = 0, independent_orders: bool = False, randomness=None):
    """Rebuild the lists if needed, then one sweep of every member with the scene's strategy.

    ``randomness`` (sequential strategy, shared order only): the sweep's
    :func:`ensemble_randomness`, drawn ahead by the caller.
    """
    if randomness is not None and (scene.strategy != "sequential" or independent_orders):
        raise ValueError("randomness: only the sequential strategy with a shared visiting order takes "
                         "random numbers drawn ahead")
    state, rebuilt = maybe_rebuild(scene, spec, state, params, diameters)
    if scene.strategy == "checkerboard":
        return checkerboard_sweep(scene, cell_capacity, member_keys, state, params, diameters, weights,
                                  rebuilt)
    if independent_orders:
        def one(key, st, par, d, w, rb):
            batched = jax.tree_util.tree_map(lambda v: v[None], (st, par, d, w, rb))
            new_state, info = sequential_sweep(scene, key, key[None], *batched)
            return jax.tree_util.tree_map(lambda v: v[0], (new_state, info))

        return jax.vmap(one)(member_keys, state, params, diameters, weights, rebuilt)
    return sequential_sweep(scene, order_key, member_keys, state, params, diameters, weights, rebuilt,
                            randomness)


# ----------------------------------------------------------------------------- init / single packing
@functools.partial(jax.jit, static_argnames=("spec",))
def build_batch_lists(scene, positions, active, diameters, *, spec):
    """Lists of a batch (module level, so it compiles once per scene statics, spec and B)."""
    return jax.vmap(lambda p, a, d: nbr_lib.build(scene, p, a, spec, d))(positions, active, diameters)


def ensemble_init(scene, positions, active=None, spec: Optional[nbr_lib.NeighbourSpec] = None,
                  diameters=None, all_pairs=None):
    """Batched initial state from (B, N, 3) positions (host side: allocates the capacities).

    Returns:
        ``(state, spec)``: a PackingState with leading axis B and the static NeighbourSpec.
    """
    dtype = scene.float_dtype
    pos = jnp.asarray(positions, dtype)
    if pos.ndim == 2:
        pos = pos[None]
    batch = pos.shape[0]
    if active is None:
        act = jnp.ones((batch, scene.num_spheres), bool)
    else:
        act = jnp.broadcast_to(jnp.asarray(active, bool), (batch, scene.num_spheres))
    diam = jnp.broadcast_to(jnp.asarray(scene.diameters if diameters is None else diameters, dtype),
                            (batch, scene.num_spheres))
    if spec is None:
        spec = nbr_lib.allocate(scene, np.asarray(pos), np.asarray(act), diameters=np.asarray(diam),
                                all_pairs=all_pairs)
    neighbours, error = build_batch_lists(scene, pos, act, diam, spec=spec)
    state = PackingState(
        positions=pos,
        active=act,
        neighbours=neighbours,
        reference_positions=pos,
        sweep=jnp.zeros((batch,), jnp.int32),
        error=error,
    )
    return state, spec


def init(rng_key, scene, positions, active=None, spec=None) -> PackingState:
    """Initial state of ONE packing (the key is unused: the start is given; kept for the API)."""
    del rng_key
    state, _ = ensemble_init(scene, positions, active, spec)
    return jax.tree_util.tree_map(lambda v: v[0], state)


def metropolis(scene, spec: Optional[nbr_lib.NeighbourSpec] = None, cell_capacity: int = 0) -> Sampler:
    """The blackjax-style ``Sampler(init, step)`` for one packing of ``scene``.

    ``step(rng_key, state, params=None, order_key=None)`` rebuilds the neighbour list if needed and
    makes one sweep. ``order_key`` defaults to ``rng_key`` (distinct streams); pass the ensemble's
    order key to reproduce one member of an ensemble. For many packings use :mod:`hsjax.run`,
    whose ensemble kernel is faster than ``vmap(step)``.
    """
    spec_box = {"spec": spec}

    def init_fn(rng_key, scene_, positions, active=None, spec_=None):
        state, allocated = ensemble_init(scene_, positions, active, spec_ or spec_box["spec"])
        spec_box["spec"] = allocated
        return jax.tree_util.tree_map(lambda v: v[0], state)

    def step_fn(rng_key, state, params=None, order_key=None):
        if params is None:
            params = default_params(scene)
        if spec_box["spec"] is None:
            raise ValueError("step: call init first (it allocates the neighbour capacity)")
        order_key = rng_key if order_key is None else order_key
        batched = jax.tree_util.tree_map(lambda v: jnp.asarray(v)[None], (state, params))
        d, w = member_arrays(scene, 1)
        capacity = cell_capacity
        if scene.strategy == "checkerboard" and capacity == 0:
            capacity = checkerboard_capacity(scene, np.asarray(state.positions))
        new_state, info = ensemble_sweep(scene, spec_box["spec"], order_key, jnp.asarray(rng_key)[None],
                                         batched[0], batched[1], d, w, cell_capacity=capacity)
        return jax.tree_util.tree_map(lambda v: v[0], (new_state, info))

    return Sampler(init=init_fn, step=step_fn)


# ----------------------------------------------------------------------------- reference
def reference_sweep(scene, order, displacement, log_u, positions, active=None, params=None):
    """Plain O(N^2) NumPy float64 sequential sweep with given random numbers (tests only).

    Checks each trial against every other sphere by minimum image; no neighbour list, no cells.

    Returns:
        ``(new_positions (N, 3), accepted)``.
    """
    pos = np.array(positions, dtype=np.float64, copy=True)
    n = pos.shape[0]
    act = np.ones(n, bool) if active is None else np.asarray(active, bool)
    params = params or default_params(scene)
    diam = np.asarray(scene.diameters, np.float64)
    weights = np.asarray(scene.masses, np.float64) / float(scene.reference_diameter)
    box = np.asarray(scene.box, np.float64)
    t_star = float(params.temperature)
    g = float(params.gravity_strength)
    ceiling = float(scene.ceiling_height)
    accepted = 0
    for step, i in enumerate(np.asarray(order)):
        if not act[i] or bool(params.frozen):
            continue
        old = pos[i].copy()
        trial = space.wrap_numpy(old + np.asarray(displacement[step], np.float64), box, scene.periodic)
        r = 0.5 * diam[i]
        if scene.has_floor and trial[2] < r:
            continue
        if scene.has_ceiling and trial[2] > ceiling - r:
            continue
        if any((not scene.periodic[a]) and (trial[a] < r or trial[a] > box[a] - r) for a in range(2)):
            continue
        dr = space.minimum_image_numpy(pos - trial, box, scene.periodic)
        r2 = np.sum(dr * dr, axis=1)
        contact = 0.5 * (diam[i] + diam)
        clash = (r2 < contact * contact) & act
        clash[i] = False
        if clash.any():
            continue
        if scene.has_gravity:
            d_energy = g * weights[i] * (trial[2] - old[2])
            if d_energy > 0:
                if not scene.thermal or not (d_energy < -t_star * float(log_u[step])):
                    continue
        pos[i] = trial
        accepted += 1
    return pos, accepted
