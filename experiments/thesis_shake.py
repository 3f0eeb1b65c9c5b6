"""Thesis shake (Park 1990, Secs. 4.1-4.3, 4.5; Tables C.2, C.4, C.6, C.8, C.10).

Starts from the poured beds of ``thesis_pour.py`` (``--from``, default
``<out>/pour_positions.npz``; without it the beds are poured here with the same settings) and
runs the thesis's two shaking variants on every replica, in one jitted ensemble each:

* **10 cycles** of a rigid lift of every sphere by d/6 followed by a fixed number of athermal
  passes (40,000 in the thesis; Secs. 4.1-4.3, Tables C.2-C.8);
* **12 cycles** x 20,000 passes (Sec. 4.5, C.10, Figs. 4.11b / 4.12b; its amplitude is not
  stated, d/6 is used).

Each variant is a library run (:func:`hsjax.jobs.run_job` on the poured beds) with its run
folder ``<out>/runs/thesis_shake_10_cycles`` / ``thesis_shake_12_cycles`` (``hsjax analyze``
reads them). The two variants' members take the two halves of the member streams
:func:`hsjax.rng.ensemble_keys` derives from ``--seed`` for 2 x replicas members, so they are
independent of each other while starting from the same beds.

Each shaken bed gets the analyses of ``thesis_pour.py`` (NN-CDF bins 1e-5 d as C.10), plus the
bulk packing fraction after every cycle.

Forms (flags override): ``--reduced``: 200 passes per 10-cycle cycle and 100 per 12-cycle cycle;
full: 40,000 and 20,000 (the thesis's).

Usage::

    python3 experiments/thesis_pour.py --reduced && python3 experiments/thesis_shake.py --reduced
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import thesis_common as tc
import thesis_pour

from hsjax import jobs, outputs, rng, run
from hsjax.config import ProtocolSpec

REDUCED = {"passes_10": 200, "passes_12": 100}
FULL = {"passes_10": 40_000, "passes_12": 20_000}


def parser():
    p = thesis_pour.parser()
    p.description = __doc__
    p.add_argument("--from", dest="source", type=Path, default=None,
                   help="pour_positions.npz of thesis_pour.py (default <out>/pour_positions.npz)")
    p.add_argument("--passes-10", type=int, default=None, help="passes per cycle, 10-cycle variant")
    p.add_argument("--passes-12", type=int, default=None, help="passes per cycle, 12-cycle variant")
    p.add_argument("--amplitude", type=float, default=1.0 / 6.0, help="lift per cycle [d]")
    p.add_argument("--skip-12", action="store_true", help="run only the 10-cycle variant")
    return p


def shake_variant(scene, start, keys, name, cycles, passes, amplitude, *, source, seed, out):
    """One shaking variant as a library run (:func:`hsjax.jobs.run_job`) into its run folder.

    Args:
        start: (B, N, 3) poured beds; keys: ``(order_key, member_keys (B,))``.
        amplitude: lift per cycle [length].

    Returns:
        ``(final positions (B, N, 3) float64, the shake's result of summary.json, the run
        summary, the run folder, wall seconds)``.
    """
    folder = tc.run_folder(out, f"thesis_shake_{name}")
    options = {"amplitude": float(amplitude), "cycles": int(cycles), "passes": int(passes),
               "chunk": min(int(passes), 500)}
    ens = run.make_ensemble(scene, start, order_key=keys[0], member_keys=keys[1])
    recipe = dict(scene.to_dict(), seed=int(seed), replicas=len(start),
                  init={"method": "positions", "source": source,
                        "note": "member b starts from poured bed b of the source"},
                  protocol=[dict(kind="shake", **options)],
                  study={"kind": "thesis_shake", "variant": name})
    t = time.perf_counter()
    summary = jobs.run_job(ens, [ProtocolSpec("shake", options)], recipe=recipe, out_dir=str(folder),
                           progress=False, overwrite=True)
    wall = time.perf_counter() - t
    positions = outputs.read_final(folder / "final.npz")["positions"]
    return positions, summary["protocols"][0], summary, folder, wall


def main(argv=None) -> dict:
    args = parser().parse_args(argv)
    s = dict(REDUCED if args.reduced else FULL)
    for key in ("passes_10", "passes_12"):
        if getattr(args, key) is not None:
            s[key] = tc.check_positive_int(key, getattr(args, key))
    if not 0 < args.amplitude <= 2:
        raise SystemExit(f"amplitude: expected a lift in (0, 2] d, got {args.amplitude!r}")
    timer = tc.Timer()
    scene = thesis_pour.make_scene(args)
    source = args.source or (args.out / "pour_positions.npz")
    times = {}
    if Path(source).is_file():
        with np.load(source) as data:
            start = np.asarray(data["positions"], np.float64)
            pour_seed = int(data["seed"])
        if start.shape[1:] != (scene.num_spheres, 3):
            raise SystemExit(f"--from: {source} holds beds of shape {start.shape[1:]}, but the scene has "
                             f"{scene.num_spheres} spheres (pass the same --n / --floor as the pour)")
        if args.replicas is not None:
            start = start[: args.replicas]
        poured_from = str(source)
    else:
        ps = thesis_pour.settings(args)
        start, _, _, pour_folder, times = thesis_pour.pour_beds(scene, ps["replicas"], args.seed, ps, args.out)
        pour_seed, poured_from = args.seed, f"poured here ({pour_folder}): {ps}"
    d = float(np.asarray(scene.diameters)[0])
    box = np.asarray(scene.box, np.float64)
    variants = [("10_cycles", 10, s["passes_10"], 1e-5)]
    if not args.skip_12:
        variants.append(("12_cycles", 12, s["passes_12"], 1e-5))
    out, folders = {}, {}
    # every variant starts from the same poured beds; variant v's members take member streams
    # v B ... v B + B - 1 of the library's keys for 2 B members (one seed, independent streams)
    batch = len(start)
    order_key, member_keys, _ = rng.ensemble_keys(args.seed, 2 * batch)
    for v, (name, cycles, passes, nn_bin) in enumerate(variants):
        keys = (order_key, member_keys[v * batch:(v + 1) * batch])
        pos, shaken, _, folder, wall = shake_variant(
            scene, start, keys, name, cycles, passes, args.amplitude * d, source=poured_from, seed=args.seed,
            out=args.out)
        folders[name] = str(folder)
        # (C + 1, B): before shaking, then after every cycle (null where the bed is too thin)
        phi = [shaken["initial_bulk_packing_fraction"]] + [r["bulk_packing_fraction"] for r in shaken["records"]]
        phi = np.asarray([[np.nan if x is None else x for x in row] for row in phi], np.float64)
        t = time.perf_counter()
        tables = tc.thesis_tables(pos, np.asarray(scene.diameters), box, scene.periodic, nn_bin_width=nn_bin)
        times[f"shake_{name}_s"] = wall
        times[f"analysis_{name}_s"] = time.perf_counter() - t
        out[name] = dict(cycles=cycles, passes_per_cycle=passes, amplitude_over_d=args.amplitude,
                         bulk_packing_fraction_per_cycle=phi,
                         energy_per_cycle=[r["energy"] for r in shaken["records"]], run_folder=str(folder),
                         **tables)
        if name == "10_cycles":
            summary = tables["summary"]
            tc.write_csv(args.out / "shake_coordination.csv", {
                "contacts": np.arange(13),
                **{f"percent_{t}": summary[f"coordination/{t}/percent"]["mean"] for t in ("1.01", "1.05", "1.1")}})
            tc.write_csv(args.out / "shake_phi_per_cycle.csv", {
                "cycle": np.arange(cycles + 1), "phi_bulk_mean": np.nanmean(phi, axis=1)})
    payload = {"study": "thesis_shake", "form": tc.form_label(args.reduced, s, REDUCED, FULL), "settings": s,
                   "poured_from": poured_from, "pour_seed": pour_seed, "seed": args.seed, "replicas": len(start),
                   "wall_time_s": dict(total=timer.total(), **times,
                                    note="each shake includes its jit compilation and its run folder's outputs"),
                   "machine": tc.machine_info(), "command": tc.command_line(), "run_folders": folders,
                   "variants": out}
    path = tc.write_json(args.out, "thesis_shake.json", payload)
    for name in out:
        sm = out[name]["summary"]
        print(f"thesis_shake {name}: phi_bulk {sm['bulk_packing_fraction']}, "
              f"Z(1.05) {sm['coordination/1.05/mean']}")
    print(f"wall {timer.total():.1f} s -> {path}")
    return payload


if __name__ == "__main__":
    tc.use_every_core()
    main()
