"""The ``hsjax`` command line.

    hsjax pour [options]                  pour the thesis's default scene until it settles
    hsjax shake [options]                 pour, then shake it (10 cycles, lift d/6) like the thesis
    hsjax anneal [options]                the thesis's anneal (N = 64, d = 0.75, staged T*), or a
                                          batch of schedules: --schedules S1 S2 ... --replicas R
    hsjax scan [options]                  the thesis's system-size study in one call (--layout padded|grouped)
    hsjax run SCENE.toml --out DIR        run any scene file (see hsjax.config)
    hsjax run --resume DIR                continue a checkpointed run (any of the above)
    hsjax analyze DIR                     analyse a run folder (see hsjax.analysis)
    hsjax plan SCENE.toml --target-error E [--budget SECONDS]
                                          a timed pilot, then the cheapest settings for that error

Every input error is reported as one line ``hsjax: error: ...`` naming the parameter and its valid
range, with exit status 2, before anything is compiled; no traceback from inside JAX reaches the
user.

Every core by default: before JAX starts, the command gives JAX's CPU backend one device per
usable core (``--cores N`` or ``HSJAX_CORES=N`` choose another count; a count already fixed by
``JAX_NUM_CPU_DEVICES`` or ``XLA_FLAGS`` is kept), and the job runner splits the members over
them; the results are the same bit for bit (:mod:`hsjax.devices`).
"""

from __future__ import annotations

import argparse
import os
import sys

from .devices import CORES_VARIABLE, cli_cores
from .settings import SIZE_SCAN_MAX_SWEEPS, AnnealSettings, ShakeSettings

__all__ = ["build_parser", "main"]


class _Parser(argparse.ArgumentParser):
    """An argument parser whose every error is one line ``hsjax: error: ...`` with exit status 2.

    argparse's own error prints the usage block first and names the subcommand (``hsjax pour:
    error:``); the module contract is one line, the same for every input error.
    """

    def error(self, message):
        self.exit(2, "hsjax: error: " + " ".join(str(message).split()) + "\n")


def _number_text(text, kind):
    """``text`` as an ``int`` or ``float``: the lexical step only, the range is the validator's."""
    try:
        return kind(text)
    except ValueError:
        expected = "an integer" if kind is int else "a number"
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None


def _validated(flag, kind, check, **bounds):
    """An argparse type: parse ``kind``, then apply the scene-file reader's own ``check`` (so the
    command line and scene files accept the same values). argparse prefixes ``argument FLAG:``."""

    def parse(text):
        from .config import ConfigError

        value = _number_text(text, kind)
        try:
            return check(flag, value, **bounds)
        except ConfigError as exc:
            raise argparse.ArgumentTypeError(str(exc).removeprefix(f"{flag}: ")) from None

    return parse


def _count(flag, low=1):
    """A count with the scene files' rule for counts: an integer in [low, 2**31 - 1]."""
    from .config import check_integer

    return _validated(flag, int, check_integer, low=low)


def _seed(flag):
    """A seed with the scene files' rule (:func:`hsjax.config.check_seed`)."""
    from .config import check_seed

    return _validated(flag, int, check_seed)


def _setting(flag, strict=False):
    """A non-negative (``strict``: positive) finite number with the scene files' rule."""
    from .config import check_number

    return _validated(flag, float, check_number, low=0.0, strict=strict)


def _nonnegative_float(name):
    """A finite number >= 0: the lexical pre-check of a scene length (the scene refines it)."""
    def parse(text):
        value = _number_text(text, float)
        if not (value >= 0 and value != float("inf")):
            raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
        return value

    return parse


def _positive_float(name):
    def parse(text):
        value = _nonnegative_float(name)(text)
        if value == 0:
            raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
        return value

    return parse


DEFAULT_CHECKPOINT_EVERY = 10000
DEFAULT_TRACE_EVERY = 100
# The protocol flags' defaults are the settings classes' (hsjax.settings), their one home.
SHAKE_CYCLE_MAX_SWEEPS = ShakeSettings.max_sweeps  # the thesis's cap per shake cycle
SCAN_MAX_SWEEPS = SIZE_SCAN_MAX_SWEEPS  # a size scan's pour cap: the 1000-sphere bed needs a little over 40,000
NEIGHBOUR_LIST_HELP = ("how trials find the spheres they may hit: a Verlet list, none (all pairs; "
                       "sequential only) or auto (all pairs for small hot or batched scenes)")


