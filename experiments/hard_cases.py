"""Stability report of the hard-case suite (issue 5): the suite's large variants, longer and bigger.

Runs every case of ``tests/test_hard_cases.py`` through the same builders and the same float64
checks (:func:`run_case`, :func:`check_run`), in segments, checking after each segment, and writes

    experiments/results/hard_cases.md   (markdown table; hard_cases_quick.* with --quick)
    experiments/results/hard_cases.csv

with one row per case (and one per adversarial float32 contact test of the kernel's overlap
arithmetic, where "trial moves" counts the pairs tested): sweeps, trial moves, overlaps found
beyond the float32 contact tolerance
(must be 0), the largest relative energy error (last ``potential_energy`` against the energy
recomputed from the stored positions, over all members and segments), the worst contact gap
(smallest ``r / sigma - 1`` in float64 over all members and segments; negative values down to
``-tau`` are float32 touching, see the test module's docstring) and ``tau`` itself.

    python3 experiments/hard_cases.py            # large variants (about 20 min on 2 shared CPU cores)
    python3 experiments/hard_cases.py --quick    # the default-tier sizes, a few seconds each
    python3 experiments/hard_cases.py --cases wide_box tall_column
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import math
import os
import platform
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)


def _suite():
    spec = importlib.util.spec_from_file_location("hard_cases_suite", os.path.join(ROOT, "tests", "test_hard_cases.py"))
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


ORDER = ["thesis_pour", "extremes", "athermal", "jammed", "n1", "n2", "wall_column", "tall_column", "wide_box", "polydisperse",
         "big_ensemble"]


def run_one(suite, name, size, segments):
    case = suite.build_case(name, size)
    segment = max(case.chunk, int(math.ceil(case.sweeps / segments / case.chunk)) * case.chunk)
    worst_gap, worst_energy, overlaps, trials, tau = math.inf, 0.0, 0, 0, 0.0
    outside = nonfinite = 0

    def on_segment(res, reports):
        nonlocal worst_gap, worst_energy, overlaps, trials, tau, outside, nonfinite
        trials += res.trial_moves
        for rep in reports:
            worst_gap = min(worst_gap, rep.min_gap)
            worst_energy = max(worst_energy, rep.energy_rel_error)
            overlaps += rep.overlaps
            outside += rep.outside + rep.out_of_period
            nonfinite += rep.nonfinite
            tau = max(tau, rep.tolerance)

    start = time.perf_counter()
    status = "ok"
    try:
        suite.run_case(case, segment=segment, on_segment=on_segment)
    except AssertionError as exc:  # a check failed: report it in the table, keep going
        status = "FAILED: " + str(exc).splitlines()[0][:200]
    return dict(key=name, case=case.name, members=len(case.labels), spheres=case.scene.num_spheres, sweeps=case.sweeps,
                trial_moves=trials, overlaps=overlaps, outside=outside, nonfinite=nonfinite,
                max_rel_energy_error=worst_energy, worst_contact_gap=worst_gap, tau=tau,
                dtype=case.scene.dtype, seconds=time.perf_counter() - start, status=status)


HEADER = ["key", "case", "members", "spheres", "dtype", "sweeps", "trial_moves", "overlaps", "outside", "nonfinite",
          "max_rel_energy_error", "worst_contact_gap", "tau", "seconds", "status"]


def write_tables(args, rows):
    """Write the CSV and markdown tables; rows of cases not run this time are kept from the CSV."""
    os.makedirs(args.out, exist_ok=True)
    stem = "hard_cases_quick" if args.quick else "hard_cases"
    path = os.path.join(args.out, stem + ".csv")
    merged = {}
    if os.path.exists(path):
        with open(path, newline="") as handle:
            for old in csv.DictReader(handle):
                merged[old["key"]] = old
    for r in rows:
        merged[r["key"]] = {h: (f"{r[h]:.6g}" if isinstance(r[h], float) else r[h]) for h in HEADER}
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=HEADER)
        writer.writeheader()
        for r in merged.values():
            writer.writerow(r)
    lines = [f"Hard cases, {'quick (default-tier sizes)' if args.quick else 'large variants'}; "
             f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs. Each run checked after each of "
             f"{args.segments} segments; gap = smallest r/sigma - 1 in float64 over all members and checks "
             "(>= -tau is float32 touching).", "",
             "| case | members x N | sweeps | trial moves | overlaps | max rel. energy error | worst contact gap "
             "| tau | status |", "|---|---|---:|---:|---:|---:|---:|---:|---|"]
    for r in merged.values():
        lines.append(f"| {r['case']} | {r['members']} x {r['spheres']} | {int(r['sweeps']):,} | "
                     f"{int(r['trial_moves']):,} | {r['overlaps']} | {float(r['max_rel_energy_error']):.1e} | "
                     f"{float(r['worst_contact_gap']):+.1e} | {float(r['tau']):.1e} | {r['status']} |")
    with open(os.path.join(args.out, stem + ".md"), "w") as handle:
        handle.write("\n".join(lines) + "\n")
    return lines


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="default-tier sizes instead of the large variants")
    parser.add_argument("--cases", nargs="+", default=ORDER, choices=ORDER)
    parser.add_argument("--segments", type=int, default=5, help="checks per case (after each segment)")
    parser.add_argument("--out", default=os.path.join(HERE, "results"))
    args = parser.parse_args(argv)
    suite = _suite()
    size = "small" if args.quick else "large"
    rows = []
    for name in args.cases:
        row = run_one(suite, name, size, args.segments)
        rows.append(row)
        write_tables(args, rows)  # after every case: a long run that stops keeps what it has
        print(f"{row['case']:45s} {row['sweeps']:>9d} sweeps {row['trial_moves']:>12d} moves  overlaps "
              f"{row['overlaps']}  dE/E {row['max_rel_energy_error']:.2e}  gap {row['worst_contact_gap']:+.2e} "
              f"(tau {row['tau']:.1e})  {row['seconds']:.0f} s  {row['status']}", flush=True)
    # the kernel's float32 contact test alone, on adversarial pairs placed at contact
    for label in suite.ADVERSARIAL:
        start = time.perf_counter()
        pairs = 200_000 if args.quick else 2_000_000
        accepted, rejected, worst, tau = suite.adversarial_contacts(label, pairs=pairs)
        rows.append(dict(key="adversarial: " + label, case=f"kernel test, adversarial pairs: {label}", members=1, spheres=2, sweeps=0,
                         trial_moves=accepted + rejected, overlaps=int(worst < -tau), outside=0, nonfinite=0,
                         max_rel_energy_error=0.0, worst_contact_gap=worst, tau=tau, dtype="float32",
                         seconds=time.perf_counter() - start, status="ok" if worst >= -tau else "FAILED"))
        print(f"{rows[-1]['case']:45s} {pairs} pairs, {accepted} accepted, worst gap {worst:+.2e} (tau {tau:.1e})")
    print("\n".join(write_tables(args, rows)))
    return 0 if all(r["status"] == "ok" for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
