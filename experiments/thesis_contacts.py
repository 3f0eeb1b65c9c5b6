"""Contact closure of the thesis pour against passes (Park 1990, Sec. 4.5, Table C.9).

The thesis reports, after 4.15e5 passes of its athermal pour, a median nearest-neighbour distance
D_mnn = 1.0000066 d (a median gap of 6.6e-6 d) and coordination numbers Z(1.01 d) = 4.98,
Z(1.05 d) = 5.96... (C.1). A T* = 0 Metropolis bed closes its gaps only as fast as the accepted
moves let it, so the gap at a given pass count is a property of the run length. This script
records, at log-spaced pass counts of one pour (``--checkpoints`` of them from ``--first`` to
``--max-passes``), for every replica:

* the median nearest-neighbour gap ``D_nn / d - 1`` over all spheres and over unique pairs (the
  thesis's D_mnn), its quartiles, and the smallest gap (the overlap check, in float64);
* the coordination Z at 1.01 / 1.05 / 1.10 d in the bulk region of ``hsjax analyze``;
* the bulk packing fraction and the mean height.

The pour is a library run (:func:`hsjax.jobs.execute`: random insertion, member streams from
``--seed``, exactly ``--max-passes`` passes, no plateau stop) with its run folder
``<out>/runs/thesis_contacts`` (checkpointed every ``--checkpoint-every`` passes; ``hsjax
analyze`` reads it). The records are taken between chunks (chunk ``--chunk`` passes, so the
checkpoints are rounded to multiples of it) and rewritten to ``thesis_contacts.json`` after each
one, so an interrupted run keeps every record it made; the beds of each record point are saved
as ``beds_<passes>.npz``. At the end the full thesis tables of
``thesis_pour.py`` are computed on the final beds.

``--resume`` continues an interrupted study from its run folder's latest checkpoint (the same
command line plus ``--resume``; the settings, seed and scene must be those of
``thesis_contacts.json``). The pour continues bit-identically (:func:`hsjax.jobs.resume`); the
records up to the checkpoint are kept, those the interrupted process made after it are made
again from the same beds, and a record point that falls on the checkpoint itself is taken from
the checkpoint's positions (the job saves before it calls the record hook, so a process killed
between the two lost it). A record's ``wall_s`` after a resume is the checkpoint's booked pour
seconds (insertion included) plus this process's seconds since it started.

Three causes of a slower closure than the thesis's can be separated:

* ``--float64``: the sampler in float64. float32 positions near z = 1.5 in resolve about 1e-7 in
  (4e-7 d), and the contact margin of float32 is 2**-18 d (3.8e-6 d) against 2**-44 d in float64,
  so float32 cannot close a gap below a few 1e-6 d: that would show as a floor of the gap.
* ``--order fixed-last``: the thesis's FORTRAN visiting order, a uniform random permutation of
  labels 1 .. N-1 followed by label N in every pass (its list shifting keeps the last label
  last). This is an option of this experiment only: it replaces
  :func:`hsjax.draws.visiting_order` in this process before anything is compiled; the library
  default (a fresh uniform permutation of all N) is unchanged. Both orders leave the Boltzmann
  distribution invariant.
* the move distribution is the thesis's (uniform in a cube of half-side delta = d/6) in every run.

Forms: ``--reduced``: 2 replicas, 3,000 passes, 5 checkpoints (seconds to minutes; checks the
code path). Full: 4 replicas, 415,000 passes (the thesis's Sec. 4.5 pour), 16 checkpoints from
500 passes.

Usage::

    python3 experiments/thesis_contacts.py --reduced
    python3 experiments/thesis_contacts.py --replicas 8 --out results/thesis_long/contacts_f32
    python3 experiments/thesis_contacts.py --float64 --out results/thesis_long/contacts_f64
    python3 experiments/thesis_contacts.py --order fixed-last --out results/thesis_long/contacts_fixed_last
    python3 experiments/thesis_contacts.py --replicas 8 --out results/thesis_long/contacts_f32 --resume
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import thesis_common as tc

from hsjax import analysis as an
from hsjax import checkpoint as ckpt_lib
from hsjax import draws, io, jobs, outputs
from hsjax import rng as rng_lib
from hsjax.config import InitSpec, ProtocolSpec, RunSpec
from hsjax.scene import thesis_scene

REDUCED = {"replicas": 2, "max_passes": 3_000, "checkpoints": 5, "first": 500}
FULL = {"replicas": 4, "max_passes": 415_000, "checkpoints": 16, "first": 500}
ORDERS = ("random", "fixed-last")


def parser():
    p = tc.base_parser(__doc__)
    p.add_argument("--max-passes", type=int, default=None, help="passes of the pour (no plateau stop)")
    p.add_argument("--checkpoints", type=int, default=None, help="log-spaced record points (>= 2)")
    p.add_argument("--first", type=int, default=None, help="first record point [passes]")
    p.add_argument("--extra-points", default="", metavar="P1,P2,...",
                   help="more record points [passes] (e.g. 400000 to read a size-study row off the same run)")
    p.add_argument("--chunk", type=int, default=500, help="passes per jitted chunk (records fall on multiples)")
    p.add_argument("--checkpoint-every", type=int, default=20_000, help="run-folder checkpoint interval [passes]")
    p.add_argument("--order", choices=ORDERS, default="random",
                   help="visiting order: random (the library's) or fixed-last (the thesis's FORTRAN)")
    p.add_argument("--float64", action="store_true", help="run the sampler in float64")
    p.add_argument("--n", type=int, default=1000, help="spheres (the thesis: 1000; smaller for tests)")
    p.add_argument("--floor", type=float, default=3.0, help="floor side [in] (the thesis: 3.0)")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted study in --out from its latest checkpoint (same settings)")
    return p


def settings(args) -> dict:
    s = dict(REDUCED if args.reduced else FULL)
    for key in ("replicas", "max_passes", "checkpoints", "first"):
        if getattr(args, key) is not None:
            s[key] = getattr(args, key)
    tc.check_positive_int("replicas", s["replicas"])
    tc.check_positive_int("max_passes", s["max_passes"])
    tc.check_positive_int("checkpoints", s["checkpoints"], low=2)
    tc.check_positive_int("first", s["first"])
    tc.check_positive_int("chunk", args.chunk)
    tc.check_positive_int("checkpoint_every", args.checkpoint_every)
    tc.check_positive_int("n", args.n, low=2)
    if not args.floor > 0.6:
        raise SystemExit(f"floor: expected a floor side > 0.6 in (2 d), got {args.floor!r}")
    if s["first"] > s["max_passes"]:
        raise SystemExit(f"first: expected at most --max-passes ({s['max_passes']}), got {s['first']}")
    try:
        extra = sorted({int(v) for v in str(args.extra_points).split(",") if v.strip()})
    except ValueError:
        raise SystemExit(f"extra-points: expected comma-separated integers, got {args.extra_points!r}") from None
    if any(not 1 <= v <= s["max_passes"] for v in extra):
        raise SystemExit(f"extra-points: expected pass counts in [1, {s['max_passes']}], got {args.extra_points!r}")
    s.update(extra_points=extra)
    s.update(chunk=int(args.chunk), order=args.order, dtype="float64" if args.float64 else "float32",
             checkpoint_every=int(args.checkpoint_every))
    return s


def record_points(first: int, last: int, count: int, chunk: int) -> list:
    """Log-spaced pass counts from ``first`` to ``last``, rounded up to multiples of ``chunk``
    (the records are taken between chunks); ``last`` itself is always included."""
    raw = np.geomspace(first, last, count)
    # (the small slack keeps a point that geomspace lands a rounding error above a multiple on it)
    points = sorted({min(int(np.ceil(v / chunk - 1e-9)) * chunk, last) for v in raw} | {last})
    return points


def fixed_last_order(scene, order_key, sweep):
    """(N,) int32: the thesis's visiting order, a uniform random permutation of ``0 .. N-2`` from
    the sweep's order stream, then ``N-1`` (the FORTRAN's label n moved last in every pass)."""
    import jax.numpy as jnp

    n = scene.num_spheres
    head = rng_lib.permutation(rng_lib.stream(order_key, sweep, rng_lib.STREAM_ORDER), n - 1)
    return jnp.concatenate([head, jnp.full((1,), n - 1, head.dtype)])


def use_order(order: str):
    """Install the visiting order of this process (before anything is compiled); returns the
    function it replaced (``main`` puts it back and drops the compiled chunks that used it)."""
    previous = draws.visiting_order
    if order == "fixed-last":
        draws.visiting_order = fixed_last_order
    elif order != "random":
        raise SystemExit(f"order: expected one of {ORDERS}, got {order!r}")
    return previous


def closure_metrics(positions, diameters, box, periodic) -> list:
    """Per replica of ``positions`` (B, N, 3): the gap statistics, Z at the thesis's tolerances in
    the bulk region of ``hsjax analyze``, the bulk packing fraction and the mean height."""
    args, d = tc.batch_args(positions, diameters, box, periodic)
    pos = args[0]
    batch = pos.shape[0]
    regions = an.analysis_regions(*args)
    region = np.stack([regions.z_lo, regions.z_hi], axis=1)
    coord = an.coordination_numbers(*args, tolerances=an.THESIS_TOLERANCES, z_range=region)
    bulk_range = np.stack([np.full(batch, 3.0 * d), regions.bed_top - 2.0 * d], axis=1)
    bulk = np.where(regions.bulk_fits, an.bulk_packing_fraction(*args, z_range=np.where(
        regions.bulk_fits[:, None], bulk_range, np.stack([np.zeros(batch), regions.bed_top], 1))).packing_fraction,
        np.nan)
    nn = an.nearest_neighbours(*args)
    rows = []
    for b in range(batch):
        gaps = nn.ratio[b] - 1.0
        unique = gaps[nn.unique[b]]
        rows.append({
            "median_gap": float(np.median(gaps)),
            "median_gap_unique": float(np.median(unique)),
            "gap_quartiles": np.quantile(gaps, [0.25, 0.75]).tolist(),
            "min_gap": float(np.min(gaps)),
            "z": {f"{t:g}": float(coord.mean[b, k]) for k, t in enumerate(coord.tolerances)},
            "bulk_packing_fraction": None if not regions.bulk_fits[b] else float(bulk[b]),
            "mean_height_over_d": float(pos[b, :, 2].mean() / d),
        })
    return rows


def summarise_records(records: list) -> list:
    """Per record point: the median over replicas of the median gap, and mean / spread of the rest."""
    out = []
    for rec in records:
        reps = rec["replicas"]
        gaps = np.array([r["median_gap"] for r in reps])
        row = {"passes": rec["passes"], "wall_s": rec["wall_s"],
               "median_gap": tc.spread(gaps), "median_gap_unique": tc.spread([r["median_gap_unique"] for r in reps]),
               "min_gap": float(min(r["min_gap"] for r in reps))}
        for t in ("1.01", "1.05", "1.1"):
            row[f"z_{t}"] = tc.spread([r["z"][t] for r in reps])
        bulk = [r["bulk_packing_fraction"] for r in reps if r["bulk_packing_fraction"] is not None]
        row["bulk_packing_fraction"] = tc.spread(bulk) if bulk else None
        out.append(row)
    return out


def closure_slope(summary: list, since: int) -> dict:
    """Least-squares slope of log(median gap) against log(passes) over the record points at or
    after ``since`` passes (a power law gap ~ passes**slope), and the gap it extrapolates to at
    the thesis's 4.15e5 passes."""
    pts = [(r["passes"], r["median_gap"]["mean"]) for r in summary
           if r["passes"] >= since and r["median_gap"]["mean"] and r["median_gap"]["mean"] > 0]
    if len(pts) < 2:
        return {"since": since, "slope": None, "gap_at_415000": None, "points": len(pts)}
    x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    slope, icpt = np.polyfit(x, y, 1)
    return {"since": since, "slope": float(slope), "gap_at_415000": float(np.exp(icpt + slope * np.log(415_000))),
            "points": len(pts)}


