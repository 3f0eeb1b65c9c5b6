"""Scene files (TOML): one physical scene, its initial configuration and a protocol list.

Contract (keys are case-sensitive; unknown keys are an error)::

    n = 1000
    box = [3.0, 3.0, 5.0]           # Lx, Ly, H (H bounds the initial insertion)
    diameter = 0.3                  # or: diameters = [...] (one per sphere)
    periodic = [true, true, false]  # default
    ceiling = false                 # or a height
    gravity = true
    temperature = 0.0               # T* = kT / (m_ref g d_ref); 0 = athermal
    max_move = 0.05                 # delta; default d_ref / 6
    seed = 0
    dtype = "float32"               # or "float64"
    strategy = "sequential"         # or "checkerboard"
    # optional: gravity_strength, masses, reference_diameter, neighbour_skin, thermal,
    # neighbour_list ("auto", "verlet" or "all_pairs")

    [init]
    method = "random"               # "random" | "lattice" | "layered" | "file"
    # random: max_attempts; lattice: spacing; layered: layers = [nv, nh, nw]; file: path

    [[protocol]]
    kind = "pour"                   # criterion, window, tolerance, eps, max_sweeps, fortran_mean
    [[protocol]]
    kind = "shake"                  # amplitude (default d_ref / 6), cycles (10), passes (a fixed
                                    # count per cycle) or the pour keys (settle per member),
                                    # stop_when_stalled, min_rise, patience; needs no ceiling
    [[protocol]]
    kind = "anneal"                 # schedule = "thesis:scale=0.01" or a table
                                    # {kind = "exponential", start = 15.81, end = 0.002, sweeps = 1e4};
                                    # or schedules = [...] (K schedules, members in K equal groups);
                                    # needs thermal = true (see hsjax.schedules); chunk
    [[protocol]]
    kind = "sample"                 # sweeps, equilibrate, every (sweeps between records),
                                    # chunk (default: sized for throughput)

A size scan is a scene file with a ``[scan]`` table instead of ``n`` and ``diameter``::

    box = [3.0, 3.0, 5.0]
    replicas = 3                    # members per system
    [scan]
    systems = [[64, 0.75], [125, 0.55]]   # [n, diameter] of each system
    layout = "auto"                 # "padded" | "grouped" | "auto"; workers = threads (grouped)
    max_move_fraction = 0.1667      # each system's delta / d
    [[protocol]]
    kind = "pour"

It takes only ``box``, ``temperature``, ``thermal``, ``dtype``, ``strategy``, ``seed``,
``replicas``, ``scan`` and ``protocol``: any other key would be ignored, and is an error.

Protocols run in order on the same ensemble. A key the protocol would ignore is an error too:
``window`` / ``tolerance`` outside the plateau criterion, ``eps`` / ``fortran_mean`` outside the
thesis one, the settling keys of a shake with ``passes``, ``patience`` / ``min_rise`` without
``stop_when_stalled`` (:func:`check_settling_keys`, shared with the command line).

Each ``[[protocol]]`` table is mapped onto its settings class (:mod:`hsjax.settings`:
``PourSettings``, ``ShakeSettings``, ``AnnealSettings``, ``SampleSettings``), the one home of its
defaults and rules, shared with the command line. ``dtype``, ``strategy``, ``neighbour_list`` and
``neighbour_skin`` are the sampler's options (``SamplerOptions``), not physics: a run's recipe
stores them apart (``sampler`` in ``run.json``), and a resumed run may change the neighbour list
and skin, which never change a trajectory, but not the strategy or dtype, which do.

Every problem is reported as :class:`ConfigError` (a ``ValueError``) naming the key and the valid
range, before anything is compiled.
"""

from __future__ import annotations

import dataclasses
import os
from typing import List, Optional

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib  # type: ignore

from .scene import Scene, SceneError
from .settings import (
    CRITERION_KEYS,
    MAX_COUNT,
    ConfigError,
    PourSettings,
    check_integer,
    check_number,
    check_settling_keys,
    settings_for,
)

__all__ = [
    "CRITERION_KEYS",
    "INIT_METHODS",
    "MAX_COUNT",
    "MAX_SEED",
    "PROTOCOL_KINDS",
    "ConfigError",
    "InitSpec",
    "ProtocolSpec",
    "RunSpec",
    "ScanSpec",
    "check_integer",
    "check_number",
    "check_protocols",
    "check_seed",
    "check_settling_keys",
    "load_scene_file",
    "parse_config",
    "scene_from_dict",
    "scene_recipe",
    "spec_to_dict",
]

