"""What a sweep's random numbers cost, and what the hand-written Threefry saves, in the user's chunk.

The thesis pour (N = 1000, d = 0.3, athermal, delta = 0.05), B = 1 (``--members``), on a bed
settled for ``--settle`` sweeps. Times the chunk ``hsjax run`` executes (``hsjax.run.chunk_body``,
jitted, ``--chunk`` sweeps with the random numbers drawn ahead in blocks, list upkeep, per-sweep
diagnostics) in two builds that differ only in how uint32 random bits are made:

* ``jax.random.bits``: JAX's ``threefry2x32`` primitive;
* ``hsjax.rng.bits``: the same cipher and counter layout written as plain uint32 vector code
  (the default).

Both must end bit-identical, and the bed the chunk ends with must have no overlapping pair and no
centre outside the walls in a float64 recheck (both checked before timing). Also times the draws alone inside a scan (the
visiting order: two sort rounds; the trial displacements), with each way of making the bits.
Rounds alternate so that load changes hit both alike; medians are printed. Compilation excluded.

    python3 experiments/profile_draws.py [--settle 2000] [--chunk 500] [--rounds 7] [--members 1]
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

from hsjax import draws
from hsjax import rng as rng_lib

HERE = os.path.dirname(os.path.abspath(__file__))
OWN_BITS = rng_lib.bits


def jax_bits(key, shape):
    return jax.random.bits(key, tuple(shape), jnp.uint32)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--settle", type=int, default=2000, help="sweeps of the settled state")
    parser.add_argument("--chunk", type=int, default=500, help="sweeps per timed chunk")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--members", type=int, default=1)
    parser.add_argument("--out", default=os.path.join(HERE, "results", "profile_draws.json"))
    args = parser.parse_args(argv)
    for name in ("settle", "chunk", "rounds", "members"):
        if getattr(args, name) < 1:
            parser.error(f"--{name}: expected an integer >= 1, got {getattr(args, name)}")
    scene, ens, chunk = settled_thesis_chunk(args.members, args.settle, args.chunk)
    sweep0 = int(np.asarray(ens.state.sweep)[0])

    def draws_only(sweeps, part):
        def body(total, s):
            if part == "order":
                out = draws.visiting_order(scene, ens.order_key, s)
            else:
                out = draws.trial_draws(scene, ens.member_keys[0], s, scene.max_move)[0]
            return total + jnp.sum(out).astype(jnp.float32), None
        return jax.lax.scan(body, jnp.float32(0), sweeps)[0]

    sweeps = sweep0 + jnp.arange(args.chunk, dtype=jnp.int32)
    calls = {}
    for label, bits in (("jax.random.bits", jax_bits), ("hsjax.rng.bits", OWN_BITS)):
        calls[("chunk", label)] = (traced_with(rng_lib, "bits", bits, chunk), (ens.state,))
        for part in ("order", "trials"):
            calls[(f"draws: {part}", label)] = (traced_with(rng_lib, "bits", bits, lambda s, p=part: draws_only(s, p)),
                                                (sweeps,))
    results = {key: jax.block_until_ready(fn(*a)) for key, (fn, a) in calls.items()}  # compile
    for what in ("chunk", "draws: order", "draws: trials"):
        a, b = (results[(what, lab)] for lab in ("jax.random.bits", "hsjax.rng.bits"))
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            if not np.array_equal(np.asarray(x), np.asarray(y)):
                raise SystemExit(f"{what}: the two ways of making bits disagree")
    # the timed chunk's beds, rechecked in float64: no overlap, no centre outside the walls
    check_beds(scene, results[("chunk", "hsjax.rng.bits")].positions)
    times = {key: [] for key in calls}
    for _ in range(args.rounds):
        for key, (fn, a) in calls.items():
            tick = time.perf_counter()
            jax.block_until_ready(fn(*a))
            times[key].append((time.perf_counter() - tick) / args.chunk)
    rows = []
    for what in ("chunk", "draws: order", "draws: trials"):
        base = float(np.median(times[(what, "jax.random.bits")]))
        for label in ("jax.random.bits", "hsjax.rng.bits"):
            med = float(np.median(times[(what, label)]))
            rows.append(dict(what=what, bits=label, us_per_sweep=round(1e6 * med, 1), speedup=round(base / med, 3)))
            print(f"{what:16s} {label:16s} {1e6 * med:8.1f} us/sweep  {base / med:5.2f}x", flush=True)
    chunk_rows = [r for r in rows if r["what"] == "chunk"]
    print(f"B = {args.members}: trial moves/s {args.members * scene.num_spheres / (chunk_rows[0]['us_per_sweep'] * 1e-6):.3g}"
          f" -> {args.members * scene.num_spheres / (chunk_rows[1]['us_per_sweep'] * 1e-6):.3g}; positions bit-identical, "
          "0 overlaps (float64)")
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    meta = dict(machine=platform.machine(), cpus=os.cpu_count(), load=load, jax=jax.__version__,
                settle=args.settle, chunk=args.chunk, rounds=args.rounds, members=args.members)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as handle:
        json.dump(dict(meta=meta, rows=rows), handle, indent=1)
    print(f"machine: {meta['machine']}, {meta['cpus']} CPUs, load {load}; -> {args.out}")


if __name__ == "__main__":
    main()