def _add_scene_args(parser, *, n, diameter, box, temperature=True):
    parser.add_argument("--n", type=_count("--n"), default=n, help="number of spheres")
    parser.add_argument("--diameter", type=_nonnegative_float("--diameter"), default=diameter)
    parser.add_argument("--box", type=_nonnegative_float("--box"), nargs=3, default=list(box),
                        metavar=("LX", "LY", "H"))
    parser.add_argument("--max-move", type=_nonnegative_float("--max-move"), default=None,
                        help="trial half-side delta (default d/6)")
    if temperature:
        parser.add_argument("--temperature", type=_nonnegative_float("--temperature"), default=0.0)
    parser.add_argument("--replicas", type=_count("--replicas"), default=1)
    parser.add_argument("--seed", type=_seed("--seed"), default=0, help="an integer in [0, 2**63)")
    parser.add_argument("--strategy", choices=("sequential", "checkerboard"), default="sequential")
    parser.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    parser.add_argument("--neighbour-list", choices=("auto", "verlet", "all_pairs"), default="auto",
                        help=NEIGHBOUR_LIST_HELP)


def _add_pour_args(parser, max_sweeps=None):
    """The settling flags. Their defaults are None so that only a flag the user gave can be
    refused where it would not act (the library's defaults are :class:`hsjax.settings.PourSettings`')."""
    from .settings import PourSettings

    POUR_DEFAULTS = PourSettings.defaults()
    max_sweeps = POUR_DEFAULTS["max_sweeps"] if max_sweeps is None else max_sweeps
    parser.add_argument("--max-sweeps", type=_count("--max-sweeps"), default=None,
                        help=f"pour pass cap (default {max_sweeps})")
    parser.add_argument("--criterion", choices=("plateau", "thesis", "passes"), default=None,
                        help="plateau (default), thesis (running-mean ratio) or passes (exactly "
                        "--max-sweeps passes)")
    parser.add_argument("--window", type=_count("--window"), default=None,
                        help=f"plateau: sweeps per block mean (default {POUR_DEFAULTS['window']})")
    parser.add_argument("--tolerance", type=_setting("--tolerance"), default=None,
                        help="plateau: allowed mean drop per sphere per window [d] (default "
                        f"{POUR_DEFAULTS['tolerance']:g})")
    parser.add_argument("--eps", type=_setting("--eps"), default=None,
                        help=f"thesis criterion tolerance on the running-mean ratio (default {POUR_DEFAULTS['eps']:g})")


def _add_outputs(parser):
    parser.add_argument("--out", default=None, help="write final.npz, trace.csv, summary.json, GSD and "
                        "XYZ files here")
    parser.add_argument("--checkpoint-every", type=_count("--checkpoint-every", low=0),
                        default=None,
                        help=f"checkpoint every this many sweeps (needs --out; default {DEFAULT_CHECKPOINT_EVERY}; "
                        "0: never); continue with hsjax run --resume OUT")
    _add_overwrite(parser)
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument("--no-progress", action="store_true")
    _add_cores(parser)


def _add_cores(parser):
    parser.add_argument("--cores", type=_count("--cores"), default=None,
                        help="CPU devices for JAX, the members split over them (default: one per usable "
                        f"core, or ${CORES_VARIABLE}; results are the same for any count)")