SCENE_KEYS = {
    "n", "box", "diameter", "diameters", "periodic", "ceiling", "gravity", "gravity_strength",
    "temperature", "thermal", "max_move", "masses", "reference_diameter", "dtype", "strategy",
    "neighbour_skin", "neighbour_list",
}
TOP_KEYS = SCENE_KEYS | {"seed", "init", "protocol", "replicas", "scan"}
# A size scan ([scan] table): every system's n and diameter come from its systems list, its
# starts from random insertion per system, its delta from max_move_fraction * d.
SCAN_KEYS = {"systems", "layout", "workers", "max_move_fraction"}
SCAN_TOP_KEYS = {"box", "temperature", "thermal", "dtype", "strategy", "seed", "replicas", "protocol", "scan"}
SCAN_LAYOUTS = ("auto", "padded", "grouped")
INIT_METHODS = {
    "random": {"max_attempts"},
    "lattice": {"spacing"},
    "layered": {"layers", "max_attempts"},
    "file": {"path"},
}
# The pour defaults of the library, the TOML contract and every command, from their one home
# (hsjax.settings.PourSettings; kept here for the code that reads them as a dict).
POUR_DEFAULTS = {k: v for k, v in PourSettings.defaults().items()
                 if k in ("criterion", "window", "tolerance", "eps", "max_sweeps")}

PROTOCOL_KINDS = {kind: settings_for(kind).keys() for kind in ("pour", "shake", "anneal", "sample")}
POUR_KEYS = PROTOCOL_KINDS["pour"]


# The largest integer a TOML file can hold; jax.random.key takes any seed in [0, 2**64).
MAX_SEED = 2**63 - 1


@dataclasses.dataclass(frozen=True)
class InitSpec:
    """How the initial configuration is made."""

    method: str = "random"
    options: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class ProtocolSpec:
    """One entry of the protocol list."""

    kind: str
    options: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """A parsed scene file."""

    scene: Scene
    init: InitSpec
    protocols: List[ProtocolSpec]
    seed: int
    replicas: int = 1
    source: Optional[str] = None


@dataclasses.dataclass(frozen=True)
class ScanSpec:
    """A parsed scene file with a ``[scan]`` table: a size scan, run by
    :func:`hsjax.studies.size_scan` (``hsjax run`` does).

    Args:
        systems: ``[(n, diameter), ...]``: the systems, each n spheres of one diameter.
        box: ``(Lx, Ly, H)`` shared by every system [length].
        protocols: the protocol list every system runs.
        seed: the scan's seed.
        replicas: members per system.
        temperature, thermal, dtype, strategy: the systems' common scene settings.
        layout: ``"padded"`` (one ensemble padded to the largest n), ``"grouped"`` (one ensemble
            per system, side by side in threads) or ``"auto"`` (grouped on a CPU, padded on an
            accelerator).
        workers: threads of the grouped layout, each job on one device (None: with several devices
            and at least as many replicas, the systems in turn, each split over the devices;
            otherwise one thread per CPU core).
        max_move_fraction: each system's delta / d, in (0, 0.5].
    """

    systems: list
    box: tuple
    protocols: List[ProtocolSpec]
    seed: int
    replicas: int = 1
    temperature: float = 0.0
    thermal: Optional[bool] = None
    dtype: str = "float32"
    strategy: str = "sequential"
    layout: str = "auto"
    workers: Optional[int] = None
    max_move_fraction: float = 1.0 / 6.0
    source: Optional[str] = None

    def size_scan_arguments(self) -> dict:
        """The keyword arguments of :func:`hsjax.studies.size_scan` this file asks for."""
        return dict(systems=list(self.systems), box=tuple(self.box), replicas=self.replicas, seed=self.seed,
                    protocols=[dict(kind=p.kind, **p.options) for p in self.protocols],
                    temperature=self.temperature, thermal=self.thermal, dtype=self.dtype, strategy=self.strategy,
                    layout=self.layout, workers=self.workers, max_move_fraction=self.max_move_fraction)


def check_seed(key, value) -> int:
    """The seed rule of scene files and of every command's ``--seed``: an integer in [0, 2**63)."""
    return check_integer(key, value, low=0, high=MAX_SEED)


