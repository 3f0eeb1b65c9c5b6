"""Trial moves per second of the sampler on the thesis pour scene.

Measures, for the sequential and checkerboard strategies, float32 and float64, and ensembles of
B = 1, 16 and 64 packings, the rate of trial moves on

* ``settled``: the settled bed of the thesis scene (N = 1000, d = 0.3, 3 x 3 floor), the regime in
  which a pour spends nearly all of its sweeps;
* ``settling``: the first sweeps after random insertion (the falling gas, where the Verlet lists
  are rebuilt often).

Each figure is the median of ``--repeats`` timed runs of ``--sweeps`` sweeps after a warm-up run
with exactly the same shapes and static values (so no timed call compiles). Ratios are against
HOOMD-blue HPMC's 2e6 trial moves / s on one core of this kind of machine (performance.md).

    python3 experiments/bench_sampler.py            # full table
    python3 experiments/bench_sampler.py --quick    # B = 1 and 16, float32, sequential only
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import statistics
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)  # float64 rows; float32 scenes stay float32

import numpy as np  # noqa: E402

from hsjax import initial, protocols, run  # noqa: E402
from hsjax.scene import thesis_scene  # noqa: E402

HOOMD_ONE_CORE = 2.0e6
HERE = os.path.dirname(os.path.abspath(__file__))


def settled_bed(path, sweeps=20000):
    """A settled thesis bed (cached): random insertion, then `sweeps` athermal sweeps."""
    if os.path.exists(path):
        return np.load(path)
    scene = thesis_scene()
    ens = run.make_ensemble(scene, initial.random_insertion(scene, 0)[None], seed=0)
    res = run.run_sweeps(ens, sweeps, chunk=500)
    pos = np.asarray(res.ensemble.state.positions[0], np.float64)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    np.save(path, pos)
    return pos


def measure(scene, starts, sweeps, repeats, chunk):
    rates = []
    for r in range(repeats + 1):
        ens = run.make_ensemble(scene, starts, seed=100 + r)
        res = run.run_sweeps(ens, sweeps, chunk=chunk, warmup=(r == 0))
        if r > 0:
            rates.append(res.trial_moves_per_second)
        acceptance = res.infos["accepted"].sum() / max(1, res.trial_moves)
        rebuilds = int(res.infos["rebuilt"][:, 0].sum())
    return statistics.median(rates), acceptance, rebuilds, ens.spec.capacity


def switches(args):
    """Speed of each compile-time switch, as ratios within one run (B = 16, settled thesis bed)."""
    bed = settled_bed(os.path.join(HERE, "results", "thesis_settled_bed.npy"))
    small = np.where(np.arange(1000) % 2 == 0, 0.3, 0.297)  # polydisperse, still overlap-free
    variants = [
        ("baseline: gravity, athermal, monodisperse, no walls", {}),
        ("thermal (T* = 0.01): acceptance randomness", dict(temperature=0.01)),
        ("no gravity", dict(gravity=False)),
        ("polydisperse contact table", dict(diameter=None, diameters=small)),
        ("side walls in x (not periodic)", dict(periodic=(False, True, False))),
        ("ceiling at z = 5", dict(ceiling=5.0)),
    ]
    batch = 16
    starts = np.repeat(bed[None], batch, axis=0)
    base_rate = None
    print(f"{'switch':55s} {'trial/s':>10s} {'ratio':>6s}")
    for label, changes in variants:
        # The same skin for every variant (a scene without gravity would default to a thicker one),
        # so that each row differs from the baseline by its switch only.
        scene = thesis_scene(**changes, neighbour_skin=thesis_scene().neighbour_skin)
        st = starts
        if not scene.periodic[0]:
            # keep the bed legal against the new walls: drop spheres... instead clamp into (r, L - r)
            st = starts.copy()
            st[..., 0] = np.clip(st[..., 0], 0.15, 3.0 - 0.15)
            report = initial.check_configuration(scene, st[0])
            if report["overlaps"]:
                print(f"{label:55s} skipped (clamping made {report['overlaps']} overlaps)")
                continue
        rate, _, _, _ = measure(scene, st, args.sweeps, args.repeats, chunk=min(args.sweeps, 100))
        base_rate = base_rate or rate
        print(f"{label:55s} {rate:10.3g} {rate / base_rate:6.2f}", flush=True)
    return 0


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--sweeps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default=os.path.join(HERE, "results", "bench_sampler.csv"))
    parser.add_argument("--switches", action="store_true",
                        help="only the cost of each compile-time switch (B = 16, settled bed)")
    args = parser.parse_args(argv)
    if args.switches:
        return switches(args)

    bed = settled_bed(os.path.join(HERE, "results", "thesis_settled_bed.npy"))
    gas = initial.random_insertion(thesis_scene(), 1)
    strategies = ["sequential"] if args.quick else ["sequential", "checkerboard"]
    dtypes = ["float32"] if args.quick else ["float32", "float64"]
    batches = [1, 16] if args.quick else [1, 16, 64]
    rows = []
    print(f"machine: {platform.platform()}, {os.cpu_count()} cpus, jax {jax.__version__} "
          f"({jax.default_backend()})")
    header = f"{'regime':9s} {'strategy':12s} {'dtype':7s} {'B':>4s} {'trial/s':>10s} {'vs HOOMD':>9s} " \
             f"{'accept':>7s} {'rebuilds':>8s} {'K':>3s}"
    print(header)
    for regime, start in (("settled", bed), ("settling", gas)):
        for strategy in strategies:
            for dtype in dtypes:
                for batch in batches:
                    if strategy == "checkerboard" and batch > 16:
                        continue  # gather-bound on CPU; see the note printed below
                    scene = thesis_scene(strategy=strategy, dtype=dtype)
                    starts = np.repeat(start[None], batch, axis=0)
                    sweeps = args.sweeps if strategy == "sequential" else max(20, args.sweeps // 10)
                    rate, acc, rebuilds, capacity = measure(scene, starts, sweeps, args.repeats,
                                                            chunk=min(sweeps, 100))
                    rows.append(dict(regime=regime, strategy=strategy, dtype=dtype, batch=batch,
                                     trial_moves_per_second=rate, ratio_to_hoomd=rate / HOOMD_ONE_CORE,
                                     acceptance=acc, rebuilds=rebuilds, capacity=capacity,
                                     sweeps=sweeps))
                    print(f"{regime:9s} {strategy:12s} {dtype:7s} {batch:4d} {rate:10.3g} "
                          f"{rate / HOOMD_ONE_CORE:9.2f} {acc:7.4f} {rebuilds:8d} {capacity:3d}", flush=True)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
