"""Thesis system-size study (Park 1990, Sec. 4.4, Fig. 4.10).

N = 64 / 125 / 216 / 343 spheres of d = 0.75 / 0.55 / 0.45 / 0.40 in, plus the 1000 of
d = 0.3 in, all in the 3 x 3 in floor (periodic x, y), delta = d/6, athermal, poured in **one**
call (:func:`hsjax.studies.size_scan`), ``--replicas`` members per size (the thesis ran each size
3 times). ``--layout padded``: one ensemble, every member padded to 1000 slots with inactive
spheres, each with its own diameters, step and masses; ``--layout grouped``: one unpadded
ensemble per size, the sizes run side by side in threads; ``auto`` (default) is grouped on a CPU.
The stored full-form results (``results/thesis_full``) were made with the padded layout. The
scan's run folder is ``<out>/runs/thesis_sizes`` (``hsjax analyze`` reads it: one row per size).

Reported per size: the bulk packing fraction where the bed is deep enough for the 3 d / 2 d
margins, the whole-bed fraction, the plane-growth mean over the thesis's heights (C.5 style), the
coordination at 1.05 d, the mean centre height Z-bar (the thesis's "normalised configuration
energy" Table: g Z-bar), and the passes.

Forms: ``--reduced``: 1 replica, at most 2,000 passes. Full: 3 replicas, at most 44,000 passes
(Sec. 4.4; Sec. 5 says 400,000: pass ``--max-sweeps 400000``).

Usage::

    python3 experiments/thesis_sizes.py --reduced
"""

from __future__ import annotations

import time

import numpy as np
import thesis_common as tc

from hsjax import studies

REDUCED = {"replicas": 1, "max_sweeps": 2_000, "window": 500, "tolerance": 2e-4}
FULL = {"replicas": 3, "max_sweeps": 44_000, "window": 500, "tolerance": 2e-4}
#: The thesis's reported values (Sec. 4.4) and implied mean centre heights [in] (its energy table).
THESIS = {64: (0.553, 1.490), 125: (0.535, 1.182), 216: (0.545, 1.084), 343: (0.564, 1.159), 1000: (0.555, None)}


def parser():
    p = tc.base_parser(__doc__)
    p.add_argument("--max-sweeps", type=int, default=None, help="pass cap of the pour")
    p.add_argument("--window", type=int, default=None, help="plateau window [passes]")
    p.add_argument("--tolerance", type=float, default=None, help="plateau tolerance [d per sphere per window]")
    p.add_argument("--systems", type=str, default=None,
                   help="comma-separated n:d pairs (default the thesis's 64:0.75,125:0.55,216:0.45,"
                        "343:0.40,1000:0.3)")
    p.add_argument("--layout", choices=studies.LAYOUTS, default="auto", help="size-scan layout")
    p.add_argument("--criterion", choices=("plateau", "passes"), default="plateau",
                   help="plateau: stop each member once its mean height stops falling (capped at "
                        "--max-sweeps); passes: run exactly --max-sweeps passes (plateau disabled)")
    return p


def parse_systems(text):
    if text is None:
        return list(studies.THESIS_SIZES)
    out = []
    for item in text.split(","):
        try:
            n, d = item.split(":")
            out.append((int(n), float(d)))
        except ValueError:
            raise SystemExit(f"systems: expected comma-separated n:d pairs such as 64:0.75, got {item!r}") from None
    return out


def pour_protocol(s: dict, criterion: str) -> dict:
    """The size scan's pour: the plateau criterion capped at ``max_sweeps``, or exactly
    ``max_sweeps`` passes (``criterion="passes"``; the window then only sets the chunk)."""
    if criterion == "passes":
        return {"kind": "pour", "criterion": "passes", "max_sweeps": int(s["max_sweeps"]),
                "chunk": int(s["window"])}
    return {"kind": "pour", "window": int(s["window"]), "tolerance": float(s["tolerance"]),
            "max_sweeps": int(s["max_sweeps"])}


