"""Typed protocol settings and sampler options: one home for every default and every rule.

Protocol settings. :class:`PourSettings`, :class:`ShakeSettings`, :class:`AnnealSettings` and
:class:`SampleSettings` are frozen dataclasses whose field defaults are *the* defaults of the
library, the scene file and the command line (:data:`hsjax.config.POUR_DEFAULTS` and the
``hsjax.protocols`` signatures are derived from them). Building one validates it and raises
:class:`ConfigError` (a ``ValueError``) naming the key and its valid range. The scene-file reader
(``[[protocol]]`` tables) and the commands (their flags) both go through
:meth:`~_Settings.from_mapping`, which names a key as its caller spells it (``protocol[0].window``,
``--window``). :meth:`~_Settings.to_options` gives the plain options dict a run's recipe stores:
the keys that were given (plus those the reader always fills in), as before, so recipes and
fingerprints of existing runs are unchanged.

Sampler options. :class:`SamplerOptions` holds the sampler's choices, the counterpart of HOOMD's
integrator settings: the sweep ``strategy``, the float ``dtype``, the ``neighbour_list`` kernel
and the Verlet ``neighbour_skin``. The :class:`~hsjax.scene.Scene` still carries them (the
kernels read them as static fields), but a run's recipe stores them apart from the physics
(``sampler`` in ``run.json``), and only the trajectory-changing ones (strategy and dtype) must
match when a run is resumed: the neighbour list and its skin decide how a trial finds the spheres
it may hit, never which trials are accepted, so a run checkpointed with one kernel resumes
bit-identically with the other (``hsjax run --resume DIR --neighbour-list all_pairs``). The
checkerboard's cell grid is not an option: it follows from the box and the largest diameter.
"""

from __future__ import annotations

import dataclasses
import numbers
from typing import Callable, ClassVar, Optional, Tuple

__all__ = [
    "AnnealSettings",
    "ConfigError",
    "CRITERION_KEYS",
    "MAX_COUNT",
    "POUR_CRITERIA",
    "PourSettings",
    "SIZE_SCAN_MAX_SWEEPS",
    "SampleSettings",
    "SamplerOptions",
    "ShakeSettings",
    "check_integer",
    "check_number",
    "check_settling_keys",
    "protocol_arguments",
    "settings_for",
    "size_scan_pour",
]


class ConfigError(ValueError):
    """Invalid scene file; the message names the key and the valid values."""


# Sweep counts, pass caps and windows are int32 inside the jitted scan (the sweep counter and the
# pour monitor), so a larger count would overflow after compiling instead of being refused here.
MAX_COUNT = 2**31 - 1
POUR_CRITERIA = ("plateau", "thesis", "passes")
# Which settling keys each pour criterion reads (the others would be accepted and ignored).
CRITERION_KEYS = {"plateau": {"window", "tolerance"}, "thesis": {"eps", "fortran_mean"}, "passes": set()}

# A size scan's pour cap: the thesis's 40,000 passes do not quite settle its 1000-sphere bed,
# which needs a little over 40,000 (Sec. 4.4), so the scan's default pour allows 44,000. The
# criterion, window and tolerance are the pour's own (PourSettings).
SIZE_SCAN_MAX_SWEEPS = 44_000


def _int(key, value, low=0, high=MAX_COUNT):
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ConfigError(f"{key}: expected an integer >= {low}, got {value!r}")
    if value < low:
        raise ConfigError(f"{key}: must be >= {low}, got {value}")
    if value > high:
        raise ConfigError(f"{key}: must be <= {high}, got {value}")
    return int(value)


def _number(key, value, low=0.0, strict=False):
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ConfigError(f"{key}: expected a number, got {value!r}")
    value = float(value)
    if value != value or value in (float("inf"), float("-inf")):
        raise ConfigError(f"{key}: must be finite, got {value!r}")
    if value < low or (strict and value == low):
        raise ConfigError(f"{key}: must be {'>' if strict else '>='} {low:g}, got {value:g}")
    return value


def _bool(key, value):
    if not isinstance(value, bool):
        raise ConfigError(f"{key}: expected true or false, got {value!r}")
    return value


# The validators the command line shares with the scene-file reader (one rule for both).
check_integer = _int
check_number = _number


