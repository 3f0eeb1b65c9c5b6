"""Thesis annealing study (Park 1990, Sec. 4.6, Table "4.3").

64 spheres of d = 0.75 in on the 3 x 3 in floor (periodic x, y; L = 4 d), delta = d/6, started
from random insertion. Two groups of ``--replicas`` members run as one ensemble:

* **annealed**: the thesis's staged schedule T* = 15.81 -> 1.58 -> 0.158 -> 0.0158 -> 0.00316
  -> 0.00211 with the thesis's cumulative pass numbers 120k / 280k / 440k / 560k / 680k
  (:func:`hsjax.schedules.thesis`; half of the first 120k at 15.81, our reading), times ``--scale``;
* **not annealed**: athermal (T* = 0, the thesis's beta = 1e30) for the same number of passes;
  its density is also recorded at 550k x scale passes, the thesis's comparison point (0.565).

Each box is one library schedule sweep (:func:`hsjax.studies.schedule_sweep`: random insertion
and member streams from ``--seed``) with its run folder ``<out>/runs/thesis_anneal_<box label>``
(``hsjax analyze`` reads it); the beds at the stage ends are taken between chunks.

The packing density is recorded at the end of every stage. The thesis does not say how it
measured it; here it is the whole-bed fraction (solid volume below the measured bed top over
Lx Ly top; the 3 d / 2 d bulk margins do not fit a 3.7 d bed), the core fraction (1 d above the
floor to 1 d below the top) and, at the end, every analysis of ``thesis_pour.py`` (the Voronoi
fraction of the cells inside the bed among them).

Is the annealed gain random close packing or ordering in a box only 4 d wide (a 4 x 4 square
layer fits the periodic cell exactly)? Three probes: the local and global Steinhardt q6 (random
packings: local q6 ~0.37-0.45, global Q6 ~0.02-0.05 at this N; fcc 0.575, hcp 0.485 with 12
neighbours), the same pair of groups in a **non-commensurate control box** (L = 4.5 d, N = 81, so
the bed has the same height), and the layering of the density profile.

Forms: ``--reduced``: scale 0.01 (6,800 passes), 4 replicas per group. Full: scale 1
(680,000 passes, the thesis's), 4 replicas per group.

Usage::

    python3 experiments/thesis_anneal.py --reduced
"""

from __future__ import annotations

import math
import time

import numpy as np
import thesis_common as tc

from hsjax import outputs, schedules, studies
from hsjax.scene import Scene

REDUCED = {"replicas": 4, "scale": 0.01}
FULL = {"replicas": 4, "scale": 1.0}
D = 0.75
#: (label, number of spheres, floor side [in]): the thesis's box and the non-commensurate control.
BOXES = (("thesis_box_L4d", 64, 3.0), ("control_box_L4.5d", 81, 4.5 * D))


def parser():
    p = tc.base_parser(__doc__)
    p.add_argument("--scale", type=float, default=None, help="multiplies every stage length")
    p.add_argument("--no-control", action="store_true", help="skip the non-commensurate control box")
    return p