def check_protocol(index: int, entry) -> ProtocolSpec:
    """One ``[[protocol]]`` table, mapped onto its settings class (:mod:`hsjax.settings`, where
    every key's default and rule live)."""
    where = f"protocol[{index}]"
    if not isinstance(entry, dict):
        raise ConfigError(f"{where}: expected a table with a 'kind', got {entry!r}")
    if "kind" not in entry:
        raise ConfigError(f"{where}.kind: missing; one of {sorted(PROTOCOL_KINDS)}")
    kind = entry["kind"]
    if kind not in PROTOCOL_KINDS:
        raise ConfigError(f"{where}.kind: must be one of {sorted(PROTOCOL_KINDS)}, got {kind!r}")
    options = {k: v for k, v in entry.items() if k != "kind"}
    settings = settings_for(kind).from_mapping(options, where=where)
    return ProtocolSpec(kind=kind, options=settings.to_options())


def parse_config(data: dict, source: Optional[str] = None):
    """Validate a parsed TOML document and build the :class:`RunSpec` (a :class:`ScanSpec` when
    it has a ``[scan]`` table)."""
    if not isinstance(data, dict):
        raise ConfigError("scene file: expected a TOML table at the top level")
    if "scan" in data:
        return _parse_scan(data, source)
    unknown = set(data) - TOP_KEYS
    if unknown:
        raise ConfigError(f"unknown key(s) {sorted(unknown)}; allowed: {sorted(TOP_KEYS)}")
    for key in ("n", "box"):
        if key not in data:
            raise ConfigError(f"{key}: missing (required)")
    # sphere indices are int32 (neighbour lists), and the cap keeps a huge n from allocating its
    # per-sphere arrays before the scene's own "does it fit the box" check refuses it
    check_integer("n", data["n"], low=1)
    scene_args = {k: v for k, v in data.items() if k in SCENE_KEYS and k not in ("n", "box")}
    if "periodic" in scene_args and not isinstance(scene_args["periodic"], list):
        raise ConfigError(f"periodic: expected a list of three booleans, got {scene_args['periodic']!r}")
    for key in ("dtype", "strategy", "neighbour_list"):
        if key in scene_args and not isinstance(scene_args[key], str):
            raise ConfigError(f"{key}: expected a string, got {scene_args[key]!r}")
    try:
        scene = Scene.create(data["n"], data["box"], **scene_args)
    except SceneError as exc:
        raise ConfigError(str(exc)) from None
    except TypeError as exc:
        raise ConfigError(f"scene: {exc}") from None
    seed = check_seed("seed", data.get("seed", 0))
    replicas = check_integer("replicas", data.get("replicas", 1), low=1)

    init = data.get("init", {"method": "random"})
    if not isinstance(init, dict):
        raise ConfigError(f"init: expected a table, got {init!r}")
    method = init.get("method", "random")
    if method not in INIT_METHODS:
        raise ConfigError(f"init.method: must be one of {sorted(INIT_METHODS)}, got {method!r}")
    init_options = {k: v for k, v in init.items() if k != "method"}
    unknown = set(init_options) - INIT_METHODS[method]
    if unknown:
        raise ConfigError(f"init: unknown key(s) {sorted(unknown)} for method '{method}'; allowed "
                          f"{sorted(INIT_METHODS[method])}")
    if method == "file":
        if "path" not in init_options or not isinstance(init_options["path"], str):
            raise ConfigError("init.path: required for method 'file' (a file name)")
        path = init_options["path"]
        if source is not None and not os.path.isabs(path):
            path = os.path.join(os.path.dirname(os.path.abspath(source)), path)
        if not os.path.exists(path):
            raise ConfigError(f"init.path: no such file {path!r}")
        init_options["path"] = path
    if method == "layered":
        layers = init_options.get("layers")
        if (not isinstance(layers, list) or len(layers) != 3
                or any(isinstance(v, bool) or not isinstance(v, int) or v < 1 for v in layers)):
            raise ConfigError(f"init.layers: expected three integers >= 1 [nv, nh, nw], got {layers!r}")
    if "max_attempts" in init_options:
        init_options["max_attempts"] = check_integer("init.max_attempts", init_options["max_attempts"], low=1)
    if "spacing" in init_options:
        init_options["spacing"] = check_number("init.spacing", init_options["spacing"], low=0.0, strict=True)

    protocols = data.get("protocol", [{"kind": "pour"}])
    if not isinstance(protocols, list) or not protocols:
        raise ConfigError("protocol: expected a non-empty list of [[protocol]] tables")
    specs = [check_protocol(i, entry) for i, entry in enumerate(protocols)]
    check_protocols(scene, specs)
    return RunSpec(scene=scene, init=InitSpec(method, init_options), protocols=specs, seed=seed,
                   replicas=replicas, source=source)


