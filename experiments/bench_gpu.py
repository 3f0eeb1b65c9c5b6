"""Prepared GPU benchmark: ensembles of 1e3 - 1e4 thesis packings (N = 1000) on one GPU.

Prints trial moves per second and device memory for both strategies in float32, each the median
of timed chunks after a warm-up chunk of the same shape. It is sized to finish in under about five
minutes on one H100; on a machine without a GPU it says so and exits with status 0.

    python3 experiments/bench_gpu.py                 # B = 1024, 4096, 8192 (sequential), 1024 (checkerboard)
    python3 experiments/bench_gpu.py --batches 256   # a quick check
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import jax
import numpy as np


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batches", type=int, nargs="*", default=[1024, 4096, 8192])
    parser.add_argument("--sweeps", type=int, default=20, help="sweeps per timed chunk")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--checkerboard-batch", type=int, default=1024)
    parser.add_argument("--allow-cpu", action="store_true", help="run even without a GPU (tiny sizes)")
    args = parser.parse_args(argv)
    gpus = [d for d in jax.devices() if d.platform == "gpu"]
    if not gpus and not args.allow_cpu:
        print(f"no GPU visible (jax backend: {jax.default_backend()}); nothing to benchmark")
        return 0
    from hsjax import initial, run
    from hsjax.scene import thesis_scene

    device = (gpus or jax.devices())[0]
    print(f"device: {device.device_kind}, jax {jax.__version__}")
    scene_seq = thesis_scene()
    scene_cb = thesis_scene(strategy="checkerboard")
    start = initial.random_insertion(scene_seq, 0)
    plan = [("sequential", b) for b in args.batches]
    if args.checkerboard_batch:
        plan.append(("checkerboard", args.checkerboard_batch))
    print(f"{'strategy':12s} {'B':>6s} {'spheres':>9s} {'trial/s':>10s} {'GiB':>6s}")
    for strategy, batch in plan:
        scene = scene_seq if strategy == "sequential" else scene_cb
        starts = np.repeat(start[None], batch, axis=0)
        ens = run.make_ensemble(scene, starts, seed=1)
        table = run.params_table(scene, batch, args.sweeps)
        state, _, _ = run.run_chunk(ens, table)  # warm-up: compiles this exact shape
        jax.block_until_ready(state)
        rates = []
        for _ in range(args.repeats):
            ens.state = state
            t0 = time.perf_counter()
            state, _, infos = run.run_chunk(ens, table)
            jax.block_until_ready(state)
            elapsed = time.perf_counter() - t0
            rates.append(int(np.asarray(infos.attempted).sum()) / elapsed)
        stats = device.memory_stats() or {}
        peak = stats.get("peak_bytes_in_use", 0) / 2**30
        print(f"{strategy:12s} {batch:6d} {batch * scene.num_spheres:9d} {statistics.median(rates):10.3g} "
              f"{peak:6.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