def check_settling_keys(kind: str, options: dict, name=None) -> None:
    """Refuse settling keys that a pour or shake would accept and ignore.

    A pour reads ``window`` and ``tolerance`` only under the plateau criterion, ``eps`` and
    ``fortran_mean`` only under the thesis one, and none of them with ``criterion = "passes"``; a
    shake with a fixed ``passes`` per cycle reads none of the settling keys, and ``patience`` and
    ``min_rise`` act only with ``stop_when_stalled``. Shared by the scene file and the command
    line, where ``name(key)`` spells a key as the user wrote it (``protocol[0].eps``, ``--eps``).

    Raises:
        ConfigError: naming the first ignored key and why it would be ignored.
    """
    name = name or (lambda key: key)
    if kind == "shake" and "passes" in options:
        for key in ("criterion", "window", "tolerance", "eps", "fortran_mean", "max_sweeps"):
            if key in options:
                raise ConfigError(f"{name(key)}: a shake with {name('passes')} runs exactly that many passes "
                                  "per cycle and settles by no criterion, so this would be ignored; drop one "
                                  "of the two")
    else:
        criterion = options.get("criterion", PourSettings.criterion)
        for key in ("window", "tolerance", "eps", "fortran_mean"):
            if key in options and key not in CRITERION_KEYS.get(criterion, {key}):
                users = [c for c, keys in CRITERION_KEYS.items() if key in keys]
                raise ConfigError(f"{name(key)}: only the {users[0]!r} criterion reads it; this {kind} settles "
                                  f"by the {criterion!r} criterion ({name('criterion')}), which would ignore it")
    if kind == "shake" and not options.get("stop_when_stalled", False):
        for key in ("patience", "min_rise"):
            if key in options:
                raise ConfigError(f"{name(key)}: acts only with {name('stop_when_stalled')} (stop a member once "
                                  "its packing fraction stops rising); without it this would be ignored")


# ----------------------------------------------------------------------------- protocol settings
class _Settings:
    """What every protocol's settings share: building from a mapping, the options dict."""

    KIND: ClassVar[str] = ""
    ALWAYS: ClassVar[Tuple[str, ...]] = ()  # keys the options dict always holds (the reader fills them in)
    ALIASES: ClassVar[Tuple[str, ...]] = ()  # further keys a mapping may hold (anneal: schedule)

    @classmethod
    def fields(cls) -> Tuple[str, ...]:
        """The settings' keys (dataclass fields, without the bookkeeping of which were given)."""
        return tuple(f.name for f in dataclasses.fields(cls) if f.name != "given")

    @classmethod
    def keys(cls) -> set:
        """The keys a mapping (a ``[[protocol]]`` table) may hold."""
        return set(cls.fields()) | set(cls.ALIASES)

    @classmethod
    def defaults(cls) -> dict:
        """Every key's default."""
        return {f.name: f.default for f in dataclasses.fields(cls) if f.name != "given"}

    @classmethod
    def from_mapping(cls, options, where: Optional[str] = None, name: Optional[Callable[[str], str]] = None):
        """Validated settings from a mapping of the keys given (the rest keep their defaults).

        Args:
            options: ``{key: value}``, the keys of a ``[[protocol]]`` table without ``kind``.
            where: prefix of the keys in messages (``"protocol[0]"`` names ``protocol[0].window``).
            name: or spell each key in messages (the command line: ``--window``).

        Raises:
            ConfigError: an unknown key, a value out of range, or a key the protocol would ignore.
        """
        if name is None:
            name = (lambda key: f"{where}.{key}") if where else (lambda key: key)
        options = dict(options)
        unknown = set(options) - cls.keys()
        if unknown:
            raise ConfigError(f"{where or cls.KIND}: unknown key(s) {sorted(unknown)} for kind '{cls.KIND}'; "
                              f"allowed {sorted(cls.keys())}")
        values = cls._check(options, name)
        return cls(**values, given=tuple(k for k in values if k in cls.fields()))

    def __init_subclass__(cls, **kwargs):
        # every kind states its value rules (a classmethod _check(options, name) -> dict): a kind
        # without them would accept any value, so it is refused when its class is made
        super().__init_subclass__(**kwargs)
        if not any("_check" in vars(c) for c in cls.__mro__ if c is not _Settings):
            raise TypeError(f"{cls.__name__}: a settings kind must define _check (its value rules)")

    def __post_init__(self):
        fields = self.fields()
        if self.given is None:  # built directly: the keys that differ from their defaults were given
            given = tuple(k for k, v in self.defaults().items() if getattr(self, k) != v)
        else:
            given = tuple(self.given)
        unknown = set(given) - set(fields)
        if unknown:
            raise ConfigError(f"given: unknown key(s) {sorted(unknown)} for kind '{self.KIND}'")
        values = self._check({k: getattr(self, k) for k in given}, lambda key: key)
        values = dict({k: getattr(self, k) for k in fields}, **values)
        self._check_all(values)
        for key, value in values.items():
            object.__setattr__(self, key, value)
        object.__setattr__(self, "given", given)

    def _check_all(self, values: dict) -> None:
        """Checks of the values of every key, given or not (the defaults pass them)."""

    def to_options(self) -> dict:
        """The plain options dict of the protocol (the recipe's ``[[protocol]]`` entry without
        ``kind``): the keys given, and those the reader always fills in."""
        keys = [k for k in self.fields() if k in self.given or k in self.ALWAYS]
        return {k: _plain(getattr(self, k)) for k in keys}

    def arguments(self) -> dict:
        """Every key with its value: the keyword arguments of the ``hsjax.protocols`` function."""
        return {k: getattr(self, k) for k in self.fields()}