def _parse_scan(data: dict, source: Optional[str]) -> ScanSpec:
    """The ``[scan]`` form of a scene file (see :class:`ScanSpec`)."""
    scan = data["scan"]
    if not isinstance(scan, dict):
        raise ConfigError(f"scan: expected a table ([scan] with systems = [[n, d], ...]), got {scan!r}")
    unknown = sorted(set(scan) - SCAN_KEYS)
    if unknown:
        raise ConfigError(f"scan: unknown key(s) {unknown}; allowed: {sorted(SCAN_KEYS)}")
    systems = scan.get("systems")
    if not isinstance(systems, list) or not systems:
        raise ConfigError(f"scan.systems: expected a non-empty list of [n, diameter] pairs, got {systems!r}")
    parsed = []
    for i, item in enumerate(systems):
        if not isinstance(item, list) or len(item) != 2:
            raise ConfigError(f"scan.systems[{i}]: expected [n, diameter], got {item!r}")
        parsed.append((check_integer(f"scan.systems[{i}][0] (n)", item[0], low=1),
                       check_number(f"scan.systems[{i}][1] (diameter)", item[1], low=0.0, strict=True)))
    layout = scan.get("layout", "auto")
    if layout not in SCAN_LAYOUTS:
        raise ConfigError(f"scan.layout: must be one of {SCAN_LAYOUTS}, got {layout!r}")
    workers = scan.get("workers")
    if workers is not None:
        workers = check_integer("scan.workers", workers, low=1, high=1024)
        if layout == "padded":
            raise ConfigError("scan.workers: sets the threads of the grouped layout; this scan is padded "
                              "(one ensemble in one call), so drop workers or set layout = 'grouped'")
    fraction = check_number("scan.max_move_fraction", scan.get("max_move_fraction", 1.0 / 6.0), low=0.0, strict=True)
    if fraction > 0.5:
        raise ConfigError(f"scan.max_move_fraction: expected delta / d in (0, 0.5], got {fraction:g}")
    if "box" not in data:
        raise ConfigError("box: missing (required)")
    foreign = sorted(set(data) - SCAN_TOP_KEYS)
    if foreign:
        raise ConfigError(f"{foreign[0]}: not used by a size scan ([scan]), so it would be ignored: every system "
                          "takes n and diameter from scan.systems, delta from scan.max_move_fraction and a random "
                          f"start; a scan file takes {sorted(SCAN_TOP_KEYS)}")
    common = {k: data[k] for k in ("temperature", "thermal", "dtype", "strategy") if k in data}
    for key in ("dtype", "strategy"):
        if key in common and not isinstance(common[key], str):
            raise ConfigError(f"{key}: expected a string, got {common[key]!r}")
    protocols = data.get("protocol", [{"kind": "pour"}])
    if not isinstance(protocols, list) or not protocols:
        raise ConfigError("protocol: expected a non-empty list of [[protocol]] tables")
    specs = [check_protocol(i, entry) for i, entry in enumerate(protocols)]
    for i, (n, d) in enumerate(parsed):  # every system's scene and protocols, before any compile
        try:
            scene = Scene.create(n, data["box"], d, max_move=fraction * d, **common)
        except SceneError as exc:
            raise ConfigError(f"scan.systems[{i}] (n = {n}, d = {d:g}): {exc}") from None
        except TypeError as exc:
            raise ConfigError(f"scene: {exc}") from None
        try:
            check_protocols(scene, specs)
        except ConfigError as exc:
            raise ConfigError(f"scan.systems[{i}] (n = {n}, d = {d:g}): {exc}") from None
    return ScanSpec(systems=parsed, box=tuple(float(v) for v in data["box"]), protocols=specs,
                    seed=check_seed("seed", data.get("seed", 0)),
                    replicas=check_integer("replicas", data.get("replicas", 1), low=1),
                    temperature=float(common.get("temperature", 0.0)), thermal=common.get("thermal"),
                    dtype=common.get("dtype", "float32"), strategy=common.get("strategy", "sequential"),
                    layout=layout, workers=workers, max_move_fraction=fraction, source=source)


