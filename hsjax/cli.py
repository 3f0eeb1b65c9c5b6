"""The ``hsjax`` command line.

    hsjax pour [options]                  pour the thesis's default scene until it settles
    hsjax shake [options]                 pour, then shake it (10 cycles, lift d/6) like the thesis
    hsjax anneal [options]                the thesis's anneal (N = 64, d = 0.75, staged T*), or a
                                          batch of schedules: --schedules S1 S2 ... --replicas R
    hsjax scan [options]                  the thesis's system-size study in one call (--layout padded|grouped)
    hsjax run SCENE.toml --out DIR        run any scene file (see hsjax.config)
    hsjax run --resume DIR                continue a checkpointed run (any of the above)
    hsjax analyze DIR                     analyse a run folder (see hsjax.analysis)

Every input error is reported as one line ``hsjax: error: ...`` naming the parameter and its valid
range, with exit status 2, before anything is compiled; no traceback from inside JAX reaches the
user.
"""

from __future__ import annotations

import argparse
import os
import sys

__all__ = ["main", "build_parser"]


def _positive_int(name):
    def parse(text):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: expected an integer >= 1, got {text!r}") from None
        if value < 1:
            raise argparse.ArgumentTypeError(f"{name}: must be >= 1, got {value}")
        return value

    return parse


def _nonnegative_float(name):
    def parse(text):
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: expected a number, got {text!r}") from None
        if not (value >= 0 and value != float("inf")):
            raise argparse.ArgumentTypeError(f"{name}: must be a finite number >= 0, got {text}")
        return value

    return parse


def _positive_float(name):
    def parse(text):
        value = _nonnegative_float(name)(text)
        if value == 0:
            raise argparse.ArgumentTypeError(f"{name}: must be > 0, got {text}")
        return value

    return parse


def _nonnegative_int(name):
    def parse(text):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: expected an integer >= 0, got {text!r}") from None
        if value < 0:
            raise argparse.ArgumentTypeError(f"{name}: must be >= 0, got {value}")
        return value

    return parse


DEFAULT_CHECKPOINT_EVERY = 10000


