"""Check ``hsjax plan`` against reality: predicted vs measured wall time and error.

For two scenes (a pour, and a sample protocol measuring the bulk pressure Z of hard spheres at
eta = 0.35 in a periodic box), run :func:`hsjax.planning.plan` with a target error, then run
the recommended settings (with another seed, so that the run is independent of the pilot) and
compare: the run's wall time after compilation (``cost``: its chunks, first chunk of each
protocol left out, scaled to all its sweeps) and its standard error, each as a ratio to the
prediction. The wall time is measured here and not in a test because a shared machine's load
scatters it by tens of percent.

Usage::

    python3 experiments/check_plan.py            # ~2 minutes on 2 cores
    python3 experiments/check_plan.py --out /tmp/plan

Writes ``plan.json`` (both plans, both runs, the ratios and the machine's load) to
``experiments/results/plan/`` by default, and prints the plan tables and the comparison.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import platform
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from hsjax import io, jobs, planning  # noqa: E402
from hsjax.config import InitSpec, ProtocolSpec, RunSpec  # noqa: E402
from hsjax.scene import Scene, thesis_scene  # noqa: E402


def pour_spec():
    scene = thesis_scene(n=60, box=(0.9, 0.9, 5.0))
    pour = dict(max_sweeps=20_000, window=200, tolerance=1e-3)
    return RunSpec(scene=scene, init=InitSpec("random", {}), protocols=[ProtocolSpec("pour", pour)],
                   seed=11, replicas=4)


def bulk_spec(n=108, eta=0.35):
    side = (n * math.pi / 6 / eta) ** (1 / 3)
    layers = math.ceil(n ** (1 / 3) - 1e-9)
    scene = Scene.create(n, (side,) * 3, 1.0, periodic=(True, True, True), gravity=False, temperature=1.0,
                         max_move=0.2)
    sample = dict(sweeps=1000, equilibrate=200, every=5)
    return RunSpec(scene=scene, init=InitSpec("lattice", {"spacing": 0.999 * side / layers}),
                   protocols=[ProtocolSpec("sample", sample)], seed=12, replicas=4)


def steady_wall(summary):
    """The run's wall time after compilation: its seconds per member-sweep times its sweeps."""
    cost = summary["cost"]
    return cost["seconds_per_member_sweep"] * cost["batch"] * sum(t["sweeps"] for t in cost["protocols"])


def check(name, spec, target, pilot_replicas):
    t0 = time.perf_counter()
    result = planning.plan(spec, target_error=target, pilot_replicas=pilot_replicas)
    plan_s = time.perf_counter() - t0
    print(f"\n=== {name}: hsjax plan --target-error {target:g} --pilot-replicas {pilot_replicas} "
          f"({plan_s:.1f} s)\n" + planning.format_plan(result), flush=True)
    best = result["recommended"]
    run_spec = dataclasses.replace(planning.plan_spec(spec, best, result["mode"]), seed=spec.seed + 1000)
    load_before = os.getloadavg()[0]
    summary = jobs.execute(run_spec, None, progress=False)
    est = summary["estimates"]["quantities"][result["quantity"]]
    wall = steady_wall(summary)
    row = dict(scene=name, quantity=result["quantity"], target_error=target, replicas=best["replicas"],
               sweeps=best["sweeps"], predicted_error=best["predicted_error"],
               predicted_error_range=best["predicted_error_range"], measured_error=est["stderr"],
               error_ratio=est["stderr"] / best["predicted_error"], measured_value=est["value"],
               predicted_wall_s=best["predicted_wall_s"], measured_wall_s=wall,
               wall_ratio=wall / best["predicted_wall_s"], measured_wall_with_compile_s=summary["wall_time_s"],
               measured_sweeps=summary["sweeps"], load_average=[load_before, os.getloadavg()[0]])
    print(f"--- real run ({best['replicas']} replicas, {summary['sweeps']} sweeps, seed {run_spec.seed}): "
          f"error {est['stderr']:.3g} (predicted {best['predicted_error']:.3g}, ratio {row['error_ratio']:.2f}); "
          f"wall {wall:.1f} s after compilation (predicted {best['predicted_wall_s']:.1f} s, ratio "
          f"{row['wall_ratio']:.2f}; {summary['wall_time_s']:.1f} s with compilation); value "
          f"{est['value']:.5g}", flush=True)
    return dict(plan=result, run=row)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)),
                                                      "results", "plan"))
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    out = dict(machine=dict(platform=platform.platform(), cpu_count=os.cpu_count(),
                            note="shared machine: other engineers' jobs ran concurrently; see load_average"),
               checks=[check("pour N = 60", pour_spec(), 0.003, 8),
                       check("bulk Z, N = 108, eta = 0.35", bulk_spec(), 0.03, 4)])
    io.write_json(os.path.join(args.out, "plan.json"), out)
    print("\nscene                          quantity                         error pred / meas (ratio)   "
          "wall pred / meas [s] (ratio)")
    for c in out["checks"]:
        r = c["run"]
        print(f"{r['scene']:<30s} {r['quantity']:<32s} {r['predicted_error']:.3g} / {r['measured_error']:.3g} "
              f"({r['error_ratio']:.2f})      {r['predicted_wall_s']:.1f} / {r['measured_wall_s']:.1f} "
              f"({r['wall_ratio']:.2f})")
    print(f"written {os.path.join(args.out, 'plan.json')}")


if __name__ == "__main__":
    main()
