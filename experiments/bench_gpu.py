"""Prepared GPU benchmark: ensembles of 1024 - 8192 thesis packings (N = 1000) on one GPU.

Prints, for both strategies in float32, trial moves per second (median of timed chunks after an
untimed execution of the same compiled program), the compile time, XLA's memory estimate of the
compiled chunk (``compiled.memory_analysis()``: arguments + outputs - aliased + temporaries) and
the device's peak memory in use (``device.memory_stats()["peak_bytes_in_use"]``, cumulative over
the process). Every chunk is compiled ahead of time (``lower().compile()``) on exactly the shapes
that are timed, so no timed call compiles.

Start: the settled thesis bed ``results/thesis_settled_bed.npy`` (made by ``bench_sampler.py``;
``results/`` is git-ignored, so carry it to the GPU machine), each member with its own key. A
settled bed is where a pour spends its sweeps, and it needs almost no Verlet rebuilds. Without the
file the start is a loose simple-cubic lattice (``hsjax.initial.lattice``), which settles and
rebuilds its lists during the run: the output says which start was used and the rebuild fraction.

Time guard: the plan (smallest first) is sized to finish in about 3 minutes on an H100; each
point gets a share of ``--budget`` seconds (default 240): a point whose predicted cost (last
compile time plus its calls at the last measured rate) does not fit what is left is skipped, the
timed calls of a point are cut to fit, and a watchdog ends the process (status 3) at
``--budget + 45`` seconds whatever happens (for example a compile that never returns).

    python3 experiments/bench_gpu.py                      # the GPU benchmark
    python3 experiments/bench_gpu.py --smoke              # tiny sizes on any backend (CPU check)
    python3 experiments/bench_gpu.py --out $OUT/gpu.csv   # also write the rows as CSV

On a machine without a GPU (and without ``--smoke``) it says so and exits with status 0.
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import statistics
import sys
import threading
import time

import jax
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
THESIS_BED = os.path.join(HERE, "results", "thesis_settled_bed.npy")
# (strategy, B), smallest first so that the time guard drops the largest points.
PLAN = [("sequential", 1024), ("checkerboard", 1024), ("sequential", 4096), ("checkerboard", 4096),
        ("sequential", 8192)]
SMOKE_PLAN = [("sequential", 2), ("checkerboard", 2)]
TRIALS_PER_CALL = 5e7  # about 0.05 - 0.5 s per call at 1e8 - 1e9 trial moves / s
COMPILE_GUESS_S = 60.0  # before the first compile has been measured


def _watchdog(limit_s):
    def fire():
        print(f"time guard: {limit_s:.0f} s elapsed, stopping (status 3)", flush=True)
        os._exit(3)

    timer = threading.Timer(limit_s, fire)
    timer.daemon = True
    timer.start()
    return timer


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--smoke", action="store_true",
                        help="tiny sizes (B = 2, 2 sweeps) on whatever backend there is")
    parser.add_argument("--budget", type=float, default=240.0, help="seconds for the whole plan")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per point (median)")
    parser.add_argument("--bed", default=THESIS_BED, help="(1000, 3) .npy start (default: the cached settled bed)")
    parser.add_argument("--out", default=None, help="optional CSV path for the rows")
    args = parser.parse_args(argv)
    if args.budget <= 0 or args.repeats < 1:
        parser.error("--budget must be > 0 and --repeats >= 1")
    began = time.perf_counter()
    gpus = [d for d in jax.devices() if d.platform == "gpu"]
    if not gpus and not args.smoke:
        print(f"no GPU visible (jax backend: {jax.default_backend()}); nothing to benchmark "
              "(use --smoke for a tiny check on this backend)")
        return 0
    _watchdog(args.budget + 45.0)

    sys.path.insert(0, HERE)
    from bench_suite import compile_chunk, ensemble_of, time_calls  # noqa: E402

    from hsjax import initial
    from hsjax.scene import thesis_scene

    device = (gpus or jax.devices())[0]
    print(f"device: {device.platform} {device.device_kind}; jax {jax.__version__}; host {platform.node()}; "
          f"load average {', '.join(f'{v:.2f}' for v in os.getloadavg())}")
    if os.path.exists(args.bed):
        start = np.load(args.bed)
        start_name = f"settled bed {os.path.relpath(args.bed)}"
    else:
        start = initial.lattice(thesis_scene())
        start_name = "loose simple-cubic lattice (no settled bed found: it settles during the run)"
    if start.shape != (1000, 3):
        print(f"--bed: expected a (1000, 3) array, got {start.shape}")
        return 2
    print(f"start: {start_name}")
    plan = SMOKE_PLAN if args.smoke else PLAN
    repeats = 1 if args.smoke else args.repeats
    scenes = {s: thesis_scene(strategy=s) for s in ("sequential", "checkerboard")}
    print(f"{'strategy':12s} {'B':>5s} {'spheres':>8s} {'sweeps':>6s} {'trial/s':>10s} {'compile_s':>9s} "
          f"{'xla_GiB':>7s} {'peak_GiB':>8s} {'accept':>7s} {'rebuild':>7s}")
    rows, rates, compile_guess = [], {}, COMPILE_GUESS_S
    for strategy, batch in plan:
        left = args.budget - (time.perf_counter() - began)
        sweeps = 2 if args.smoke else max(2, int(round(TRIALS_PER_CALL / (1000 * batch))))
        rate_guess = rates.get(strategy, min(rates.values(), default=None))
        call_guess = 0.0 if rate_guess is None else sweeps * 1000 * batch / rate_guess
        if compile_guess + (repeats + 1) * call_guess > left:
            print(f"{strategy:12s} {batch:5d} skipped by the time guard ({left:.0f} s left, predicted "
                  f"{compile_guess + (repeats + 1) * call_guess:.0f} s)", flush=True)
            continue
        ens = ensemble_of(scenes[strategy], start, batch, seed=1)
        call, info = compile_chunk(ens, sweeps)
        compile_guess = max(compile_guess if rows else 0.0, info["lower_s"] + info["compile_s"])
        left = args.budget - (time.perf_counter() - began)
        state, times, attempted, accepted, rebuilt = time_calls(call, ens.state, repeats, budget_s=left)
        error = int(np.bitwise_or.reduce(np.asarray(state.error)))
        rate = attempted / len(times) / statistics.median(times)
        rates[strategy] = rate
        stats = device.memory_stats() or {}
        peak = stats.get("peak_bytes_in_use", float("nan")) / 2**30
        row = dict(strategy=strategy, B=batch, spheres=batch * 1000, sweeps_per_call=sweeps,
                   timed_calls=len(times), trial_moves_per_s=rate,
                   lower_s=info["lower_s"], compile_s=info["compile_s"],
                   xla_bytes=info["footprint_bytes"], peak_bytes=peak * 2**30,
                   acceptance=accepted / max(1, attempted),
                   rebuild_fraction=rebuilt / max(1, len(times) * sweeps * batch), error=error)
        rows.append(row)
        note = f"  ERROR bits {error} (capacity overflow: figure invalid)" if error else ""
        print(f"{strategy:12s} {batch:5d} {batch * 1000:8d} {sweeps:6d} {rate:10.3g} "
              f"{info['lower_s'] + info['compile_s']:9.1f} {info['footprint_bytes'] / 2**30:7.2f} {peak:8.2f} "
              f"{row['acceptance']:7.4f} {row['rebuild_fraction']:7.4f}{note}", flush=True)
        del ens, call, state
    if args.out and rows:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w", newline="") as handle:
            handle.write(f"# device {device.device_kind}, jax {jax.__version__}, start: {start_name}\n")
            writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        print(f"wrote {args.out}")
    print(f"done in {time.perf_counter() - began:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
