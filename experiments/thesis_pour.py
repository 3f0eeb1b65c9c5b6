"""Thesis pour (Park 1990, Secs. 4.1-4.3 and 4.5; Tables C.1, C.3, C.5, C.7, C.9).

Pours ``--replicas`` independent beds of the thesis scene (:func:`hsjax.scene.thesis_scene`:
N = 1000, d = 0.3 in, 3 x 3 in floor periodic in x and y, insertion below 5 in, delta = d/6,
athermal) in one jitted ensemble, until each has settled (plateau criterion: the block mean of the
mean height falls by less than ``--tolerance`` d per ``--window`` passes) or ``--max-sweeps``.
The pour is a library run (:func:`hsjax.jobs.execute`, random insertion and member streams from
``--seed``) whose run folder is ``<out>/runs/thesis_pour`` (``hsjax analyze`` reads it). Then
every bed is analysed with :mod:`hsjax.analysis`:

* coordination at 1.01 / 1.05 / 1.10 d (C.1), with and without rattlers, next to the Voronoi
  face-neighbour count (the thesis's Sec. 5 proposal);
* spherical growth (C.3): the thesis's uncorrected form (sample centres in cubes of half-side
  2 / 3 / 4 d around its sample centre, sample spheres not clipped to the bed) and the corrected
  one (only sample spheres inside the bed);
* plane growth (C.5) at the thesis's heights 0.5 ... 2.9 in, below the bed top;
* g_code (C.7, the thesis's un-normalised bins of 0.2 d) with its peaks, and the normalised g(r);
* nearest-neighbour distances and their CDF in bins of 2e-6 d (C.9), the median D_mnn and the
  "corrected packing density" phi (D_mnn / d)^3 (Sec. 4.5);
* q4 / q6 and a float64 overlap recheck.

Forms (flags override): ``--reduced``: 2 replicas, at most 3,000 passes (a few minutes on 2
cores; not settled to the thesis's level). Full: 3 replicas, at most 415,000 passes (the
Sec. 4.5 pour), window 2,000, tolerance 1e-4 d (hours on a CPU; meant for a GPU).

Writes ``thesis_pour.json``, ``pour_positions.npz`` (the beds, read by ``thesis_shake.py``),
``pour_*.csv`` and the run folder ``runs/thesis_pour/`` into ``--out`` (``--analyse-only`` runs
nothing and writes no run folder).

Usage::

    python3 experiments/thesis_pour.py --reduced
    python3 experiments/thesis_pour.py --replicas 4 --max-sweeps 100000
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import thesis_common as tc

from hsjax import jobs, outputs
from hsjax.config import InitSpec, ProtocolSpec, RunSpec
from hsjax.scene import thesis_scene

REDUCED = {"replicas": 2, "max_sweeps": 3_000, "window": 500, "tolerance": 2e-4}
FULL = {"replicas": 3, "max_sweeps": 415_000, "window": 2_000, "tolerance": 1e-4}


def parser():
    p = tc.base_parser(__doc__)
    p.add_argument("--max-sweeps", type=int, default=None, help="pass cap of the pour")
    p.add_argument("--window", type=int, default=None, help="plateau window [passes]")
    p.add_argument("--tolerance", type=float, default=None, help="plateau tolerance [d per sphere per window]")
    p.add_argument("--n", type=int, default=1000, help="spheres (the thesis: 1000; smaller for tests)")
    p.add_argument("--floor", type=float, default=3.0, help="floor side [in] (the thesis: 3.0)")
    p.add_argument("--float64", action="store_true",
                   help="run the sampler in float64 (float32 resolves gaps only down to ~1e-6 d, "
                        "coarser than the thesis's C.9 bins of 2e-6 d)")
    p.add_argument("--analyse-only", type=Path, default=None, metavar="NPY",
                   help="skip the pour: analyse stored beds, an (N, 3) or (B, N, 3) .npy (e.g. "
                        "results/thesis_settled_bed.npy, 20,000 passes, from bench_sampler.py)")
    p.add_argument("--stored-passes", type=int, default=20_000,
                   help="with --analyse-only: the passes the stored beds ran (recorded only)")
    return p


def settings(args) -> dict:
    base = dict(REDUCED if args.reduced else FULL)
    for key in ("replicas", "max_sweeps", "window", "tolerance"):
        if getattr(args, key) is not None:
            base[key] = getattr(args, key)
    tc.check_positive_int("replicas", base["replicas"])
    tc.check_positive_int("max_sweeps", base["max_sweeps"])
    tc.check_positive_int("window", base["window"])
    if not base["tolerance"] > 0:
        raise SystemExit(f"tolerance: expected > 0, got {base['tolerance']!r}")
    tc.check_positive_int("n", args.n)
    if not args.floor > 0.6:
        raise SystemExit(f"floor: expected a floor side > 0.6 in (2 d), got {args.floor!r}")
    return base


def make_scene(args):
    if args.float64:
        import jax

        jax.config.update("jax_enable_x64", True)
    return thesis_scene(n=int(args.n), box=(float(args.floor), float(args.floor), 5.0),
                        dtype="float64" if args.float64 else "float32")


def pour_beds(scene, replicas: int, seed: int, s: dict, out):
    """Random insertion of every replica, then the pour, as one library run (:func:`hsjax.jobs.execute`,
    every draw from ``seed``) into the run folder ``<out>/runs/thesis_pour``.

    Returns:
        ``(positions (B, N, 3) float64, the pour's result of summary.json, the run summary, the
        run folder, wall times)``.
    """
    folder = tc.run_folder(out, "thesis_pour")
    pour = ProtocolSpec("pour", {"window": int(s["window"]), "tolerance": float(s["tolerance"]),
                                 "max_sweeps": int(s["max_sweeps"]), "chunk": min(int(s["window"]), 500)})
    spec = RunSpec(scene=scene, init=InitSpec("random", {}), protocols=[pour], seed=int(seed),
                   replicas=int(replicas))
    t = time.perf_counter()
    summary = jobs.execute(spec, str(folder), progress=False, overwrite=True)
    wall = time.perf_counter() - t
    positions = outputs.read_final(folder / "final.npz")["positions"]
    insertion = float(summary["init"]["seconds"])
    return positions, summary["protocols"][0], summary, folder, {"insertion_s": insertion, "pour_s": wall - insertion}


def main(argv=None) -> dict:
    args = parser().parse_args(argv)
    s = settings(args)
    timer = tc.Timer()
    scene = make_scene(args)
    if args.analyse_only is not None:
        pos = np.load(args.analyse_only).astype(np.float64)
        pos = pos[None] if pos.ndim == 2 else pos
        if pos.shape[1:] != (scene.num_spheres, 3):
            raise SystemExit(f"analyse-only: {args.analyse_only} holds shape {pos.shape}, expected "
                             f"(B, {scene.num_spheres}, 3)")
        passes = [int(args.stored_passes)] * len(pos)
        return write_results(args.out, scene, pos, passes, [False] * len(pos), {}, timer,
                             {"source": str(args.analyse_only), "max_sweeps": int(args.stored_passes)},
                             form=f"stored beds ({len(pos)}), analysis only", seed=args.seed, trial_moves=0)
    pos, poured, summary, folder, times = pour_beds(scene, s["replicas"], args.seed, s, args.out)
    return write_results(args.out, scene, pos, poured["passes"], poured["converged"], times, timer, s,
                         form=tc.form_label(args.reduced, s, REDUCED, FULL), seed=args.seed,
                         trial_moves=int(summary["trial_moves"]), run_folder=folder)


def write_results(out, scene, pos, passes, converged, times, timer, s, *, form, seed, trial_moves,
                  run_folder=None) -> dict:
    """Analyse the poured beds ``pos`` (B, N, 3) and write thesis_pour.json, the npz and CSVs;
    ``run_folder``: the library run folder of the pour (recorded in the JSON; None for stored
    beds)."""
    out = Path(out)
    diam = np.asarray(scene.diameters, np.float64)
    box = np.asarray(scene.box, np.float64)
    t = time.perf_counter()
    tables = tc.thesis_tables(pos, diam, box, scene.periodic, nn_bin_width=2e-6)
    times = dict(times, analysis_s=time.perf_counter() - t)
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / "pour_positions.npz", positions=pos, diameters=diam, box=box,
             periodic=np.asarray(scene.periodic), seed=seed, passes=np.asarray(passes))
    summary = tables["summary"]
    tc.write_csv(out / "pour_coordination.csv", {
        "contacts": np.arange(13),
        **{f"percent_{t}": summary[f"coordination/{t}/percent"]["mean"] for t in ("1.01", "1.05", "1.1")}})
    tc.write_csv(out / "pour_g_code.csv", {"r_over_d": summary["g_code/r_over_d"],
                                           "g_code_mean": summary["g_code/g"]["mean"]})
    payload = dict(
        study="thesis_pour", form=form, settings=s,
        scene={"n": scene.num_spheres, "box": box, "diameter": float(diam[0]), "max_move": float(scene.max_move),
                   "periodic": scene.periodic, "temperature": 0.0, "dtype": scene.dtype},
        seed=seed, passes=passes, converged=converged,
        wall_time_s=dict(total=timer.total(), **times,
                         note="pour_s includes the one-time jit compilation of the sweep chunk and the run folder's outputs"),
        trial_moves=trial_moves, machine=tc.machine_info(), command=tc.command_line(),
        run_folder=None if run_folder is None else str(run_folder),
        **tables)
    path = tc.write_json(out, "thesis_pour.json", payload)
    print(f"thesis_pour: {len(pos)} replicas, passes {np.asarray(passes).tolist()}, "
          f"phi_bulk {summary['bulk_packing_fraction']}, Z(1.05) {summary['coordination/1.05/mean']}, "
          f"wall {timer.total():.1f} s -> {path}")
    return payload


if __name__ == "__main__":
    tc.use_every_core()
    main()
