"""hsjax against a plain C loop: the same pour, the same start, side by side in one invocation.

The yardstick is ``experiments/yardstick/pour.c``: a sequential C99 pour with exactly hsjax's
move and acceptance rule (its header states the rule; ``tests/test_experiments.py`` replays
hsjax's reference sweep through it and compares the positions bit for bit). It uses a cell list
and rejects an uphill move before looking at any neighbour, as a fast C code would, in double
precision, on one core. This script builds it on demand with the system C compiler (``$CC``,
else ``cc``, ``gcc`` or ``clang``) into ``experiments/yardstick/build/`` (git-ignored; one binary
per source and flags) and, when no compiler is found, says so in one line and exits with status 2.

From one start, ``hsjax.initial.random_insertion(thesis_scene(), 0)`` (the thesis pour: N = 1000,
d = 0.3, 3 x 3 periodic floor, free top, athermal, delta = 0.05), for the same number of passes, it
runs

* ``c``: the C pour, once before and once after the hsjax runs (the machine is shared: the two
  bracket the noise); its wall time is ``clock_gettime`` around the pass loop;
* ``cli``: hsjax as a user runs it, ``hsjax run SCENE.toml --out DIR --replicas B`` in a
  subprocess (the scene file starts from the same positions, ``[init] method = "file"``, and
  pours exactly that many passes, ``criterion = "passes"``; ``hsjax pour`` has no start-file
  option), float32 (the default), for each B of ``--replicas`` (every member starts from the same
  positions with its own random numbers). The subprocess calls ``hsjax.cli.main`` as the console
  script does, and logs the job's booking of every jitted chunk's seconds (the bookings that
  ``summary.json``'s ``cost`` sums) with ``hsjax.run.TRACE_COUNTER``, the count of traces
  (compilations) of the chunk body. A chunk that traced is left out of the rate: the first
  (compile and the first 500 passes, not separable), and any later one that recompiled after
  the bed outgrew the neighbour capacity allocated for the start (the driver regrows it and
  reruns the chunk). ``compile`` estimates those chunks' extra seconds from their neighbours;
  ``end-to-end`` is the subprocess's wall time (Python and JAX start-up, compile, pour, outputs);
* ``library``: the same pour in this process through the library's job runner
  (``hsjax.jobs.execute``, no output folder) after a warm-up run of one chunk with the same
  shapes. A chunk hook records every chunk's seconds and whether it traced, and the rates leave
  the traced chunks out as for the CLI (:func:`chunks_timing`); with the first chunk compiled
  by the warm-up, the whole pour's rate is defined too. ``chunk traces`` is "warm-up + timed
  run".

Every final bed is rechecked in float64 (``hsjax.initial.check_configuration`` with d = 0.3
exactly: overlapping pairs and centres outside the walls), and its bulk packing fraction is
measured by ``hsjax.analysis.bulk_packing_fraction`` over one common height region for all beds
(the intersection of every bed's bulk region, 3 d above the floor to 2 d below its top). The
table's ratios compare one window of the pour, the passes after the first chunk (501 to the end;
the C pour times that window apart with ``--split 500``): every code's rate there over the mean
C rate of the same invocation (its two C runs). That window leaves the CLI's compilation out and
treats every code alike; the falling gas of the first 500 passes, where hsjax rebuilds its
neighbour lists nearly every sweep, is in the whole-pour rates (C and the warmed-up library).
A row's overlaps are summed over its members.
HOOMD-blue's row was measured separately (see ``HOOMD``), not by this script; it has a whole-pour
figure, and its ratio is over the C pour's whole-pour rate.

    python3 experiments/bench_vs_c.py                 # 20 000 passes, B = 1 and 16 (several minutes)
    python3 experiments/bench_vs_c.py --quick         # 2 000 passes
    python3 experiments/bench_vs_c.py --codes c --passes 200 --n 250 --floor 1.8   # the C pour only

Writes ``bench_vs_c.csv`` and ``bench_vs_c.json`` (``bench_vs_c_quick.*`` with ``--quick``) into
``--out`` (default ``experiments/results``).
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
import types

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
SOURCE = os.path.join(HERE, "yardstick", "pour.c")
BUILD_DIR = os.path.join(HERE, "yardstick", "build")
# -ffp-contract=off: no fused multiply-add, so that the replay matches NumPy bit for bit.
C_FLAGS = ("-O2", "-std=c99", "-ffp-contract=off")
CODES = ("c", "cli", "library")
POUR_CHUNK = 500  # sweeps per jitted chunk of a pour with criterion "passes" (hsjax.protocols)
# HOOMD-blue 4.8.2 HPMC, one thread, ball moves of radius 0.05, nselect = 1, on the thesis pour,
# measured separately on this kind of machine (2-core x86-64 VM): not run by this script.
HOOMD = dict(code="HOOMD-blue 4.8.2 (measured separately)", replicas=1, passes=20000, loop_wall_s=11.5,
             whole_pour_trial_moves_per_s=1.74e6, settled_trial_moves_per_s=1.49e6, bulk_packing_fraction=0.559,
             overlaps=0)


class NoCompiler(RuntimeError):
    """No C compiler on this machine."""


# ----------------------------------------------------------------------------- the C pour
def find_compiler():
    """The C compiler: ``$CC`` if set, else the first of cc, gcc, clang on the PATH (or None)."""
    candidates = [os.environ["CC"]] if os.environ.get("CC") else ["cc", "gcc", "clang"]
    for name in candidates:
        path = shutil.which(name)
        if path:
            return path
    return None


def build_c_pour(build_dir=BUILD_DIR):
    """``(binary path, build seconds or None when the cached binary was reused)``.

    The binary's name carries a hash of the source, the compiler and the flags, so an edited
    source or another compiler builds afresh.

    Raises:
        NoCompiler: when no C compiler is found.
    """
    compiler = find_compiler()
    if compiler is None:
        raise NoCompiler("no C compiler found ($CC, cc, gcc or clang): install one (e.g. gcc) to build "
                         "experiments/yardstick/pour.c")
    with open(SOURCE, "rb") as handle:
        source = handle.read()
    key = hashlib.sha256(source + compiler.encode() + " ".join(C_FLAGS).encode()).hexdigest()[:12]
    binary = os.path.join(build_dir, f"pour-{key}")
    if os.path.isfile(binary) and os.access(binary, os.X_OK):
        return binary, None
    os.makedirs(build_dir, exist_ok=True)
    scratch = f"{binary}.{os.getpid()}.tmp"
    t0 = time.perf_counter()
    done = subprocess.run([compiler, *C_FLAGS, "-o", scratch, SOURCE, "-lm"], capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if done.returncode != 0:
        raise RuntimeError(f"building {SOURCE} with {compiler} failed:\n{done.stderr}")
    os.replace(scratch, binary)  # atomic: a concurrent run never sees half a binary
    return binary, seconds


def c_geometry(scene) -> dict:
    """The C pour's physical settings of a hsjax scene (its float leaves as Python floats).

    The C program covers monodisperse, equal-mass spheres on a hard floor under unit gravity:

    Raises:
        ValueError: naming the scene field the C pour does not support.
    """
    if not scene.monodisperse:
        raise ValueError("diameters: the C pour takes one diameter and equal masses (monodisperse)")
    if scene.periodic[2] or not scene.has_gravity:
        raise ValueError("periodic / gravity: the C pour needs a floor (z not periodic) and gravity")
    if float(scene.gravity_strength) != 1.0:
        raise ValueError(f"gravity_strength: the C pour has g = 1, got {float(scene.gravity_strength):g}")
    d = float(np.asarray(scene.diameters)[0])
    if float(scene.reference_diameter) != d or float(np.asarray(scene.masses)[0]) != 1.0:
        raise ValueError("reference_diameter / masses: the C pour measures dU in m g d of its one sphere kind")
    return dict(n=scene.num_spheres, diameter=d, box=[float(v) for v in np.asarray(scene.box)],
                max_move=float(scene.max_move), temperature=float(scene.temperature),
                walls=(not scene.periodic[0], not scene.periodic[1]),
                ceiling=float(scene.ceiling_height) if scene.has_ceiling else None)


def write_replay(path, orders, displacements, log_u):
    """The C pour's ``--replay`` file: for each pass, (N,) int64 order, (N, 3) float64
    displacements [length] and (N,) float64 log(u).

    Args:
        orders: (P, N) visiting orders; displacements: (P, N, 3); log_u: (P, N).
    """
    with open(path, "wb") as handle:
        for order, disp, lu in zip(orders, displacements, log_u):
            handle.write(np.ascontiguousarray(order, "<i8").tobytes())
            handle.write(np.ascontiguousarray(disp, "<f8").tobytes())
            handle.write(np.ascontiguousarray(lu, "<f8").tobytes())


def run_c_pour(binary, geometry: dict, start, passes: int, seed: int, workdir, *, replay=None,
               cell_capacity=None, split=None):
    """Run the C pour from ``start`` (N, 3) for ``passes`` passes (``split``: also time passes
    ``[0, split)`` and ``[split, passes)`` apart).

    Returns:
        ``(final positions (N, 3) float64, its JSON line as a dict, end-to-end seconds)``.
    """
    start_path = os.path.join(workdir, "c_start.bin")
    final_path = os.path.join(workdir, "c_final.bin")
    np.ascontiguousarray(start, "<f8").tofile(start_path)
    g = geometry
    command = [binary, "--in", start_path, "--out", final_path, "--n", str(g["n"]),
               "--diameter", repr(g["diameter"]), "--box", *[repr(v) for v in g["box"]],
               "--max-move", repr(g["max_move"]), "--passes", str(int(passes)), "--seed", str(int(seed)),
               "--temperature", repr(g.get("temperature", 0.0))]
    walls = g.get("walls", (False, False))
    command += ["--walls-x"] * bool(walls[0]) + ["--walls-y"] * bool(walls[1])
    if g.get("ceiling") is not None:
        command += ["--ceiling", repr(g["ceiling"])]
    if replay is not None:
        command += ["--replay", os.fspath(replay)]
    if cell_capacity is not None:
        command += ["--cell-capacity", str(int(cell_capacity))]
    if split is not None:
        command += ["--split", str(int(split))]
    t0 = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if done.returncode != 0:
        raise RuntimeError(f"the C pour failed (status {done.returncode}): {done.stderr.strip()}")
    final = np.fromfile(final_path, "<f8").reshape(-1, 3)
    return final, json.loads(done.stdout), seconds


# ----------------------------------------------------------------------------- hsjax
def write_scene_file(path, args, start_path, passes):
    """The scene file of the hsjax runs: the thesis pour from ``start_path``, exactly ``passes``."""
    text = "\n".join([
        f"n = {args.n}",
        f"box = [{args.floor!r}, {args.floor!r}, {args.height!r}]",
        f"diameter = {args.diameter!r}",
        f"max_move = {args.max_move!r}",
        "temperature = 0.0",
        f"seed = {args.seed}",
        "[init]",
        'method = "file"',
        f"path = {json.dumps(os.path.abspath(start_path))}",
        "[[protocol]]",
        'kind = "pour"',
        'criterion = "passes"',
        f"max_sweeps = {int(passes)}",
        "",
    ])
    with open(path, "w") as handle:
        handle.write(text)


# The console script ``hsjax`` is ``sys.exit(hsjax.cli.main())``; this is the same call, with the
# job's chunk booking (``jobs._Job._time_chunk``, which the summary's ``cost`` is summed from)
# also logged chunk by chunk together with ``hsjax.run.TRACE_COUNTER`` (the traces of the chunk
# body so far), printed on stderr at the end. Nothing else changes.
CLI_ENTRY = """
import json, sys
from hsjax import cli, jobs, run
chunks, book = [], jobs._Job._time_chunk
def logged(self, seconds, sweeps):
    chunks.append(dict(seconds=seconds, sweeps=sweeps, traces=run.TRACE_COUNTER["chunk"]))
    return book(self, seconds, sweeps)
