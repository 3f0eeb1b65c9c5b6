"""Benchmark of hsjax.analysis on a batch of 64 packings of ~1000 spheres.

Packings: blocks of the Baranau-Tallarek jammed packing (../shared/data/baranau-packing, read in
place): 64 blocks of 10.04 x 10.04 x 8 d (x, y, z offsets drawn at random in the periodic cube,
~1000 spheres each, padded to a common N with an ``active`` mask), shifted up by d/2 so that
they sit on a floor, in a slab box (L/2, L/2, 30) periodic in x and y. The blocks are not
periodic-consistent across their x / y seams (a few spheres overlap an image there); that is
irrelevant for timing, which depends on N and the density.

Prints the median wall time of several repeats (after one warm-up call) of each analysis on
the whole batch, of ``analyze_run`` without Voronoi (with its CSV tables and ensemble plots),
and of the Voronoi tessellation per packing.

Usage::

    python3 experiments/bench_analysis.py [--members 64] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from hsjax.analysis import (
    analyze_run,
    bulk_packing_fraction,
    coordination_numbers,
    cumulative_packing_fraction,
    nearest_neighbours,
    packing_fraction_profile,
    radial_distribution,
    segregation,
    spherical_growth_packing_fraction,
    steinhardt_order,
    thesis_radial_distribution,
    voronoi_cells,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "baranau-packing"
SIDE = 20.0823593086113


def make_batch(members: int, seed: int = 0):
    records = np.fromfile(DATA / "packing.xyzd", dtype="<f8").reshape(-1, 4)
    cube = np.mod(records[:, :3], SIDE)
    rng = np.random.default_rng(seed)
    block = np.array([SIDE / 2, SIDE / 2, 8.0])
    blocks = []
    for _ in range(members):
        shifted = np.mod(cube - rng.uniform(0, SIDE, 3), SIDE)
        inside = np.all(shifted < block, axis=1)
        blocks.append(shifted[inside] + [0.0, 0.0, 0.5])
    slots = max(len(b) for b in blocks)
    positions = np.zeros((members, slots, 3))
    active = np.zeros((members, slots), dtype=bool)
    for b, points in enumerate(blocks):
        positions[b, : len(points)] = points
        active[b, : len(points)] = True
    box = np.array([SIDE / 2, SIDE / 2, 30.0])
    return positions, np.ones(slots), box, (True, True, False), active


def median_time(function, repeats: int) -> tuple[float, float]:
    """Median wall and CPU seconds (all threads) of ``repeats`` calls after one warm-up.

    The CPU time is less sensitive than the wall time to other jobs sharing the machine.
    """
    function()  # warm-up (imports, caches)
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        function()
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return statistics.median(wall), statistics.median(cpu)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--members", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    positions, diameters, box, periodic, active = make_batch(args.members)
    counts = active.sum(axis=1)
    common = dict(periodic=periodic, active=active)
    print(
        f"machine: {platform.processor() or platform.machine()}, python "
        f"{platform.python_version()}, numpy {np.__version__}"
    )
    print(f"load average before: {os.getloadavg()[0]:.2f} (2 cores: > 0.5 means other work ran)")
    print(
        f"batch: {args.members} packings, {counts.min()}-{counts.max()} spheres "
        f"(mean {counts.mean():.0f}), box {box.round(3).tolist()}; "
        f"median of {args.repeats} after a warm-up\n"
    )
    heights = np.arange(1, 26) / 3.0
    cases = {
        "bulk packing fraction": lambda: bulk_packing_fraction(positions, diameters, box, **common),
        "phi(z) profile (0.05 d)": lambda: packing_fraction_profile(
            positions, diameters, box, **common
        ),
        "plane growth (25 planes)": lambda: cumulative_packing_fraction(
            positions, diameters, box, heights, **common
        ),
        "spherical growth, corrected": lambda: spherical_growth_packing_fraction(
            positions, diameters, box, **common
        ),
        "spherical growth, thesis": lambda: spherical_growth_packing_fraction(
            positions,
            diameters,
            box,
            **common,
            mode="thesis",
            sample_centre=(box[0] / 2, box[1] / 2, 4.5),
        ),
        "coordination, 3 tolerances": lambda: coordination_numbers(
            positions, diameters, box, **common
        ),
        "coordination + rattler removal": lambda: coordination_numbers(
            positions, diameters, box, **common, remove_rattlers=True
        ),
        "g(r), 0.02 d bins to 4 d": lambda: radial_distribution(
            positions, diameters, box, **common
        ),
        "thesis g_code (all pairs)": lambda: thesis_radial_distribution(
            positions, diameters, box, **common
        ),
        "nearest neighbours": lambda: nearest_neighbours(positions, diameters, box, **common),
        "Steinhardt q4, q6 (12 nn)": lambda: steinhardt_order(positions, diameters, box, **common),
        "segregation": lambda: segregation(positions, diameters, box, **common),
    }
    total = np.zeros(2)
    print(f"  {'':34s} {'wall':>8s}    {'ms/packing':>10s}  {'CPU':>8s}")
    for name, function in cases.items():
        seconds, cpu = median_time(function, args.repeats)
        total += (seconds, cpu)
        print(f"  {name:34s} {seconds:8.3f} s  {1e3 * seconds / args.members:8.1f}    {cpu:8.3f} s")
    print(f"  {'sum of the above':34s} {total[0]:8.3f} s  {'':10s}  {total[1]:8.3f} s")

    with tempfile.TemporaryDirectory() as directory:
        run = Path(directory) / "run"
        run.mkdir()
        np.savez(
            run / "final.npz",
            positions=positions,
            diameters=diameters,
            box=box,
            periodic=np.array(periodic),
            active=active,
        )
        seconds, cpu = median_time(
            lambda: analyze_run(run, Path(directory) / "out", voronoi=False, member_plots="none"),
            args.repeats,
        )
    print(f"\n  {'analyze_run, no Voronoi (all above,':34s}")
    print(f"  {' CSVs, JSON, 5 ensemble PNGs)':34s} {seconds:8.3f} s  {'':10s}  {cpu:8.3f} s")

    per_packing = []
    for b in range(min(args.members, 8)):
        one = positions[b][active[b]]

        def tessellate(points=one):
            return voronoi_cells(points, diameters[: len(points)], box, periodic)

        per_packing.append(median_time(tessellate, args.repeats)[0])
    print(f"\nload average after: {os.getloadavg()[0]:.2f}")
    print(
        f"\n  Voronoi (pyvoro, radical), per packing: median {statistics.median(per_packing):.3f}"
        f" s over {len(per_packing)} packings"
    )


if __name__ == "__main__":
    main()