def check_protocols(scene, specs) -> None:
    """Scene-dependent protocol checks (before anything is compiled)."""
    for i, spec in enumerate(specs):
        if spec.kind in ("pour", "shake") and (not scene.has_gravity or not scene.has_floor):
            raise ConfigError(f"protocol[{i}].kind: '{spec.kind}' needs gravity = true and a floor "
                              "(periodic z = false)")
        fixed_passes = spec.options.get("criterion") == "passes" or "passes" in spec.options
        if spec.kind in ("pour", "shake") and float(scene.gravity_strength) == 0 and not fixed_passes:
            # The settling criteria watch the potential energy m g z fall. With g = 0 it is zero
            # throughout: the thesis ratio 0 / 0 never converges (the pour runs to its cap) and
            # the plateau test "converges" on a flat zero after two windows, settled or not.
            raise ConfigError(f"protocol[{i}].kind: '{spec.kind}' settles the bed by its falling potential "
                              "energy, but gravity_strength = 0 makes that energy zero, so the criterion "
                              "cannot tell a settled bed; use kind = 'sample' (a fixed number of sweeps) or "
                              + ("passes = N per cycle" if spec.kind == "shake" else "criterion = 'passes'"))
        if spec.kind == "shake" and scene.has_ceiling:
            raise ConfigError(f"protocol[{i}].kind: 'shake' lifts every sphere and needs a free top; the scene "
                              f"has a ceiling at {float(scene.ceiling_height):g} (set ceiling = false)")
        if spec.kind == "anneal" and not scene.thermal:
            from . import schedules as schedules_lib

            if any(schedules_lib.from_dict(s).table().max() > 0 for s in spec.options["schedules"]):
                raise ConfigError(f"protocol[{i}]: 'anneal' runs temperatures > 0, but the scene is athermal; "
                                  "set thermal = true (or a temperature > 0)")


def scene_recipe(scene: Scene) -> dict:
    """A scene as a run's recipe stores it: the physics at the top level
    (:meth:`Scene.physics_dict`), the sampler's choices apart under ``sampler``
    (:class:`~hsjax.settings.SamplerOptions`), so that a resume can tell the options that must
    match from those it may change."""
    return dict(scene.physics_dict(), sampler=scene.sampler_options().to_dict())


def scene_from_dict(data: dict) -> Scene:
    """A :class:`Scene` from :meth:`Scene.to_dict` or :func:`scene_recipe` output (checkpoints,
    ``run.json``; a recipe's ``sampler`` table, where it has one, gives the sampler options)."""
    spec = dict(data)
    spec.update(spec.pop("sampler", None) or {})
    n, box = spec.pop("n"), spec.pop("box")
    if spec.get("dtype") == "float64":
        import jax

        jax.config.update("jax_enable_x64", True)
    try:
        return Scene.create(n, box, **spec)
    except (SceneError, TypeError) as exc:
        raise ConfigError(f"scene: {exc}") from None


def spec_to_dict(spec: RunSpec, replicas: Optional[int] = None) -> dict:
    """The JSON recipe of a run (stored in ``run.json`` and in checkpoints).

    The physics keys at the top level, the sampler options under ``sampler``
    (:func:`scene_recipe`), then ``init``, ``protocol``, ``seed``, ``replicas``.
    """
    out = scene_recipe(spec.scene)
    out.update(seed=int(spec.seed), replicas=int(replicas or spec.replicas),
               init=dict(method=spec.init.method, **spec.init.options),
               protocol=[dict(kind=p.kind, **to_plain(p.options)) for p in spec.protocols])
    return out


def to_plain(value):
    if isinstance(value, dict):
        return {k: to_plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_plain(v) for v in value]
    if hasattr(value, "to_dict"):
        return value.to_dict()
    if hasattr(value, "item"):
        return value.item()
    return value


def load_scene_file(path):
    """Read and validate a TOML scene file: a :class:`RunSpec`, or a :class:`ScanSpec` for a
    size scan (a ``[scan]`` table)."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise ConfigError(f"scene file: no such file {path!r}")
    try:
        with open(path, "rb") as handle:
            data = tomllib.load(handle)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"scene file {path!r}: not valid TOML ({exc})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"scene file {path!r}: cannot be read ({exc})") from None
    return parse_config(data, source=path)