def _add_overwrite(parser):
    parser.add_argument("--overwrite", action="store_true",
                        help="the --out folder may hold another run: remove that run's files first "
                        "(without it such a folder is refused)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="hsjax", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    pour = sub.add_parser("pour", help="pour the thesis's default scene (N = 1000, d = 0.3, "
                          "3 x 3 floor, height 5, delta = d/6, athermal) until it settles")
    _add_scene_args(pour, n=1000, diameter=0.3, box=(3.0, 3.0, 5.0))
    _add_pour_args(pour)
    _add_outputs(pour)

    shake = sub.add_parser("shake", help="pour the thesis's scene, then shake it: every cycle lifts all "
                           "spheres by the amplitude and resettles them (thesis: 10 cycles, d/6)")
    _add_scene_args(shake, n=1000, diameter=0.3, box=(3.0, 3.0, 5.0))
    shake.add_argument("--cycles", type=_count("--cycles"), default=ShakeSettings.cycles)
    shake.add_argument("--amplitude", type=_setting("--amplitude", strict=True), default=1.0 / 6.0,
                       help="lift per cycle in diameters (default 1/6; the thesis used 1/6 to 1/3)")
    shake.add_argument("--passes", type=_count("--passes"), default=None,
                       help="a fixed number of passes per cycle (default: settle each member by the "
                       "pour criterion, at most --cycle-max-sweeps)")
    shake.add_argument("--cycle-max-sweeps", type=_count("--cycle-max-sweeps"), default=None,
                       help=f"pass cap per cycle (default {SHAKE_CYCLE_MAX_SWEEPS}, the thesis's)")
    shake.add_argument("--until-stalled", action="store_true",
                       help="stop a member once its bulk packing fraction stops rising")
    shake.add_argument("--patience", type=_count("--patience"), default=None,
                       help="with --until-stalled: cycles without a rise before a member stops (default 1)")
    shake.add_argument("--from", dest="start_file", default=None,
                       help="start from this packing (final.npz / .xyz / text) instead of pouring")
    _add_pour_args(shake)
    _add_outputs(shake)

    anneal = sub.add_parser("anneal", help="anneal along temperature schedules (default the thesis's: "
                            "N = 64, d = 0.75, T* = 15.81 ... 0.00211 over 680,000 sweeps)")
    _add_scene_args(anneal, n=64, diameter=0.75, box=(3.0, 3.0, 5.0), temperature=False)
    anneal.add_argument("--schedules", nargs="+", default=None, metavar="SCHEDULE",
                        help="K schedules of equal length, each KIND[:key=value,...] (thesis, stages, "
                        "exponential, cosine, linear, piecewise, constant) or JSON; with --replicas R: "
                        "K x R members")
    anneal.add_argument("--scale", type=_positive_float("--scale"), default=None,
                        help="scale the stage lengths of every thesis schedule that names no scale of its "
                        "own (the default schedule is thesis; 0.01: 6,800 sweeps)")
    anneal.add_argument("--quench", type=_count("--quench", low=0), default=0,
                        help="athermal sweeps appended to every schedule")
    anneal.add_argument("--chunk", type=_count("--chunk"), default=AnnealSettings.chunk)
    _add_outputs(anneal)

    scan = sub.add_parser("scan", help="system sizes in one call (default the thesis's "
                          "N = 64/125/216/343/1000 with d = 0.75/0.55/0.45/0.40/0.3, 3 x 3 x 5 box)")
    scan.add_argument("--systems", default="64:0.75,125:0.55,216:0.45,343:0.40,1000:0.3",
                      help="comma-separated N:d pairs")
    scan.add_argument("--box", type=_nonnegative_float("--box"), nargs=3, default=[3.0, 3.0, 5.0],
                      metavar=("LX", "LY", "H"))
    scan.add_argument("--replicas", type=_count("--replicas"), default=3, help="members per system")
    scan.add_argument("--seed", type=_seed("--seed"), default=0, help="an integer in [0, 2**63)")
    scan.add_argument("--temperature", type=_nonnegative_float("--temperature"), default=0.0)
    scan.add_argument("--max-move-fraction", type=_positive_float("--max-move-fraction"), default=1.0 / 6.0,
                      help="each member's delta / d")
    scan.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    scan.add_argument("--layout", choices=("auto", "padded", "grouped"), default="auto",
                      help="padded: one ensemble, every member padded to the largest N; grouped: one "
                      "ensemble per system, the systems in turn, each split over the cores when --replicas fills "
                      "them (else, or with --workers, side by side in threads); auto (default): grouped on a "
                      "CPU, padded on an accelerator")
    scan.add_argument("--workers", type=_count("--workers"), default=None,
                      help="grouped layout: jobs run at once in threads, each on one core (default: no "
                      "threads, each system split over the --cores devices, when --replicas fills them)")
    _add_pour_args(scan, max_sweeps=SCAN_MAX_SWEEPS)
    _add_outputs(scan)

    run = sub.add_parser("run", help="run a scene file (TOML), or continue one with --resume")
    run.add_argument("scene", nargs="?", default=None, help="scene file (TOML); optional with --resume "
                     "(then it must match the checkpoint)")
    run.add_argument("--out", default=None, help="output folder (required unless --resume)")
    run.add_argument("--resume", default=None, metavar="DIR",
                     help="continue the run in DIR from its latest checkpoint (bit-identical)")
    run.add_argument("--replicas", type=_count("--replicas"), default=None)
    run.add_argument("--neighbour-list", choices=("auto", "verlet", "all_pairs"), default=None,
                     help="with --resume: continue with this kernel (" + NEIGHBOUR_LIST_HELP + "); it never "
                     "changes the trajectory, so the resumed run stays bit-identical")
    run.add_argument("--neighbour-skin", type=_positive_float("--neighbour-skin"), default=None,
                     help="with --resume: continue with this Verlet skin [length] (trajectory-neutral too)")
    run.add_argument("--checkpoint-every", type=_count("--checkpoint-every", low=0), default=None,
                     help=f"checkpoint every this many sweeps (default {DEFAULT_CHECKPOINT_EVERY}, or the "
                     "resumed run's; 0: never)")
    run.add_argument("--trace-every", type=_count("--trace-every"), default=None,
                     help=f"sweeps per trace.csv row (default {DEFAULT_TRACE_EVERY}; 1: every pass, like "
                     "the thesis's mc3d.erg); not with --resume, which keeps the run's own")
    _add_overwrite(run)
    run.add_argument("--json", action="store_true", help="print the summary as JSON")
    run.add_argument("--no-progress", action="store_true")
    _add_cores(run)

    plan = sub.add_parser("plan", help="run a short timed pilot of a scene file and print the cheapest "
                          "settings (replicas, sweeps, tolerance) that meet --target-error or fit --budget")
    plan.add_argument("scene", help="scene file (TOML) whose last sample protocol (or final pour) is planned")
    plan.add_argument("--target-error", type=_positive_float("--target-error"), default=None,
                      help="the standard error wanted, in the units of the quantity")
    plan.add_argument("--budget", type=_positive_float("--budget"), default=None,
                      help="wall seconds available (after compilation)")
    plan.add_argument("--pilot-sweeps", type=_count("--pilot-sweeps", low=10), default=400,
                      help="sweeps of the pilot's sample protocol (default 400; at least 20 samples)")
    plan.add_argument("--pilot-replicas", type=_count("--pilot-replicas", low=2), default=4,
                      help="members of the pilot (default 4)")
    plan.add_argument("--quantity", default=None, help="the estimate to plan for (default the protocol's "
                      "main one: Z, the floor contact density, or the bulk packing fraction)")
    plan.add_argument("--json", action="store_true", help="print the plan as JSON")
    plan.add_argument("--no-progress", action="store_true")
    _add_cores(plan)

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
            lines += _pour_members(proto)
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
        devices = (summary.get("machine") or {}).get("devices")
        lines.append(f"trial moves / s     {rate:.3g}" + (f" (on {devices} devices)" if devices and devices > 1 else ""))
    lines += _estimate_lines(summary)
    for warning in summary.get("warnings") or []:
        lines.append(f"warning             {warning}")
    print("\n".join(lines))