jobs._Job._time_chunk = logged
status = cli.main(sys.argv[1:])
print("bench_vs_c chunks:", json.dumps(chunks), file=sys.stderr)
sys.exit(status)
"""


def run_cli(scene_path, out_dir, replicas):
    """``hsjax run SCENE --out DIR --replicas B`` in a subprocess, with this checkout's hsjax.

    Returns:
        ``(summary dict, final positions (B, N, 3), end-to-end seconds, per-chunk records)``; a
        record is ``dict(seconds, sweeps, traces)``, ``traces`` those of that chunk.
    """
    env = dict(os.environ)
    env["PYTHONPATH"] = REPO + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    command = [sys.executable, "-c", CLI_ENTRY, "run", scene_path, "--out", out_dir,
               "--replicas", str(int(replicas)), "--no-progress", "--json"]
    t0 = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, env=env, cwd=REPO)
    seconds = time.perf_counter() - t0
    if done.returncode != 0:
        raise RuntimeError(f"hsjax run failed (status {done.returncode}):\n{done.stderr[-4000:]}")
    logged = [json.loads(line.split(":", 1)[1]) for line in done.stderr.splitlines()
              if line.startswith("bench_vs_c chunks:")]
    if not logged:
        raise RuntimeError("hsjax run printed no chunk log: hsjax.jobs._Job._time_chunk has changed, update CLI_ENTRY")
    cumulative = [0] + [c["traces"] for c in logged[-1]]
    chunks = [dict(c, traces=cumulative[k + 1] - cumulative[k]) for k, c in enumerate(logged[-1])]
    with open(os.path.join(out_dir, "summary.json")) as handle:
        summary = json.load(handle)
    with np.load(os.path.join(out_dir, "final.npz")) as final:
        positions = np.asarray(final["positions"], np.float64)
    return summary, positions, seconds, chunks


def run_library(scene_path, warm_path, replicas):
    """The same pour through ``hsjax.jobs.execute`` in this process, after a one-chunk warm-up.

    A chunk may still compile in the timed run: when the bed compacts past the neighbour capacity
    allocated for the start, the run driver grows the capacity and the chunk body is traced anew
    for it. Each chunk's seconds (as the job books them) and whether it traced are recorded, so
    that the rate leaves such chunks out.

    Returns:
        ``(summary, final positions (B, N, 3), end-to-end seconds of the timed run, warm-up
        seconds, traces in the warm-up, per-chunk records)``; a record is ``dict(seconds,
        sweeps, traces)``.
    """
    from hsjax import config, jobs
    from hsjax import run as run_lib

    timed = config.load_scene_file(scene_path)
    warm = config.load_scene_file(warm_path)
    before = run_lib.TRACE_COUNTER["chunk"]
    t0 = time.perf_counter()
    jobs.execute(warm, None, replicas=replicas, progress=False)
    warm_s = time.perf_counter() - t0
    warm_traces = run_lib.TRACE_COUNTER["chunk"] - before
    marks = [dict(seconds=0.0, sweeps=0, traces=run_lib.TRACE_COUNTER["chunk"])]
    captured = {}

    def hook(job):
        captured["ens"] = job.ens
        marks.append(dict(seconds=job.timings[job.index]["seconds"], sweeps=job.timings[job.index]["sweeps"],
                          traces=run_lib.TRACE_COUNTER["chunk"]))

    t0 = time.perf_counter()
    summary = jobs.execute(timed, None, replicas=replicas, progress=False, chunk_hook=hook)
    seconds = time.perf_counter() - t0
    chunks = [dict(seconds=b["seconds"] - a["seconds"], sweeps=b["sweeps"] - a["sweeps"],
                   traces=b["traces"] - a["traces"]) for a, b in zip(marks, marks[1:])]
    positions = np.asarray(captured["ens"].state.positions, np.float64)
    return summary, positions, seconds, warm_s, warm_traces, chunks


def chunks_timing(chunks, batch, n) -> dict:
    """Rates over the chunks that did not trace; the traced chunks' extra seconds as compilation.

    ``trial_moves_per_s`` is over the chunks after the first (the window every row of the table
    compares), ``whole_pour_trial_moves_per_s`` over all of them, None when a chunk of the first
    500 passes traced (the CLI's first chunk: its compilation and its sweeps are not separable).
    A traced chunk ran once plus once per overflow rerun (a rerun follows a capacity regrowth,
    which is what makes a later chunk trace), so its compile estimate is its seconds less one
    (first chunk) or two (later chunks) of its neighbouring chunks' seconds.
    """
    def rate(selected):
        seconds = sum(c["seconds"] for c in selected)
        return sum(c["sweeps"] for c in selected) * batch * n / seconds if seconds > 0 else None

    clean = [k for k, c in enumerate(chunks) if c["traces"] == 0]
    out = dict(loop_wall_s=sum(c["seconds"] for c in chunks), chunks=len(chunks),
               sweeps=sum(c["sweeps"] for c in chunks), trial_moves=sum(c["sweeps"] for c in chunks) * batch * n,
               trial_moves_per_s=rate([chunks[k] for k in clean if k > 0]),
               whole_pour_trial_moves_per_s=rate(chunks) if len(clean) == len(chunks) else None,
               retraced_chunks=sum(1 for k, c in enumerate(chunks) if c["traces"] and k > 0))
    if out["whole_pour_trial_moves_per_s"] is None and chunks and not chunks[0]["traces"]:
        out["whole_pour_trial_moves_per_s"] = rate([chunks[k] for k in clean])
    compile_s = 0.0
    for k, c in enumerate(chunks):
        if c["traces"]:
            near = [chunks[j]["seconds"] for j in (k - 1, k + 1) if 0 <= j < len(chunks) and not chunks[j]["traces"]]
            steady = float(np.mean(near)) if near else 0.0
            compile_s += max(0.0, c["seconds"] - (1.0 if k == 0 else 2.0) * steady)
    out["compile_s"] = compile_s
    return out


# ----------------------------------------------------------------------------- checks
def recheck(positions, args) -> dict:
    """Float64 overlap and wall check of one bed with d exactly ``args.diameter``."""
    from hsjax import initial

    view = types.SimpleNamespace(diameters=np.full(args.n, args.diameter), box=(args.floor, args.floor, args.height),
                                 periodic=(True, True, False), has_ceiling=False, ceiling_height=args.height)
    return initial.check_configuration(view, positions)


def common_region(beds, args):
    """``(z_lo, z_hi, kinds)``: the intersection of every bed's analysis region, or None if empty."""
    from hsjax.analysis import analysis_regions

    box = (args.floor, args.floor, args.height)
    lows, highs, kinds = [], [], set()
    for bed in beds:
        regions = analysis_regions(bed, np.full(args.n, args.diameter), box, (True, True, False))
        lows.append(float(regions.z_lo))
        highs.append(float(regions.z_hi))
        kinds.add(str(regions.kind))
    z_lo, z_hi = max(lows), min(highs)
    return (z_lo, z_hi, sorted(kinds)) if z_hi > z_lo else (None, None, sorted(kinds))


def bulk_fraction(bed, region, args):
    from hsjax.analysis import bulk_packing_fraction

    if region[0] is None:
        return None
    result = bulk_packing_fraction(bed, np.full(args.n, args.diameter), (args.floor, args.floor, args.height),
                                   (True, True, False), z_range=(region[0], region[1]))
    return float(result.packing_fraction)


# ----------------------------------------------------------------------------- the table
COLUMNS = ("code", "replicas", "passes", "loop_wall_s", "trial_moves_per_s", "ratio_to_c",
           "whole_pour_trial_moves_per_s", "compile_s", "end_to_end_s", "bulk_packing_fraction", "overlaps",
           "outside", "chunk_traces")
HEADERS = ("code", "B", "passes", "loop wall [s]", "trial moves/s (after pass 500)", "ratio to C",
           "trial moves/s (whole pour)", "compile [s]", "end-to-end [s]", "bulk phi", "overlaps", "outside",
           "chunk traces")


def _cell(value, key):
    if value is None:
        return "-"
    if isinstance(value, str):
        return value
    if key.endswith("trial_moves_per_s"):
        return f"{value:.3g}"
    if key == "ratio_to_c":
        return f"{value:.3f}"
    if key == "bulk_packing_fraction":
        return f"{value:.4f}"
    if isinstance(value, float):
        return f"{value:.2f}"
    return str(value)


def markdown_table(rows) -> str:
    lines = ["| " + " | ".join(HEADERS) + " |", "|" + "|".join(["---"] + ["---:"] * (len(HEADERS) - 1)) + "|"]
    for row in rows:
        lines.append("| " + " | ".join(_cell(row.get(k), k) for k in COLUMNS) + " |")
    return "\n".join(lines)


def parser():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--passes", type=int, default=None, help="passes of every pour (default 20000; --quick 2000)")
    p.add_argument("--quick", action="store_true", help="2000 passes (unless --passes), results *_quick.*")
    p.add_argument("--replicas", type=str, default="1,16", help="comma-separated B of the hsjax runs")
    p.add_argument("--codes", type=str, default=",".join(CODES), help=f"comma-separated subset of {CODES}")
    p.add_argument("--n", type=int, default=1000, help="spheres (default the thesis's 1000)")
    p.add_argument("--floor", type=float, default=3.0, help="side of the square periodic floor [in]")
    p.add_argument("--height", type=float, default=5.0, help="insertion height [in]")
    p.add_argument("--diameter", type=float, default=0.3)
    p.add_argument("--max-move", type=float, default=0.05)
    p.add_argument("--seed", type=int, default=0, help="insertion seed and every code's seed")
    p.add_argument("--out", type=str, default=os.path.join(HERE, "results"), help="folder of the CSV / JSON")
    return p


def main(argv=None):
    args = parser().parse_args(argv)
    passes = args.passes if args.passes is not None else (2000 if args.quick else 20000)
    if passes < 1:
        raise SystemExit(f"--passes: must be >= 1, got {passes}")
    codes = [c.strip() for c in args.codes.split(",") if c.strip()]
    if not codes or any(c not in CODES for c in codes):
        raise SystemExit(f"--codes: a comma-separated subset of {CODES}, got {args.codes!r}")
    try:
        batches = [int(b) for b in args.replicas.split(",")]
    except ValueError:
        batches = [0]
    if any(b < 1 for b in batches):
        raise SystemExit(f"--replicas: comma-separated integers >= 1, got {args.replicas!r}")
    try:
        binary, build_s = build_c_pour()
    except NoCompiler as exc:
        print(f"bench_vs_c: {exc}", file=sys.stderr)
        return 2

    from hsjax import initial
    from hsjax.scene import thesis_scene

    scene = thesis_scene(n=args.n, box=(args.floor, args.floor, args.height), diameter=args.diameter,
                         max_move=args.max_move)
    start = initial.random_insertion(scene, args.seed)
    geometry = dict(n=args.n, diameter=args.diameter, box=[args.floor, args.floor, args.height],
                    max_move=args.max_move, temperature=0.0)
    if "cli" in codes and passes > POUR_CHUNK and passes % POUR_CHUNK:
        # the last chunk runs whole, its surplus sweeps frozen: its seconds would be booked to fewer sweeps
        print(f"# warning: --passes {passes} is not a multiple of the pour's chunk ({POUR_CHUNK}): the run-phase "
              "rate of the hsjax rows is understated", flush=True)
    load_start = os.getloadavg()
    print(f"# {platform.machine()} {platform.processor() or ''}, {os.cpu_count()} cores; load average "
          f"{', '.join(f'{v:.2f}' for v in load_start)}; N = {args.n}, {passes} passes, d = {args.diameter}, "
          f"{args.floor} x {args.floor} floor, delta = {args.max_move}", flush=True)
    print(f"# C pour: {binary} ({'built in %.2f s' % build_s if build_s is not None else 'cached build'})", flush=True)
    rows, c_runs, beds = [], [], {}
    with tempfile.TemporaryDirectory(prefix="bench_vs_c_") as work:
        start_path = os.path.join(work, "start.npy")
        np.save(start_path, start)
        scene_path, warm_path = os.path.join(work, "pour.toml"), os.path.join(work, "warm.toml")
        write_scene_file(scene_path, args, start_path, passes)
        write_scene_file(warm_path, args, start_path, min(passes, 500))

        def c_run(label):
            final, info, seconds = run_c_pour(binary, geometry, start, passes, args.seed, work,
                                              split=POUR_CHUNK if passes > POUR_CHUNK else None)
            c_runs.append(dict(label=label, final=final, info=info, end_to_end_s=seconds))
            print(f"  C pour ({label}): {info['wall_s']:.3f} s, {info['trial_moves_per_s']:.3g} trial moves/s, "
                  f"{info['accepted']} accepted", flush=True)

        if "c" in codes:
            c_run("before")
        hsjax_rows = []
        for batch in batches if "cli" in codes else []:
            summary, positions, seconds, chunks = run_cli(scene_path, os.path.join(work, f"cli_B{batch}"), batch)
            timing = chunks_timing(chunks, batch, args.n)
            traces = sum(c["traces"] for c in chunks)
            hsjax_rows.append(dict(code="hsjax CLI (hsjax run)", replicas=batch, passes=passes, end_to_end_s=seconds,
                                   chunk_traces=traces, chunk_seconds=chunks, library_overlaps=summary["overlaps"],
                                   summary_cost=summary["cost"], **timing))
            beds[len(hsjax_rows) - 1] = positions
            print(f"  hsjax CLI B = {batch}: run phase {timing['trial_moves_per_s'] or float('nan'):.3g} trial moves/s, "
                  f"loop {timing['loop_wall_s']:.1f} s, end-to-end {seconds:.1f} s, chunk traces {traces} "
                  f"(compile {timing['compile_s']:.1f} s, left out of the rate)", flush=True)
        for batch in batches if "library" in codes else []:
            summary, positions, seconds, warm_s, warm_traces, chunks = run_library(scene_path, warm_path, batch)
            timing = chunks_timing(chunks, batch, args.n)
            traces = sum(c["traces"] for c in chunks)
            hsjax_rows.append(dict(code="hsjax library (jobs.execute, warmed up)", replicas=batch, passes=passes,
                                   end_to_end_s=seconds, warm_up_s=warm_s, chunk_traces=f"{warm_traces} + {traces}",
                                   warm_up_traces=warm_traces, timed_traces=traces, chunk_seconds=chunks,
                                   library_overlaps=summary["overlaps"], **timing))
            beds[len(hsjax_rows) - 1] = positions
            print(f"  hsjax library B = {batch}: {timing['trial_moves_per_s']:.3g} trial moves/s, loop "
                  f"{timing['loop_wall_s']:.1f} s; chunk traces: warm-up {warm_traces}, timed run {traces} "
                  f"(recompile {timing['compile_s']:.1f} s, left out of the rate)", flush=True)
        if "c" in codes:
            c_run("after")
    load_end = os.getloadavg()

    all_beds = [r["final"] for r in c_runs] + [b for k in sorted(beds) for b in beds[k]]
    region = common_region(all_beds, args)
    def c_window_rate(info):  # the window the hsjax rows measure: after the first chunk
        return info["split_trial_moves_per_s"][1] if "split" in info else info["trial_moves_per_s"]

    c_rate = float(np.mean([c_window_rate(r["info"]) for r in c_runs])) if c_runs else None
    c_whole = float(np.mean([r["info"]["trial_moves_per_s"] for r in c_runs])) if c_runs else None
    for r in c_runs:
        check = recheck(r["final"], args)
        rows.append(dict(code=f"C pour ({r['label']})", replicas=1, passes=passes, loop_wall_s=r["info"]["wall_s"],
                         trial_moves_per_s=c_window_rate(r["info"]),
                         whole_pour_trial_moves_per_s=r["info"]["trial_moves_per_s"],
                         ratio_to_c=c_window_rate(r["info"]) / c_rate, compile_s=build_s,
                         end_to_end_s=r["end_to_end_s"], bulk_packing_fraction=bulk_fraction(r["final"], region, args),
                         overlaps=check["overlaps"], outside=check["outside"], min_gap=check["min_gap"],
                         accepted=r["info"]["accepted"], chunk_traces="-",
                         mean_height_start=float(np.mean(start[:, 2])),
                         mean_height_final=float(np.mean(r["final"][:, 2])),
                         max_rise=float(np.max(r["final"][:, 2] - start[:, 2]))))
    for k, row in enumerate(hsjax_rows):
        checks = [recheck(bed, args) for bed in beds[k]]
        phis = [bulk_fraction(bed, region, args) for bed in beds[k]]
        rate = row["trial_moves_per_s"]
        row.update(overlaps=sum(c["overlaps"] for c in checks), outside=sum(c["outside"] for c in checks),
                   min_gap=min(c["min_gap"] for c in checks),
                   bulk_packing_fraction=None if None in phis else float(np.mean(phis)),
                   bulk_packing_fraction_members=phis,
                   ratio_to_c=rate / c_rate if (rate and c_rate) else None,
                   mean_height_final=float(np.mean(beds[k][:, :, 2])))
        rows.append(row)
    # HOOMD-blue has a whole-pour figure only: its ratio is over the C pour's whole-pour rate
    hoomd = dict(HOOMD, chunk_traces="-", ratio_to_c=(f"{HOOMD['whole_pour_trial_moves_per_s'] / c_whole:.3f} "
                                                      "(whole pour)") if c_whole else None)
    rows.append(hoomd)

    print()
    print(markdown_table(rows))
    print("\nbulk region (common to every bed): "
          + (f"z = {region[0]:.4f} .. {region[1]:.4f} ({', '.join(region[2])})" if region[0] is not None
             else f"empty ({', '.join(region[2])} regions do not overlap)"))
    print(f"load average at the end: {', '.join(f'{v:.2f}' for v in load_end)}")
    print("ratios: trial moves/s after pass 500 (compile excluded) over the mean C rate of this invocation "
          "in the same window; the HOOMD-blue row was measured separately")

    os.makedirs(args.out, exist_ok=True)
    stem = os.path.join(args.out, "bench_vs_c_quick" if args.quick else "bench_vs_c")
    with open(stem + ".csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(COLUMNS)
        for row in rows:
            writer.writerow(["" if row.get(k) is None else row.get(k) for k in COLUMNS])
    payload = dict(
        command="python3 experiments/bench_vs_c.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        machine=dict(platform=platform.platform(), processor=platform.processor(), cpus=os.cpu_count(),
                     load_average_start=list(load_start), load_average_end=list(load_end)),
        c_binary=os.path.basename(binary), c_flags=list(C_FLAGS), c_build_s=build_s, passes=passes, n=args.n,
        seed=args.seed, bulk_region=dict(z_lo=region[0], z_hi=region[1], kinds=region[2]),
        c_trial_moves_per_s_mean=c_rate, c_whole_pour_trial_moves_per_s_mean=c_whole, rows=rows)
    with open(stem + ".json", "w") as handle:
        json.dump(payload, handle, indent=1, default=float)
    print(f"wrote {stem}.csv and {stem}.json")
    return payload


if __name__ == "__main__":
    result = main()
    sys.exit(result if isinstance(result, int) else 0)
