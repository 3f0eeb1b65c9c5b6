"""Where the time of a sequential sweep goes, on the settled thesis bed (N = 1000, d = 0.3).

The sequential kernel is a ``lax.scan`` over the N spheres; each step reads the sphere's tables,
gathers its K listed neighbours (in blocks of ``metropolis.GATHER_BLOCK``), tests the trial and
writes the sphere back. This script times one sweep per trial move while varying what a step
does, all on the same bed, in one process (ratios are what to read; absolute figures depend on the
load of the machine):

* the neighbour capacity K (the list's static width: the real largest count, 47 (what
  ``allocate`` picks here), 64, 96, 128), which separates the fixed per-step cost (loop, table
  reads, write-back) from the cost of each gathered block of neighbours;
* the system size (N = 1000 and the 4 x 4 tiling of the bed, N = 16 000): the cost per trial
  must not grow with N;
* the ensemble size B = 1, 4, 16, 64 (the batch-minor kernel vectorises across members);
* one Verlet-list build of the bed, the cost a falling bed pays before nearly every sweep.

The neighbours are gathered in blocks of ``GATHER_BLOCK`` = 32, so the cost rises in steps at
K = 33, 65, 97. Every timed call is preceded by a compiled warm-up with exactly
its shapes.

    python3 experiments/profile_sweep.py [--sweeps 200] [--repeats 3]
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import statistics
import time

import jax
import numpy as np

from hsjax import metropolis as mp
from hsjax import run
from hsjax.scene import thesis_scene

HERE = os.path.dirname(os.path.abspath(__file__))


def time_chunk(ens, sweeps, repeats, return_infos=False, **columns):
    """Median trial moves per second of ``sweeps`` sweeps (one jitted chunk), compile excluded.

    ``columns`` override the sweep table (``run.member_table``, e.g. ``temperature=...``);
    ``return_infos=True`` also returns the last timed chunk's per-sweep infos.
    """
    table = run.member_table(ens, sweeps, **columns)
    jax.block_until_ready(run.run_chunk(ens, table))  # compile with these exact shapes
    rates = []
    for _ in range(repeats):
        tick = time.perf_counter()
        state, _, infos = run.run_chunk(ens, table)
        jax.block_until_ready(state.positions)
        rates.append(float(np.asarray(infos.attempted).sum()) / (time.perf_counter() - tick))
    rate = statistics.median(rates)
    return (rate, infos) if return_infos else rate


def with_capacity(ens, capacity):
    spec = ens.spec._replace(capacity=capacity)
    neighbours, error = run._build_lists(ens.scene, ens.state.positions, ens.state.active, ens.diameters,
                                         spec=spec)
    state = ens.state._replace(neighbours=neighbours, error=error * 0)
    return run.Ensemble(**{**ens.__dict__, "state": state, "spec": spec})


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sweeps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default=os.path.join(HERE, "results", "profile_sweep.csv"))
    args = parser.parse_args(argv)
    bed = np.load(os.path.join(HERE, "results", "thesis_settled_bed.npy"))
    scene = thesis_scene()
    print(f"machine: {platform.platform()}, {os.cpu_count()} cpus, jax {jax.__version__}; "
          f"load average at start {os.getloadavg()}")
    rows = []
    base = run.make_ensemble(scene, bed[None], seed=3)
    print(f"allocated K = {base.spec.capacity}; largest real neighbour count "
          f"{int((np.asarray(base.state.neighbours[0]) < scene.num_spheres).sum(axis=1).max())}; "
          f"gather block {mp.GATHER_BLOCK}")
    real_max = int((np.asarray(base.state.neighbours[0]) < scene.num_spheres).sum(axis=1).max())
    # One Verlet-list build of the bed (what a falling bed pays before nearly every sweep).
    build = lambda: run._build_lists(scene, base.state.positions, base.state.active,  # noqa: E731
                                     base.diameters, spec=base.spec)[0].block_until_ready()
    build()  # compile
    build_times = []
    for _ in range(max(args.repeats, 5)):
        tick = time.perf_counter()
        build()
        build_times.append(time.perf_counter() - tick)
    build_ms = 1e3 * statistics.median(build_times)
    print(f"list build of the bed (K = {base.spec.capacity}, cells {base.spec.grid} x {base.spec.cell_capacity}): "
          f"{build_ms:.2f} ms", flush=True)
    # Only capacities that hold every listed neighbour: a truncated list lets spheres move into
    # unlisted contacts, which makes the bed drift and rebuild every sweep (not a timing probe).
    for capacity in sorted({real_max, base.spec.capacity, 64, 96, 128}):
        ens = with_capacity(base, capacity)
        rate = time_chunk(ens, args.sweeps, args.repeats)
        rows.append(dict(n=1000, batch=1, capacity=capacity, trial_moves_per_second=rate, us_per_trial=1e6 / rate,
                         list_build_ms=build_ms if capacity == base.spec.capacity else ""))
        print(f"N = 1000  B = 1  K = {capacity:3d}: {rate:10.3g} trial/s ({1e6 / rate:.3f} us/trial)", flush=True)
    tiles = np.concatenate([bed + np.array([3.0 * i, 3.0 * j, 0.0]) for i in range(4) for j in range(4)])
    big = run.make_ensemble(thesis_scene(n=16000, box=(12.0, 12.0, 5.0)), tiles[None], seed=3)
    rate = time_chunk(big, max(10, args.sweeps // 10), args.repeats)
    rows.append(dict(n=16000, batch=1, capacity=big.spec.capacity, trial_moves_per_second=rate,
                     us_per_trial=1e6 / rate))
    print(f"N = 16000 B = 1  K = {big.spec.capacity:3d}: {rate:10.3g} trial/s ({1e6 / rate:.3f} us/trial)")
    for batch in (4, 16, 64):
        ens = run.make_ensemble(scene, np.repeat(bed[None], batch, axis=0), seed=3)
        rate = time_chunk(ens, max(20, args.sweeps // 4), args.repeats)
        rows.append(dict(n=1000, batch=batch, capacity=ens.spec.capacity, trial_moves_per_second=rate,
                         us_per_trial=1e6 / rate))
        print(f"N = 1000  B = {batch:2d} K = {ens.spec.capacity:3d}: {rate:10.3g} trial/s aggregate "
              f"({1e6 / rate:.3f} us/trial)", flush=True)
    pts = [(-(-r["capacity"] // mp.GATHER_BLOCK), r["us_per_trial"]) for r in rows
           if r["batch"] == 1 and r["n"] == 1000]
    blocks, t = np.array(pts, float).T
    slope, intercept = np.polyfit(blocks, t, 1)
    print(f"fit (N = 1000, B = 1): us/trial = {intercept:.3f} + {slope:.3f} x (gather blocks of "
          f"{mp.GATHER_BLOCK})  (fixed per-step cost + per block)")
    print(f"load average at end {os.getloadavg()}")
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]), restval="")
        writer.writeheader()
        writer.writerows(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