def _pour_members(proto) -> list:
    """Per member: what stopped the pour and its last window's drift against the tolerance."""
    if "stopped_by" not in proto or len(proto["passes"]) > 16:
        return []
    lines = []
    tolerance = proto.get("tolerance")
    for b, (passes, stop) in enumerate(zip(proto["passes"], proto["stopped_by"])):
        drift = proto["last_window_drift"][b]
        text = "-" if drift is None else f"{drift:.2g}"
        if tolerance is not None and drift is not None:
            text += f" {'<=' if drift <= tolerance else '>'} tolerance {tolerance:g}"
        verdict = "converged" if stop == "criterion" else f"STOPPED BY THE {stop.upper()}"
        under = proto["expected_under_read"][b]
        tail = "" if under is None else f"; phi reads low by ~{under:.2g}"
        lines.append(f"  member {b:<3d}        {verdict} after {passes} passes (last window drift {text}{tail})")
    return lines


_ESTIMATE_LABELS = {"bulk_packing_fraction": "bulk phi", "plane_growth_packing_fraction": "plane growth phi",
                    "coordination_1.05d": "contacts (1.05 d)", "mean_height": "mean height",
                    "sampled_mean_height": "mean height", "sampled_potential_energy": "potential energy",
                    "sampled_contact_density": "contact density", "sampled_compressibility_factor": "Z = bP/rho"}


