"""Past the thesis, Sec. 5 item (1): an optimised annealing schedule for a fixed sweep budget.

Park (1990) annealed the 64-sphere system (d = 0.75 in, 3 x 3 in floor, periodic x/y) along
T* = 15.81 -> 1.58 -> 0.158 -> 0.0158 -> 0.00316 -> 0.00211 over 680,000 passes and reported
0.618 against 0.565 for the un-annealed pour; his Sec. 5 asks for "an optimized sequence of
values T*". This script searches schedule families at fixed compute budgets (sweeps):

* ``pour``: T* = 0 for the whole budget (the un-annealed reference, same budget);
* ``staged``: the thesis's staged schedule (its stage temperatures at or below T*_0, the
  thesis's relative stage lengths, scaled to the budget; T*_0 = 15.81 is the thesis schedule);
* ``exponential``: T* = T*_0 (T*_end / T*_0)^(t / (S - 1));
* ``cosine``: cosine decay from T*_0 to T*_end;

each from T*_0 in ``--starts`` down to the thesis's last temperature T*_end = 0.00211, every
member starting from its own random insertion. One budget is **one** jitted ensemble call
(:func:`hsjax.protocols.anneal`, one schedule per member, K schedules x R replicas); every budget
reuses the same compiled chunk (same batch, same chunk length).

Measured per member (hsjax.analysis): the packing fraction of the height region 1 d above the
floor to 1 d below the bed top (the 64-sphere bed is ~3.5 d deep, too thin for the default
3 d / 2 d region; the same region ``schedule_sweep`` falls back to), the whole-bed fraction
N v / (A h_top), and the Steinhardt mean local q6 (12 nearest neighbours) of the same region.

Crystallinity criterion. A schedule counts only if its mean local q6 stays below

    q6_max = q6_pour + (q6_hcp - q6_pour) / 2,

halfway from the un-annealed pour (the random reference, measured here at the largest budget)
to the less ordered of the two close-packed crystals (hcp; fcc is higher). Both crystal values
are computed here from perfect lattices with the same analysis code (12 neighbours), not typed
in. A packing past that midpoint is at least half way to a crystal on this measure; the L = 4 d
box admits a commensurate square-layer crystal, which is exactly what the criterion guards.

Usage::

    python3 experiments/anneal_search.py --reduced          # ~2-4 min on 2 idle cores
    python3 experiments/anneal_search.py                    # full: budgets 300 ... 8000; 3 replicas
    python3 experiments/anneal_search.py --scene n216       # larger, non-commensurate box (L = 6.67 d)

Outputs (``--out``, default ``experiments/results/past_thesis``): ``anneal_search.json``,
``anneal_pareto.png`` and the report fragment ``anneal_search.md``.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)  # thesis_common, the experiments' shared helpers

from hsjax import initial, io, protocols, run, schedules
from hsjax.analysis import bed_top_height, bulk_packing_fraction, steinhardt_order
from hsjax.scene import Scene
from thesis_common import format_stat, load_average, replica_stats

DEFAULT_OUT = os.path.join(HERE, "results", "past_thesis")
T_END = schedules.THESIS_TEMPERATURES[-1]  # 0.00211, the thesis's last stage
# Thesis stage lengths per temperature (Park 1990, Sec. 4.6; the 15.81 stage is half of the first 120k,
# hsjax.schedules.thesis's hot_fraction = 0.5): 60k, 60k, 160k, 160k, 120k, 120k.
THESIS_LENGTHS = (60_000, 60_000, 160_000, 160_000, 120_000, 120_000)
FAMILIES = ("pour", "staged", "exponential", "cosine")
SCENES = {
    # name: (n, diameter [in], box [in]); the thesis's Sec. 4.6 system and a larger one whose
    # side L / d = 6.67 is not an integer (L = 4 d is commensurate: a 4 x 4 layer fits)
    "thesis64": (64, 0.75, (3.0, 3.0, 5.0)),
    "n216": (216, 0.45, (3.0, 3.0, 5.0)),
}
REGION = dict(floor_margin=1.0, top_margin=1.0)  # [d]; see the module docstring
THESIS_ANNEALED, THESIS_POURED = 0.618, 0.565  # Park 1990, Sec. 4.6 (measure not stated in the thesis)


# --------------------------------------------------------------------------- schedules
def _split(total: int, weights) -> list:
    """Integer lengths >= 1 proportional to ``weights`` summing exactly to ``total``
    (largest remainder)."""
    weights = np.asarray(weights, np.float64)
    if total < len(weights):
        raise ValueError(f"budget: {total} sweeps cannot hold {len(weights)} stages")
    raw = weights / weights.sum() * total
    base = np.maximum(np.floor(raw).astype(int), 1)
    while base.sum() > total:
        base[np.argmax(base)] -= 1
    order = np.argsort(-(raw - np.floor(raw)))
    i = 0
    while base.sum() < total:
        base[order[i % len(base)]] += 1
        i += 1
    return base.tolist()


def staged(start: float, budget: int) -> schedules.Schedule:
    """The thesis's stages at or below ``start`` with the thesis's relative lengths."""
    keep = [k for k, t in enumerate(schedules.THESIS_TEMPERATURES) if t <= start * (1 + 1e-9)]
    if not keep:
        raise ValueError(f"starts: T*_0 = {start} is below the thesis's last stage {T_END}")
    temps = [schedules.THESIS_TEMPERATURES[k] for k in keep]
    return schedules.stages(temps, _split(budget, [THESIS_LENGTHS[k] for k in keep]))


def build_schedules(budget: int, starts) -> list:
    """``[(family, T*_0, Schedule), ...]`` for one budget: the pour, then every family x start.
    Every schedule has exactly ``budget`` sweeps."""
    out = [("pour", 0.0, schedules.constant(0.0, budget))]
    for start in starts:
        if not (start > T_END and math.isfinite(start)):
            raise ValueError(f"starts: every T*_0 must be a finite number > T*_end = {T_END}, got {start}")
        out.append(("staged", float(start), staged(start, budget)))
        out.append(("exponential", float(start), schedules.exponential(start, T_END, budget)))
        out.append(("cosine", float(start), schedules.cosine(start, T_END, budget)))
    return out


# --------------------------------------------------------------------------- references
def fcc_lattice(cells: int = 4) -> tuple:
    """(4 cells^3, 3) perfect fcc with nearest-neighbour distance 1, and its cubic box."""
    a = math.sqrt(2.0)
    basis = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]])
    grid = np.stack(np.meshgrid(*[np.arange(cells)] * 3, indexing="ij"), -1).reshape(-1, 1, 3)
    return ((grid + basis[None]) * a).reshape(-1, 3), np.full(3, cells * a)


def hcp_lattice(cells: int = 4) -> tuple:
    """Perfect hcp (ABAB, nearest-neighbour distance 1) in an orthorhombic periodic box."""
    b, c = math.sqrt(3.0), math.sqrt(8.0 / 3.0)
    basis = np.array([[0, 0, 0], [0.5, b / 2, 0], [0.5, b / 6, c / 2], [0, 2 * b / 3, c / 2]])
    cell = np.array([1.0, b, c])
    grid = np.stack(np.meshgrid(*[np.arange(cells)] * 3, indexing="ij"), -1).reshape(-1, 1, 3)
    return (grid * cell + basis[None]).reshape(-1, 3), cells * cell


def crystal_q6() -> dict:
    """Mean local q6 (12 nearest neighbours) of perfect fcc and hcp, computed here."""
    out = {}
    for name, (pos, box) in (("fcc", fcc_lattice()), ("hcp", hcp_lattice())):
        res = steinhardt_order(pos, np.ones(len(pos)), box, (True, True, True), degrees=(6,))
        out[name] = float(np.asarray(res.local_mean).ravel()[0])
    return out


def q6_threshold(q6_pour: float, q6_hcp: float) -> float:
    """Halfway from the random (poured) reference to hcp (module docstring)."""
    return float(q6_pour + 0.5 * (q6_hcp - q6_pour))


# --------------------------------------------------------------------------- measurement
def measure(ens) -> dict:
    """Per-member (B,) packing fractions, q6 and overlaps of a finished ensemble (host, float64)."""
    scene = ens.scene
    pos = np.asarray(ens.state.positions, np.float64)
    diam = np.asarray(ens.diameters, np.float64)
    box = np.asarray(scene.box, np.float64)
    bulk, bed, q6, q6_global, overlaps, energy = [], [], [], [], [], protocols.member_energies(ens)
    for b in range(ens.size):
        try:
            phi = float(bulk_packing_fraction(pos[b], diam[b], box, scene.periodic, **REGION).packing_fraction)
            st = steinhardt_order(pos[b], diam[b], box, scene.periodic, degrees=(6,), **REGION)
            q, qg = float(np.ravel(st.local_mean)[0]), float(np.ravel(st.global_order)[0])
        except ValueError:  # bed too thin even for 1 d / 1 d margins (an unsettled gas)
            phi, q, qg = math.nan, math.nan, math.nan
        top = float(bed_top_height(pos[b], diam[b], box, scene.periodic))
        bulk.append(phi)
        bed.append(float(np.sum(np.pi / 6 * diam[b] ** 3) / (box[0] * box[1] * top)))
        q6.append(q)
        q6_global.append(qg)
        # float64 host check; a float32 run may leave rounding-level contacts, hence 1e-5 d
        overlaps.append(initial.check_configuration(scene, pos[b], tolerance=1e-5)["overlaps"])
    return dict(phi_bulk=bulk, phi_bed=bed, q6=q6, q6_global=q6_global, overlaps=overlaps,
                energy=energy.tolist())


def pareto_front(points) -> list:
    """Indices of the admissible points not dominated by another admissible point (fewer or equal
    sweeps and a higher or equal mean packing fraction, one of them strictly), sorted by sweeps.

    ``points``: list of dicts with ``sweeps``, ``phi`` (mean) and ``admissible``.
    """
    idx = [i for i, p in enumerate(points) if p["admissible"] and math.isfinite(p["phi"])]
    front = []
    for i in idx:
        pi = points[i]
        dominated = any((points[j]["sweeps"] <= pi["sweeps"] and points[j]["phi"] >= pi["phi"])
                        and (points[j]["sweeps"] < pi["sweeps"] or points[j]["phi"] > pi["phi"])
                        for j in idx if j != i)
        if not dominated:
            front.append(i)
    return sorted(front, key=lambda i: (points[i]["sweeps"], points[i]["phi"]))


# --------------------------------------------------------------------------- main


def _insert(scene, seed: int, tries: int = 5) -> np.ndarray:
    """Random insertion with seed ``seed``; the thesis's 64 spheres fill ~0.31 of the 3 x 3 x 5
    box, close to what random sequential insertion reaches, so an unlucky seed can run out of
    attempts: then the next seeds of a fixed sequence (seed + 7919 k) are tried, deterministically."""
    for k in range(tries):
        try:
            return initial.random_insertion(scene, seed + 7919 * k, max_attempts=400_000)
        except initial.InsertionError:
            continue
    raise initial.InsertionError(f"init: random insertion failed for {tries} seeds from {seed}")


def run_search(args) -> dict:
    n, d, box = SCENES[args.scene]
    scene = Scene.create(n, box, d, thermal=True, max_move=d / 6.0, dtype=args.dtype)
    members_per_budget = None
    rows, calls = [], []
    t_all = time.perf_counter()
    for bi, budget in enumerate(args.budgets):
        scheds = build_schedules(int(budget), args.starts)
        batch = len(scheds) * args.replicas
        if members_per_budget not in (None, batch):  # pragma: no cover - same starts each budget
            raise RuntimeError("every budget must have the same batch (one compiled chunk)")
        members_per_budget = batch
        seed = int(args.seed) * 1000 + bi
        starts = np.stack([_insert(scene, seed * 10_000 + b) for b in range(batch)])
        ens = run.make_ensemble(scene, starts, seed=seed)
        tick = time.perf_counter()
        res = protocols.anneal(ens, [s for _, _, s in scheds], chunk=args.chunk)
        wall = time.perf_counter() - tick
        m = measure(res.run.ensemble)
        calls.append(dict(budget=int(budget), members=batch, wall_s=wall, trial_moves=res.run.trial_moves,
                          first_call_includes_compile=bi == 0, load_average=load_average()))
        print(f"budget {budget}: {batch} members, {wall:.1f} s", flush=True)
        for k, (family, start, sched) in enumerate(scheds):
            sel = np.nonzero(res.members == k)[0]
            rows.append(dict(
                budget=int(budget), family=family, start=start, label=sched.label,
                schedule=sched.to_dict(),
                final_temperature=float(sched.table()[-1]),
                phi_bulk=replica_stats(np.asarray(m["phi_bulk"])[sel]), phi_bed=replica_stats(np.asarray(m["phi_bed"])[sel]),
                q6=replica_stats(np.asarray(m["q6"])[sel]), q6_global=replica_stats(np.asarray(m["q6_global"])[sel]),
                overlaps=int(np.sum(np.asarray(m["overlaps"])[sel])),
                values=dict(phi_bulk=np.asarray(m["phi_bulk"])[sel].tolist(),
                            phi_bed=np.asarray(m["phi_bed"])[sel].tolist(),
                            q6=np.asarray(m["q6"])[sel].tolist())))
    crystals = crystal_q6()
    longest = max(args.budgets)
    pour_row = next(r for r in rows if r["family"] == "pour" and r["budget"] == longest)
    q6_pour = pour_row["q6"]["mean"]
    threshold = q6_threshold(q6_pour, crystals["hcp"])
    points = []
    for r in rows:
        r["admissible"] = bool(math.isfinite(r["q6"]["mean"]) and r["q6"]["mean"] < threshold)
        points.append(dict(sweeps=r["budget"], phi=r["phi_bulk"]["mean"], admissible=r["admissible"]))
    front = pareto_front(points)
    for i, r in enumerate(rows):
        r["pareto"] = i in front
    best = {}
    for budget in args.budgets:
        cand = [r for r in rows if r["budget"] == budget and r["admissible"] and math.isfinite(r["phi_bulk"]["mean"])]
        if cand:
            top = max(cand, key=lambda r: r["phi_bulk"]["mean"])
            best[str(budget)] = dict(label=top["label"], family=top["family"], start=top["start"],
                                     phi_bulk=top["phi_bulk"], q6=top["q6"])
    return dict(
        scene=dict(name=args.scene, n=n, diameter=d, box=list(box), max_move=d / 6.0, dtype=args.dtype,
                   periodic=list(scene.periodic), box_over_d=box[0] / d),
        budgets=[int(b) for b in args.budgets], starts=list(args.starts), end_temperature=T_END,
        replicas=args.replicas, seed=args.seed, reduced=args.reduced,
        region="1 d above the floor to 1 d below the bed top",
        q6=dict(fcc=crystals["fcc"], hcp=crystals["hcp"], pour=q6_pour, threshold=threshold,
                rule="q6_pour + (q6_hcp - q6_pour) / 2 (mean local q6, 12 nearest neighbours)"),
        thesis=dict(annealed=THESIS_ANNEALED, poured=THESIS_POURED, passes_annealed=680_000,
                    passes_poured=550_000),
        rows=rows, pareto=[dict(budget=rows[i]["budget"], label=rows[i]["label"],
                                phi_bulk=rows[i]["phi_bulk"]["mean"]) for i in front],
        best=best, calls=calls, wall_s=time.perf_counter() - t_all,
        machine=dict(platform=platform.platform(), cpus=os.cpu_count(), python=platform.python_version(),
                     load_average_end=load_average()),
    )


def plot(result, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 5))
    markers = dict(pour="s", staged="D", exponential="o", cosine="^")
    starts = sorted({r["start"] for r in result["rows"] if r["family"] != "pour"})
    colours = dict(zip(starts, plt.cm.viridis(np.linspace(0.1, 0.85, max(len(starts), 1)))))
    offsets = {f: k for k, f in enumerate(FAMILIES)}
    seen = set()
    for r in result["rows"]:
        x = r["budget"] * (1.0 + 0.04 * (offsets[r["family"]] - 1.5))  # spread families apart
        colour = "k" if r["family"] == "pour" else colours[r["start"]]
        label = "pour (T* = 0)" if r["family"] == "pour" else f"{r['family']}, T*0 = {r['start']:g}"
        face = colour if r["admissible"] else "none"
        ax.errorbar(x, r["phi_bulk"]["mean"], yerr=r["phi_bulk"]["sem"], fmt=markers[r["family"]],
                    color=colour, mfc=face, ms=6, capsize=2, lw=0.8,
                    label=None if label in seen else label)
        seen.add(label)
    front = [r for r in result["rows"] if r["pareto"]]
    if front:
        ax.plot([r["budget"] for r in front], [r["phi_bulk"]["mean"] for r in front], "-", color="crimson",
                lw=2.5, alpha=0.5, zorder=0, label="Pareto front (admissible)")
    ax.axhline(THESIS_ANNEALED, color="grey", ls="--", lw=0.8)
    ax.axhline(THESIS_POURED, color="grey", ls=":", lw=0.8)
    ax.set_xscale("log")
    # x in axes units, y in data units: the labels stay inside the axes on a log x axis
    ax.text(0.01, THESIS_ANNEALED, "thesis annealed 0.618 (680k passes)", va="bottom", fontsize=7,
            transform=ax.get_yaxis_transform())
    ax.text(0.01, THESIS_POURED, "thesis pour 0.565 (550k passes)", va="bottom", fontsize=7,
            transform=ax.get_yaxis_transform())
    ax.set_xlabel("compute budget [sweeps]")
    ax.set_ylabel("packing fraction (1 d above floor to 1 d below top)")
    s = result["scene"]
    ax.set_title(f"Annealing schedules, N = {s['n']}, d = {s['diameter']} in, "
                 f"{result['replicas']} replicas (mean +- s.e.)\nhollow: q6 >= {result['q6']['threshold']:.3f} "
                 "(excluded)", fontsize=9)
    ax.legend(fontsize=7, ncol=2, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def markdown(result, figure_rel) -> str:
    s, q = result["scene"], result["q6"]
    lines = [
        "## Optimised annealing schedule (thesis Sec. 5, further research 1)",
        "",
        (f"*Generated by `experiments/anneal_search.py{' --reduced' if result['reduced'] else ''}` "
        f"(seed {result['seed']}); wall time {result['wall_s']:.0f} s on a shared {result['machine']['cpus']}-core "
        f"CPU machine, load average at the end {', '.join(f'{v:.1f}' for v in result['machine']['load_average_end'])}.*"),
        "",
        (f"**Method.** N = {s['n']} spheres of d = {s['diameter']} in on a {s['box'][0]} x {s['box'][1]} in "
        f"periodic floor (L/d = {s['box_over_d']:.2f}), delta = d/6, {s['dtype']}. For each compute budget "
        f"({', '.join(str(b) for b in result['budgets'])} sweeps) one batched ensemble call "
        "(`protocols.anneal`, one schedule per member) ran the un-annealed pour (T* = 0) and three schedule "
        f"families from T*0 in {{{', '.join(f'{v:g}' for v in result['starts'])}}} down to the thesis's last "
        f"T* = {result['end_temperature']}: the thesis's staged schedule (its stages at or below T*0, its "
        "relative stage lengths scaled to the budget), exponential and cosine decay. "
        f"{result['replicas']} replicas each, every member from its own random insertion. The packing "
        f"fraction is that of the region {result['region']} (the bed is only ~3.5 d deep); q6 is the mean "
        "local Steinhardt q6 (12 nearest neighbours) of the same region."),
        "",
        (f"**Crystallinity threshold.** Perfect lattices analysed by the same code give q6 = {q['fcc']:.4f} "
        f"(fcc) and {q['hcp']:.4f} (hcp); the un-annealed pour at the largest budget gives "
        f"{q['pour']:.4f}. A schedule is admissible when its mean q6 < {q['threshold']:.4f}, halfway "
        "from the pour to hcp (the less ordered close-packed crystal): the box is commensurate with "
        "a square-layer crystal (L = 4 d), and a 'denser' packing that is half-way crystalline is not "
        "a random packing."),
        "",
        "| budget [sweeps] | schedule | packing fraction | whole-bed fraction | mean local q6 | admissible | Pareto |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        name = "pour (T* = 0)" if r["family"] == "pour" else f"{r['family']} from T*0 = {r['start']:g}"
        lines.append(f"| {r['budget']} | {name} | {format_stat(r['phi_bulk'])} | {format_stat(r['phi_bed'])} | "
                     f"{format_stat(r['q6'])} | {'yes' if r['admissible'] else 'no'} | {'**yes**' if r['pareto'] else ''} |")
    lines += ["", f"![Packing fraction against budget]({figure_rel})", "", "**Interpretation.**"]
    lines += interpretation(result)
    lines.append("")
    return "\n".join(lines)


def interpretation(result) -> list:
    """Sentences derived from the numbers (no claim without its comparison)."""
    out = []
    rows = result["rows"]
    for budget in result["budgets"]:
        pour = next(r for r in rows if r["budget"] == budget and r["family"] == "pour")
        best = result["best"].get(str(budget))
        if best is None:
            out.append(f"- {budget} sweeps: no admissible schedule.")
            continue
        diff = best["phi_bulk"]["mean"] - pour["phi_bulk"]["mean"]
        err = math.hypot(best["phi_bulk"]["sem"] or 0.0, pour["phi_bulk"]["sem"] or 0.0)
        if best["family"] == "pour":
            verdict = "is the plain pour: no annealing schedule beat it"
        elif math.isfinite(err) and err > 0 and diff > 2 * err:
            verdict = f"beats the pour by {diff:.3f} ({diff / err:.1f} combined standard errors)"
        else:
            verdict = (f"is {diff:+.3f} from the pour, within two combined standard errors ({2 * err:.3f}): "
                       "not a resolved gain with these replicas")
        start = "" if best["family"] == "pour" else f" from T*0 = {best['start']:g}"
        out.append(f"- {budget} sweeps: densest admissible schedule {best['family']}{start}, packing fraction "
                   f"{format_stat(best['phi_bulk'])}, q6 {format_stat(best['q6'])}; it {verdict}.")
    excluded = [r for r in rows if not r["admissible"]]
    for r in excluded:
        out.append(f"- Excluded as partly crystalline: {r['family']} from T*0 = {r['start']:g} at {r['budget']} "
                   f"sweeps, packing fraction {format_stat(r['phi_bulk'])} but q6 {format_stat(r['q6'])} >= "
                   f"{result['q6']['threshold']:.3f}. The densest packings in this commensurate box start "
                   "to order, as the thesis's L = 4 d set-up invites (a 4 x 4 layer fits its periodic cell).")
    k = len({(r["family"], r["start"]) for r in rows})
    out.append(f"- Selection bias: each budget's winner is the best of {k} candidates, so its mean is "
               "biased upward by roughly one standard error (the expected maximum of several noisy "
               "means); gains of 3-5 combined standard errors survive that, gains near 2 do not.")
    hot = [r for r in rows if r["family"] != "pour" and r["start"] >= 10]
    if hot:
        worst = min(hot, key=lambda r: r["phi_bulk"]["mean"] if math.isfinite(r["phi_bulk"]["mean"]) else -1)
        out.append(f"- Starting as hot as the thesis (T*0 = {worst['start']:g}, a barometric scale height of "
                   f"{worst['start']:g} d) spends much of a short budget on a gas that must first "
                   "re-condense (cosine decay, which stays near T*0 longest, suffers most): the worst such "
                   f"entry is {worst['family']} at {worst['budget']} sweeps, "
                   f"{format_stat(worst['phi_bulk'])}.")
    out.append("- The thesis's 0.618 (annealed, 680,000 passes) and 0.565 (pour, 550,000 passes) come from "
               "runs 50-700 times longer than these budgets and from an unstated density measure; "
               "they are drawn for orientation, not as a comparison of equals.")
    rising = bool(result["pareto"]) and result["pareto"][-1]["budget"] == max(result["budgets"])
    out.append(f"- Error bars are standard errors over {result['replicas']} replicas (with so few, the "
               "error bars themselves are uncertain by tens of per cent); differences smaller than about "
               "twice them are not resolved. The budgets are far below the thesis's, so the optimum found "
               "is the optimum *for these budgets*"
               + ("; the front is still rising at the largest budget, so longer budgets would pack denser."
                  if rising else "."))
    if any(r["overlaps"] for r in rows):
        out.append("- WARNING: overlaps were found in some final configurations (see the JSON).")
    else:
        out.append("- No final configuration has an overlap (float64 check, tolerance 1e-5 d).")
    return out


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--reduced", action="store_true", help="small budgets for a quick run")
    p.add_argument("--out", default=DEFAULT_OUT, help="output directory")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scene", choices=sorted(SCENES), default="thesis64")
    p.add_argument("--budgets", type=int, nargs="+", help="sweep budgets (default: reduced 300 1000; full 300 1000 3000 8000)")
    p.add_argument("--starts", type=float, nargs="+", help="T*_0 values (default: reduced 1.58 0.158; full 15.81 1.58 0.158)")
    p.add_argument("--replicas", type=int, help="replicas per schedule (default: reduced 2, full 3)")
    p.add_argument("--chunk", type=int, default=100, help="sweeps per jitted chunk (divides the budgets)")
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    args = p.parse_args(argv)
    if args.budgets is None:
        args.budgets = [300, 1000] if args.reduced else [300, 1000, 3000, 8000]
    if args.starts is None:
        args.starts = [1.58, 0.158] if args.reduced else [15.81, 1.58, 0.158]
    if args.replicas is None:
        args.replicas = 2 if args.reduced else 3
    if args.replicas < 2:
        p.error("--replicas: need >= 2 for error bars")
    if any(b < 10 for b in args.budgets):
        p.error("--budgets: each budget must be >= 10 sweeps")
    if args.chunk < 1:
        p.error("--chunk: must be >= 1")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.dtype == "float64":
        import jax

        jax.config.update("jax_enable_x64", True)
    os.makedirs(args.out, exist_ok=True)
    result = run_search(args)
    fig = os.path.join(args.out, "anneal_pareto.png")
    plot(result, fig)
    result["figure"] = fig
    io.write_json(os.path.join(args.out, "anneal_search.json"), result)  # strict JSON: NaN as null
    rel = os.path.relpath(fig, HERE).replace(os.sep, "/")
    with open(os.path.join(args.out, "anneal_search.md"), "w") as fh:
        fh.write(markdown(result, rel))
    print(io.dumps(dict(best=result["best"], q6=result["q6"], wall_s=result["wall_s"]), indent=1))
    return result


if __name__ == "__main__":
    main()
