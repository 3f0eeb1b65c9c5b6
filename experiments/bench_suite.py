"""Benchmark suite: trial moves and sweeps per second against N, B, strategy and dtype.

Two scenes:

* ``settled``: the thesis pour geometry (d = 0.3, periodic in x and y, hard floor, gravity,
  athermal, delta = d / 6, insertion height 5) with the floor scaled so that every N has the
  thesis's bed height: ``L = 3 sqrt(N / 1000)``. The beds are settled:

  - N = 1000: the cached thesis bed ``results/thesis_settled_bed.npy`` (random insertion and
    20 000 athermal sweeps, from ``bench_sampler.py``);
  - N = 1000 kx ky (4000, 16 000, 64 000): kx x ky copies of that bed side by side. The bed is
    periodic in x and y, so the tiling is exactly a settled bed of the larger floor (pair
    distances change only by float32 rounding of the shifted coordinates, about 1e-7 d);
  - N < 1000 (64, 250): its own pour, cached in ``results/bench_suite_settled_N{N}.npy``
    (random insertion at the thesis's insertion density, then ``POUR_SWEEPS`` athermal sweeps;
    the thesis bed of 1000 spheres settles in about 4400 sweeps, and the settling time is set by
    the fall height, not by N).

* ``fluid``: bulk hard spheres at packing fraction 0.5 (d = 1, fully periodic cube, no gravity,
  T* = 1, delta = d / 6), N = 2 m^3. The start is a body-centred cubic lattice at exactly packing
  fraction 0.5 (nearest-neighbour gap 0.108 d) run for ``MELT_SWEEPS`` sweeps (cached in
  ``results/bench_suite_fluid_N{N}.npy``; the log prints the rms displacement from the lattice
  sites). A simple-cubic lattice is not usable here: at packing fraction 0.5 it is 95 % of
  simple-cubic close packing, each sphere is caged within 0.016 d, and with delta = d / 6 it
  accepted 1e-3 of the trials and did not move in 100 sweeps (measured). The BCC start is only
  partly melted: after 200 sweeps (N = 1024) the acceptance was 0.13 and the rms displacement from
  the sites 0.21 d (nearest-neighbour distance 1.108 d), so it is a dense, disordered crystal at
  the right density, not an equilibrated fluid (melting it costs far more sweeps than a benchmark
  should, see the rebuild note below). The cost per trial depends on the density (neighbour
  count) and on the mobility (Verlet rebuilds); with the library's default skin (0.3 d beyond the
  trial reach) the lists are rebuilt before every sweep in this scene (``rebuild_fraction`` 1),
  as in any fluid, so the figure is the rebuild-dominated cost a user gets by default.

Every (scene, N, B, strategy, dtype) point is compiled ahead of time with
``jax.jit(...).lower(...).compile()`` on exactly the shapes and static values that are then timed
(the lower and compile times are reported), run once untimed, then timed ``repeats`` times; each
figure is the median over those calls. A call is one chunk of ``sweeps_per_call`` sweeps of every
member (``hsjax.run.run_chunk``), including the in-scan Verlet-list rebuilds the run driver would
do. ``sweeps/s`` counts ensemble sweeps (one trial of every sphere of every member);
``trial/s = N B sweeps/s``. Members start from the same configuration with their own keys.

Memory per sphere is XLA's buffer assignment of the compiled chunk
(``compiled.memory_analysis()``: arguments + outputs - aliased + temporaries) divided by N B;
the process's resident set (VmRSS) after each point is recorded as well (it only grows, so it
bounds the peak, it does not measure one point).

The float32 rows run with ``jax_enable_x64`` off (a user's float32 run), then x64 is switched on
for the float64 rows.

    python3 experiments/bench_suite.py --quick   # a subset, a few minutes on 2 shared cores
    python3 experiments/bench_suite.py --full    # the whole grid (hours on a 2-core machine)

The CSV (``results/bench_suite.csv``) starts with ``#`` header lines (machine, jax, device, load
average); read it with ``pandas.read_csv(path, comment="#")``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import os
import platform
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from hsjax import initial, run
from hsjax import metropolis as mp
from hsjax import rng as rng_lib
from hsjax import space
from hsjax.scene import Scene, thesis_scene

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")
THESIS_BED = os.path.join(RESULTS, "thesis_settled_bed.npy")

# Peer figures (performance.md): HOOMD-blue HPMC, one core of this kind of machine.
HOOMD = {"settled": 2.0e6, "fluid": 2.04e6}
POUR_SWEEPS = 6000
MELT_SWEEPS = 200
FLUID_PACKING = 0.5

SETTLED_N = (64, 250, 1000, 4000, 16000, 64000)
FLUID_CELLS = (4, 6, 8, 13, 20, 31)  # BCC, N = 2 m^3 = 128, 432, 1024, 4394, 16000, 59582
FULL_B = (1, 4, 16, 64, 256, 1024)
# Largest N * B per point in --full: about one second per sweep on one core of this kind of
# machine (sequential, 1e6 trial/s), five times less for the checkerboard (2-3e5 trial/s).
CAP = {"sequential": 2**20, "checkerboard": 2**18}

# --quick: (scene, N, B, strategy, dtype). Enough for the N exponent (4 sizes, B = 1), the
# ensemble gain at N = 1000, one checkerboard and one float64 comparison per scene.
QUICK = [
    ("settled", 64, 1, "sequential", "float32"),
    ("settled", 1000, 1, "sequential", "float32"),
    ("settled", 16000, 1, "sequential", "float32"),
    ("settled", 64000, 1, "sequential", "float32"),
    ("settled", 1000, 16, "sequential", "float32"),
    ("settled", 1000, 256, "sequential", "float32"),
    ("settled", 64, 1024, "sequential", "float32"),
    ("settled", 1000, 1, "checkerboard", "float32"),
    ("settled", 1000, 16, "checkerboard", "float32"),
    ("fluid", 1024, 1, "sequential", "float32"),
    ("fluid", 16000, 1, "sequential", "float32"),
    ("fluid", 1024, 16, "sequential", "float32"),
    ("fluid", 1024, 1, "checkerboard", "float32"),
    ("settled", 1000, 1, "sequential", "float64"),
]


# ----------------------------------------------------------------------------- scenes and starts
def settled_scene(n, strategy, dtype):
    side = 3.0 * math.sqrt(n / 1000.0)
    return thesis_scene(n=n, box=(side, side, 5.0), strategy=strategy, dtype=dtype)


def bcc_cells(n):
    m = round((n / 2) ** (1.0 / 3.0))
    if 2 * m**3 != n:
        raise ValueError(f"fluid N must be 2 m^3 (a BCC lattice of m^3 cells), got {n}")
    return m


def fluid_scene(n, strategy, dtype, neighbour_skin=None):
    length = (n * math.pi / (6.0 * FLUID_PACKING)) ** (1.0 / 3.0)  # d = 1
    return Scene.create(n, (length, length, length), 1.0, periodic=(True, True, True), gravity=False,
                        temperature=1.0, strategy=strategy, dtype=dtype, neighbour_skin=neighbour_skin)


def make_scene(kind, n, strategy, dtype):
    return settled_scene(n, strategy, dtype) if kind == "settled" else fluid_scene(n, strategy, dtype)


def settled_bed(n, log):
    """(N, 3) float64 settled bed of the scaled thesis floor (see the module docstring)."""
    base = np.load(THESIS_BED)
    if n % 1000 == 0 and math.isqrt(n // 1000) ** 2 == n // 1000:
        k = math.isqrt(n // 1000)
        base = base.copy()
        base[:, :2] = np.mod(base[:, :2], 3.0)
        tiles = [base + np.array([3.0 * i, 3.0 * j, 0.0]) for i in range(k) for j in range(k)]
        return np.concatenate(tiles)
    path = os.path.join(RESULTS, f"bench_suite_settled_N{n}.npy")
    if os.path.exists(path):
        return np.load(path)
    if n > 1000:
        raise ValueError(f"settled N > 1000 must be 1000 k^2 (tiles of the thesis bed), got {n}")
    scene = settled_scene(n, "sequential", "float32")
    log(f"  pouring a settled bed of N = {n} ({POUR_SWEEPS} athermal sweeps; cached in {path})")
    ens = run.make_ensemble(scene, initial.random_insertion(scene, 0)[None], seed=0)
    res = run.run_sweeps(ens, POUR_SWEEPS, chunk=500)
    pos = np.asarray(res.ensemble.state.positions[0], np.float64)
    np.save(path, pos)
    return pos


def fluid_start(n, log):
    """(N, 3) float64 BCC lattice at packing fraction 0.5 after ``MELT_SWEEPS`` sweeps (cached)."""
    path = os.path.join(RESULTS, f"bench_suite_fluid_N{n}.npy")
    if os.path.exists(path):
        return np.load(path)
    # A wide skin (D budget 0.5 d instead of 0.15 d) so the melt is not a rebuild every sweep; the
    # skin only sizes the Verlet list, it never changes the trajectory.
    scene = fluid_scene(n, "sequential", "float32", neighbour_skin=2.0 * math.sqrt(3.0) / 6.0 + 1.0)
    m = bcc_cells(n)
    a = float(scene.box[0]) / m
    corner = (np.stack(np.meshgrid(*(np.arange(m),) * 3, indexing="ij"), -1).reshape(-1, 3) + 0.25) * a
    sites = np.concatenate([corner, corner + 0.5 * a])
    log(f"  melting a BCC lattice of N = {n} at packing fraction {FLUID_PACKING} ({MELT_SWEEPS} sweeps; "
        f"cached in {path})")
    ens = run.make_ensemble(scene, sites[None], seed=0)
    res = run.run_sweeps(ens, MELT_SWEEPS, chunk=25)
    pos = np.asarray(res.ensemble.state.positions[0], np.float64)
    box = np.asarray(scene.box, np.float64)
    rms = float(np.sqrt(np.mean(np.sum(space.minimum_image_numpy(pos - sites, box, scene.periodic) ** 2, -1))))
    acc = res.infos["accepted"].sum() / max(1, res.trial_moves)
    log(f"  melt: acceptance {acc:.3f}, rms displacement from the lattice sites {rms:.2f} d "
        f"(nearest-neighbour distance {a * math.sqrt(3) / 2:.3f} d)")
    np.save(path, pos)
    return pos


def bed_summary(kind, scene, pos):
    """A one-number description of the start: packing fraction (fluid) or bed height (settled)."""
    if kind == "fluid":
        return f"phi={float(np.sum(np.pi / 6 * np.asarray(scene.diameters, np.float64) ** 3)) / float(np.prod(np.asarray(scene.box, np.float64))):.3f}"
    z = np.sort(pos[:, 2])
    return f"z99={z[int(0.99 * (len(z) - 1))]:.3f}"


def ensemble_of(scene, start, batch, seed):
    """An ensemble of B copies of one start, each member with its own key.

    Capacities are allocated once on one copy (the copies are identical), so the host cost does
    not grow with B (``make_ensemble`` sizes them member by member).
    """
    one = run.make_ensemble(scene, start[None], seed=seed)
    if batch == 1:
        return one
    order_key, member_keys, _ = rng_lib.ensemble_keys(seed, batch)
    state = jax.tree_util.tree_map(lambda v: jnp.repeat(v, batch, axis=0), one.state)
    diameters, weights = mp.member_arrays(scene, batch)
    return dataclasses.replace(one, state=state, order_key=order_key, member_keys=member_keys,
                               diameters=diameters, weights=weights)


# ----------------------------------------------------------------------------- one point
def rss_mib():
    try:
        with open("/proc/self/status") as handle:
            for line in handle:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


# Relative cost of a trial (measured here: sequential settled ~1-3 us, checkerboard ~15x that,
# the fluid ~30x because its default Verlet skin makes it rebuild before every sweep).
COST = {("settled", "sequential"): 1.0, ("settled", "checkerboard"): 15.0,
        ("fluid", "sequential"): 30.0, ("fluid", "checkerboard"): 30.0}


def sweeps_per_call(kind, n, batch, strategy, target):
    return int(min(200, max(1, round(target / (COST[kind, strategy] * n * batch)))))


def compile_chunk(ens, sweeps):
    """Compile ``run.run_chunk`` ahead of time for this ensemble and a chunk of ``sweeps`` sweeps.

    Returns ``(call, info)``: ``call(state) -> (state, monitor_state, infos)`` runs the compiled
    program (it cannot recompile); ``info`` holds ``lower_s``, ``compile_s`` and
    ``footprint_bytes`` / ``temp_bytes`` from ``compiled.memory_analysis()``.
    """
    table = run.params_table(ens.scene, ens.size, sweeps)
    index = jnp.asarray(0, jnp.int32)
    args = (ens.scene, ens.order_key, ens.member_keys, ens.state, table, ens.diameters, ens.weights,
            None, index)
    static = dict(spec=ens.spec, cell_capacity=ens.cell_capacity, independent_orders=False, monitor=None)
    t0 = time.perf_counter()
    lowered = run._chunk_jit.lower(*args, **static)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    mem = compiled.memory_analysis()
    footprint = (mem.argument_size_in_bytes + mem.output_size_in_bytes - mem.alias_size_in_bytes
                 + mem.temp_size_in_bytes)

    def call(state):
        return compiled(ens.scene, ens.order_key, ens.member_keys, state, table, ens.diameters,
                        ens.weights, None, index)

    return call, dict(lower_s=t1 - t0, compile_s=t2 - t1, footprint_bytes=footprint,
                      temp_bytes=mem.temp_size_in_bytes)


def time_calls(call, state, repeats, budget_s=None):
    """One untimed execution, then ``repeats`` timed calls (fewer if ``budget_s`` runs out).

    Returns ``(state, times, attempted, accepted, rebuilt)`` summed over the timed calls.
    """
    tick = time.perf_counter()
    state, _, infos = call(state)  # untimed first execution of the compiled program
    jax.block_until_ready((state, infos))
    first = time.perf_counter() - tick
    if budget_s is not None:
        repeats = max(1, min(repeats, int((budget_s - first) // max(first, 1e-9))))
    times, attempted, accepted, rebuilt = [], 0, 0, 0
    for _ in range(repeats):
        tick = time.perf_counter()
        state, _, infos = call(state)
        jax.block_until_ready((state, infos))
        times.append(time.perf_counter() - tick)
        attempted += int(np.asarray(infos.attempted).sum())
        accepted += int(np.asarray(infos.accepted).sum())
        rebuilt += int(np.asarray(infos.rebuilt).sum())
    return state, times, attempted, accepted, rebuilt


def measure(kind, n, batch, strategy, dtype, start, repeats, target):
    scene = make_scene(kind, n, strategy, dtype)
    ens = ensemble_of(scene, start, batch, seed=7)
    sweeps = sweeps_per_call(kind, n, batch, strategy, target)
    call, info = compile_chunk(ens, sweeps)
    footprint, temp = info["footprint_bytes"], info["temp_bytes"]
    state, times, attempted, accepted, rebuilt = time_calls(call, ens.state, repeats)
    error = int(np.bitwise_or.reduce(np.asarray(state.error)))
    call_time = statistics.median(times)
    trials_per_call = attempted / len(times)
    return dict(
        scene=kind, N=n, B=batch, strategy=strategy, dtype=dtype,
        trial_moves_per_s=trials_per_call / call_time,
        sweeps_per_s=sweeps / call_time,
        member_sweeps_per_s=sweeps * batch / call_time,
        time_per_sweep_s=call_time / sweeps,
        ns_per_trial=1e9 * call_time / trials_per_call,
        spread=(max(times) - min(times)) / call_time,
        ratio_to_hoomd=trials_per_call / call_time / HOOMD[kind],
        acceptance=accepted / max(1, attempted),
        rebuild_fraction=rebuilt / max(1, len(times) * sweeps * batch),
        sweeps_per_call=sweeps, repeats=len(times),
        K=ens.spec.capacity, cell_capacity=ens.cell_capacity,
        lower_s=info["lower_s"], compile_s=info["compile_s"],
        bytes_per_sphere=footprint / (n * batch),
        temp_bytes_per_sphere=temp / (n * batch),
        rss_mib=rss_mib(), load1=os.getloadavg()[0],
        error=error,
    )


# ----------------------------------------------------------------------------- the grid
def full_grid():
    points, skipped = [], []
    for dtype in ("float32", "float64"):
        for kind, sizes in (("settled", SETTLED_N), ("fluid", tuple(2 * m**3 for m in FLUID_CELLS))):
            for strategy in ("sequential", "checkerboard"):
                for n in sizes:
                    for batch in FULL_B:
                        point = (kind, n, batch, strategy, dtype)
                        (points if n * batch <= CAP[strategy] else skipped).append(point)
    return points, skipped


def fit_exponent(rows):
    """Least-squares slope of log(time per sweep) against log N for each (scene, strategy, dtype, B)."""
    groups = {}
    for row in rows:
        if row["error"]:
            continue
        groups.setdefault((row["scene"], row["strategy"], row["dtype"], row["B"]), []).append(row)
    fits = []
    for key, group in sorted(groups.items()):
        group = sorted(group, key=lambda r: r["N"])
        for low in sorted({min(r["N"] for r in group), 1000}):
            sub = [r for r in group if r["N"] >= low]
            if len(sub) < 3:
                continue
            x = np.log([r["N"] for r in sub])
            y = np.log([r["time_per_sweep_s"] for r in sub])
            slope, _ = np.polyfit(x, y, 1)
            fits.append(dict(zip(("scene", "strategy", "dtype", "B"), key), exponent=float(slope),
                             n_min=sub[0]["N"], n_max=sub[-1]["N"], points=len(sub)))
    return fits


def header_lines(mode):
    device = jax.devices()[0]
    lines = [
        f"hsjax bench_suite ({mode}), {time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())}",
        f"machine: {platform.node()}, {platform.platform()}, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} logical cpus",
        f"python {platform.python_version()}, jax {jax.__version__}, numpy {np.__version__}",
        f"device: {device.platform} {device.device_kind} ({jax.default_backend()})",
        "load average (1, 5, 15 min) at start: " + ", ".join(f"{v:.2f}" for v in os.getloadavg()),
    ]
    return lines


COLUMNS = [("scene", "8s"), ("N", "6d"), ("B", "5d"), ("strategy", "12s"), ("dtype", "7s"),
           ("trial_moves_per_s", "10.3g"), ("sweeps_per_s", "9.3g"), ("ns_per_trial", "8.1f"),
           ("ratio_to_hoomd", "6.2f"), ("acceptance", "6.3f"), ("rebuild_fraction", "6.3f"),
           ("K", "3d"), ("compile_s", "6.1f"), ("bytes_per_sphere", "8.0f"), ("load1", "5.2f")]
SHORT = dict(trial_moves_per_s="trial/s", sweeps_per_s="sweeps/s", ns_per_trial="ns/trial",
             ratio_to_hoomd="xHOOMD", acceptance="accept", rebuild_fraction="rebld",
             compile_s="comp_s", bytes_per_sphere="B/sphere", load1="load1")


def format_row(row):
    out = []
    for name, fmt in COLUMNS:
        width = int("".join(ch for ch in fmt.split(".")[0] if ch.isdigit()))
        out.append(format(row[name], fmt).rjust(width))
    text = " ".join(out)
    if row["error"]:
        text += f"  ERROR bits {row['error']} (capacity overflow: figure invalid)"
    return text


def title_row():
    cells = []
    for name, fmt in COLUMNS:
        width = int("".join(ch for ch in fmt.split(".")[0] if ch.isdigit()))
        label = SHORT.get(name, name)
        cells.append(label.ljust(width) if fmt.endswith("s") else label.rjust(width))
    return " ".join(cells)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="a subset (a few minutes; the default)")
    mode.add_argument("--full", action="store_true", help="the whole grid, N * B capped (hours on 2 cores)")
    parser.add_argument("--repeats", type=int, default=None, help="timed calls per point (median)")
    parser.add_argument("--target", type=float, default=None,
                        help="trial moves per timed call (sets sweeps per call)")
    parser.add_argument("--out", default=os.path.join(RESULTS, "bench_suite.csv"))
    args = parser.parse_args(argv)
    full = bool(args.full)
    repeats = args.repeats or (7 if full else 5)
    target = args.target or (1e6 if full else 2e5)
    if repeats < 1 or target <= 0:
        parser.error("--repeats must be >= 1 and --target > 0")
    if full:
        points, skipped = full_grid()
    else:
        points = list(QUICK)
        skipped = full_grid()[1]
    # float32 first with x64 off, then float64 with x64 on (the switch is process-wide).
    points.sort(key=lambda p: p[4] == "float64")

    lines = header_lines("full" if full else "quick")
    for line in lines:
        print(line)
    print(f"{len(points)} points, {repeats} timed calls each of ~{target:.0e} trial moves; median reported")
    print(f"skipped in --full (N*B above {CAP['sequential']} sequential / {CAP['checkerboard']} checkerboard): "
          + ", ".join(f"{k}/{s[:3]}/{d[-2:]}:N={n},B={b}" for k, n, b, s, d in skipped if d == "float32")
          + " (and the same float64 points)")

    os.makedirs(RESULTS, exist_ok=True)
    log = lambda msg: print(msg, flush=True)  # noqa: E731
    starts = {}
    rows = []
    print(title_row(), flush=True)
    for kind, n, batch, strategy, dtype in points:
        if dtype == "float64" and not jax.config.read("jax_enable_x64"):
            jax.config.update("jax_enable_x64", True)
        if (kind, n) not in starts:
            starts[kind, n] = settled_bed(n, log) if kind == "settled" else fluid_start(n, log)
            report = None
            if n <= 4000:  # the O(N^2) overlap check is cheap up to here
                scene = make_scene(kind, n, "sequential", "float32")
                report = initial.check_configuration(scene, starts[kind, n], tolerance=1e-5)
                if report["overlaps"] or report["outside"]:
                    raise RuntimeError(f"{kind} start of N = {n} is not legal: {report}")
        row = measure(kind, n, batch, strategy, dtype, starts[kind, n], repeats, target)
        rows.append(row)
        print(format_row(row), flush=True)

    fits = fit_exponent(rows)
    end_load = os.getloadavg()
    print("load average (1, 5, 15 min) at end: " + ", ".join(f"{v:.2f}" for v in end_load))
    print("cost growth: time per sweep ~ N^p (least squares in log-log)")
    for fit in fits:
        print(f"  {fit['scene']:8s} {fit['strategy']:12s} {fit['dtype']:7s} B={fit['B']:<5d} "
              f"p = {fit['exponent']:.3f} over N = {fit['n_min']}..{fit['n_max']} ({fit['points']} sizes)")
    lines.append("load average (1, 5, 15 min) at end: " + ", ".join(f"{v:.2f}" for v in end_load))
    for fit in fits:
        lines.append(f"exponent {fit['scene']} {fit['strategy']} {fit['dtype']} B={fit['B']}: "
                     f"{fit['exponent']:.3f} over N = {fit['n_min']}..{fit['n_max']} ({fit['points']} sizes)")
    lines.append("skipped (N*B cap): " + "; ".join(f"{k} {s} {d} N={n} B={b}" for k, n, b, s, d in skipped))
    with open(args.out, "w", newline="") as handle:
        for line in lines:
            handle.write(f"# {line}\n")
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