def _ranges(members) -> str:
    """``[0, 1, 2, 5]`` as ``0-2, 5``."""
    out, start = [], None
    for i, m in enumerate(members):
        if start is None:
            start = m
        if i + 1 == len(members) or members[i + 1] != m + 1:
            out.append(f"{start}" if start == m else f"{start}-{m}")
            start = None
    return ", ".join(out)


def _estimate_lines(summary) -> list:
    """Each estimate with its error and method, the cost and what halving the errors costs."""
    block = summary.get("estimates")
    if not block:
        return []
    lines = ["estimates           value +- standard error (method, n)"]
    undefined, projection = [], None
    groups = block.get("by_group")
    entries = [(None, name, est) for name, est in block["quantities"].items()] if groups is None else [
        (group, name, est) for group in groups for name, est in group["quantities"].items()]
    shown = None
    for group, name, est in entries:
        if group is not None and group["label"] != shown:  # a study: its estimates per system or schedule
            shown = group["label"]
            lines.append(f"  {shown[:60]} (members {_ranges(group['members'])})")
        label = _ESTIMATE_LABELS.get(name, name)
        if est.get("value") is None:
            lines.append(f"  {label:<18s}-  ({est.get('stderr_note') or est.get('note')})")
            continue
        if est.get("stderr") is None:
            lines.append(f"  {label:<18s}{est['value']:.5g}  (no error bar)")
            undefined.append(est.get("stderr_note") or "")
            continue
        extra = f"n = {est['n']}"
        if est["method"] == "autocorrelation":
            extra = (f"{est['n']} samples, tau_int {est['tau_int']:.3g}, "
                     f"{est['effective_samples']:.0f} effective")
        elif est.get("ci95") is not None:
            extra += f"; 95 % CI +- {est['ci95']:.2g}"
        ref = est.get("reference")
        if ref is not None:
            extra += f"; sum rule {ref:.5g}"
        lines.append(f"  {label:<18s}{est['value']:.5g} +- {est['stderr']:.2g}  ({est['method']}, {extra})")
        if est.get("note"):
            lines.append(f"  {'':<18s}note: {est['note']}")
        projection = projection or est.get("to_halve_the_error")
    for note in dict.fromkeys(undefined):
        lines.append(f"error bars          {note}")
    cost = summary.get("cost") or {}
    per = cost.get("seconds_per_member_sweep")
    if per is not None:
        lines.append(f"cost                {per * 1e6:.3g} us per member-sweep after compilation (first chunks, "
                     f"which compile: {cost['first_chunks_s']:.2f} s)")
    if projection is not None:
        others = ", ".join(f"{k} ~{v:.1f} s" for k, v in projection["options"].items())
        lines.append(f"to halve the errors {projection['option']}: ~{projection['predicted_wall_s']:.1f} s "
                     f"({others}; {projection['why']})")
    return lines


# The settling flags and the protocol keys they set (the shared check names keys by these flags).
SETTLING_FLAGS = {"criterion": "--criterion", "window": "--window", "tolerance": "--tolerance", "eps": "--eps"}


def _settling_options(args) -> dict:
    """The pour-criterion options the user gave: only those, so that a default never trips the
    check that refuses a setting the criterion would ignore."""
    return {key: getattr(args, key) for key in SETTLING_FLAGS if getattr(args, key) is not None}


def _protocol(kind, options, **flags):
    """The :class:`~hsjax.config.ProtocolSpec` of ``options`` (the keys the flags gave), built
    through its settings class (:mod:`hsjax.settings`: the scene file's rules), with the keys
    spelled as this command's flags in messages."""
    from .config import ProtocolSpec
    from .settings import settings_for

    names = dict(SETTLING_FLAGS, **flags)
    settings = settings_for(kind).from_mapping(options, name=lambda key: names.get(key, key))
    return ProtocolSpec(kind, settings.to_options())


