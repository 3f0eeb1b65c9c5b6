"""The checkerboard kernel of one packing (HOOMD-blue's HPMC scheme; vmap it for ensembles).

The box is cut into cells of side ``>= d_max`` (an even number on periodic axes), the grid is
shifted by a random vector each sweep, and the cells are coloured by the parities of their
indices (8 colours). Colours are visited in a random order; within one colour every cell moves one
of its spheres at a time, in parallel across cells, each sphere of the cell once, in random order.
A trial that leaves its cell is rejected, so same-colour cells (one full cell apart) never
interact and the parallel moves are exactly sequential moves. Each sphere gets one trial per sweep.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import draws, rules, space
from . import rng as rng_lib
from .scene import check_allocation
from .state import ERROR_CELL_OVERFLOW, PackingState, SweepParams

__all__ = ["CheckerboardSpec", "checkerboard_capacity", "checkerboard_capacity_for_scene", "colour_tables",
           "checkerboard_sweep_one"]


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


def checkerboard_capacity_for_scene(scene) -> int:
    """Spheres per checkerboard cell that no non-overlapping configuration exceeds (+30 %), from
    the scene alone (the densest packing of its smallest spheres in one cell)."""
    grid = scene.cell_grid
    box = np.asarray(scene.box, np.float64)
    extent = np.array([box[0], box[1], box[2] if scene.periodic[2] else scene.insertion_height])
    volume = float(np.prod(extent / np.asarray(grid)))
    d_min = float(np.min(np.asarray(scene.diameters)))
    return int(min(scene.num_spheres, math.ceil(1.3 * 0.7405 * volume / (math.pi / 6.0 * d_min**3)) + 2))


def colour_tables(grid):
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
    displacement = params.max_move.astype(dtype) * draws.cube_uniform(
        rng_lib.stream(member_key, sweep, rng_lib.STREAM_TRIAL), n, dtype)
    if scene.thermal and scene.has_gravity:
        abits = rng_lib.bits(rng_lib.stream(member_key, sweep, rng_lib.STREAM_ACCEPT), (n,))
        threshold = -params.temperature * draws.log_uniform(abits, dtype)
    tie = rng_lib.bits(rng_lib.stream(member_key, sweep, rng_lib.STREAM_CELL_ORDER), (n,))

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

    colour_cells_np, width_m = colour_tables(grid)
    colour_cells = jnp.asarray(colour_cells_np)
    steps_colour = jnp.repeat(colour_order.astype(jnp.int32), cell_capacity)
    steps_slot = jnp.tile(jnp.arange(cell_capacity, dtype=jnp.int32), 8)

    poly = not scene.monodisperse
    radius = 0.5 * diameters.astype(dtype)
    bounds = rules.wall_bounds(scene, radius, dtype)  # (N, 3) each or None
    contact_mono = rules.contact_squared(diameters[0].astype(dtype), dtype)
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
        overlap = jnp.any(rules.inside_contact(  # (M, K)
            trial[:, None, :], others, coordinate_axis=-1, periodic_sides=(side, inverse_side),
            contact=0.5 * (diameters[safe][:, None] + diam_pad[nb]) if poly else None,
            mono_contact2=contact_mono), axis=1)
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
