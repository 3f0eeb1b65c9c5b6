"""All pairs against the Verlet list: trial moves per second of the sequential kernel.

The sequential kernel can test a trial against a Verlet list (gathering the K listed neighbours
of the moving sphere) or against every slot of the packing with no list at all (a dense,
gather-free vector operation; ``capacity = 0`` in :class:`hsjax.neighbours.NeighbourSpec`). The
list costs K gathered coordinates per trial plus a rebuild whenever a sphere has moved half its
skin; all pairs costs N compared coordinates per trial and never rebuilds. This script measures
where one beats the other, on the size-scan family of the thesis (3 x 3 floor, N spheres of
diameter d, T* as given), in two states:

* ``fluid``: straight from random insertion at T* = 15.81 (the thesis's hottest anneal stage),
  where the list is rebuilt before nearly every sweep;
* ``settled``: after 2000 athermal sweeps, where the list is rarely rebuilt.

For each (N, B, state) it prints and writes (``--csv``) the median microseconds per trial move of
both kernels (``profile_sweep.time_chunk``: one ``run.run_chunk``, compiled with the exact shapes
before timing) and the fraction of sweeps that rebuilt the list. The two kernels are bit-identical on the same random numbers
(``tests/test_metropolis.py``), so only their cost differs.

    python3 experiments/bench_all_pairs.py [--sweeps 300] [--repeats 3] [--csv experiments/results/all_pairs.csv]
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import sys

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import profile_sweep  # noqa: E402  (the shared timing helper of the experiments)

from hsjax import initial, run  # noqa: E402
from hsjax.scene import Scene  # noqa: E402

SYSTEMS = ((32, 0.9), (64, 0.75), (125, 0.55), (216, 0.45), (343, 0.40))


def us_per_trial(ens, sweeps, repeats, temperature):
    """(median microseconds per trial move, fraction of sweeps that rebuilt the list)."""
    rate, infos = profile_sweep.time_chunk(ens, sweeps, repeats, return_infos=True, temperature=temperature)
    return 1e6 / rate, float(np.mean(np.asarray(infos.rebuilt)))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sweeps", type=int, default=300)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--batches", type=str, default="1,8,32")
    p.add_argument("--csv", type=str, default=None)
    args = p.parse_args(argv)
    batches = [int(b) for b in args.batches.split(",")]
    rows = []
    print(f"# {platform.node()} {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"jax {jax.__version__} {jax.default_backend()}; load average {os.getloadavg()[0]:.2f}")
    print(f"{'N':>5} {'B':>4} {'state':>8} {'verlet us':>10} {'rebuilt':>8} {'all-pairs us':>13} {'ratio':>6}")
    for n, d in SYSTEMS:
        scene = Scene.create(n, (3.0, 3.0, 5.0), d, thermal=True)
        for batch in batches:
            starts = np.stack([initial.random_insertion(scene, s) for s in range(batch)])
            settled = run.run_sweeps(run.make_ensemble(scene, starts, seed=3, all_pairs=False), 2000,
                                     chunk=500).ensemble.state.positions
            for state, pos, temperature in (("fluid", starts, 15.81), ("settled", np.asarray(settled), 0.0)):
                out = {}
                for all_pairs in (False, True):
                    ens = run.make_ensemble(scene, pos, seed=5, all_pairs=all_pairs)
                    out[all_pairs] = us_per_trial(ens, args.sweeps, args.repeats, temperature)
                (us_list, rebuilt), (us_dense, _) = out[False], out[True]
                rows.append(dict(n=n, batch=batch, state=state, verlet_us_per_trial=round(us_list, 4),
                                 verlet_rebuilt_fraction=round(rebuilt, 3),
                                 all_pairs_us_per_trial=round(us_dense, 4),
                                 speedup_all_pairs=round(us_list / us_dense, 3)))
                print(f"{n:>5} {batch:>4} {state:>8} {us_list:>10.3f} {rebuilt:>8.2f} {us_dense:>13.3f} "
                      f"{us_list / us_dense:>6.2f}", flush=True)
    if args.csv:
        os.makedirs(os.path.dirname(os.path.abspath(args.csv)), exist_ok=True)
        with open(args.csv, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    return rows


if __name__ == "__main__":
    main()