def _checkpoint_every(args) -> int:
    """The checkpoint interval: checkpoints live in the --out folder, so an explicit
    --checkpoint-every without --out is refused instead of dropped."""
    if args.out is None:
        if args.checkpoint_every is not None:
            raise ValueError(f"--checkpoint-every: checkpoints are written into the --out folder, and none is "
                             f"given; add --out DIR (or drop --checkpoint-every {args.checkpoint_every})")
        return 0
    return DEFAULT_CHECKPOINT_EVERY if args.checkpoint_every is None else args.checkpoint_every


def _scene(args, **extra):
    from .scene import Scene

    return Scene.create(args.n, args.box, args.diameter, max_move=args.max_move, strategy=args.strategy,
                        dtype=args.dtype, neighbour_list=args.neighbour_list, **extra)


def _run_pour(args) -> dict:
    from .config import InitSpec, RunSpec
    from .jobs import execute
    from .settings import PourSettings

    checkpoint_every = _checkpoint_every(args)
    pour = _protocol("pour", dict(_settling_options(args), max_sweeps=PourSettings.max_sweeps
                                  if args.max_sweeps is None else args.max_sweeps), max_sweeps="--max-sweeps")
    scene = _scene(args, temperature=args.temperature)
    spec = RunSpec(scene=scene, init=InitSpec("random", {}), protocols=[pour],
                   seed=args.seed, replicas=args.replicas)
    return execute(spec, args.out, progress=not args.no_progress, checkpoint_every=checkpoint_every,
                   overwrite=args.overwrite)


def _shake_protocols(args) -> list:
    """The shake command's protocol list: a pour (unless --from), then the shake.

    The settling flags act on the first pour and, unless --passes fixes the passes per cycle, on
    every cycle too; --max-sweeps caps the first pour, --cycle-max-sweeps each cycle. A flag that
    acts on neither is refused (for example --eps with --from and --passes).
    """
    from .settings import PourSettings

    settling = _settling_options(args)
    protocols = []
    if args.start_file is not None and not os.path.isfile(args.start_file):
        # checked here, as the scene file's init.path is, before the output folder is touched
        raise ValueError(f"--from: no such file {args.start_file!r}")
    if args.start_file is None:
        pour = dict(settling, max_sweeps=PourSettings.max_sweeps if args.max_sweeps is None else args.max_sweeps)
        protocols.append(_protocol("pour", pour, max_sweeps="--max-sweeps"))
    elif args.max_sweeps is not None:
        raise ValueError("--max-sweeps: caps the pour before the first cycle, and --from starts from a packing "
                         "without one; the cap per shake cycle is --cycle-max-sweeps")
    shake = {"cycles": args.cycles, "amplitude": args.amplitude * args.diameter}
    if args.passes is not None:
        shake["passes"] = args.passes
        if args.start_file is None:
            settling = {}  # they act on the first pour above
    elif args.cycle_max_sweeps is None:
        shake["max_sweeps"] = SHAKE_CYCLE_MAX_SWEEPS
    if args.cycle_max_sweeps is not None:
        shake["max_sweeps"] = args.cycle_max_sweeps
    shake.update(settling)
    if args.until_stalled:
        shake["stop_when_stalled"] = True
    if args.patience is not None:
        shake["patience"] = args.patience
    protocols.append(_protocol("shake", shake, max_sweeps="--cycle-max-sweeps", passes="--passes",
                               stop_when_stalled="--until-stalled", patience="--patience", cycles="--cycles",
                               amplitude="--amplitude"))
    return protocols


def _run_shake(args) -> dict:
    from .config import InitSpec, RunSpec
    from .jobs import execute

    checkpoint_every = _checkpoint_every(args)
    scene = _scene(args, temperature=args.temperature)  # first: the lift is --amplitude x --diameter
    protocols = _shake_protocols(args)
    init = InitSpec("random", {}) if args.start_file is None else InitSpec("file", {"path": args.start_file})
    spec = RunSpec(scene=scene, init=init, protocols=protocols, seed=args.seed, replicas=args.replicas)
    return execute(spec, args.out, progress=not args.no_progress, checkpoint_every=checkpoint_every,
                   overwrite=args.overwrite)