def main(argv=None) -> dict:
    """Run the study (see the module doc); a caller's process gets its visiting order and float
    width back afterwards (the library default is never changed for anyone else)."""
    import jax

    args = parser().parse_args(argv)
    s = settings(args)
    x64 = jax.config.read("jax_enable_x64")
    previous = use_order(s["order"])
    try:
        if args.float64:
            jax.config.update("jax_enable_x64", True)
        return _study(args, s)
    finally:
        if draws.visiting_order is not previous:
            draws.visiting_order = previous
            jax.clear_caches()  # compiled chunks hold the order they were traced with
        jax.config.update("jax_enable_x64", x64)


def scene_record(scene) -> dict:
    """The scene fields ``thesis_contacts.json`` stores (and a resume checks)."""
    return {"n": scene.num_spheres, "box": [float(v) for v in np.asarray(scene.box, np.float64)],
            "diameter": float(np.asarray(scene.diameters, np.float64)[0]), "max_move": float(scene.max_move),
            "dtype": scene.dtype}


def resumable(out: Path, folder: Path, s: dict, seed: int, scene) -> dict:
    """What a resumed study continues from: ``{"records", "done", "wall", "positions"}``, the
    stored records up to the checkpoint, its pass count, booked seconds and (B, N, 3) positions.
    Exits with a message naming what differs when ``out`` holds another study (or none)."""
    path = out / "thesis_contacts.json"
    if not path.is_file():
        raise SystemExit(f"resume: {path} not found; start the study without --resume")
    stored = json.loads(path.read_text())
    # compared as stored: through the same JSON writer
    mine = json.loads(io.dumps({"settings": s, "seed": int(seed), "scene": scene_record(scene)}))
    for key, value in mine.items():
        if stored.get(key) != value:
            raise SystemExit(f"resume: {path} was made with other {key} ({stored.get(key)!r}); this command "
                             f"gives {value!r}")
    try:
        tree, meta = ckpt_lib.Checkpointer(jobs.checkpoint_folder(folder)).restore()
    except ckpt_lib.CheckpointError as exc:
        raise SystemExit(f"resume: no checkpoint to continue from in {folder} ({exc})") from None
    done = int(meta["done"])
    records = [r for r in stored.get("records", []) if int(r["passes"]) <= done]
    wall = float(meta.get("wall", 0.0)) + float(meta.get("init_seconds", 0.0))
    return {"records": records, "done": done, "wall": wall,
            "positions": np.asarray(tree["ensemble"]["state"]["positions"], np.float64)}