def _plain(value):
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value


def _check_settle(options: dict, name) -> dict:
    """The pour keys (also a shake's): each value's range."""
    out = dict(options)
    if "criterion" in out and out["criterion"] not in POUR_CRITERIA:
        raise ConfigError(f"{name('criterion')}: must be one of {POUR_CRITERIA}, got {out['criterion']!r}")
    for key in ("window", "max_sweeps", "chunk"):
        if key in out and not (key == "chunk" and out[key] is None):
            out[key] = _int(name(key), out[key], low=1)
    for key in ("tolerance", "eps"):
        if key in out:
            out[key] = _number(name(key), out[key], low=0.0)
    if "fortran_mean" in out:
        _bool(name("fortran_mean"), out["fortran_mean"])
    return out


@dataclasses.dataclass(frozen=True)
class PourSettings(_Settings):
    """A pour: settle every member until its criterion says it has (:func:`hsjax.protocols.pour`).

    The defaults: the plateau criterion (the mean height falls by less than 1e-3 d per sphere per
    500-sweep window) with the thesis's own cap of 40,000 passes (Park 1990, Table 3.2: passes
    per cycle); the thesis criterion's ``eps`` is the listing's 1e-6.

    Attributes:
        criterion: ``"plateau"``, ``"thesis"`` or ``"passes"`` (exactly ``max_sweeps`` passes).
        window, tolerance: the plateau criterion's block length [sweeps] and allowed drop per
            sphere per window [m_ref g d_ref].
        eps, fortran_mean: the thesis criterion's tolerance on the running-mean ratio, and its
            listing's biased mean.
        max_sweeps: the pass cap.
        chunk: sweeps per jitted chunk (None: the window; 500 for the thesis criterion).
        given: the keys that were given (the rest are defaults); set by :meth:`from_mapping`.
    """

    KIND: ClassVar[str] = "pour"

    criterion: str = "plateau"
    window: int = 500
    tolerance: float = 1e-3
    eps: float = 1e-6
    max_sweeps: int = 40_000
    fortran_mean: bool = False
    chunk: Optional[int] = None
    given: Optional[Tuple[str, ...]] = dataclasses.field(default=None, compare=False, repr=False)

    @classmethod
    def _check(cls, options, name):
        out = _check_settle(options, name)
        check_settling_keys(cls.KIND, out, name=name)
        return out


