"""What accuracy costs in wall time: error against a reference vs the knobs a user controls.

Three tasks, each a one-knob-at-a-time scan around a baseline setting (every other knob at its
baseline value), every setting run as one ensemble of R independent replicas:

1. **pour**: bulk packing fraction (``analysis.bulk_packing_fraction``, 3 d above the floor and
   2 d below the bed top excluded) of the settled athermal bed of the thesis scene (N = 1000,
   d = 0.3 on a 3 x 3 floor; ``--reduced``: N = 120 on a 1.2 x 1.2 floor, same d and insertion
   height) against a reference pour (many replicas, tight plateau tolerance, delta = d/6).
   Knobs: delta, plateau tolerance, a fixed pass count instead of the criterion, strategy,
   dtype, neighbour skin (which forces the Verlet list), the list-free kernel, replicas.
2. **anneal**: bulk packing fraction (1 d margins: a thin bed) of the thesis's anneal system
   (N = 64, d = 0.75, 3 x 3 floor, thermal) after the thesis's staged schedule scaled to S sweeps,
   against the same schedule much longer with more replicas. Knobs: S, delta, the Verlet list
   instead of the default list-free kernel, replicas.
3. **bulk Z**: Z = beta P / rho = 1 + 4 eta g(d+) at eta = 0.4, fully periodic, no gravity
   (N = 108 in ``--reduced``, 512 in the full form), from a pair-distance histogram every 5 sweeps
   (quadratic extrapolation over [d, 1.08 d], the estimator of ``tests/test_physics.py``), against
   the Hansen-Goos equation of state (Hansen-Goos 2016: Z_HG = 6.94503, accurate to ~1e-4).
   Knobs: production sweeps, delta, strategy, dtype, the Verlet list (default: no list),
   replicas.

Errors. For a setting with R replicas the estimate is the replica mean (pour, anneal) or the
delete-one-replica jackknife (Z), ``se`` its standard error from the spread over replicas (the
statistical error). ``bias = estimate - reference``; its error bar ``err_bar = sqrt(se^2 +
se_ref^2)`` (the reference run's own statistical error; 0 for Hansen-Goos). ``|bias|`` is the
error plotted and ranked; ``bias / err_bar`` says whether a deviation is a real bias (|.| > 2)
or noise. The "expected error" of one run of that setting, ``rms = sqrt(bias^2 + se^2)``, is also
tabulated; the Pareto front ranks (wall_s, rms). Note for pour and anneal that delta, the strategy and the schedule are part of the
protocol: a different delta makes a (slightly) different random packing, so their "bias" is the
protocol's effect on the answer, not a numerical error of the same answer.

Timing. ``wall_s`` is the wall time of the whole setting (all R replicas together, one jitted
ensemble; for Z including the equilibration and the host-side pair histogram) measured **after a
warm-up of the same shapes** (same scene statics, batch, chunk and monitor: the compile is
excluded; the warm-up time is reported as ``warmup_s``). The float64 settings enable 64-bit JAX
only around their own runs. The machine is shared: the machine, CPU count and load average
(``os.getloadavg()``) before and after each task are recorded, and timings on a loaded machine
scatter by tens of percent.

Outputs (``--out``, default ``experiments/results/accuracy/``): ``accuracy.csv``,
``accuracy.json`` (rows + machine/load metadata), ``pareto.png`` (error vs wall time per task,
Pareto front drawn) and ``accuracy.md`` (the table and a guide, for the README).

Usage::

    python3 experiments/accuracy_vs_time.py --reduced          # ~10 min on 2 lightly loaded cores
                                                               # (26 min at load average 10-24)
    python3 experiments/accuracy_vs_time.py --reduced --skin-check   # + the skin identity check
    python3 experiments/accuracy_vs_time.py                    # full form (hours on a CPU)
    python3 experiments/accuracy_vs_time.py --reduced --tasks z --out /tmp/acc
    python3 experiments/accuracy_vs_time.py --replot   # table/plot again from accuracy.json
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import json
import math
import os
import platform
import sys
import time

import jax
import numpy as np
from scipy.spatial import cKDTree

from hsjax import estimates, initial, protocols, run, schedules
from hsjax.scene import Scene, thesis_scene

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
import physics_refs as refs  # noqa: E402  (the independent EOS and estimators of the tests)

TASKS = ("pour", "anneal", "z")
CELL_CAPACITY = 12  # checkerboard cell capacity set up front (an overflow would rerun + recompile)


# ------------------------------------------------------------------ machine, timing, x64
def machine_info():
    return dict(platform=platform.platform(), processor=platform.processor(),
                cpu_count=os.cpu_count(), jax=jax.__version__,
                backend=jax.default_backend(), devices=[str(d) for d in jax.devices()],
                note="shared machine: other engineers' jobs run concurrently; see load averages")


def load():
    return [round(x, 2) for x in os.getloadavg()]


@contextlib.contextmanager
def precision(dtype):
    """64-bit JAX only around the float64 settings (restored afterwards)."""
    previous = jax.config.read("jax_enable_x64")
    jax.config.update("jax_enable_x64", dtype == "float64")
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", previous)


_WARM = set()


def timed(key, warm_fn, fn):
    """``(result, wall_s, warmup_s)``: ``warm_fn`` compiles the shapes named by ``key`` (once per
    key), then ``fn`` is timed alone."""
    warm_s = 0.0
    if key not in _WARM:
        t0 = time.perf_counter()
        jax.block_until_ready(jax.tree_util.tree_leaves(warm_fn()))
        warm_s = time.perf_counter() - t0
        _WARM.add(key)
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0, warm_s


def mean_se(values):
    """``(mean, standard error)`` over replicas by :func:`hsjax.estimates.from_replicas`; NaN
    where undefined (the callers do arithmetic on them)."""
    est = estimates.from_replicas(values)
    return (math.nan if est.value is None else est.value), (math.nan if est.stderr is None else est.stderr)


# ------------------------------------------------------------------ 1. pour
@dataclasses.dataclass(frozen=True)
class PourKnobs:
    delta: float = 1.0 / 6.0      # [d]
    criterion: str = "plateau"
    tolerance: float = 1e-3       # plateau: mean centre drop per window [d]
    window: int = 500
    max_sweeps: int = 20_000
    strategy: str = "sequential"
    dtype: str = "float32"
    skin: float = 0.0             # [d] extra over the minimum 2 sqrt(3) delta; 0 = library default
    replicas: int = 4
    neighbour_list: str = "auto"  # "verlet" / "all_pairs" force the kernel (hsjax.neighbours)

    def label(self, base):
        diff = [f"{f.name}={getattr(self, f.name):g}" if isinstance(getattr(self, f.name), float)
                else f"{f.name}={getattr(self, f.name)}"
                for f in dataclasses.fields(self) if getattr(self, f.name) != getattr(base, f.name)]
        return ", ".join(diff) or "baseline"


def pour_scene_spec(reduced):
    return dict(n=120, box=(1.2, 1.2, 5.0)) if reduced else dict(n=1000, box=(3.0, 3.0, 5.0))


def run_pour(k: PourKnobs, reduced, seed):
    spec = pour_scene_spec(reduced)
    d = 0.3
    extra = {} if k.skin == 0.0 else dict(neighbour_skin=2 * math.sqrt(3) * k.delta * d + k.skin * d)
    # A skin only matters to the Verlet list: a skin setting forces it (the auto choice may be the
    # list-free kernel for this small scene).
    kernel = "verlet" if k.skin != 0.0 and k.neighbour_list == "auto" else k.neighbour_list
    if k.strategy != "sequential":
        kernel = "auto"
    with precision(k.dtype):
        scene = thesis_scene(**spec, max_move=k.delta * d, dtype=k.dtype, strategy=k.strategy,
                             neighbour_list=kernel, **extra)
        starts = np.stack([initial.random_insertion(scene, seed + r) for r in range(k.replicas)])
        ens = run.make_ensemble(scene, starts, seed=seed)
        if k.strategy == "checkerboard":
            ens = dataclasses.replace(ens, cell_capacity=max(ens.cell_capacity, CELL_CAPACITY))
        chunk = min(k.window, k.max_sweeps) if k.criterion == "plateau" else min(500, k.max_sweeps)
        opts = dict(criterion=k.criterion, window=k.window, tolerance=k.tolerance, chunk=chunk)
        key = ("pour", reduced, k.strategy, k.dtype, k.skin, k.replicas, chunk, k.criterion, kernel)
        res, wall, warm = timed(key, lambda: protocols.pour(ens, max_sweeps=chunk, **opts).run.ensemble.state,
                                lambda: protocols.pour(ens, max_sweeps=k.max_sweeps, **opts))
        phi = protocols.member_packing_fractions(res.run.ensemble)
    return dict(values=phi, wall_s=wall, warmup_s=warm, sweeps=float(np.mean(res.passes)),
                converged=int(np.sum(res.converged)), reruns=int(res.run.reruns))


def pour_settings(reduced):
    """Baseline, reference and the scan. Every knob that is a traced leaf (delta, tolerance, the
    pass cap) reuses the baseline's compiled chunk; the large-ensemble setting has the reference's
    batch size for the same reason (each new shape costs 5-45 s of compile on a loaded CPU)."""
    big = 12 if reduced else 32
    base = PourKnobs(replicas=4 if reduced else 8, window=300 if reduced else 500)
    ref = dataclasses.replace(base, tolerance=3e-4 if reduced else 1e-4, replicas=big,
                              max_sweeps=20_000 if reduced else 100_000)
    grid = [base,
            dataclasses.replace(base, delta=1.0 / 3.0),
            dataclasses.replace(base, delta=0.5),
            dataclasses.replace(base, tolerance=5e-3),
            dataclasses.replace(base, tolerance=3e-4),
            dataclasses.replace(base, max_sweeps=1500),  # a pass cap below convergence
            dataclasses.replace(base, strategy="checkerboard"),
            dataclasses.replace(base, dtype="float64"),
            dataclasses.replace(base, skin=0.1),
            dataclasses.replace(base, neighbour_list="all_pairs"),
            dataclasses.replace(base, replicas=big)]
    if not reduced:
        grid += [dataclasses.replace(base, delta=1.0 / 12.0),
                 dataclasses.replace(base, tolerance=1e-4, max_sweeps=100_000),
                 dataclasses.replace(base, criterion="passes", max_sweeps=3000),
                 dataclasses.replace(base, skin=1.0),
                 dataclasses.replace(base, replicas=2)]
    return base, ref, grid


# ------------------------------------------------------------------ 2. anneal
@dataclasses.dataclass(frozen=True)
class AnnealKnobs:
    sweeps: int = 4000            # length of the scaled thesis schedule
    delta: float = 1.0 / 6.0      # [d]
    replicas: int = 8
    neighbour_list: str = "auto"
    label = PourKnobs.label


def run_anneal(k: AnnealKnobs, reduced, seed):
    d = 0.75
    scene = Scene.create(64, (3.0, 3.0, 5.0), d, thermal=True, max_move=k.delta * d,
                         neighbour_list=k.neighbour_list)
    schedule = schedules.thesis(scale=k.sweeps / 680_000)
    starts = np.stack([initial.random_insertion(scene, seed + r) for r in range(k.replicas)])
    ens = run.make_ensemble(scene, starts, seed=seed)
    chunk = 250  # divides every schedule length of the scan: no frozen surplus sweeps
    key = ("anneal", k.replicas, chunk, k.neighbour_list)
    res, wall, warm = timed(key, lambda: protocols.anneal(ens, schedules.constant(1.0, chunk),
                                                          chunk=chunk).run.ensemble.state,
                            lambda: protocols.anneal(ens, schedule, chunk=chunk))
    # N = 64 makes a bed ~3.5 d thick: 1 d margins (as experiments/bench_protocols.py)
    phi = protocols.member_packing_fractions(res.run.ensemble, floor_margin=1.0, top_margin=1.0)
    return dict(values=phi, wall_s=wall, warmup_s=warm, sweeps=float(schedule.num_sweeps),
                converged=k.replicas, reruns=int(res.run.reruns))


def anneal_settings(reduced):
    big = 16 if reduced else 64
    base = AnnealKnobs(sweeps=1000 if reduced else 20_000, replicas=8)
    ref = AnnealKnobs(sweeps=4000 if reduced else 136_000, replicas=big)
    lengths = (250, 500, 2000) if reduced else (2000, 6800, 68_000)
    grid = [base] + [dataclasses.replace(base, sweeps=s) for s in lengths]
    grid += [dataclasses.replace(base, delta=1.0 / 3.0), dataclasses.replace(base, delta=1.0 / 12.0),
             dataclasses.replace(base, neighbour_list="verlet"),
             dataclasses.replace(base, replicas=big)]
    if not reduced:
        grid.append(dataclasses.replace(base, replicas=4))
    return base, ref, grid


# ------------------------------------------------------------------ 3. bulk Z at eta = 0.4
ETA = 0.4
BIN = 0.005  # [d], pair-distance bins of the contact extrapolation
EDGES = 1.0 + BIN * np.arange(21)  # [d, 1.1 d]


@dataclasses.dataclass(frozen=True)
class ZKnobs:
    sweeps: int = 2000           # production sweeps (histogram every 5)
    equilibrate: int = 300       # sweeps melting the lattice (timed too)
    delta: float = 0.15          # [d]; acceptance ~0.3 at eta = 0.4 (measured)
    strategy: str = "sequential"
    dtype: str = "float32"
    replicas: int = 8
    neighbour_list: str = "auto"
    label = PourKnobs.label


def run_z(k: ZKnobs, n, seed):
    side = refs.box_side_for(n, ETA)
    skin = max(2.0, side / 3.0 - 1.0 + 0.05)  # when a list is used: the O(N^2) builder, fastest here
    every = 5  # one chunk length for equilibration and sampling: one compile
    m = math.ceil(n ** (1.0 / 3.0) - 1e-9)
    with precision(k.dtype):
        scene = Scene.create(n, (side, side, side), 1.0, periodic=(True, True, True), gravity=False,
                             temperature=1.0, max_move=k.delta, neighbour_skin=skin,
                             strategy=k.strategy, dtype=k.dtype,
                             neighbour_list=k.neighbour_list if k.strategy == "sequential" else "auto")
        start = initial.lattice(scene, spacing=0.999 * side / m)
        ens = run.make_ensemble(scene, np.stack([start] * k.replicas), seed=seed)
        if k.strategy == "checkerboard":
            ens = dataclasses.replace(ens, cell_capacity=max(ens.cell_capacity, CELL_CAPACITY))
        counts = np.zeros((k.replicas, EDGES.size - 1))

        def histogram(e, *_):
            pos = np.asarray(e.state.positions, np.float64)
            for b in range(k.replicas):
                p = np.mod(pos[b], side)
                p[p >= side] = 0.0
                pairs = cKDTree(p, boxsize=side).query_pairs(EDGES[-1], output_type="ndarray")
                dr = p[pairs[:, 0]] - p[pairs[:, 1]]
                dr -= side * np.round(dr / side)
                counts[b] += np.histogram(np.sqrt(np.sum(dr * dr, axis=1)), EDGES)[0]

        def body():
            e = run.run_sweeps(ens, k.equilibrate, chunk=every).ensemble
            # sampling in chunks of `every` sweeps: reuse one compiled chunk length for both
            return run.run_sweeps(e, k.sweeps, chunk=every, callback=histogram)

        key = ("z", n, k.strategy, k.dtype, k.replicas, k.neighbour_list)
        res, wall, warm = timed(
            key, lambda: run.run_sweeps(ens, every, chunk=every).ensemble.state, body)
        acc = float(np.sum(res.infos["accepted"]) / max(np.sum(res.infos["attempted"]), 1))
    snapshots = k.sweeps // every

    def z_of(total, kk):
        g, _ = refs.contact_value_g(total, EDGES, snapshots * kk, n, side**3)
        return 1.0 + 4.0 * ETA * g

    z, se = refs.jackknife(z_of, counts)
    return dict(values=None, estimate=z, se=se, wall_s=wall, warmup_s=warm,
                sweeps=float(k.sweeps + k.equilibrate), converged=k.replicas,
                reruns=int(res.reruns), acceptance=acc)


def z_settings(reduced):
    base = ZKnobs(sweeps=1000 if reduced else 10_000, equilibrate=200 if reduced else 1000)
    grid = [base] + [dataclasses.replace(base, sweeps=s)
                     for s in ((250, 500, 2000) if reduced else (2000, 5000, 20_000))]
    grid += [dataclasses.replace(base, delta=0.08), dataclasses.replace(base, delta=0.3),
             dataclasses.replace(base, strategy="checkerboard"),
             dataclasses.replace(base, dtype="float64"),
             dataclasses.replace(base, neighbour_list="verlet"),
             dataclasses.replace(base, replicas=16)]
    if not reduced:
        grid.append(dataclasses.replace(base, replicas=4))
    return base, None, grid


def skin_check(reduced):
    """Pour the baseline's replicas (same seeds as the scan's baseline, 100) with the default skin
    and with 0.1 d and 1.0 d above the minimum: the Verlet list is exact for any valid skin, so the
    packings must agree to rounding; only the wall time may change."""
    base = pour_settings(reduced)[0]
    out = {}
    for extra in (0.0, 0.1, 1.0):
        o = run_pour(dataclasses.replace(base, skin=extra), reduced, 100)
        out[f"skin+{extra:g}d" if extra else "default"] = dict(values=o["values"].tolist(),
                                                                wall_s=o["wall_s"], load=load())
    ref = np.asarray(out["default"]["values"])
    out["max_abs_difference"] = float(max(np.max(np.abs(np.asarray(v["values"]) - ref))
                                          for k, v in out.items() if isinstance(v, dict)))
    return out


# ------------------------------------------------------------------ driver
def row_for(task, knobs, base, out, ref_value, ref_se, ref_label):
    if out.get("values") is not None:
        est, se = mean_se(out["values"])
        n_ok = int(np.sum(np.isfinite(out["values"])))
    else:
        est, se, n_ok = out["estimate"], out["se"], knobs.replicas
    bias = est - ref_value
    err_bar = math.hypot(se, ref_se)
    return dict(task=task, setting=knobs.label(base), **{f"knob_{k}": v for k, v in
                                                         dataclasses.asdict(knobs).items()},
                replicas_used=n_ok, estimate=est, se=se, reference=ref_value, reference_se=ref_se,
                reference_setting=ref_label, bias=bias, error=abs(bias), err_bar=err_bar,
                bias_sigma=bias / err_bar if err_bar > 0 else math.nan,
                rms=math.hypot(bias, se) if np.isfinite(se) else abs(bias),
                wall_s=out["wall_s"], warmup_s=out["warmup_s"], mean_sweeps=out["sweeps"],
                converged=out["converged"], reruns=out["reruns"],
                acceptance=out.get("acceptance", math.nan))


def pareto(rows):
    """Mark rows on the Pareto front of (wall_s, rms) within each task.

    Ranked on rms = sqrt(bias^2 + se^2), the expected error of one run of the setting, rather than
    on |bias| alone: a noisy setting whose mean lands on the reference by chance is not better.
    """
    for r in rows:
        r["pareto"] = not any(o is not r and o["task"] == r["task"] and o["wall_s"] <= r["wall_s"]
                              and o["rms"] <= r["rms"]
                              and (o["wall_s"] < r["wall_s"] or o["rms"] < r["rms"])
                              for o in rows)


def run_task(task, args, rows, meta):
    reduced = args.reduced
    meta["load"][task] = {"before": load()}
    t_task = time.perf_counter()
    if task == "pour":
        base, ref, grid = pour_settings(reduced)
        fn = lambda k, s: run_pour(k, reduced, s)  # noqa: E731
    elif task == "anneal":
        base, ref, grid = anneal_settings(reduced)
        fn = lambda k, s: run_anneal(k, reduced, s)  # noqa: E731
    else:
        base, ref, grid = z_settings(reduced)
        n = 108 if reduced else 512
        fn = lambda k, s: run_z(k, n, s)  # noqa: E731
    if ref is None:
        ref_value, ref_se, ref_label = float(refs.z_hansen_goos(ETA)), 0.0, "Hansen-Goos (2016) EOS"
    else:
        out = fn(ref, 10_000)
        ref_value, ref_se = mean_se(out["values"])
        ref_label = f"{ref.label(base)} (reference run)"
        meta["references"][task] = dict(setting=ref.label(base), knobs=dataclasses.asdict(ref),
                                        value=ref_value, se=ref_se,
                                        wall_s=out["wall_s"], mean_sweeps=out["sweeps"],
                                        converged=out["converged"],
                                        replicas_used=int(np.sum(np.isfinite(out["values"]))))
        print(f"[{task}] reference {ref_label}: {ref_value:.5f} +- {ref_se:.5f} "
              f"({out['wall_s']:.1f} s, {out['sweeps']:.0f} sweeps)", flush=True)
    for i, k in enumerate(grid):
        out = fn(k, 100 * (i + 1))
        r = row_for(task, k, base, out, ref_value, ref_se, ref_label)
        rows.append(r)
        print(f"[{task}] {r['setting']:<40s} est {r['estimate']:.5f} +- {r['se']:.5f}  bias "
              f"{r['bias']:+.5f} ({r['bias_sigma']:+.1f} sigma)  wall {r['wall_s']:.1f} s "
              f"(warm-up {r['warmup_s']:.1f} s)  load {load()[0]}", flush=True)
    meta["load"][task]["after"] = load()
    meta["task_seconds"][task] = time.perf_counter() - t_task


UNITS = {"pour": "phi_bulk", "anneal": "phi_bulk", "z": "Z"}
# quick look / publication thresholds on |bias| (+ 2 err_bar for publication)
THRESHOLDS = {"pour": (0.01, 0.004), "anneal": (0.01, 0.005), "z": (0.07, 0.02)}


def plot(rows, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = [t for t in TASKS if any(r["task"] == t for r in rows)]
    fig, axes = plt.subplots(1, len(tasks), figsize=(5.5 * len(tasks), 4.5), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        rs = sorted([r for r in rows if r["task"] == task], key=lambda r: r["wall_s"])
        x = np.array([r["wall_s"] for r in rs])
        y = np.array([max(r["rms"], 1e-6) for r in rs])
        b = np.array([max(r["error"], 1e-6) for r in rs])
        e = np.array([r["err_bar"] if np.isfinite(r["err_bar"]) else 0.0 for r in rs])
        col = ["C3" if r["pareto"] else "C0" for r in rs]
        ax.errorbar(x, b, yerr=np.minimum(e, 0.95 * b), fmt="o", mfc="none", mec="0.5", ecolor="0.7",
                    lw=1, ms=4, label="|bias| +- err_bar")
        ax.scatter(x, y, c=col, zorder=3, label="rms = sqrt(bias^2 + se^2)")
        front = [r for r in rs if r["pareto"]]
        ax.plot([r["wall_s"] for r in front], [max(r["rms"], 1e-6) for r in front], "C3--", lw=1,
                label="Pareto front (rms)")
        ax.scatter(x, [r["se"] for r in rs], marker="_", c="k", s=60, label="statistical error (se)")
        for r, xi, yi in zip(rs, x, y):
            ax.annotate(r["setting"], (xi, yi), fontsize=6, xytext=(3, 3), textcoords="offset points")
        ax.set_xscale("log")
        ax.set_yscale("log")
        floor = [v for r in rs for v in (r["se"], r["rms"]) if np.isfinite(v) and v > 0]
        if floor:  # a |bias| that hits the reference by chance would stretch the axis
            ax.set_ylim(bottom=0.3 * min(floor))
        ax.set_xlabel("wall time per setting (all replicas, compile excluded) [s]")
        ax.set_ylabel(f"error of {UNITS[task]} vs reference")
        ax.set_title({"pour": "pour: bulk packing fraction", "anneal": "anneal: final bulk phi",
                      "z": f"bulk Z at eta = {ETA} vs Hansen-Goos"}[task], fontsize=10)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def fmt(v, digits=4):
    return "nan" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"


def guide(rows):
    lines = []
    for task in TASKS:
        rs = sorted([r for r in rows if r["task"] == task and r["pareto"]], key=lambda r: r["wall_s"])
        if not rs:
            continue
        quick_t, pub_t = THRESHOLDS[task]
        quick = next((r for r in rs if r["rms"] <= quick_t), None)
        pub = next((r for r in rs if r["error"] + 2 * r["err_bar"] <= pub_t), None)
        name = {"pour": "pour", "anneal": "anneal", "z": "bulk Z"}[task]

        def say(r):
            return (f"`{r['setting']}` ({r['replicas_used']} replicas, {r['wall_s']:.0f} s, "
                    f"|bias| {fmt(r['error'])} +- {fmt(r['err_bar'])})") if r else "none in this scan"
        lines.append(f"*{name}*: quick look (rms <= {quick_t:g}): {say(quick)}; "
                     f"publication (|bias| + 2 err_bar <= {pub_t:g}): {say(pub)}.")
    return lines


def write_markdown(rows, meta, path):
    out = ["## Accuracy vs wall time", "",
           f"Measured by `python3 experiments/accuracy_vs_time.py{' --reduced' if meta['reduced'] else ''}` "
           f"on {meta['machine']['cpu_count']} CPU cores ({meta['machine']['backend']}, JAX "
           f"{meta['machine']['jax']}), a **shared** machine: load average (1, 5, 15 min) "
           + "; ".join(f"{t}: {v['before']} before, {v.get('after')} after" for t, v in meta['load'].items())
           + ". Wall times are per setting, all replicas together, after a warm-up of the same "
           "shapes (compile excluded). bias = estimate - reference, err_bar = sqrt(se^2 + se_ref^2); "
           "`sigma` = bias / err_bar; rms = sqrt(bias^2 + se^2) is the expected error of one run "
           "of the setting and is what the Pareto front ranks. With R = 4 replicas se has 3 degrees "
           "of freedom (itself uncertain by ~40 %), so |sigma| up to ~3 occurs by chance "
           "(Student t_3); each setting uses its own seeds. "
           "One knob is changed at a time from the baseline.", ""]
    for task, ref in meta["references"].items():
        out.append(f"Reference for {task}: {ref['value']:.5f} +- {ref['se']:.5f} "
                   f"({ref['replicas_used']} replicas, {ref['setting']}, {ref['wall_s']:.0f} s).")
    if any(r["task"] == "z" for r in rows):
        out.append(f"Reference for z: the Hansen-Goos (2016) equation of state, Z(eta = {ETA}) = "
                   f"{float(refs.z_hansen_goos(ETA)):.5f} (a fit to Kolafa et al. 2004, ~1e-4 relative).")
    out.append("`sweeps` is the mean number of sweeps per replica (a load-independent cost: wall "
               "times on this shared machine scatter by tens of per cent with the load).")
    out += ["", "| task | setting | R | wall [s] | sweeps | estimate +- se | reference | bias (sigma) "
            "| rms | Pareto |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['task']} | {r['setting']} | {r['replicas_used']} | {r['wall_s']:.1f} | "
                   f"{r['mean_sweeps']:.0f} | {fmt(r['estimate'])} +- {fmt(r['se'])} | "
                   f"{fmt(r['reference'])} | {r['bias']:+.4f} ({r['bias_sigma']:+.1f}) | "
                   f"{fmt(r['rms'])} | {'yes' if r['pareto'] else ''} |")
    check = meta.get("skin_check")
    if check:
        walls = ", ".join(f"{k} {v['wall_s']:.0f} s (load {v['load'][0]})" for k, v in check.items()
                          if isinstance(v, dict))
        out += ["", f"Skin check (baseline pour, baseline seeds): largest difference of the "
                    f"replicas' packing fractions between skins = {check['max_abs_difference']:.3g}; "
                    f"wall {walls}."]
    out += ["", "Cheapest Pareto settings meeting a tolerance (computed from the table):", ""]
    out += [f"- {line}" for line in guide(rows)]
    out += ["", GUIDE_PARAGRAPH, ""]
    with open(path, "w") as fh:
        fh.write("\n".join(out))


# The one-paragraph guide. Written from the reduced run of this script (see the report of the
# run it comes from); the automatic lines above it are recomputed on every run.
GUIDE_PARAGRAPH = """**Which settings to pick (from the reduced run, CPU, idle 2 cores).** *Quick look*: the
defaults: sequential, float32, delta = d/6, the automatic neighbour kernel, the plateau
criterion at the CLI's tolerance 1e-3 d per window, 4 replicas. The reduced pour (N = 120) then
lands within 0.002 +- 0.004 of the tightly converged 12-replica reference in ~4 s; loosening the
tolerance to 5e-3 halves the sweeps but stops the pour early (phi 0.009 low), and a pass cap
below convergence (1500) leaves it 0.03 low, so a fixed pass count is not a shortcut. For a bulk
EOS point take >= 1000-2000 sweeps after the melt (250-500 sweeps of 8 replicas read Z 1.5-2.6 %
low; 2000 sweeps agree with Hansen-Goos to -0.1 +- 0.3 % even at N = 108). *Publication
figure*: buy accuracy with replicas and convergence, nothing else: plateau tolerance <= 3e-4
(1.5x the sweeps, no detectable shift), 12-32 replicas (se ~ 1/sqrt(R); one jitted call), N >= 512
and >= 1e4 sweeps for Z (independent runs: 0.15-0.25 %); quote the spread over replicas. Keep
float32 (float64 agrees within the errors and costs 1.0-1.3x here), sequential (checkerboard
gives the same answers but was 4x (pour) to 21x (Z) slower on this CPU; it is for GPUs and large
N), and the default neighbour kernel and skin: they only set speed. The Verlet list and the
list-free kernel make bit-identical decisions on the same random numbers, and a valid skin never
changes a packing (``--skin-check``, in the previous run: bit-identical packings for skins 0.1 d and 1.0 d above the
minimum); their rows differ from the baseline only through their own seeds. The list-free
kernel, the default for these small hot or batched scenes, was 2.3x faster than the list for the
anneal and 1.4x for Z. Keep delta = d/6 (delta is part of the protocol: d/3 and d/2 pour beds
0.010 and 0.022 looser, and are slower because the skin grows with delta). An anneal is dominated
by its schedule length: phi rose from 0.466 to 0.566 between 250 and 4000 sweeps of the scaled
thesis schedule and was still rising (0.017 from 2000 to 4000), so no setting here meets even the
quick-look tolerance against the reduced reference; use the longest schedule you can afford and
show that doubling it moves phi by less than your error bar (delta = d/12 beat d/6 by 0.011 at
1000 sweeps, d/3 was 0.033 worse)."""


def write_csv(rows, path):
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0].keys()) + sorted(
            {k for r in rows for k in r} - set(rows[0])))
        w.writeheader()
        w.writerows(rows)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--reduced", action="store_true", help="small scenes, ~10 min on 2 cores")
    parser.add_argument("--out", default=os.path.join("experiments", "results", "accuracy"))
    parser.add_argument("--tasks", default=",".join(TASKS),
                        help=f"comma-separated subset of {TASKS}")
    parser.add_argument("--skin-check", action="store_true",
                        help="also pour the baseline's seeds with two other skins and record "
                             "whether the packings are identical (the skin should change only speed)")
    parser.add_argument("--replot", action="store_true",
                        help="only redo the Pareto ranking, accuracy.csv, pareto.png and accuracy.md from "
                             "--out/accuracy.json")
    args = parser.parse_args(argv)
    if args.replot:
        with open(os.path.join(args.out, "accuracy.json")) as fh:
            saved = json.load(fh)
        pareto(saved["rows"])
        write_csv(saved["rows"], os.path.join(args.out, "accuracy.csv"))
        with open(os.path.join(args.out, "accuracy.json"), "w") as fh:
            json.dump(saved, fh, indent=1, default=float)
        plot(saved["rows"], os.path.join(args.out, "pareto.png"))
        write_markdown(saved["rows"], saved["meta"], os.path.join(args.out, "accuracy.md"))
        print(f"rewrote {args.out}/accuracy.csv, pareto.png and accuracy.md", flush=True)
        return
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    bad = [t for t in tasks if t not in TASKS]
    if bad or not tasks:
        parser.error(f"--tasks: expected a comma-separated subset of {TASKS}, got {args.tasks!r}")
    os.makedirs(args.out, exist_ok=True)
    meta = dict(machine=machine_info(), reduced=args.reduced, load={}, references={},
                task_seconds={}, started=time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()))
    rows = []
    for task in tasks:
        run_task(task, args, rows, meta)
        if task == "pour" and args.skin_check:
            meta["skin_check"] = skin_check(args.reduced)
            print(f"[pour] skin check: {meta['skin_check']}", flush=True)
        pareto(rows)
        # write after every task so a partial run leaves results
        write_csv(rows, os.path.join(args.out, "accuracy.csv"))
        with open(os.path.join(args.out, "accuracy.json"), "w") as fh:
            json.dump(dict(meta=meta, rows=rows), fh, indent=1, default=float)
        plot(rows, os.path.join(args.out, "pareto.png"))
        write_markdown(rows, meta, os.path.join(args.out, "accuracy.md"))
    print(f"wrote {args.out}/accuracy.csv, accuracy.json, pareto.png, accuracy.md", flush=True)


if __name__ == "__main__":
    main()