def _study(args, s) -> dict:
    timer = tc.Timer()
    scene = thesis_scene(n=int(args.n), box=(float(args.floor), float(args.floor), 5.0), dtype=s["dtype"])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    points = sorted(set(record_points(s["first"], s["max_passes"], s["checkpoints"], s["chunk"]))
                    | {min(int(np.ceil(v / s["chunk"])) * s["chunk"], s["max_passes"]) for v in s["extra_points"]})
    diam = np.asarray(scene.diameters, np.float64)
    box = np.asarray(scene.box, np.float64)
    folder = tc.run_folder(out, "thesis_contacts")
    records, pending = [], list(points)
    started = time.perf_counter()
    wall_before = 0.0  # seconds booked before this process (a resumed study)
    payload = {}

    def write(final=None):
        payload.update(
            study="thesis_contacts", form=tc.form_label(args.reduced, s, REDUCED, FULL), settings=s,
            scene=scene_record(scene), seed=args.seed, record_points=points, records=records,
            summary=summarise_records(records), machine=tc.machine_info(), command=tc.command_line(),
            run_folder=str(folder))
        if final is not None:
            payload.update(final)
        tc.write_json(out, "thesis_contacts.json", payload)

    def take_record(passes, positions):
        # the beds themselves, for any later analysis (git-ignored arrays)
        np.savez(out / f"beds_{int(passes)}.npz", positions=positions, diameters=diam, box=box,
                 periodic=np.asarray(scene.periodic), passes=int(passes))
        records.append({"passes": int(passes), "wall_s": wall_before + time.perf_counter() - started,
                        "replicas": closure_metrics(positions, diam, box, scene.periodic)})
        last = records[-1]["replicas"]
        print(f"thesis_contacts: {passes:>7d} passes, median gap "
              f"{np.median([r['median_gap'] for r in last]):.3e} d, Z(1.01) "
              f"{np.mean([r['z']['1.01'] for r in last]):.3f}", flush=True)
        write()

    def hook(job):
        if pending and job.done >= pending[0]:
            while pending and job.done >= pending[0]:
                pending.pop(0)
            take_record(job.done, np.asarray(job.ens.state.positions, np.float64))

    if args.resume:
        previous = resumable(out, folder, s, args.seed, scene)
        records[:] = previous["records"]
        wall_before = previous["wall"]
        pending[:] = [p for p in points if p > previous["done"]]
        recorded = {int(r["passes"]) for r in records}
        if previous["done"] in points and previous["done"] not in recorded:
            take_record(previous["done"], previous["positions"])
        print(f"thesis_contacts: resuming at {previous['done']} passes with {len(records)} records", flush=True)

    pour = ProtocolSpec("pour", {"criterion": "passes", "max_sweeps": int(s["max_passes"]), "chunk": int(s["chunk"])})
    spec = RunSpec(scene=scene, init=InitSpec("random", {}), protocols=[pour], seed=int(args.seed),
                   replicas=int(s["replicas"]))
    if args.resume:
        summary = jobs.resume(str(folder), spec, progress=False, chunk_hook=hook,
                              checkpoint_every=int(s["checkpoint_every"]))
    else:
        summary = jobs.execute(spec, str(folder), progress=False, overwrite=True, chunk_hook=hook,
                               checkpoint_every=int(s["checkpoint_every"]))
    pour_s = time.perf_counter() - started
    final = np.asarray(outputs.read_final(folder / "final.npz")["positions"], np.float64)
    tables = tc.thesis_tables(final, diam, box, scene.periodic, nn_bin_width=2e-6, spherical=False)
    recs = summarise_records(records)
    write(final=dict(
        trial_moves=int(summary["trial_moves"]), overlaps_float64=summary["overlaps"],
        slope={"late": closure_slope(recs, 20_000), "all": closure_slope(recs, s["first"])},
        wall_time_s={"total": timer.total(), "pour_s": pour_s,
                     "note": "pour_s includes the one-time compilation and the records' analysis"},
        final_tables=tables))
    print(f"thesis_contacts: {s['replicas']} replicas, {s['max_passes']} passes, {s['dtype']}, order {s['order']}, "
          f"wall {timer.total():.0f} s -> {out / 'thesis_contacts.json'}")
    return payload


if __name__ == "__main__":
    tc.use_every_core()
    main()
