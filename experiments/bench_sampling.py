"""The cost of sampling: the per-sweep fixed cost of tiny systems, and records made inside the scan.

Three measurements, each in one process, compile excluded (every timed call follows a warm-up
with exactly its shapes and static values), ratios within the run:

1. Per-sweep cost of one jitted chunk (``hsjax.run.run_chunk``), B = 4 members, for N = 1 and 2
   (one / two spheres under gravity at T* = 1, the barometric scene of the physics tests), N = 64
   (the thesis's anneal system, d = 0.75, T* = 1) and N = 1000 (the settled thesis bed,
   athermal). ``draw in sweep`` is the simple path, each sweep drawing its own random numbers (the
   chunk before random numbers were drawn ahead); ``drawn ahead`` draws them for blocks of
   ``run.random_block`` sweeps, as a long chunk does by default. At N = 1 and 2 the sweep is
   nearly all fixed cost.
2. Bar (a): a settled 50-sphere bed (poured athermally, sampled at T* = 0.02, B = 4) sampled
   through ``protocols.sample`` every 5 sweeps must cost at most 1.3x sampling it every 500.
3. Bar (b): one sphere under gravity (T* = 1), 4 replicas, through ``protocols.sample`` every 5
   and every 100 sweeps: at least 2e5 trial moves / s. Beside it, the old path: one jitted
   chunk of ``every`` sweeps per record, each sweep drawing its own numbers, with the host's
   table, checks and copies between chunks (what ``sample`` ran before the records moved into
   the scan).

    python3 experiments/bench_sampling.py            # about a minute on a quiet 2-core machine
    python3 experiments/bench_sampling.py --quick    # fewer sweeps (noisier)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import time

import jax
import numpy as np

from hsjax import initial, protocols, run
from hsjax.scene import Scene, thesis_scene

HERE = os.path.dirname(os.path.abspath(__file__))
BATCH = 4


def barometric(n: int, batch: int = BATCH, seed: int = 1):
    """``n`` spheres (d = 1) on the floor of a 6 x 6 box at T* = 1, delta = d / 2 (tests/test_physics)."""
    scene = Scene.create(n, (6.0, 6.0, 4.0), 1.0, temperature=1.0, max_move=0.5)
    rng = np.random.default_rng(seed)
    start = np.zeros((batch, n, 3))
    start[..., :2] = rng.uniform(0.0, 6.0, (batch, n, 2))
    start[..., 2] = 0.5 + 1.5 * np.arange(n)  # stacked 1.5 d apart: no overlap whatever x, y
    return run.make_ensemble(scene, start, seed=seed)


def ensemble_for(n: int):
    if n <= 2:
        return barometric(n)
    if n == 64:
        scene = Scene.create(64, (3.0, 3.0, 8.0), 0.75, temperature=1.0)
        return run.make_ensemble(scene, np.stack([initial.random_insertion(scene, s) for s in range(BATCH)]),
                                 seed=2)
    bed = np.load(os.path.join(HERE, "results", "thesis_settled_bed.npy"))
    return run.make_ensemble(thesis_scene(), np.stack([bed] * BATCH), seed=3)


def per_sweep_us(ens, sweeps, repeats, draw_blocks):
    """Median microseconds per sweep of one chunk of ``sweeps`` sweeps for each of
    ``draw_blocks`` (the sweeps whose random numbers are drawn at once), timed in interleaved
    rounds (the load drifts)."""
    table = run.member_table(ens, sweeps)
    for block in draw_blocks:
        jax.block_until_ready(run.run_chunk(ens, table, draw_block=block))
    times = {block: [] for block in draw_blocks}
    for _ in range(repeats):
        for block in draw_blocks:
            tick = time.perf_counter()
            jax.block_until_ready(run.run_chunk(ens, table, draw_block=block))
            times[block].append(time.perf_counter() - tick)
    return [statistics.median(times[block]) / sweeps * 1e6 for block in draw_blocks]


def old_sample(ens, sweeps, every):
    """The sampling loop as it was: a chunk of ``every`` sweeps per record, drawing in the sweep,
    the host between chunks building the table, checking the error bits, copying the infos and
    the positions. Returns the samples (B, S, N, 3)."""
    samples, done = [], 0
    while done < sweeps:
        table = run.member_table(ens, every)
        state, _, infos = run.run_chunk(ens, table, None, None, done, draw_block=1)
        int(np.bitwise_or.reduce(np.asarray(state.error)))
        {k: np.asarray(v) for k, v in infos._asdict().items()}
        ens = dataclasses.replace(ens, state=state)
        samples.append(np.asarray(state.positions))
        done += every
    return np.stack(samples, axis=1)


def timed(fn, repeats):
    """Median seconds of ``fn()`` over ``repeats`` calls after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        tick = time.perf_counter()
        fn()
        times.append(time.perf_counter() - tick)
    return statistics.median(times)