@dataclasses.dataclass(frozen=True)
class ShakeSettings(PourSettings):
    """A shake: lift every sphere, resettle it with the pour rule, repeat
    (:func:`hsjax.protocols.shake`; Park 1990, Sec. 3.3).

    Attributes:
        amplitude: lift per cycle [length] (None: each member's largest diameter / 6, the thesis).
        cycles: the most cycles (the thesis ran 10).
        passes: a fixed number of passes per cycle (None: settle each member by the pour keys).
        stop_when_stalled, min_rise, patience: stop a member once its bulk packing fraction has
            risen by no more than ``min_rise`` for ``patience`` cycles.
        The pour keys settle each cycle (see :class:`PourSettings`).
    """

    KIND: ClassVar[str] = "shake"

    amplitude: Optional[float] = None
    cycles: int = 10
    passes: Optional[int] = None
    stop_when_stalled: bool = False
    min_rise: float = 0.0
    patience: int = 1

    @classmethod
    def _check(cls, options, name):
        out = _check_settle(options, name)
        for key in ("cycles", "passes", "patience"):
            if key in out and not (key == "passes" and out[key] is None):
                out[key] = _int(name(key), out[key], low=1)
        if "amplitude" in out and out["amplitude"] is not None:
            out["amplitude"] = _number(name("amplitude"), out["amplitude"], low=0.0, strict=True)
        if "min_rise" in out:
            out["min_rise"] = _number(name("min_rise"), out["min_rise"], low=0.0)
        if "stop_when_stalled" in out:
            _bool(name("stop_when_stalled"), out["stop_when_stalled"])
        check_settling_keys(cls.KIND, out, name=name)
        return out


@dataclasses.dataclass(frozen=True)
class AnnealSettings(_Settings):
    """An anneal: every member along its temperature schedule (:func:`hsjax.protocols.anneal`).

    Attributes:
        schedules: K schedules of equal length, as :meth:`hsjax.schedules.Schedule.to_dict`
            dicts (the members are split into K equal groups); a mapping may give one as
            ``schedule``. Default the thesis's.
        chunk: sweeps per jitted chunk.
    """

    KIND: ClassVar[str] = "anneal"
    ALWAYS: ClassVar[Tuple[str, ...]] = ("schedules",)
    ALIASES: ClassVar[Tuple[str, ...]] = ("schedule",)

    schedules: Tuple[dict, ...] = ({"kind": "thesis"},)
    chunk: int = 500
    given: Optional[Tuple[str, ...]] = dataclasses.field(default=None, compare=False, repr=False)

    @classmethod
    def _check(cls, options, name):
        from . import schedules as schedules_lib

        out = dict(options)
        if "schedule" in out and "schedules" in out:
            where = name("schedule").rsplit(".", 1)[0] if "." in name("schedule") else "anneal"
            raise ConfigError(f"{where}: give either schedule (all members) or schedules (one per group), not both")
        if "schedule" in out:
            raw = [out.pop("schedule")]
        else:
            raw = out.pop("schedules", ["thesis"])
        if isinstance(raw, tuple):
            raw = list(raw)
        if not isinstance(raw, list) or not raw:
            raise ConfigError(f"{name('schedules')}: expected a non-empty list of schedules")
        parsed = []
        for k, item in enumerate(raw):
            try:
                parsed.append(schedules_lib.from_dict(item))
            except schedules_lib.ScheduleError as exc:
                raise ConfigError(f"{name('schedules')}[{k}]: {exc}") from None
        try:
            schedules_lib.check_equal_lengths(
                parsed, name=name("schedules"),
                hint="give each the same number of sweeps (sweeps = ..., or scale for thesis and stages)")
        except schedules_lib.ScheduleError as exc:
            raise ConfigError(str(exc)) from None
        out["schedules"] = tuple(p.to_dict() for p in parsed)
        if "chunk" in out:
            out["chunk"] = _int(name("chunk"), out["chunk"], low=1)
        return out


@dataclasses.dataclass(frozen=True)
class SampleSettings(_Settings):
    """A sample: equilibrate, then record configurations (:func:`hsjax.protocols.sample`).

    Attributes:
        sweeps: sweeps sampled.
        equilibrate: sweeps run first, unrecorded.
        every: sweeps between recorded configurations (recorded inside the jitted chunks: it
            does not set how often the host runs).
        chunk: sweeps per jitted chunk, a multiple of every (None: sized for throughput; no
            chunk length changes a sample).
    """

    KIND: ClassVar[str] = "sample"
    ALWAYS: ClassVar[Tuple[str, ...]] = ("sweeps", "equilibrate", "every")

    sweeps: int = 1000
    equilibrate: int = 0
    every: int = 100
    chunk: Optional[int] = None
    given: Optional[Tuple[str, ...]] = dataclasses.field(default=None, compare=False, repr=False)

    @classmethod
    def _check(cls, options, name):
        out = dict(options)
        if "sweeps" in out:
            out["sweeps"] = _int(name("sweeps"), out["sweeps"], low=1)
        if "equilibrate" in out:
            out["equilibrate"] = _int(name("equilibrate"), out["equilibrate"], low=0)
        if "every" in out:
            out["every"] = _int(name("every"), out["every"], low=1)
        if out.get("chunk") is not None:
            out["chunk"] = _int(name("chunk"), out["chunk"], low=1)
            every = out.get("every", cls.every)
            if out["chunk"] % every:
                raise ConfigError(f"{name('chunk')}: must be a multiple of {name('every')} = {every} (whole "
                                  f"records per chunk), got {out['chunk']}")
        return out


