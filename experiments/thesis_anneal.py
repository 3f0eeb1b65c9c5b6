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
from pathlib import Path

import anneal_search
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


#: The thesis's sample centre height of its analysis programs, 2.5 d above the floor [d].
SAMPLE_CENTRE_D = 2.5


def measure_variants(positions, diameters, box, periodic) -> dict:
    """Every reading of "the packing density" of beds ``positions`` (B, N, 3) the thesis might
    have meant, each with the Steinhardt q6 (12 nearest neighbours) of the spheres in the same
    region, so that a value near the thesis's 0.618 can be told apart from a partly crystalline
    bed.

    Variants: ``whole_bed`` (solid below the bed top), ``core_1d`` / ``core_0.5d`` (1 d or 0.5 d
    above the floor to as far below the top), ``bulk`` (3 d / 2 d margins; only where they fit),
    ``plane_growth`` (mean of the cumulative fractions at the thesis's heights 0.5 ... 2.9 in below
    the top), ``spherical_thesis_{2,3,4}d`` (the thesis's uncorrected spherical growth, mean over
    radii), ``spherical_corrected`` and ``voronoi_region`` / ``voronoi_local`` (cells inside the
    core). Values are mean / spread over the beds.
    """
    args, d = tc.batch_args(positions, diameters, box, periodic)
    pos, diam = args[0], args[1]
    batch = pos.shape[0]
    phi_bed, tops = tc.bed_packing_fraction(*args)

    def ranges(lo, hi_margin):
        return np.stack([np.full(batch, lo), tops - hi_margin], axis=1)

    def q6_in(z_range):
        res = tc._try(tc.an.steinhardt_order, *args, degrees=(6,), z_range=z_range)
        return (np.full(batch, np.nan), np.full(batch, np.nan)) if res is None else (
            np.asarray(res.local_mean)[:, 0], np.asarray(res.global_order)[:, 0])

    def region_fraction(z_range):
        res = tc._try(tc.an.bulk_packing_fraction, *args, z_range=z_range)
        return np.full(batch, np.nan) if res is None else np.asarray(res.packing_fraction, np.float64)

    rows = {}
    whole = ranges(0.0, 0.0)
    rows["whole_bed"] = (phi_bed, *q6_in(whole))
    for label, margin in (("core_1d", 1.0), ("core_0.5d", 0.5)):
        z = ranges(margin * d, margin * d)
        rows[label] = (region_fraction(z), *q6_in(z))
    bulk = ranges(3.0 * d, 2.0 * d)
    fits = bulk[:, 1] - bulk[:, 0] >= d
    rows["bulk"] = (np.where(fits, region_fraction(np.where(fits[:, None], bulk, whole)), np.nan), *q6_in(
        np.where(fits[:, None], bulk, whole)))
    plane = np.full(batch, np.nan)
    for b in range(batch):
        heights = tc.THESIS_PLANE_HEIGHTS[tc.THESIS_PLANE_HEIGHTS <= tops[b]]
        if len(heights):
            plane[b] = float(np.mean(tc.an.cumulative_packing_fraction(pos[b], diam[b], box, heights, periodic)))
    rows["plane_growth"] = (plane, *q6_in(whole))
    centre_z = ranges(max(0.0, SAMPLE_CENTRE_D - 1.5) * d, 0.0)
    for w in (2.0, 3.0, 4.0):
        g = tc._try(tc.an.spherical_growth_packing_fraction, *args, mode="thesis", centre_half_width=w,
                    sample_centre=np.array([box[0] / 2, box[1] / 2, SAMPLE_CENTRE_D * d]))
        rows[f"spherical_thesis_{int(w)}d"] = (np.full(batch, np.nan) if g is None else np.asarray(g.mean),
                                              *q6_in(centre_z))
    g = tc._try(tc.an.spherical_growth_packing_fraction, *args, mode="corrected")
    rows["spherical_corrected"] = (np.full(batch, np.nan) if g is None else np.asarray(g.mean), *q6_in(whole))
    core = ranges(1.0 * d, 1.0 * d)
    cells = tc._try(tc.an.voronoi_cells, *args, z_range=core)
    if cells is not None:
        rows["voronoi_region"] = (np.asarray(cells.region_packing_fraction), *q6_in(core))
        rows["voronoi_local"] = (np.asarray(cells.mean_local_packing_fraction), *q6_in(core))
    return {name: {"phi": tc.spread(v), "q6_local": tc.spread(q), "Q6_global": tc.spread(g6),
                   "phi_per_bed": v, "q6_per_bed": q}
            for name, (v, q, g6) in rows.items()}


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
    np.savez(Path(out) / f"anneal_{label}_stages.npz", marks=np.asarray(marks),
             **{f"positions_{m}": recorded[m] for m in marks})
    t = time.perf_counter()
    final = {"annealed": tc.thesis_tables(pos[:r], diam, box, scene.periodic, spherical=False),
             "not_annealed": tc.thesis_tables(pos[r:], diam, box, scene.periodic, spherical=False)}
    variants = {f"{key}_{mark}": measure_variants(recorded[mark][sl], diam, box, scene.periodic)
                for mark in sorted({total, compare})
                for key, sl in (("annealed", slice(0, r)), ("not_annealed", slice(r, 2 * r)))}
    profiles = {}
    for key, sl in (("annealed", slice(0, r)), ("not_annealed", slice(r, 2 * r))):
        prof = tc.an.packing_fraction_profile(
            pos[sl], diam, box, bin_width=0.05)
        profiles[key] = {"z_over_d": prof.centres / D, "phi": np.nanmean(prof.packing_fraction, axis=0)}
    return {"label": label, "n": n, "floor": floor, "floor_over_d": floor / D, "passes": total,
                "stage_ends": stage_ends, "comparison_passes": compare, "stages": stages, "final": final,
                "profiles": profiles, "variants": variants, "run_folder": str(folder),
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
    crystals = anneal_search.crystal_q6()
    for b in out:
        # the crystallinity threshold of anneal_search.py: halfway from the box's random reference
        # (its not-annealed beds, whole bed, at the end) to perfect hcp
        ref = b["variants"][f"not_annealed_{b['passes']}"]["whole_bed"]["q6_local"]["mean"]
        threshold = anneal_search.q6_threshold(ref, crystals["hcp"])
        b["crystallinity"] = {"q6_fcc": crystals["fcc"], "q6_hcp": crystals["hcp"], "q6_reference": ref,
                              "threshold": threshold}
        for variant in b["variants"].values():
            for row in variant.values():
                q = row["q6_local"]["mean"]
                row["crystalline"] = None if q is None else bool(q >= threshold)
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
    tc.use_every_core()
    main()