def _add_scene_args(parser, *, n, diameter, box, temperature=True):
    parser.add_argument("--n", type=_positive_int("--n"), default=n, help="number of spheres")
    parser.add_argument("--diameter", type=_nonnegative_float("--diameter"), default=diameter)
    parser.add_argument("--box", type=_nonnegative_float("--box"), nargs=3, default=list(box),
                        metavar=("LX", "LY", "H"))
    parser.add_argument("--max-move", type=_nonnegative_float("--max-move"), default=None,
                        help="trial half-side delta (default d/6)")
    if temperature:
        parser.add_argument("--temperature", type=_nonnegative_float("--temperature"), default=0.0)
    parser.add_argument("--replicas", type=_positive_int("--replicas"), default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--strategy", choices=("sequential", "checkerboard"), default="sequential")
    parser.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    parser.add_argument("--neighbour-list", choices=("auto", "verlet", "all_pairs"), default="auto",
                        help="how trials find the spheres they may hit: a Verlet list, none (all pairs; "
                             "sequential only) or auto (all pairs for small hot or batched scenes)")


def _add_pour_args(parser, max_sweeps=None):
    from .config import POUR_DEFAULTS

    max_sweeps = POUR_DEFAULTS["max_sweeps"] if max_sweeps is None else max_sweeps
    parser.add_argument("--max-sweeps", type=_positive_int("--max-sweeps"), default=max_sweeps,
                        help="pour pass cap")
    parser.add_argument("--criterion", choices=("plateau", "thesis"), default="plateau")
    parser.add_argument("--window", type=_positive_int("--window"), default=POUR_DEFAULTS["window"])
    parser.add_argument("--tolerance", type=_nonnegative_float("--tolerance"), default=POUR_DEFAULTS["tolerance"],
                        help="plateau: allowed mean drop per sphere per window [d]")
    parser.add_argument("--eps", type=_nonnegative_float("--eps"), default=1e-6,
                        help="thesis criterion tolerance on the running-mean ratio")


def _add_outputs(parser):
    parser.add_argument("--out", default=None, help="write final.npz, trace.csv, summary.json, GSD and "
                        "XYZ files here")
    parser.add_argument("--checkpoint-every", type=_nonnegative_int("--checkpoint-every"),
                        default=DEFAULT_CHECKPOINT_EVERY,
                        help="checkpoint every this many sweeps (with --out; 0: never); continue with "
                        "hsjax run --resume OUT")
    _add_overwrite(parser)
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument("--no-progress", action="store_true")


def _add_overwrite(parser):
    parser.add_argument("--overwrite", action="store_true",
                        help="the --out folder may hold another run: remove that run's files first "
                        "(without it such a folder is refused)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hsjax", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    pour = sub.add_parser("pour", help="pour the thesis's default scene (N = 1000, d = 0.3, "
                          "3 x 3 floor, height 5, delta = d/6, athermal) until it settles")
    pour.add_argument("--n", type=_positive_int("--n"), default=1000, help="number of spheres")
    pour.add_argument("--diameter", type=_nonnegative_float("--diameter"), default=0.3)
    pour.add_argument("--box", type=_nonnegative_float("--box"), nargs=3, default=[3.0, 3.0, 5.0],
                      metavar=("LX", "LY", "H"))
    pour.add_argument("--max-move", type=_nonnegative_float("--max-move"), default=None,
                      help="trial half-side delta (default d/6)")
    pour.add_argument("--temperature", type=_nonnegative_float("--temperature"), default=0.0)
    pour.add_argument("--replicas", type=_positive_int("--replicas"), default=1)
    pour.add_argument("--seed", type=int, default=0)
    _add_pour_args(pour)
    pour.add_argument("--strategy", choices=("sequential", "checkerboard"), default="sequential")
    pour.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    pour.add_argument("--neighbour-list", choices=("auto", "verlet", "all_pairs"), default="auto",
                      help="how trials find the spheres they may hit: a Verlet list, none (all pairs; "
                           "sequential only) or auto (all pairs for small hot or batched scenes)")
    _add_outputs(pour)

    shake = sub.add_parser("shake", help="pour the thesis's scene, then shake it: every cycle lifts all "
                           "spheres by the amplitude and resettles them (thesis: 10 cycles, d/6)")
    _add_scene_args(shake, n=1000, diameter=0.3, box=(3.0, 3.0, 5.0))
    shake.add_argument("--cycles", type=_positive_int("--cycles"), default=10)
    shake.add_argument("--amplitude", type=_positive_float("--amplitude"), default=1.0 / 6.0,
                       help="lift per cycle in diameters (default 1/6; the thesis used 1/6 to 1/3)")
    shake.add_argument("--passes", type=_positive_int("--passes"), default=None,
                       help="a fixed number of passes per cycle (default: settle each member by the "
                       "pour criterion, at most --cycle-max-sweeps)")
    shake.add_argument("--cycle-max-sweeps", type=_positive_int("--cycle-max-sweeps"), default=40000,
                       help="pass cap per cycle (thesis: 40,000)")
    shake.add_argument("--until-stalled", action="store_true",
                       help="stop a member once its bulk packing fraction stops rising")
    shake.add_argument("--patience", type=_positive_int("--patience"), default=1)
    shake.add_argument("--from", dest="start_file", default=None,
                       help="start from this packing (final.npz / .xyz / text) instead of pouring")
    _add_pour_args(shake)
    _add_outputs(shake)

    anneal = sub.add_parser("anneal", help="anneal along temperature schedules (default the thesis's: "
                            "N = 64, d = 0.75, T* = 15.81 ... 0.00211 over 680,000 sweeps)")
    _add_scene_args(anneal, n=64, diameter=0.75, box=(3.0, 3.0, 5.0), temperature=False)
    anneal.add_argument("--schedules", nargs="+", default=None, metavar="SCHEDULE",
                        help="K schedules, each KIND[:key=value,...] (thesis, stages, exponential, cosine, "
                        "linear, piecewise, constant) or JSON; with --replicas R: K x R members")
    anneal.add_argument("--scale", type=_positive_float("--scale"), default=1.0,
                        help="scale the default thesis schedule's stage lengths (0.01: 6,800 sweeps)")
    anneal.add_argument("--quench", type=_nonnegative_int("--quench"), default=0,
                        help="athermal sweeps appended to every schedule")
    anneal.add_argument("--chunk", type=_positive_int("--chunk"), default=500)
    _add_outputs(anneal)

    scan = sub.add_parser("scan", help="system sizes in one call (default the thesis's "
                          "N = 64/125/216/343/1000 with d = 0.75/0.55/0.45/0.40/0.3, 3 x 3 x 5 box)")
    scan.add_argument("--systems", default="64:0.75,125:0.55,216:0.45,343:0.40,1000:0.3",
                      help="comma-separated N:d pairs")
    scan.add_argument("--box", type=_nonnegative_float("--box"), nargs=3, default=[3.0, 3.0, 5.0],
                      metavar=("LX", "LY", "H"))
    scan.add_argument("--replicas", type=_positive_int("--replicas"), default=3, help="members per system")
    scan.add_argument("--seed", type=int, default=0)
    scan.add_argument("--temperature", type=_nonnegative_float("--temperature"), default=0.0)
    scan.add_argument("--max-move-fraction", type=_positive_float("--max-move-fraction"), default=1.0 / 6.0,
                      help="each member's delta / d")
    scan.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    scan.add_argument("--layout", choices=("auto", "padded", "grouped"), default="auto",
                      help="padded: one ensemble, every member padded to the largest N; grouped: one "
                      "ensemble per system, run side by side in threads; auto (default): grouped on a "
                      "CPU, padded on an accelerator")
    scan.add_argument("--workers", type=_positive_int("--workers"), default=None,
                      help="grouped layout: jobs run at once in threads (default the CPU count)")
    _add_pour_args(scan, max_sweeps=44000)
    _add_outputs(scan)

    run = sub.add_parser("run", help="run a scene file (TOML), or continue one with --resume")
    run.add_argument("scene", nargs="?", default=None, help="scene file (TOML); optional with --resume "
                     "(then it must match the checkpoint)")
    run.add_argument("--out", default=None, help="output folder (required unless --resume)")
    run.add_argument("--resume", default=None, metavar="DIR",
                     help="continue the run in DIR from its latest checkpoint (bit-identical)")
    run.add_argument("--replicas", type=_positive_int("--replicas"), default=None)
    run.add_argument("--checkpoint-every", type=_nonnegative_int("--checkpoint-every"), default=None,
                     help="checkpoint every this many sweeps (default 10000; 0: never)")
    run.add_argument("--trace-every", type=_positive_int("--trace-every"), default=100,
                     help="sweeps per trace.csv row (1: every pass, like the thesis's mc3d.erg)")
    _add_overwrite(run)
    run.add_argument("--json", action="store_true", help="print the summary as JSON")
    run.add_argument("--no-progress", action="store_true")

    try:
        from .analysis.report import add_analyze_command
    except ImportError:  # pragma: no cover - analysis extras missing
        add_analyze_command = None
    if add_analyze_command is not None:
        add_analyze_command(sub)
    return parser


def _number(value, spec=".4f") -> str:
    """``value`` formatted, or ``-`` where it is undefined (None)."""
    return "-" if value is None else format(value, spec)


def _stat(st) -> str:
    if not st or st.get("mean") is None:
        return "undefined" + (f" ({st['note']})" if st and st.get("note") else "")
    spread = "" if st.get("std") is None else f" +- {st['std']:.4f}"
    return f"phi {st['mean']:.4f}{spread} (n = {st['count']})"


def _print_summary(summary: dict) -> None:
    """The summary as aligned lines; undefined values print as ``-`` with the reason."""
    phi = summary.get("bulk_packing_fraction")
    lines = [
        f"replicas            {summary['replicas']}",
        f"sweeps run          {summary['sweeps']}",
    ]
    for proto in summary["protocols"]:
        if proto["kind"] == "pour":
            lines.append(f"pour passes         {proto['passes']} (converged: {proto['converged']})")
        elif proto["kind"] == "shake":
            amplitude = proto["amplitude"]
            amplitude = amplitude[0] if isinstance(amplitude, list) and amplitude else amplitude
            lines.append(f"shake cycles        {proto['cycles']} (amplitude "
                         f"{_number(amplitude if isinstance(amplitude, (int, float)) else None, '.4g')})")
            for rec in proto["records"] if isinstance(proto["records"], list) else []:
                text = ", ".join(_number(v) for v in rec["bulk_packing_fraction"])
                lines.append(f"  cycle {rec['cycle']:<3d}        passes {rec['passes']}  bulk phi {text}")
        elif proto["kind"] == "anneal":
            labels = "; ".join(s["label"] for s in proto["schedules"])
            lines.append(f"anneal sweeps       {proto['sweeps']} ({labels})")
    for row in summary.get("schedule_sweep") or []:
        lines.append(f"schedule            {row['label']}: {_stat(row['bulk_packing_fraction'])}")
    for row in summary.get("size_scan") or []:
        lines.append(f"N = {row['n']:<5d} d = {row['diameter']:<6g} {_stat(row['bulk_packing_fraction'])}"
                     + (f"  passes {row['passes']}" if "passes" in row else ""))
    if phi is not None:
        lines.append("bulk packing frac.  " + ", ".join(_number(v) for v in phi)
                     + "  (3 d above the floor to 2 d below the top)")
    if summary.get("bulk_packing_fraction_note"):
        lines.append(f"bulk region         undefined where '-': {summary['bulk_packing_fraction_note']}")
    lines.append("mean height         " + ", ".join(_number(v) for v in summary["mean_height"]))
    lines.append(f"overlaps            {summary['overlaps']}")
    lines.append(f"wall time           {summary['wall_time_s']:.2f} s (sampling; start "
                 f"{summary['init']['seconds']:.2f} s)")
    rate = summary.get("trial_moves_per_second")
    if rate:
        lines.append(f"trial moves / s     {rate:.3g}")
    print("\n".join(lines))


def _pour_options(args, max_sweeps=None):
    return dict(criterion=args.criterion, window=args.window, tolerance=args.tolerance, eps=args.eps,
                max_sweeps=args.max_sweeps if max_sweeps is None else max_sweeps)


def _checkpoint_every(args):
    return args.checkpoint_every if args.out else 0


def _run_pour(args) -> dict:
    from .config import RunSpec, InitSpec, ProtocolSpec
    from .jobs import execute
    from .scene import Scene

    scene = Scene.create(args.n, args.box, args.diameter, max_move=args.max_move,
                         temperature=args.temperature, strategy=args.strategy, dtype=args.dtype,
                         neighbour_list=args.neighbour_list)
    spec = RunSpec(scene=scene, init=InitSpec("random", {}), protocols=[ProtocolSpec("pour", _pour_options(args))],
                   seed=args.seed, replicas=args.replicas)
    return execute(spec, args.out, progress=not args.no_progress, checkpoint_every=_checkpoint_every(args),
                   overwrite=args.overwrite)


def _run_shake(args) -> dict:
    from .config import RunSpec, InitSpec, ProtocolSpec
    from .jobs import execute
    from .scene import Scene

    scene = Scene.create(args.n, args.box, args.diameter, max_move=args.max_move,
                         temperature=args.temperature, strategy=args.strategy, dtype=args.dtype,
                         neighbour_list=args.neighbour_list)
    protocols = []
    if args.start_file is None:
        init = InitSpec("random", {})
        protocols.append(ProtocolSpec("pour", _pour_options(args)))
    else:
        init = InitSpec("file", {"path": args.start_file})
    shake = dict(cycles=args.cycles, amplitude=args.amplitude * args.diameter,
                 stop_when_stalled=args.until_stalled, patience=args.patience)
    if args.passes is not None:
        shake["passes"] = args.passes
    else:
        shake.update(_pour_options(args, max_sweeps=args.cycle_max_sweeps))
    protocols.append(ProtocolSpec("shake", shake))
    spec = RunSpec(scene=scene, init=init, protocols=protocols, seed=args.seed, replicas=args.replicas)
    return execute(spec, args.out, progress=not args.no_progress, checkpoint_every=_checkpoint_every(args),
                   overwrite=args.overwrite)


def _run_anneal(args) -> dict:
    from . import schedules as schedules_lib
    from .scene import Scene
    from .studies import schedule_sweep

    scene = Scene.create(args.n, args.box, args.diameter, max_move=args.max_move, thermal=True,
                         strategy=args.strategy, dtype=args.dtype, neighbour_list=args.neighbour_list)
    texts = args.schedules or [f"thesis:scale={args.scale!r}"]
    schedules = [schedules_lib.parse(t) for t in texts]
    result = schedule_sweep(scene, schedules, replicas=args.replicas, seed=args.seed, quench=args.quench,
                            chunk=args.chunk, out_dir=args.out, progress=not args.no_progress,
                            checkpoint_every=_checkpoint_every(args), overwrite=args.overwrite)
    return result.summary


def _run_scan(args) -> dict:
    from .studies import size_scan

    systems = []
    for item in args.systems.split(","):
        n, sep, d = item.partition(":")
        try:
            systems.append((int(n), float(d)))
        except ValueError:
            raise ValueError(f"--systems: expected comma-separated N:d pairs, got {item!r}") from None
        if not sep:
            raise ValueError(f"--systems: expected comma-separated N:d pairs, got {item!r}")
    pour = dict(kind="pour", **_pour_options(args))
    result = size_scan(systems, args.box, replicas=args.replicas, seed=args.seed, protocols=[pour],
                       temperature=args.temperature, max_move_fraction=args.max_move_fraction,
                       dtype=args.dtype, out_dir=args.out, progress=not args.no_progress,
                       checkpoint_every=_checkpoint_every(args), layout=args.layout, workers=args.workers,
                       overwrite=args.overwrite)
    return result.summary


def _run_file(args) -> dict:
    from .config import load_scene_file
    from .jobs import execute, resume

    every = args.checkpoint_every
    if args.resume is not None:
        spec = load_scene_file(args.scene) if args.scene else None
        return resume(args.resume, spec, replicas=args.replicas, out_dir=args.out,
                      progress=not args.no_progress, checkpoint_every=every, overwrite=args.overwrite)
    if args.scene is None:
        raise ValueError("run: give a scene file (or --resume DIR to continue a run)")
    if args.out is None:
        raise ValueError("run: --out DIR is required (the output folder)")
    spec = load_scene_file(args.scene)
    return execute(spec, args.out, replicas=args.replicas, progress=not args.no_progress,
                   trace_every=args.trace_every,
                   checkpoint_every=DEFAULT_CHECKPOINT_EVERY if every is None else every,
                   overwrite=args.overwrite)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "dtype", None) == "float64":
        import jax

        jax.config.update("jax_enable_x64", True)
    from .config import ConfigError
    from .initial import InsertionError
    from .io import OutputError
    from .scene import SceneError

    try:
        if args.command == "pour":
            summary = _run_pour(args)
        elif args.command == "shake":
            summary = _run_shake(args)
        elif args.command == "anneal":
            summary = _run_anneal(args)
        elif args.command == "scan":
            summary = _run_scan(args)
        elif args.command == "run":
            summary = _run_file(args)
        else:
            return int(args.func(args) or 0)
    except (SceneError, ConfigError, InsertionError, OutputError, ValueError) as exc:
        print(f"hsjax: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        out = getattr(args, "resume", None) or getattr(args, "out", None)
        hint = ""
        from .studies import checkpointed_folders

        if out and checkpointed_folders(out):  # a run's, or a grouped scan's job folders
            hint = f" (checkpoint saved; continue with: hsjax run --resume {out})"
        print("hsjax: interrupted" + hint, file=sys.stderr)
        return 130
    if args.json:
        from .io import dumps

        print(dumps(summary, indent=2))
    else:
        _print_summary(summary)
        out = getattr(args, "out", None) or getattr(args, "resume", None)
        if out:
            print(f"outputs in          {os.path.abspath(out)}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