SETTINGS = {cls.KIND: cls for cls in (PourSettings, ShakeSettings, AnnealSettings, SampleSettings)}


def settings_for(kind: str):
    """The settings class of a protocol kind."""
    try:
        return SETTINGS[kind]
    except KeyError:
        raise ConfigError(f"kind: must be one of {sorted(SETTINGS)}, got {kind!r}") from None


def protocol_arguments(kind: str, options: dict) -> dict:
    """The keyword arguments of the ``hsjax.protocols`` function for a recipe's options: the
    options as given (scalars, or per-member arrays a library caller may pass), every other key at
    its default. No validation: the options were validated when the protocol list was built."""
    out = settings_for(kind).defaults()
    out.update(options)
    if kind == "anneal" and "schedule" in options:
        out["schedules"] = [out.pop("schedule")]
    return out


def size_scan_pour() -> PourSettings:
    """A size scan's default pour: the pour's criterion, window and tolerance, given explicitly
    (so the recipe records them), at most :data:`SIZE_SCAN_MAX_SWEEPS` passes."""
    pour = PourSettings()
    return PourSettings(window=pour.window, tolerance=pour.tolerance, max_sweeps=SIZE_SCAN_MAX_SWEEPS,
                        given=("window", "tolerance", "max_sweeps"))


# ----------------------------------------------------------------------------- sampler options
# The sampler's choices (the scene validates them with these lists too).
STRATEGIES = ("sequential", "checkerboard")
NEIGHBOUR_LISTS = ("auto", "verlet", "all_pairs")
DTYPES = ("float32", "float64")


@dataclasses.dataclass(frozen=True)
class SamplerOptions:
    """How the sampler runs a scene, apart from its physics (HOOMD's integrator settings).

    Attributes:
        strategy: ``"sequential"`` or ``"checkerboard"``: changes the trajectory.
        dtype: ``"float32"`` or ``"float64"``: changes the trajectory.
        neighbour_list: ``"auto"``, ``"verlet"`` or ``"all_pairs"``: trajectory-neutral.
        neighbour_skin: the Verlet skin [length] (None: the scene's default from ``max_move``
            and gravity): trajectory-neutral.
    """

    TRAJECTORY_NEUTRAL: ClassVar[Tuple[str, ...]] = ("neighbour_list", "neighbour_skin")

    strategy: str = "sequential"
    dtype: str = "float32"
    neighbour_list: str = "auto"
    neighbour_skin: Optional[float] = None

    def __post_init__(self):
        for key, allowed in (("strategy", STRATEGIES), ("dtype", DTYPES), ("neighbour_list", NEIGHBOUR_LISTS)):
            value = getattr(self, key)
            if not isinstance(value, str) or value not in allowed:
                raise ConfigError(f"{key}: must be one of {allowed}, got {value!r}")
        if self.neighbour_skin is not None:
            skin = self.neighbour_skin
            if isinstance(skin, bool) or not isinstance(skin, numbers.Real) or not skin > 0 or skin == float("inf"):
                raise ConfigError(f"neighbour_skin: expected a finite length > 0, got {skin!r}")
            object.__setattr__(self, "neighbour_skin", float(skin))

    @classmethod
    def fields(cls) -> Tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    def to_dict(self) -> dict:
        """``{strategy, dtype, neighbour_list, neighbour_skin}`` (a recipe's ``sampler``)."""
        return {k: getattr(self, k) for k in self.fields()}

    def trajectory_dict(self) -> dict:
        """The options that change a trajectory (they must match when a run resumes)."""
        return {k: v for k, v in self.to_dict().items() if k not in self.TRAJECTORY_NEUTRAL}