def system_row(n: int, d: float, positions, diameters, box, passes) -> dict:
    """The size table's row of one system: its beds ``positions`` (B, n, 3) analysed on their
    own spheres (no padding slots) by :func:`thesis_common.thesis_tables`, beside the thesis's
    values; ``passes`` (B,) the passes each bed ran."""
    tables = tc.thesis_tables(positions, diameters, box, (True, True, False), spherical=False, voronoi=False)
    sm = tables["summary"]
    ref = THESIS.get(n, (None, None))
    return {"n": n, "diameter": d, "floor_over_d": float(box[0]) / d, "passes": np.asarray(passes),
            "thesis_phi": ref[0], "thesis_mean_height": ref[1],
            "bulk_packing_fraction": sm.get("bulk_packing_fraction"),
            "bed_packing_fraction": sm["bed_packing_fraction"],
            "plane_growth_mean": sm.get("plane_growth/mean"),
            "coordination_1_05": sm["coordination/1.05/mean"],
            "mean_height": sm["mean_height"], "bed_top_over_d": tc.spread(
                [r["bed_top_over_d"] for r in tables["replicas"]]),
            "q6_local": sm["order/q6_local"], "min_gap": sm["checks/min_gap"],
            "overlapping_pairs": sm["checks/overlapping_pairs"],
            "replicas": tables["replicas"]}


def main(argv=None) -> dict:
    args = parser().parse_args(argv)
    s = dict(REDUCED if args.reduced else FULL)
    for key in ("replicas", "max_sweeps", "window", "tolerance"):
        if getattr(args, key) is not None:
            s[key] = getattr(args, key)
    for key in ("replicas", "max_sweeps", "window"):
        tc.check_positive_int(key, s[key])
    systems = parse_systems(args.systems)
    timer = tc.Timer()
    folder = tc.run_folder(args.out, "thesis_sizes")
    t = time.perf_counter()
    result = studies.size_scan(systems, (3.0, 3.0, 5.0), replicas=int(s["replicas"]), seed=args.seed,
                               protocols=[pour_protocol(s, args.criterion)], layout=args.layout,
                               out_dir=str(folder), overwrite=True)
    scan_s = time.perf_counter() - t
    box = result.box
    pours = [p for p in result.summary["protocols"] if p["kind"] == "pour"]
    passes = np.asarray(pours[-1]["passes"]) if pours else np.full(len(result.members), -1)
    t = time.perf_counter()
    rows = [system_row(n, d, result.final_positions(k), result.final_diameters(k), box,
                       passes[result.system_members(k)])
            for k, (n, d) in enumerate(result.systems)]
    analysis_s = time.perf_counter() - t
    payload = {"study": "thesis_sizes", "form": tc.form_label(args.reduced, s, REDUCED, FULL),
               "settings": dict(s, layout=result.layout, criterion=args.criterion),
                   "seed": args.seed, "systems": rows, "trial_moves": result.summary.get("trial_moves"),
                   "run_folder": str(folder),
                   "wall_time_s": {"total": timer.total(), "size_scan_s": scan_s, "analysis_s": analysis_s,
                                    "note": "size_scan_s includes insertion, the jit compilation and the run folder's outputs"},
                   "machine": tc.machine_info(), "command": tc.command_line()}
    path = tc.write_json(args.out, "thesis_sizes.json", payload)
    tc.write_csv(args.out / "sizes.csv", {
        "n": [r["n"] for r in rows], "diameter": [r["diameter"] for r in rows],
        "phi_plane_mean": [r["plane_growth_mean"]["mean"] if r["plane_growth_mean"] else np.nan for r in rows],
        "phi_bed_mean": [r["bed_packing_fraction"]["mean"] for r in rows],
        "thesis_phi": [r["thesis_phi"] for r in rows]})
    for r in rows:
        print(f"N={r['n']:5d} d={r['diameter']}: phi_bed {r['bed_packing_fraction']['mean']:.4f} "
              f"plane {r['plane_growth_mean']} thesis {r['thesis_phi']}")
    print(f"wall {timer.total():.1f} s -> {path}")
    return payload


if __name__ == "__main__":
    tc.use_every_core()
    main()
