"""One CPU device against two: what splitting an ensemble over the cores buys.

The process runs with two CPU devices (``hsjax.use_cores(2)``). Each case pours the thesis scene
(N = 1000, d = 0.3, 3 x 3 floor, delta = d/6, athermal) for a fixed number of sweeps
(``criterion = "passes"``) twice, side by side in interleaved rounds: on one device (the ensemble
as it is, the default before every-core) and split over both devices by the job runner's own
:func:`hsjax.parallel.split_ensemble` (bit-identical, checked here on every round). Cases:

* ``settled``: B copies of the settled thesis bed (``results/thesis_settled_bed.npy``, 20 000
  athermal sweeps after insertion), the regime a pour spends nearly all of its sweeps in;
* ``pour``: B random-insertion starts (insertion key b for member b), the falling gas of a pour's
  first sweeps (lists rebuilt almost every sweep);

each for B = 2 and B = 16. Every figure is the median over ``--rounds`` rounds of the aggregate
trial moves per second of one call, compilation excluded (a warm-up chunk of the same shapes
first); ``speedup`` is the ratio of the two medians. ``cpu`` is the process's CPU seconds over
wall seconds during the timed calls (1.0: one core busy; 2.0: both), which tells how much of the
machine the run actually got, since this machine's two cores are shared: under load the process
gets its fair share of CPU time however many devices it runs, and the wall-clock speedup only
shows on an idle machine. ``per_cpu_s`` (trial moves per CPU second) is the work each CPU
second does; its ratio says what splitting costs per core (smaller batches per device).

    python3 experiments/bench_cores.py                   # writes results/bench_cores.csv
    python3 experiments/bench_cores.py --quiet-below 0.8 # each case waits for a quiet machine
    python3 experiments/bench_cores.py --rounds 1 --settled-sweeps 50 --pour-sweeps 20   # quick
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import statistics
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))  # run as `python3 experiments/bench_cores.py` from anywhere

import jax  # noqa: E402
import numpy as np  # noqa: E402

import hsjax  # noqa: E402
from hsjax import initial, parallel, protocols, rng, run  # noqa: E402
from hsjax.scene import thesis_scene  # noqa: E402

BED = os.path.join(HERE, "results", "thesis_settled_bed.npy")


def _timed_pour(ens, sweeps, chunk):
    """``(trial moves / s, CPU s / wall s, trial moves / CPU s, final positions)`` of one fixed-length pour
    of ``ens`` (compiled beforehand by a pour of one chunk with the same shapes)."""
    cpu = time.process_time()
    wall = time.perf_counter()
    result = protocols.pour(ens, criterion="passes", max_sweeps=sweeps, chunk=chunk)
    cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    run_result = result.run
    return (run_result.trial_moves / wall, cpu / wall, run_result.trial_moves / cpu,
            np.asarray(run_result.ensemble.state.positions))


def _wait_for_quiet(below, limit_s):
    """Wait until the 1-minute load average is below ``below`` (at most ``limit_s``); returns it."""
    deadline = time.time() + limit_s
    while os.getloadavg()[0] >= below and time.time() < deadline:
        time.sleep(5)
    return os.getloadavg()[0]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[2, 16])
    parser.add_argument("--settled-sweeps", type=int, default=200)
    parser.add_argument("--pour-sweeps", type=int, default=40)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--quiet-below", type=float, default=None,
                        help="before each case, wait until the 1-minute load average is below this")
    parser.add_argument("--quiet-wait", type=float, default=1800, help="longest wait for quiet [s]")
    parser.add_argument("--out", default=os.path.join(HERE, "results", "bench_cores.csv"))
    args = parser.parse_args(argv)
    hsjax.use_cores(2)
    devices = jax.local_devices()
    if len(devices) < 2:
        raise SystemExit("bench_cores: needs two CPU devices (JAX started before use_cores?)")
    scene = thesis_scene()
    bed = np.load(BED)
    load_before = os.getloadavg()
    print(f"machine: {platform.platform()}, {os.cpu_count()} cpus ({hsjax.usable_cores()} usable), "
          f"jax {jax.__version__}, load average {load_before[0]:.2f}")
    rows = []
    for regime in ("settled", "pour"):
        sweeps = args.settled_sweeps if regime == "settled" else args.pour_sweeps
        chunk = min(sweeps, 100 if regime == "settled" else 20)
        for batch in args.batches:
            order_key, member_keys, init_keys = rng.ensemble_keys(0, batch)
            if regime == "settled":
                starts = np.repeat(bed[None], batch, axis=0)
            else:
                starts = np.stack([initial.random_insertion(scene, init_keys[b]) for b in range(batch)])
            ens = run.make_ensemble(scene, starts, order_key=order_key, member_keys=member_keys)
            split = parallel.split_ensemble(ens, devices)
            rates, shares, per_cpu = {1: [], 2: []}, {1: [], 2: []}, {1: [], 2: []}
            for start in (ens, split):  # compile both programs before any timed call
                protocols.pour(start, criterion="passes", max_sweeps=chunk, chunk=chunk)
            if args.quiet_below is not None:
                _wait_for_quiet(args.quiet_below, args.quiet_wait)
            case_load = os.getloadavg()[0]
            for _ in range(args.rounds):
                finals = {}
                for count, start in ((1, ens), (2, split)):
                    rate, share, work, finals[count] = _timed_pour(start, sweeps, chunk)
                    rates[count].append(rate)
                    shares[count].append(share)
                    per_cpu[count].append(work)
                if not np.array_equal(finals[1], finals[2]):
                    raise SystemExit(f"bench_cores: {regime} B = {batch}: two devices changed the positions")
            one, two = statistics.median(rates[1]), statistics.median(rates[2])
            for count, rate in ((1, one), (2, two)):
                rows.append(dict(regime=regime, batch=batch, devices=count, sweeps=sweeps, rounds=args.rounds,
                                 trial_moves_per_second=f"{rate:.4g}",
                                 cpu_per_wall=f"{statistics.median(shares[count]):.2f}",
                                 trial_moves_per_cpu_second=f"{statistics.median(per_cpu[count]):.4g}",
                                 speedup=f"{rate / one:.3f}", load_at_start=f"{case_load:.2f}",
                                 load_at_end=f"{os.getloadavg()[0]:.2f}"))
            print(f"{regime:8s} B = {batch:3d}: 1 device {one:10.4g} trial/s (cpu {statistics.median(shares[1]):.2f}), "
                  f"2 devices {two:10.4g} (cpu {statistics.median(shares[2]):.2f}), speedup {two / one:.2f}; "
                  f"per CPU s {statistics.median(per_cpu[2]) / statistics.median(per_cpu[1]):.2f}x "
                  f"(load {case_load:.2f} -> {os.getloadavg()[0]:.2f})",
                  flush=True)
    load_after = os.getloadavg()
    print(f"load average after: {load_after[0]:.2f}")
    for row in rows:
        row.update(machine=f"{platform.machine()} {os.cpu_count()} cpus, jax {jax.__version__} cpu")
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