def _anneal_schedules(args) -> list:
    """The anneal command's schedules, with --scale put into every thesis schedule that names no
    scale of its own, and refused where no schedule would take it; unequal lengths are refused
    (one anneal runs every member for one number of sweeps; padding would invent temperatures)."""
    from . import schedules as schedules_lib

    texts = args.schedules or ["thesis"]
    specs = []
    for k, text in enumerate(texts):
        try:
            specs.append(schedules_lib.parse_spec(text))
        except schedules_lib.ScheduleError as exc:
            raise ValueError(f"--schedules[{k}]: {exc}") from None
    if args.scale is not None:
        thesis = [k for k, spec in enumerate(specs) if spec.get("kind") == "thesis"]
        if not thesis:
            raise ValueError("--scale: scales thesis schedules, and --schedules gives none (kinds "
                             + ", ".join(repr(spec.get("kind")) for spec in specs)
                             + "); set each schedule's own length (sweeps=..., or scale=... for stages)")
        named = [k for k in thesis if "scale" in specs[k]]
        if named:
            raise ValueError(f"--scale: the thesis schedule {texts[named[0]]!r} names its own scale; give the "
                             "scale in one place (drop --scale or its scale=...)")
        for k in thesis:
            specs[k] = dict(specs[k], scale=args.scale)
    schedules = []
    for k, spec in enumerate(specs):
        try:
            schedules.append(schedules_lib.from_dict(spec))
        except schedules_lib.ScheduleError as exc:
            raise ValueError(f"--schedules[{k}]: {exc}" if args.schedules else f"--scale: {exc}") from None
    try:
        schedules_lib.check_equal_lengths(
            schedules, name="--schedules",
            hint="give each the same number of sweeps (sweeps=..., or scale=... for thesis and stages; "
                 "--scale sets every thesis schedule's); --quench appends the same athermal sweeps to "
                 "every schedule and cannot equalise them")
    except schedules_lib.ScheduleError as exc:
        raise ValueError(str(exc)) from None
    return schedules


def _run_anneal(args) -> dict:
    from .studies import schedule_sweep

    checkpoint_every = _checkpoint_every(args)
    schedules = _anneal_schedules(args)
    scene = _scene(args, thermal=True)
    result = schedule_sweep(scene, schedules, replicas=args.replicas, seed=args.seed, quench=args.quench,
                            chunk=args.chunk, out_dir=args.out, progress=not args.no_progress,
                            checkpoint_every=checkpoint_every, overwrite=args.overwrite)
    return result.summary


def _run_scan(args) -> dict:
    from .studies import resolve_layout, size_scan

    checkpoint_every = _checkpoint_every(args)
    systems = []
    for item in args.systems.split(","):
        n, sep, d = item.partition(":")
        try:
            systems.append((int(n), float(d)))
        except ValueError:
            raise ValueError(f"--systems: expected comma-separated N:d pairs, got {item!r}") from None
        if not sep:
            raise ValueError(f"--systems: expected comma-separated N:d pairs, got {item!r}")
    pour = _protocol("pour", dict(_settling_options(args), max_sweeps=SCAN_MAX_SWEEPS
                                  if args.max_sweeps is None else args.max_sweeps), max_sweeps="--max-sweeps")
    if args.workers is not None and resolve_layout(args.layout) == "padded":
        raise ValueError(f"--workers: sets the threads of the grouped layout; this scan runs padded "
                         f"(--layout {args.layout}), one ensemble in one call, so drop --workers or use "
                         "--layout grouped")
    result = size_scan(systems, args.box, replicas=args.replicas, seed=args.seed, protocols=[pour],
                       temperature=args.temperature, max_move_fraction=args.max_move_fraction,
                       dtype=args.dtype, out_dir=args.out, progress=not args.no_progress,
                       checkpoint_every=checkpoint_every, layout=args.layout, workers=args.workers,
                       overwrite=args.overwrite)
    return result.summary


