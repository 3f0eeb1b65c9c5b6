"""Past the thesis: size segregation by shaking (the Brazil-nut effect) with one large intruder.

The thesis's program descends from the 2-D segregation code of Rosato et al. (Phys. Rev. Lett.
58, 1038 (1987), "Why the Brazil nuts are on top"; thesis Sec. 5, ref. 37) but its runs are monodisperse.
Here one large sphere of diameter D = ``--ratio`` x d (default 3 d) starts on the floor of a bed
of small spheres (d = 0.3 in, the thesis's) and the bed is shaken with the thesis's protocol
(:func:`hsjax.protocols.shake`: every cycle a rigid uniform lift of all spheres by the amplitude,
then athermal Metropolis resettling, here a fixed number of passes per cycle). Several amplitudes
x replicas run as one ensemble (``shake`` takes one amplitude per member).

Recorded per cycle and member: the intruder's height above its floor position relative to the
room it has to rise,

    rise = (z_L - D/2) / (h_top - D)     (0: resting on the floor; 1: its top level with the bed top),

its centre height z_L / h_top, the bed top h_top (:func:`hsjax.analysis.bed_top_height`), and the
segregation index S = 2 (h_L - h_s) / (h_L + h_s) of :func:`hsjax.analysis.segregation`
(h = z - d_i/2 per species: S > 0 large on top). Every recorded frame is checked for overlaps
(float64 run, exact float64 host check, tolerance 0).

Control (``--controls``, default 1): the same protocol with an "intruder" of the small spheres'
own size, i.e. a tagged small sphere starting on the floor. A shaken bed mixes, so any sphere
that starts at the bottom drifts up; only a rise faster than the control's is size segregation.

Usage::

    python3 experiments/segregation.py --reduced     # ~2 min on 2 idle cores
    python3 experiments/segregation.py               # full: 300 small spheres, 15 cycles, 3 replicas

Outputs (``--out``, default ``experiments/results/past_thesis``): ``segregation.json``,
``segregation.png`` and the report fragment ``segregation.md``.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time

import jax
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)  # thesis_common, the experiments' shared helpers

from hsjax import initial, io, protocols, run
from hsjax.analysis import bed_top_height, segregation
from hsjax.scene import Scene
from thesis_common import format_stat, load_average, replica_stats

DEFAULT_OUT = os.path.join(HERE, "results", "past_thesis")
D_SMALL = 0.3  # in, the thesis's sphere


def build_scene(num_small: int, floor: float, ratio: float, dtype: str = "float64") -> Scene:
    """Sphere 0 is the intruder (D = ratio d), spheres 1..num_small the small ones.

    The insertion height is chosen for an insertion packing fraction of about 0.2 (random
    sequential insertion fills quickly below ~0.3). delta = d/6 for every sphere (the thesis's).
    """
    if not ratio >= 1.0:
        raise ValueError(f"ratio: the intruder diameter over d must be >= 1, got {ratio}")
    if num_small < 1:
        raise ValueError(f"num_small: must be >= 1, got {num_small}")
    big = ratio * D_SMALL
    if floor < big:
        raise ValueError(f"floor: the floor side {floor} must be at least the intruder diameter {big}")
    volume = math.pi / 6 * (num_small * D_SMALL**3 + big**3)
    height = max(2.0 * big, volume / (0.2 * floor * floor))
    diameters = np.full(num_small + 1, D_SMALL)
    diameters[0] = big
    return Scene.create(num_small + 1, (floor, floor, height), diameters=diameters, max_move=D_SMALL / 6.0,
                        dtype=dtype)


def initial_positions(scene, replicas: int, seed: int) -> np.ndarray:
    """(B, N, 3): the intruder resting on the floor at the floor's centre, small spheres inserted
    at random around and above it (each member its own insertion)."""
    box = np.asarray(scene.box, np.float64)
    big = float(np.asarray(scene.diameters)[0])
    fixed = np.array([[box[0] / 2, box[1] / 2, big / 2]])
    return np.stack([initial.random_insertion(scene, seed * 10_000 + b, fixed=fixed) for b in range(replicas)])


def intruder_observables(frames, diameters, box, periodic) -> dict:
    """Per frame and member: rise, z_L / h_top, h_top and the segregation index.

    Args:
        frames: (C, B, N, 3) positions [in]; sphere 0 is the intruder.
        diameters: (N,) [in].
    Returns:
        dict of (C, B) arrays.
    """
    frames = np.asarray(frames, np.float64)
    big = float(diameters[0])
    c, b = frames.shape[:2]
    flat = frames.reshape(c * b, *frames.shape[2:])
    tops = np.asarray(bed_top_height(flat, np.broadcast_to(diameters, flat.shape[:2]), box, periodic))
    seg = segregation(flat, np.broadcast_to(diameters, flat.shape[:2]), box, periodic)
    z = flat[:, 0, 2]
    return dict(rise=((z - big / 2) / (tops - big)).reshape(c, b), centre_over_top=(z / tops).reshape(c, b),
                bed_top=tops.reshape(c, b), index=np.asarray(seg.index).reshape(c, b),
                intruder_height=(z - big / 2).reshape(c, b), small_mean_height=np.asarray(seg.mean_height)[:, 0].reshape(c, b))


def overlap_report(scene, frames) -> dict:
    """Exact float64 overlaps (tolerance 0) over every frame and member; the intruder's own
    smallest gap ``r / ((D + d)/2) - 1``."""
    frames = np.asarray(frames, np.float64)
    diam = np.asarray(scene.diameters, np.float64)
    box = np.asarray(scene.box, np.float64)
    total, outside, intruder_gap = 0, 0, math.inf
    from hsjax import space

    for frame in frames.reshape(-1, *frames.shape[-2:]):
        chk = initial.check_configuration(scene, frame, tolerance=0.0)
        total += chk["overlaps"]
        outside += chk["outside"]
        dr = space.minimum_image_numpy(frame[1:] - frame[0], box, scene.periodic)
        gap = np.sqrt(np.sum(dr * dr, -1)) / (0.5 * (diam[0] + diam[1:])) - 1.0
        intruder_gap = min(intruder_gap, float(gap.min()))
    return dict(overlaps=int(total), outside=int(outside), intruder_min_gap=intruder_gap,
                frames_checked=int(frames.shape[0] * frames.shape[1]))


def run_study(args) -> dict:
    """The intruder study for ``args.ratio``, then the same protocol for each control ratio."""
    t0 = time.perf_counter()
    main = run_ratio(args, args.ratio)
    main["controls"] = [run_ratio(args, r) for r in args.controls]
    main["wall_s"]["total"] = time.perf_counter() - t0
    main["machine"]["load_average_end"] = load_average()
    return main


def run_ratio(args, ratio) -> dict:
    scene = build_scene(args.num_small, args.floor, ratio)
    amplitudes = np.asarray(args.amplitudes, np.float64) * D_SMALL  # [in]
    batch = len(amplitudes) * args.replicas
    group = np.repeat(np.arange(len(amplitudes)), args.replicas)
    t0 = time.perf_counter()
    pos = initial_positions(scene, batch, args.seed)
    ens = run.make_ensemble(scene, pos, seed=args.seed)
    tick = time.perf_counter()
    poured = protocols.pour(ens, criterion="passes", max_sweeps=args.pour_sweeps, chunk=args.chunk)
    pour_s = time.perf_counter() - tick
    bed = poured.run.ensemble
    tick = time.perf_counter()
    shaken = protocols.shake(bed, amplitude=amplitudes[group], cycles=args.cycles, passes=args.passes,
                             chunk=args.chunk)
    shake_s = time.perf_counter() - tick
    frames = np.concatenate([np.asarray(bed.state.positions)[None], shaken.frames])  # (C+1, B, N, 3)
    diam = np.asarray(scene.diameters, np.float64)
    box = np.asarray(scene.box, np.float64)
    obs = intruder_observables(frames, diam, box, scene.periodic)
    overlaps = overlap_report(scene, frames)
    cycles = np.arange(frames.shape[0])
    per_amp = []
    for a, amp in enumerate(amplitudes):
        sel = group == a
        rise = obs["rise"][:, sel]
        # least-squares rise per cycle of the replica-mean curve, and its spread over replicas
        slopes = [float(np.polyfit(cycles, rise[:, r], 1)[0]) for r in range(rise.shape[1])]
        per_amp.append(dict(
            amplitude=float(amp), amplitude_over_d=float(amp / D_SMALL),
            rise=[replica_stats(row) for row in rise], index=[replica_stats(row) for row in obs["index"][:, sel]],
            centre_over_top=[replica_stats(row) for row in obs["centre_over_top"][:, sel]],
            bed_top=[replica_stats(row) for row in obs["bed_top"][:, sel]],
            rise_per_cycle=replica_stats(slopes), rise_per_cycle_values=slopes,
            values=dict(rise=rise.T.tolist(), index=obs["index"][:, sel].T.tolist())))
    return dict(
        scene=dict(num_small=args.num_small, d=D_SMALL, intruder_diameter=float(diam[0]), ratio=float(ratio),
                   box=box.tolist(), periodic=list(scene.periodic), max_move=D_SMALL / 6, dtype=scene.dtype,
                   bed_depth_over_d=float(np.mean(obs["bed_top"][0]) / D_SMALL)),
        pour_sweeps=args.pour_sweeps, cycles=args.cycles, passes_per_cycle=args.passes,
        replicas=args.replicas, seed=args.seed, reduced=args.reduced, amplitudes=per_amp,
        overlaps=overlaps, wall_s=dict(total=time.perf_counter() - t0, pour_including_compile=pour_s,
                                       shake_including_compile=shake_s),
        trial_moves=int(poured.run.trial_moves + shaken.run.trial_moves),
        machine=dict(platform=platform.platform(), cpus=os.cpu_count(), python=platform.python_version(),
                     load_average_end=load_average()))


def plot(result, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    colours = plt.cm.plasma(np.linspace(0.1, 0.75, len(result["amplitudes"])))
    styles = ["-", "--", ":", "-."]
    for k, res in enumerate([result] + result.get("controls", [])):
        for entry, colour in zip(res["amplitudes"], colours):
            label = f"D = {res['scene']['ratio']:g} d, A = {entry['amplitude_over_d']:g} d"
            for key, ax in (("rise", axes[0]), ("index", axes[1])):
                mean = np.array([s["mean"] for s in entry[key]])
                if not np.any(np.isfinite(mean)):
                    continue  # S is undefined for one species (a D = d control)
                for curve in entry["values"][key]:
                    ax.plot(curve, color=colour, lw=0.6, alpha=0.35, ls=styles[k % 4])
                sem = np.array([s["sem"] for s in entry[key]])
                x = np.arange(len(mean))
                ax.plot(x, mean, color=colour, lw=2, label=label, ls=styles[k % 4])
                ax.fill_between(x, mean - sem, mean + sem, color=colour, alpha=0.2)
    s = result["scene"]
    axes[0].set_ylabel("intruder rise (z - D/2) / (h_top - D)")
    axes[1].set_ylabel("segregation index S (> 0: large on top)")
    for ax in axes:
        ax.set_xlabel("shake cycle")
        ax.axhline(0, color="grey", lw=0.6)
        ax.legend(fontsize=8)
    axes[0].axhline(1, color="grey", lw=0.6, ls="--")
    fig.suptitle(f"Brazil-nut test: one D = {s['ratio']:g} d intruder (controls dashed) in {s['num_small']} spheres of d = {s['d']} in, "
                 f"{result['passes_per_cycle']} passes per cycle, {result['replicas']} replicas (thin), "
                 "mean +- s.e.", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def markdown(result, figure_rel) -> str:
    s, o = result["scene"], result["overlaps"]
    amps = ", ".join(f"{a['amplitude_over_d']:g} d" for a in result["amplitudes"])
    lines = [
        "## Size segregation by shaking: the Brazil-nut test",
        "",
        (f"*Generated by `experiments/segregation.py{' --reduced' if result['reduced'] else ''}` (seed "
        f"{result['seed']}); wall time {result['wall_s']['total']:.0f} s on a shared {result['machine']['cpus']}-core CPU "
        f"machine, load average at the end {', '.join(f'{v:.1f}' for v in result['machine']['load_average_end'])}.*"),
        "",
        (f"**Method.** One intruder of D = {s['ratio']:g} d starts on the floor of a bed of {s['num_small']} "
        f"spheres of d = {s['d']} in ({s['box'][0]:g} x {s['box'][1]:g} in periodic floor, bed "
        f"{s['bed_depth_over_d']:.1f} d deep after a {result['pour_sweeps']}-pass pour), delta = d/6 for every "
        f"sphere, {s['dtype']}. Each cycle of `protocols.shake` lifts every sphere rigidly by the amplitude A "
        f"and resettles the bed athermally for {result['passes_per_cycle']} passes (the thesis's shake; "
        f"the thesis used 20,000-40,000 passes per cycle for a monodisperse bed). Amplitudes "
        f"{amps}, {result['replicas']} "
        "replicas each, all in one ensemble. Rise = (z_L - D/2) / (h_top - D): 0 on the floor, 1 with the "
        "intruder's top level with the bed top. S = 2 (h_L - h_s) / (h_L + h_s) with h = z - d_i/2 "
        "(`analysis.segregation`)."),
        "",
        "| D | A | cycle | rise | z_L / h_top | segregation index S |",
        "|---|---|---|---|---|---|",
    ]
    runs = [result] + result.get("controls", [])
    for res in runs:
        for entry in res["amplitudes"]:
            n = len(entry["rise"])
            for c in sorted({0, n // 2, n - 1}):
                lines.append(f"| {res['scene']['ratio']:g} d | {entry['amplitude_over_d']:g} d | {c} | "
                             f"{format_stat(entry['rise'][c])} | {format_stat(entry['centre_over_top'][c])} | "
                             f"{format_stat(entry['index'][c])} |")
    lines += ["", "| D | A | rise per cycle (least-squares slope over all cycles, mean ± s.e. over replicas) |",
              "|---|---|---|"]
    for res in runs:
        for entry in res["amplitudes"]:
            lines.append(f"| {res['scene']['ratio']:g} d | {entry['amplitude_over_d']:g} d | "
                         f"{format_stat(entry['rise_per_cycle'], 4)} |")
    lines += ["", f"![Intruder rise and segregation index per cycle]({figure_rel})", "", "**Interpretation.**"]
    for entry in result["amplitudes"]:
        first, last = entry["rise"][0], entry["rise"][-1]
        slope = entry["rise_per_cycle"]
        diff = last["mean"] - first["mean"]
        err = math.hypot(first["sem"] if math.isfinite(first["sem"]) else 0.0,
                         last["sem"] if math.isfinite(last["sem"]) else 0.0)
        if math.isfinite(slope["sem"]) and slope["mean"] > 2 * slope["sem"] and diff > 0:
            verdict = (f"the intruder rises: {slope['mean']:.4f} ± {slope['sem']:.4f} of the available height "
                       f"per cycle, from {first['mean']:.2f} to {last['mean']:.2f} after {len(entry['rise']) - 1} "
                       "cycles (the Brazil-nut direction)")
        elif math.isfinite(slope["sem"]) and slope["mean"] < -2 * slope["sem"]:
            verdict = f"the intruder sinks ({slope['mean']:.4f} ± {slope['sem']:.4f} per cycle)"
        else:
            verdict = (f"no resolved rise: {slope['mean']:.4f} ± {slope['sem']:.4f} per cycle "
                       f"(change {diff:+.2f} ± {err:.2f})")
        s_last = entry["index"][-1]
        lines.append(f"- A = {entry['amplitude_over_d']:g} d: {verdict}; S goes from "
                     f"{format_stat(entry['index'][0], 2)} to {format_stat(s_last, 2)}.")
    for res in result.get("controls", []):
        for entry in res["amplitudes"]:
            sl = entry["rise_per_cycle"]
            main = [e for e in result["amplitudes"] if e["amplitude_over_d"] == entry["amplitude_over_d"]]
            resolved = math.isfinite(sl["sem"]) and sl["mean"] > 2 * sl["sem"]
            if main and resolved:
                ratio = (f"; the D = {result['scene']['ratio']:g} d intruder rises "
                         f"{main[0]['rise_per_cycle']['mean'] / sl['mean']:.0f} times as fast")
            else:
                ratio = "; not resolved from zero (within two standard errors)"
            lines.append(f"- Control D = {res['scene']['ratio']:g} d (a tagged sphere starting on the floor, "
                         f"same protocol), A = {entry['amplitude_over_d']:g} d: {format_stat(sl, 4)} per cycle{ratio}.")
    if result.get("controls"):
        lines.append("- The control separates size segregation from the plain mixing a shaken bed does to any "
                     "sphere: only the part of the intruder's rise above the control's is due to its size.")
    w = result["scene"]["box"][0] / result["scene"]["d"]
    lines.append(f"- Finite size: the floor is {w:.0f} d wide, so the intruder (D = {result['scene']['ratio']:g} d) is "
                 f"separated from its periodic images by only {w - result['scene']['ratio']:.0f} d; the rates are "
                 "for this narrow periodic column, not for an isolated intruder in a wide bed.")
    lines.append("- S = -2 at cycle 0 because the intruder rests on the floor (h_L = 0). With one large sphere "
                 "S compares the intruder's height with the small spheres' mean height (about half the bed), "
                 "so it is positive once the intruder is above the middle of the bed. A rise above 1 means "
                 "the intruder sticks out of the surface (the bed top is the mean of the column maxima).")
    lines.append("- The rise per cycle is a straight-line fit over all cycles; where the intruder reaches the "
                 "surface before the last cycle (rise near or above 1) the curve flattens and the fit "
                 "underestimates the rate while it was still rising.")
    lines.append(f"- The resettling is short ({result['passes_per_cycle']} passes per cycle) and there are "
                 f"{result['replicas']} replicas, so the rates are for this protocol, not converged "
                 "thesis-length cycles. A rigid lift of every sphere opens no gap by itself; the small "
                 "spheres can get under the intruder only while the lifted bed resettles, with each "
                 "sphere's fall limited to delta = d/6 per pass.")
    lines.append(f"- Overlaps: {o['overlaps']} in {o['frames_checked']} recorded frames (exact float64 "
                 f"check, tolerance 0); the intruder's smallest gap was {o['intruder_min_gap']:.2e} of its "
                 "contact distance.")
    lines.append("")
    return "\n".join(lines)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--reduced", action="store_true", help="small bed, few cycles")
    p.add_argument("--out", default=DEFAULT_OUT)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--num-small", type=int, help="small spheres (default: reduced 150, full 300)")
    p.add_argument("--floor", type=float, help="floor side [in] (default: reduced 1.5, full 1.8)")
    p.add_argument("--ratio", type=float, default=3.0, help="intruder diameter / d (>= 1)")
    p.add_argument("--amplitudes", type=float, nargs="+", help="lift amplitudes [d] (default 0.5 1.0)")
    p.add_argument("--controls", type=float, nargs="*", default=[1.0],
                   help="control intruder ratios run with the same protocol (default 1: a tagged small sphere)")
    p.add_argument("--cycles", type=int, help="shake cycles (default: reduced 10, full 15)")
    p.add_argument("--passes", type=int, help="passes per cycle (default: reduced 150, full 200)")
    p.add_argument("--pour-sweeps", type=int, help="pour passes before shaking (default: reduced 600, full 800)")
    p.add_argument("--replicas", type=int, help="replicas per amplitude (default: reduced 2, full 3)")
    p.add_argument("--chunk", type=int, default=50, help="sweeps per jitted chunk")
    args = p.parse_args(argv)
    red = args.reduced
    for name, small, full in (("num_small", 150, 300), ("floor", 1.5, 1.8), ("cycles", 10, 15),
                              ("passes", 150, 200), ("pour_sweeps", 600, 800), ("replicas", 2, 3)):
        if getattr(args, name) is None:
            setattr(args, name, small if red else full)
    if args.amplitudes is None:
        args.amplitudes = [0.5, 1.0]
    if args.replicas < 2:
        p.error("--replicas: need >= 2 for error bars")
    if args.ratio < 1 or any(r < 1 for r in args.controls):
        p.error("--ratio/--controls: intruder diameter ratios must be >= 1")
    if any(not (a > 0) for a in args.amplitudes):
        p.error("--amplitudes: each amplitude must be > 0 (in units of d)")
    for name in ("cycles", "passes", "pour_sweeps", "num_small", "chunk"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')}: must be >= 1")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    # a float64 run, so that the exact overlap check is meaningful (enabled here, not at import,
    # so importing this module does not switch a whole test session to 64 bits)
    jax.config.update("jax_enable_x64", True)
    os.makedirs(args.out, exist_ok=True)
    result = run_study(args)
    fig = os.path.join(args.out, "segregation.png")
    plot(result, fig)
    result["figure"] = fig
    io.write_json(os.path.join(args.out, "segregation.json"), result)  # strict JSON: NaN as null
    with open(os.path.join(args.out, "segregation.md"), "w") as fh:
        fh.write(markdown(result, os.path.relpath(fig, HERE).replace(os.sep, "/")))
    print(io.dumps(dict(rise_per_cycle={a["amplitude_over_d"]: a["rise_per_cycle"] for a in result["amplitudes"]},
                          overlaps=result["overlaps"], wall_s=result["wall_s"]), indent=1))
    return result


if __name__ == "__main__":
    main()
