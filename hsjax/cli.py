"""The ``hsjax`` command line.

    hsjax pour [options]                  pour the thesis's default scene until it settles
    hsjax run SCENE.toml --out DIR        run any scene file (see hsjax.config)
    hsjax analyze DIR                     analyse a run folder (see hsjax.analysis)

Every input error is reported as one line ``hsjax: error: ...`` naming the parameter and its valid
range, with exit status 2, before anything is compiled; no traceback from inside JAX reaches the
user.
"""

from __future__ import annotations

import argparse
import json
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
    pour.add_argument("--max-sweeps", type=_positive_int("--max-sweeps"), default=40000)
    pour.add_argument("--criterion", choices=("plateau", "thesis"), default="plateau")
    pour.add_argument("--window", type=_positive_int("--window"), default=500)
    pour.add_argument("--tolerance", type=_nonnegative_float("--tolerance"), default=2e-3,
                      help="plateau: allowed mean drop per sphere per window [d]")
    pour.add_argument("--eps", type=_nonnegative_float("--eps"), default=1e-6,
                      help="thesis criterion tolerance on the running-mean ratio")
    pour.add_argument("--strategy", choices=("sequential", "checkerboard"), default="sequential")
    pour.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    pour.add_argument("--out", default=None, help="write final.npz, trace.csv, summary.json here")
    pour.add_argument("--json", action="store_true", help="print the summary as JSON")
    pour.add_argument("--no-progress", action="store_true")

    run = sub.add_parser("run", help="run a scene file (TOML)")
    run.add_argument("scene", help="scene file (TOML)")
    run.add_argument("--out", required=True, help="output folder")
    run.add_argument("--replicas", type=_positive_int("--replicas"), default=None)
    run.add_argument("--json", action="store_true", help="print the summary as JSON")
    run.add_argument("--no-progress", action="store_true")

    try:
        from .analysis.report import add_analyze_command
    except ImportError:  # pragma: no cover - analysis extras missing
        add_analyze_command = None
    if add_analyze_command is not None:
        add_analyze_command(sub)
    return parser


def _print_summary(summary: dict) -> None:
    phi = summary.get("bulk_packing_fraction")
    lines = [
        f"replicas            {summary['replicas']}",
        f"sweeps run          {summary['sweeps']}",
    ]
    for proto in summary["protocols"]:
        if proto["kind"] == "pour":
            lines.append(f"pour passes         {proto['passes']} (converged: {proto['converged']})")
    if phi is not None:
        lines.append("bulk packing frac.  " + ", ".join(f"{v:.4f}" for v in phi)
                     + "  (3 d above the floor to 2 d below the top)")
    lines.append("mean height         " + ", ".join(f"{v:.4f}" for v in summary["mean_height"]))
    lines.append(f"overlaps            {summary['overlaps']}")
    lines.append(f"wall time           {summary['wall_time_s']:.2f} s (sampling; start "
                 f"{summary['init']['seconds']:.2f} s)")
    rate = summary.get("trial_moves_per_second")
    if rate:
        lines.append(f"trial moves / s     {rate:.3g}")
    print("\n".join(lines))


def _run_pour(args) -> dict:
    from .config import RunSpec, InitSpec, ProtocolSpec
    from .jobs import execute
    from .scene import Scene

    scene = Scene.create(args.n, args.box, args.diameter, max_move=args.max_move,
                         temperature=args.temperature, strategy=args.strategy, dtype=args.dtype)
    options = dict(criterion=args.criterion, window=args.window, tolerance=args.tolerance,
                   eps=args.eps, max_sweeps=args.max_sweeps)
    spec = RunSpec(scene=scene, init=InitSpec("random", {}), protocols=[ProtocolSpec("pour", options)],
                   seed=args.seed, replicas=args.replicas)
    return execute(spec, args.out, progress=not args.no_progress)


def _run_file(args) -> dict:
    from .config import load_scene_file
    from .jobs import execute

    spec = load_scene_file(args.scene)
    return execute(spec, args.out, replicas=args.replicas, progress=not args.no_progress)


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
        elif args.command == "run":
            summary = _run_file(args)
        else:
            return int(args.func(args) or 0)
    except (SceneError, ConfigError, InsertionError, OutputError, ValueError) as exc:
        print(f"hsjax: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("hsjax: interrupted", file=sys.stderr)
        return 130
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        _print_summary(summary)
        if getattr(args, "out", None):
            print(f"outputs in          {os.path.abspath(args.out)}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