def _run_file(args) -> dict:
    from .config import ScanSpec, load_scene_file
    from .jobs import execute, resume
    from .outputs import is_grouped_scan

    every = args.checkpoint_every
    if args.resume is not None:
        if args.trace_every is not None:
            # the trace rows already written fix the interval: the resumed part must continue them
            # (and stay bit-identical to an uninterrupted run), so the checkpoint's own is kept
            raise ValueError(f"--trace-every: a resumed run keeps the trace interval it was started with "
                             f"(stored in its checkpoint); drop --trace-every {args.trace_every}")
        spec = load_scene_file(args.scene) if args.scene else None
        if isinstance(spec, ScanSpec):
            raise ValueError("--resume: a size scan resumes from the recipe stored in its folder; drop the scene "
                             f"file {args.scene!r}")
        sampler = {k: v for k, v in (("neighbour_list", args.neighbour_list), ("neighbour_skin", args.neighbour_skin))
                   if v is not None}
        if is_grouped_scan(args.resume):  # its jobs resume through the study that built them
            if spec is not None or args.replicas is not None or args.out is not None or sampler:
                raise ValueError(f"--resume {args.resume!r}: a grouped size scan resumes from its own run.json; "
                                 "give no scene file, --replicas, --out, --neighbour-list or --neighbour-skin")
            from .studies import resume_size_scan

            return resume_size_scan(args.resume, progress=not args.no_progress, checkpoint_every=every).summary
        return resume(args.resume, spec, replicas=args.replicas, out_dir=args.out,
                      progress=not args.no_progress, checkpoint_every=every, overwrite=args.overwrite,
                      sampler=sampler or None)
    for flag, value in (("--neighbour-list", args.neighbour_list), ("--neighbour-skin", args.neighbour_skin)):
        if value is not None:
            key = flag[2:].replace("-", "_")
            raise ValueError(f"{flag}: picks what a resumed run (--resume DIR) continues with; a new run takes "
                             f"{key} from its scene file (set {key} = ... there)")
    if args.scene is None:
        raise ValueError("run: give a scene file (or --resume DIR to continue a run)")
    if args.out is None:
        raise ValueError("run: --out DIR is required (the output folder)")
    spec = load_scene_file(args.scene)
    trace_every = DEFAULT_TRACE_EVERY if args.trace_every is None else args.trace_every
    checkpoint_every = DEFAULT_CHECKPOINT_EVERY if every is None else every
    if isinstance(spec, ScanSpec):  # a study in one file: the size scan it describes
        from .studies import size_scan

        options = spec.size_scan_arguments()
        if args.replicas is not None:
            options["replicas"] = args.replicas
        return size_scan(**options, out_dir=args.out, progress=not args.no_progress, trace_every=trace_every,
                         checkpoint_every=checkpoint_every, overwrite=args.overwrite).summary
    return execute(spec, args.out, replicas=args.replicas, progress=not args.no_progress,
                   trace_every=trace_every, checkpoint_every=checkpoint_every, overwrite=args.overwrite)


def _run_plan(args) -> dict:
    from .config import load_scene_file
    from .planning import PlanError, plan

    if args.target_error is None and args.budget is None:
        raise PlanError("plan: give --target-error E, --budget SECONDS, or both")
    spec = load_scene_file(args.scene)
    return plan(spec, args.target_error, args.budget, pilot_sweeps=args.pilot_sweeps,
                pilot_replicas=args.pilot_replicas, quantity=args.quantity, progress=not args.no_progress)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if hasattr(args, "cores"):  # the commands that run sweeps; before anything starts JAX's backend
        try:
            cli_cores(args.cores)
        except ValueError as exc:
            print(f"hsjax: error: {exc}", file=sys.stderr)
            return 2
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
        elif args.command == "plan":
            result = _run_plan(args)
            if args.json:
                from .io import dumps

                print(dumps(result, indent=2))
            else:
                from .planning import format_plan

                print(format_plan(result))
            return 0
        else:
            return int(args.func(args) or 0)
    except (SceneError, ConfigError, InsertionError, OutputError, ValueError) as exc:
        print(f"hsjax: error: {exc}", file=sys.stderr)
        return 2
    except MemoryError:
        # an allocation no guard estimated ahead of time: one line, not a traceback
        print("hsjax: error: out of memory: the scene or ensemble needs more memory than this machine has; "
              "use fewer spheres or replicas, or a larger diameter (fewer cells)", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        out = getattr(args, "resume", None) or getattr(args, "out", None)
        hint = ""
        from .outputs import checkpointed_folders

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