def settled_bed(n=50, seed=5):
    """A poured, settled bed of ``n`` spheres (d = 0.3 on a 1.2 x 1.2 floor), B = 4, then put in a
    thermal scene at T* = 0.02 for sampling."""
    pour_scene = Scene.create(n, (1.2, 1.2, 4.0), 0.3)
    starts = np.stack([initial.random_insertion(pour_scene, seed + b) for b in range(BATCH)])
    poured = protocols.pour(run.make_ensemble(pour_scene, starts, seed=seed), window=200, tolerance=1e-3,
                            max_sweeps=4000)
    beds = np.asarray(poured.run.ensemble.state.positions, np.float64)
    scene = Scene.create(n, (1.2, 1.2, 4.0), 0.3, temperature=0.02)
    return run.make_ensemble(scene, beds, seed=seed + 1)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer sweeps and repeats (noisier)")
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--out", default=os.path.join(HERE, "results", "bench_sampling.json"))
    args = parser.parse_args(argv)
    repeats = args.repeats or (3 if args.quick else 5)
    scale = 0.25 if args.quick else 1.0
    load0 = os.getloadavg()
    print(f"machine: {platform.platform()}, {os.cpu_count()} cpus, jax {jax.__version__}; "
          f"load average at start {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}")
    out = dict(machine=platform.platform(), cpus=os.cpu_count(), load_start=load0, batch=BATCH)

    print("\n1. per-sweep cost of a chunk, B = 4 (us/sweep)")
    print(f"{'N':>5} {'kernel':>9} {'sweeps':>7} {'draw in sweep':>14} {'drawn ahead':>12} {'ratio':>6}")
    rows = []
    for n in (1, 2, 64, 1000):
        ens = ensemble_for(n)
        sweeps = int({1: 20_000, 2: 20_000, 64: 2000, 1000: 400}[n] * max(scale, 0.5))
        block = run.random_block(ens.scene, ens.size, 10**9)  # what a long chunk draws at once
        old, new = per_sweep_us(ens, sweeps, repeats, (1, block))
        kernel = "all pairs" if ens.spec.capacity == 0 else f"K = {ens.spec.capacity}"
        print(f"{n:>5} {kernel:>9} {sweeps:>7} {old:>14.1f} {new:>12.1f} {old / new:>6.2f}", flush=True)
        rows.append(dict(n=n, kernel=kernel, sweeps=sweeps, draw_in_sweep_us=old, drawn_ahead_us=new,
                         random_block=block))
    out["per_sweep"] = rows

    print("\n2. bar (a): settled 50-sphere bed, B = 4, protocols.sample every 5 vs every 500")
    bed = settled_bed()
    sweeps = int(20_000 * scale)
    # interleaved: each round times every 500 and every 5 side by side (the load drifts)
    rounds = [[timed(lambda every=every: protocols.sample(bed, sweeps, every=every), 1) for every in (500, 5)]
              for _ in range(repeats)]
    ratios = [five / five_hundred for five_hundred, five in rounds]
    ratio = statistics.median(ratios)
    seconds = {500: statistics.median(r[0] for r in rounds), 5: statistics.median(r[1] for r in rounds)}
    print(f"{sweeps} sweeps: every 500 {seconds[500]:.3f} s, every 5 {seconds[5]:.3f} s (medians of {repeats} "
          f"interleaved rounds); ratio {ratio:.3f} (rounds {min(ratios):.3f}-{max(ratios):.3f}; bar <= 1.3: "
          f"{'met' if ratio <= 1.3 else 'NOT met'})", flush=True)
    out["bar_a"] = dict(sweeps=sweeps, every_500_s=seconds[500], every_5_s=seconds[5], ratio=ratio,
                        round_ratios=ratios)

    print("\n3. bar (b): one sphere under gravity, 4 replicas, protocols.sample (trial moves / s)")
    one = barometric(1)
    out["bar_b"] = []
    for every, sweeps in ((5, int(200_000 * scale)), (100, int(400_000 * scale))):
        new_s = timed(lambda every=every, sweeps=sweeps: protocols.sample(one, sweeps, every=every), repeats)
        old_sweeps = min(sweeps, 20_000 if every == 5 else 100_000)  # the old path is slow: fewer sweeps
        old_s = timed(lambda every=every, s=old_sweeps: old_sample(one, s, every), max(1, repeats // 2))
        rate, old_rate = sweeps * BATCH / new_s, old_sweeps * BATCH / old_s
        print(f"every {every:>3}: {rate:.3g} trial moves/s ({sweeps} sweeps; bar >= 2e5: "
              f"{'met' if rate >= 2e5 else 'NOT met'}); old path {old_rate:.3g} ({old_sweeps} sweeps); "
              f"ratio {rate / old_rate:.1f}", flush=True)
        out["bar_b"].append(dict(every=every, sweeps=sweeps, rate=rate, old_sweeps=old_sweeps, old_rate=old_rate))
    # the in-scan records are the old loop's, bit for bit
    _, samples, _ = protocols.sample(one, 1000, every=5)
    assert np.array_equal(samples, old_sample(one, 1000, 5)), "in-scan samples differ from the old path's"
    load1 = os.getloadavg()
    print(f"\nload average at end {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")
    out["load_end"] = load1
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(out, fh, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
