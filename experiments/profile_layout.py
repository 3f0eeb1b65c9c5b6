"""How the compacted kernel stores coordinates for its survivor loop, timed in the user's chunk.

The thesis pour (N = 1000, d = 0.3, athermal, delta = 0.05), one packing, on a bed settled for
``--settle`` sweeps. Times the chunk ``hsjax run`` executes (``hsjax.run.chunk_body``, jitted,
``--chunk`` sweeps: random numbers drawn ahead in blocks, list upkeep, per-sweep diagnostics) in
two builds that differ only in the layout of the coordinates the survivor loop gathers from and
writes to:

* ``rows x, y, z``: a (3, N + 1) array, one row per axis (hsjax's kernel,
  :func:`hsjax.compacted.compacted_sweep`); a block of 32 neighbours is three gathers of 32
  from contiguous rows;
* ``(N, 3) scalars``: the sphere-major (N + 1) x 3 array flattened, each block gathering 96
  scalars at ``3 j + axis`` (the kernel before, kept here as :func:`sphere_major_sweep`).

Both must end bit-identical, and the bed must have no overlapping pair and no centre outside the
walls in a float64 recheck (checked before timing). Rounds alternate so that load changes hit
both alike; the median of the per-round ratios is printed with the medians. Compilation excluded.

    python3 experiments/profile_layout.py [--settle 2000] [--chunk 500] [--rounds 15]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np
from profile_common import check_beds, settled_thesis_chunk, traced_with

from hsjax import compacted, space
from hsjax.rules import contact_squared, inside_contact

HERE = os.path.dirname(os.path.abspath(__file__))
ROWS_SWEEP = compacted.compacted_sweep


def sphere_major_sweep(scene, order, displacement, log_u, positions, active, neighbours, diameters, weights,
                       params):
    """The compacted sweep with sphere-major (N, 3) storage in its survivor loop: the same own-move
    tests and compaction (:func:`hsjax.compacted.survivors`), monodisperse scenes with a periodic
    axis (what this script times)."""
    if not scene.monodisperse or not any(scene.periodic):
        raise ValueError("sphere_major_sweep: only monodisperse scenes with a periodic axis")
    n = positions.shape[0]
    dtype = positions.dtype
    num_neighbours = neighbours.shape[-1]
    side, inverse_side = space.periodic_sides(scene.box, scene.periodic, dtype)
    count, sphere, target = compacted.survivors(scene, order, displacement, log_u, positions, active, diameters,
                                                weights, params)
    flat = jnp.concatenate([positions, jnp.full((1, 3), jnp.nan, dtype)]).reshape(-1)
    nbr_pad = jnp.concatenate([neighbours, jnp.full((1, num_neighbours), n, jnp.int32)])
    axis3 = jnp.arange(3, dtype=jnp.int32)
    contact2 = contact_squared(diameters[0].astype(dtype), dtype)

    def body(s, carry):
        flat, accepted = carry
        i = sphere[s]
        t = target[s]
        row = jax.lax.dynamic_index_in_dim(nbr_pad, i, keepdims=False)
        overlap = jnp.zeros((), bool)
        for lo_k in range(0, num_neighbours, compacted.GATHER_BLOCK):
            nb = row[lo_k:lo_k + compacted.GATHER_BLOCK]
            others = flat[3 * nb[:, None] + axis3[None, :]]
            overlap |= jnp.any(inside_contact(t[None], others, coordinate_axis=-1,
                                              periodic_sides=(side, inverse_side), mono_contact2=contact2))
        ok = ~overlap
        current = jax.lax.dynamic_slice_in_dim(flat, 3 * i, 3)
        flat = jax.lax.dynamic_update_slice_in_dim(flat, jnp.where(ok, t, current), 3 * i, axis=0)
        return flat, accepted + ok.astype(jnp.int32)

    flat, accepted = jax.lax.fori_loop(0, count, body, (flat, jnp.zeros((), jnp.int32)))
    return flat[: 3 * n].reshape(n, 3), accepted


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--settle", type=int, default=2000, help="sweeps of the settled state")
    parser.add_argument("--chunk", type=int, default=500, help="sweeps per timed chunk")
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--out", default=os.path.join(HERE, "results", "profile_layout.json"))
    args = parser.parse_args(argv)
    for name in ("settle", "chunk", "rounds"):
        if getattr(args, name) < 1:
            parser.error(f"--{name}: expected an integer >= 1, got {getattr(args, name)}")
    scene, ens, chunk = settled_thesis_chunk(1, args.settle, args.chunk)

    labels = ("(N, 3) scalars", "rows x, y, z")
    calls = {label: traced_with(compacted, "compacted_sweep", kernel, chunk)
             for label, kernel in zip(labels, (sphere_major_sweep, ROWS_SWEEP))}
    results = {label: jax.block_until_ready(fn(ens.state)) for label, fn in calls.items()}  # compile
    if not np.array_equal(np.asarray(results[labels[0]].positions), np.asarray(results[labels[1]].positions)):
        raise SystemExit("the two layouts disagree")
    check_beds(scene, results[labels[1]].positions)
    times = {label: [] for label in labels}
    for _ in range(args.rounds):
        for label, fn in calls.items():
            tick = time.perf_counter()
            jax.block_until_ready(fn(ens.state))
            times[label].append((time.perf_counter() - tick) / args.chunk)
    ratios = np.asarray(times[labels[0]]) / np.asarray(times[labels[1]])
    rows = [dict(layout=label, us_per_sweep=round(1e6 * float(np.median(times[label])), 1)) for label in labels]
    for row in rows:
        print(f"{row['layout']:16s} {row['us_per_sweep']:8.1f} us/sweep (median of {args.rounds})")
    print(f"per-round speedup of rows x, y, z: median {np.median(ratios):.3f}x (range {ratios.min():.2f}-"
          f"{ratios.max():.2f}); positions bit-identical, 0 overlaps (float64); K = {ens.state.neighbours.shape[-1]}")
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    meta = dict(machine=platform.machine(), cpus=os.cpu_count(), load=load, jax=jax.__version__,
                settle=args.settle, chunk=args.chunk, rounds=args.rounds,
                neighbour_capacity=int(ens.state.neighbours.shape[-1]))
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as handle:
        json.dump(dict(meta=meta, rows=rows, speedup_median=float(np.median(ratios)),
                       speedups=[round(float(r), 3) for r in ratios]), handle, indent=1)
    print(f"machine: {meta['machine']}, {meta['cpus']} CPUs, load {load}; -> {args.out}")


if __name__ == "__main__":
    main()