def anneal_box(label, n, floor, s, seed, out):
    """One box's annealed and not-annealed groups as one schedule sweep into its run folder;
    the stage-end packing fractions, the final analyses and the density profiles."""
    scene = Scene.create(n, (floor, floor, 5.0), D, thermal=True, max_move=D / 6.0, temperature=0.0)
    sched = schedules.thesis(scale=s["scale"])
    total = sched.num_sweeps
    table = sched.table()
    stage_ends = [int(x) for x in np.flatnonzero(np.diff(table)) + 1] + [total]
    compare = max(1, int(round(550_000 * s["scale"])))
    marks = sorted(set(stage_ends + [compare]))
    chunk = min(500, math.gcd(*marks))
    quench = schedules.constant(0.0, total)
    r = s["replicas"]
    diam = np.asarray(scene.diameters, np.float64)
    box = np.asarray(scene.box, np.float64)
    recorded = {}

    def record_stage_ends(job):
        # every mark is a multiple of the chunk, so each falls on a chunk's end
        if job.done in marks:
            recorded[job.done] = np.asarray(job.ens.state.positions, np.float64)

    folder = tc.run_folder(out, f"thesis_anneal_{label}")
    t = time.perf_counter()
    # members k r ... k r + r - 1 follow schedule k: the first r are annealed, the next r not
    studies.schedule_sweep(scene, [sched, quench], replicas=r, seed=seed, chunk=chunk, out_dir=str(folder),
                           chunk_hook=record_stage_ends, overwrite=True)
    wall = time.perf_counter() - t
    pos = outputs.read_final(folder / "final.npz")["positions"]
    recorded[total] = pos
    stages = []
    for mark in marks:
        phi, tops = tc.bed_packing_fraction(recorded[mark], diam, box)
        # the core of the bed, 1 d above the floor to 1 d below the top (NaN for a hot
        # atmosphere too thin or too dilute for it)
        core = np.full(2 * r, np.nan)
        for b in range(2 * r):
            res = tc._try(tc.an.bulk_packing_fraction, recorded[mark][b], diam, box, floor_margin=1.0,
                          top_margin=1.0)
            core[b] = np.nan if res is None else float(res.packing_fraction)
        stages.append({"passes": mark, "temperature": float(table[mark - 1]),
                           "phi_annealed": phi[:r], "phi_not_annealed": phi[r:],
                           "annealed": tc.spread(phi[:r]), "not_annealed": tc.spread(phi[r:]),
                           "core_annealed": tc.spread(core[:r]), "core_not_annealed": tc.spread(core[r:]),
                           "bed_top_annealed": tc.spread(tops[:r])})
    t = time.perf_counter()
    final = {"annealed": tc.thesis_tables(pos[:r], diam, box, scene.periodic, spherical=False),
             "not_annealed": tc.thesis_tables(pos[r:], diam, box, scene.periodic, spherical=False)}
    profiles = {}
    for key, sl in (("annealed", slice(0, r)), ("not_annealed", slice(r, 2 * r))):
        prof = tc.an.packing_fraction_profile(
            pos[sl], diam, box, bin_width=0.05)
        profiles[key] = {"z_over_d": prof.centres / D, "phi": np.nanmean(prof.packing_fraction, axis=0)}
    return {"label": label, "n": n, "floor": floor, "floor_over_d": floor / D, "passes": total,
                "stage_ends": stage_ends, "comparison_passes": compare, "stages": stages, "final": final,
                "profiles": profiles, "run_folder": str(folder),
                "wall_time_s": {"anneal_s": wall, "analysis_s": time.perf_counter() - t}}


def main(argv=None) -> dict:
    args = parser().parse_args(argv)
    s = dict(REDUCED if args.reduced else FULL)
    if args.replicas is not None:
        s["replicas"] = tc.check_positive_int("replicas", args.replicas)
    if args.scale is not None:
        if not 0 < args.scale <= 10:
            raise SystemExit(f"scale: expected a factor in (0, 10], got {args.scale!r}")
        s["scale"] = float(args.scale)
    timer = tc.Timer()
    boxes = BOXES[:1] if args.no_control else BOXES
    out = [anneal_box(label, n, floor, s, args.seed, args.out) for label, n, floor in boxes]
    payload = {"study": "thesis_anneal", "form": tc.form_label(args.reduced, s, REDUCED, FULL), "settings": s,
                   "seed": args.seed, "diameter": D, "boxes": out,
                   "wall_time_s": dict(total=timer.total(), **{b["label"]: b["wall_time_s"] for b in out},
                                    note="each box's anneal_s includes its insertion, jit compilation and run folder's outputs"),
                   "machine": tc.machine_info(), "command": tc.command_line()}
    path = tc.write_json(args.out, "thesis_anneal.json", payload)
    for b in out:
        last = b["stages"][-1]
        fa, fn = b["final"]["annealed"]["summary"], b["final"]["not_annealed"]["summary"]
        print(f"{b['label']}: phi annealed {last['annealed']}, not annealed {last['not_annealed']}, "
              f"q6 local {fa['order/q6_local']['mean']:.3f} vs {fn['order/q6_local']['mean']:.3f}")
    print(f"wall {timer.total():.1f} s -> {path}")
    return payload


if __name__ == "__main__":
    main()
