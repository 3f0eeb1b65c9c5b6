"""Benchmark of the protocols and the batched studies (hsjax.protocols, hsjax.studies).

1. The thesis pour: N = 1000, d = 0.3, 3 x 3 floor, insertion height 5, delta = d/6, athermal,
   to convergence (plateau criterion, window 500 sweeps, tolerance 1e-3 d per sphere, the CLI's
   defaults) or the pass cap.
2. 10 shake cycles of that bed, lift d/6, each cycle settled by the same rule (at most 40,000
   passes per cycle, the thesis's; 500 in the reduced mode).
3. A schedule sweep: K = 4 schedules x R = 2 replicas of the thesis's anneal system (N = 64,
   d = 0.75) as one ensemble of 8, against the same 8 members run one by one (``select_members``,
   same keys: the same trajectories).
4. The system-size scan (N = 64/125/216/343/1000, d = 0.75/0.55/0.45/0.40/0.3, same box) as one
   ``studies.size_scan`` call in the padded layout (one ensemble, every member padded to 1000
   slots), in the grouped layout (one ensemble per system, the systems side by side in host
   threads; also with one thread), against the same members run one by one.

Times are sampling wall times after compilation (every timed call is preceded by a compiled
warm-up of the same shapes), except the "incl. compile" column of the comparisons, which adds the
compilation each approach needs (one program for a batch, one per distinct scene one by one).

Usage::

    python3 experiments/bench_protocols.py            # full (minutes to hours on a CPU)
    python3 experiments/bench_protocols.py --reduced  # quick: pour capped at 5,000 passes, cycles at
                                                      # 500, shorter studies (override with the flags)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import jax
import numpy as np

from hsjax import initial, protocols, run, schedules, studies
from hsjax.scene import Scene, thesis_scene


def _timed(fn):
    """``(result, seconds)``; the drivers copy every chunk's infos to the host, so a returned
    result is complete."""
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def bench_pour_and_shake(args):
    scene = thesis_scene()
    start = initial.random_insertion(scene, 0)[None]
    ens = run.make_ensemble(scene, start, seed=0)
    window = 500
    chunk = 100 if args.reduced else window
    # compile on the same shapes (a 1-chunk pour), then time the real one
    t0 = time.perf_counter()
    protocols.pour(ens, window=window, tolerance=1e-3, max_sweeps=chunk, chunk=chunk)
    compile_s = time.perf_counter() - t0
    cap = args.pour_cap
    t0 = time.perf_counter()
    poured = protocols.pour(ens, window=window, tolerance=1e-3, max_sweeps=cap, chunk=chunk)
    pour_s = time.perf_counter() - t0
    bed = poured.run.ensemble
    phi = protocols.member_packing_fractions(bed)
    out = dict(pour=dict(n=1000, passes=int(poured.passes[0]), converged=bool(poured.converged[0]),
                         cap=cap, wall_s=pour_s, compile_and_first_chunk_s=compile_s,
                         seconds_per_sweep=pour_s / max(poured.sweeps, 1),
                         trial_moves_per_s=poured.run.trial_moves / pour_s,
                         bulk_packing_fraction=float(phi[0])))
    t0 = time.perf_counter()
    shaken = protocols.shake(bed, cycles=10, window=window, tolerance=1e-3, max_sweeps=args.cycle_cap,
                             chunk=chunk)
    shake_s = time.perf_counter() - t0
    out["shake"] = dict(cycles=10, amplitude=0.05, passes=shaken.passes[:, 0].tolist(), wall_s=shake_s,
                        cycle_cap=args.cycle_cap, sweeps=int(np.sum(shaken.sweeps)),
                        seconds_per_sweep=shake_s / max(int(np.sum(shaken.sweeps)), 1),
                        bulk_packing_fraction=[round(float(v), 4) for v in shaken.packing_fraction[:, 0]])
    return out


def _compare(batch_fn, single_fns, members, trial_moves):
    """Time a batched call and the same members one by one (after compiled warm-ups)."""
    t0 = time.perf_counter()
    batch_fn(warm=True)
    batch_compile = time.perf_counter() - t0
    _, batch_s = _timed(lambda: batch_fn(warm=False))
    single_s, single_compile = 0.0, 0.0
    for fn in single_fns:
        t0 = time.perf_counter()
        fn(warm=True)
        single_compile += time.perf_counter() - t0
        _, dt = _timed(lambda: fn(warm=False))
        single_s += dt
    return dict(members=members, batch_s=batch_s, one_by_one_s=single_s, speedup=single_s / batch_s,
                batch_trial_moves_per_s=trial_moves / batch_s, one_by_one_trial_moves_per_s=trial_moves / single_s,
                batch_incl_compile_s=batch_s + batch_compile,
                one_by_one_incl_compile_s=single_s + single_compile,
                speedup_incl_compile=(single_s + single_compile) / (batch_s + batch_compile))


def bench_schedule_sweep(args):
    thesis = schedules.thesis(scale=args.anneal_sweeps / 680_000)
    sweeps = thesis.num_sweeps
    scene = Scene.create(64, (3.0, 3.0, 5.0), 0.75, thermal=True)
    pool = [thesis, schedules.exponential(15.81, 0.00211, sweeps),
            schedules.cosine(15.81, 0.00211, sweeps), schedules.linear(1.58, 0.0, sweeps)]
    replicas = 2
    starts = np.stack([initial.random_insertion(scene, s) for s in range(len(pool) * replicas)])
    ens = run.make_ensemble(scene, starts, seed=1)
    members = protocols.schedule_members(ens.size, len(pool))
    chunk = 500

    def batch(warm):
        return protocols.anneal(ens, pool, chunk=chunk) if not warm else protocols.anneal(
            ens, [schedules.constant(1.0, chunk)] * len(pool), chunk=chunk)

    def single(b):
        one = run.select_members(ens, [b])

        def fn(warm):
            if warm:
                return protocols.anneal(one, schedules.constant(1.0, chunk), chunk=chunk)
            return protocols.anneal(one, pool[members[b]], chunk=chunk)
        return fn

    result = _compare(batch, [single(b) for b in range(ens.size)], ens.size, ens.size * 64 * sweeps)
    final = protocols.anneal(ens, pool, chunk=chunk).run.ensemble
    phi = protocols.member_packing_fractions(final, floor_margin=1.0, top_margin=1.0)  # N = 64: a thin bed
    stats = studies.group_statistics(phi, members, len(pool))
    result.update(K=len(pool), R=replicas, n=64, sweeps=sweeps,
                  per_schedule=[dict(label=p.label[:60], mean=round(s["mean"], 4), std=round(s["std"], 4))
                                for p, s in zip(pool, stats)])
    return result


def _scan_phase(systems, box, replicas, starts, sweeps, repeats):
    """One phase of :func:`bench_size_scan`: both layouts and one by one from ``starts``.

    Each approach: JAX's caches emptied, a first call (compiles, and is the "incl. compile"
    figure). Then ``repeats`` interleaved rounds of timed calls, one per approach per round; the
    median is reported."""
    protocol = [dict(kind="sample", equilibrate=sweeps, sweeps=100, every=100)]

    def scan(layout, workers=None):
        return lambda: studies.size_scan(systems, box, replicas=replicas, seed=2, positions=starts, layout=layout,
                                         workers=workers, protocols=protocol)

    def one_by_one():
        for s, system in enumerate(systems):
            for r in range(replicas):
                studies.size_scan([system], box, replicas=1, seed=10 * s + r, positions=[starts[s][r:r + 1]],
                                  layout="grouped", workers=1, protocols=protocol)

    real = sum(n for n, _ in systems) * replicas
    trial_moves = real * (sweeps + 100)
    out = dict(sweeps=sweeps + 100, repeats=repeats)
    approaches = (("one_by_one", one_by_one), ("padded", scan("padded")), ("grouped", scan("grouped")),
                  ("grouped_1_worker", scan("grouped", workers=1)))
    first = {}
    for label, fn in approaches:
        jax.clear_caches()
        first[label] = _timed(fn)[1]
    jax.clear_caches()
    for _, fn in approaches:  # compile everything again (untimed) for the interleaved rounds
        fn()
    # Interleaved rounds: this machine's speed drifts by tens of percent over minutes, so every
    # round times every approach once, and the medians compare calls made close together.
    times = {label: [] for label, _ in approaches}
    for _ in range(repeats):
        for label, fn in approaches:
            times[label].append(_timed(fn)[1])
    for label, _ in approaches:
        t = times[label]
        out[label] = dict(first_call_s=first[label], median_s=float(np.median(t)), min_s=min(t), times_s=t,
                          trial_moves_per_s=trial_moves / float(np.median(t)))
        print(label, json.dumps(out[label]), flush=True)
    base = out["one_by_one"]
    for label in ("padded", "grouped", "grouped_1_worker"):
        out[label]["speedup"] = base["median_s"] / out[label]["median_s"]
        out[label]["speedup_incl_compile"] = base["first_call_s"] / out[label]["first_call_s"]
    return out


def bench_size_scan(args):
    """The thesis's size scan through the public call, in both layouts (and the grouped one with a
    single worker thread), against its members run one by one (each its own one-member
    ``size_scan`` of its system: the same code path, its own compile per system).

    Two phases, because they cost differently:

    * ``falling``: from the random insertions, ``--scan-fall-sweeps`` sweeps: spheres fall, and the
      Verlet lists are rebuilt in most sweeps (cost per member, no gain from batching);
    * ``settled``: from the beds after a ``--scan-settle``-sweep pour (grouped, untimed),
      ``--scan-sweeps`` sweeps: a settled bed, where a pour to convergence spends most of its
      passes (tens of thousands).

    Each run is ``equilibrate`` sweeps plus one 100-sweep sample chunk, in chunks of 100, from the
    same starts (passed as ``positions``). The first call of each approach is not timed for the
    throughput: a compacting bed outgrows its first neighbour-list capacity, and the reallocated
    shapes compile during the first call, so a shorter warm-up would leave compilation inside
    the timed calls; it is the "incl. compile" figure, with JAX's caches emptied before it, so that
    no approach profits from another's compiled programs."""
    replicas = args.scan_replicas
    systems = list(studies.THESIS_SIZES)
    box = (3.0, 3.0, 5.0)
    inserted = [np.asarray(ens.state.positions, np.float64)
                for ens, _ in studies.grouped_ensembles(systems, box, replicas=replicas, seed=2)]
    real = sum(n for n, _ in systems) * replicas
    out = dict(systems=[list(s) for s in systems], replicas=replicas, n_max=1000,
               padded_slot_fraction=1 - real / (len(systems) * replicas * 1000), cpu_count=os.cpu_count(),
               note="one by one = each member its own one-member size_scan of its system; batch = one "
                    "size_scan call; every approach from the same starts")
    out["falling"] = _scan_phase(systems, box, replicas, inserted, args.scan_fall_sweeps, args.scan_repeats)
    t0 = time.perf_counter()
    settle = studies.size_scan(systems, box, replicas=replicas, seed=2, positions=inserted, layout="grouped",
                               protocols=[dict(kind="pour", window=500, tolerance=1e-3, max_sweeps=args.scan_settle,
                                               chunk=100)])
    settled = [settle.final_positions(s) for s in range(len(systems))]
    out["settle"] = dict(sweeps=args.scan_settle, wall_s=time.perf_counter() - t0,
                         bulk_packing_fraction=[row["bulk_packing_fraction"]["mean"] for row in settle.table])
    out["settled"] = _scan_phase(systems, box, replicas, settled, args.scan_sweeps, args.scan_repeats)
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--reduced", action="store_true", help="quick mode: capped pour and short runs")
    parser.add_argument("--json", default=None, help="also write the figures to this file")
    parser.add_argument("--pour-cap", type=int, default=None, help="pour pass cap (5,000 reduced; 100,000)")
    parser.add_argument("--cycle-cap", type=int, default=None, help="passes per shake cycle at most "
                        "(500 reduced; 40,000)")
    parser.add_argument("--anneal-sweeps", type=int, default=None, help="schedule length (2,000; 68,000)")
    parser.add_argument("--scan-sweeps", type=int, default=None, help="size-scan sweeps on settled beds "
                        "(300; 2,000)")
    parser.add_argument("--scan-fall-sweeps", type=int, default=None, help="size-scan sweeps from the "
                        "insertions (200; 1,000)")
    parser.add_argument("--scan-settle", type=int, default=None, help="pour before the settled phase "
                        "(1,000; 4,000)")
    parser.add_argument("--scan-replicas", type=int, default=None, help="members per system (1; 3)")
    parser.add_argument("--scan-repeats", type=int, default=None, help="timed calls per approach (2; 3)")
    parser.add_argument("--parts", default="pour,schedule,scan",
                        help="comma-separated parts to run (pour = pour and shake, schedule, scan); with "
                             "--json, the parts not run keep their figures from the existing file")
    args = parser.parse_args()
    parts = set(args.parts.split(","))
    if not parts or parts - {"pour", "schedule", "scan"}:
        parser.error(f"--parts: expected some of pour, schedule, scan, got {args.parts!r}")
    defaults = dict(pour_cap=(5000, 100_000), cycle_cap=(500, 40_000), anneal_sweeps=(2000, 68_000),
                    scan_sweeps=(300, 2000), scan_fall_sweeps=(200, 1000), scan_settle=(1000, 4000),
                    scan_replicas=(1, 3), scan_repeats=(2, 3))
    for name, (quick, full) in defaults.items():
        if getattr(args, name) is None:
            setattr(args, name, quick if args.reduced else full)
    figures = {}
    if args.json and os.path.isfile(args.json) and parts != {"pour", "schedule", "scan"}:
        with open(args.json) as handle:
            figures = json.load(handle)
    figures.update(machine=dict(platform=platform.platform(), cpu_count=os.cpu_count(),
                                backend=jax.default_backend(), jax=jax.__version__),
                   mode="reduced" if args.reduced else "full")
    if "pour" in parts:
        figures.update(bench_pour_and_shake(args))
        print(json.dumps({k: figures[k] for k in ("pour", "shake")}), flush=True)
    if "schedule" in parts:
        figures["schedule_sweep"] = bench_schedule_sweep(args)
        print(json.dumps(figures["schedule_sweep"]), flush=True)
    if "scan" in parts:
        figures["size_scan"] = bench_size_scan(args)
        figures["size_scan"]["command"] = " ".join(["python3", "experiments/bench_protocols.py"] + sys.argv[1:])
    text = json.dumps(figures, indent=2)
    print(text)
    if args.json:
        with open(args.json, "w") as handle:
            handle.write(text + "\n")


if __name__ == "__main__":
    main()
