r"""Temperature schedules over sweeps, built from ``optax`` schedules, and their tables.

A schedule maps the sweep count ``t = 0, 1, ...`` of a protocol to the reduced temperature
``T*(t)``. It is compiled to a per-sweep table (host, once per protocol) that the run driver feeds
to the scan in chunks as the ``temperature`` column of :class:`~hsjax.state.SweepParams`
(one row per sweep, the scan's ``xs``). A batch of different schedules is a table with one column per member, so K
schedules x R replicas run in one jitted call.

Kinds (``Schedule.kind`` and the scene-file / command-line spelling):

* ``thesis``: Park's staged anneal (Park 1990, Sec. 4.6): ``T* = 15.81, 1.58, 0.158, 0.0158, 0.00316,
  0.00211``. The thesis's pass numbers are cumulative (120k, 280k, 440k, 560k, 680k), giving
  stage lengths 120k / 160k / 160k / 120k / 120k for the last five temperatures, with the
  15.81 stage *inside* the first 120k. How much of it is not stated; ``hot_fraction`` (default
  0.5, our reading) is the part of the first stage spent at 15.81. ``stage_lengths`` and ``scale``
  (multiplies every length; 0.01 gives a 6,800-sweep version) are parameters.
* ``stages``: any staged schedule, ``temperatures`` and ``lengths`` (one each per stage);
  built with ``optax.join_schedules`` of constant schedules, so every value is exact.
* ``exponential``: ``optax.exponential_decay`` from ``start`` to ``end`` over ``sweeps``.
* ``cosine``: ``optax.cosine_decay_schedule`` from ``start`` to ``end`` over ``sweeps``.
* ``linear``: ``optax.linear_schedule`` from ``start`` to ``end`` over ``sweeps``.
* ``piecewise``: ``optax.piecewise_constant_schedule(start, {boundary: scale})`` over ``sweeps``
  (the scales multiply cumulatively).
* ``constant``: ``value`` for ``sweeps``.
* ``join``: ``parts`` (schedules) one after the other, ``optax.join_schedules`` with the
  boundaries at the cumulative part lengths.

Temperature and beta. The thesis works with ``beta = 1 / (k_B T)`` in J^-1; hsjax with
``T* = k_B T / (m g d)``. So ``T* = 1 / (beta m g d)`` with ``m`` in kg, ``g = 9.8 m/s^2`` and
``d`` in metres (:func:`temperature_from_beta`, :func:`beta_from_temperature`). With the thesis's
implied density 1.2334 g/cm^3 and d = 0.75 in, ``m g d = 8.335e-4 J`` and ``T* = 15.81`` is
``beta = 75.9 J^-1``.

Example:
    >>> from hsjax import schedules
    >>> s = schedules.thesis(scale=0.001)
    >>> s.num_sweeps, float(s.table()[0]), float(s.table()[-1])
    (680, 15.81, 0.00211)
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

__all__ = [
    "MAX_SWEEPS",
    "SCHEDULE_KINDS",
    "THESIS_STAGE_LENGTHS",
    "THESIS_TEMPERATURES",
    "Schedule",
    "ScheduleError",
    "beta_from_temperature",
    "check_equal_lengths",
    "constant",
    "cosine",
    "exponential",
    "from_dict",
    "join",
    "linear",
    "member_table",
    "parse",
    "parse_spec",
    "piecewise",
    "stages",
    "temperature_from_beta",
    "thesis",
]

THESIS_TEMPERATURES = (15.81, 1.58, 0.158, 0.0158, 0.00316, 0.00211)
THESIS_STAGE_LENGTHS = (120_000, 160_000, 160_000, 120_000, 120_000)
THESIS_DENSITY = 1.2334  # g/cm^3, implied by the masses of the thesis's Table 4.2 (Sec. 4.4; docs/thesis.md)
INCH = 0.0254  # m
STANDARD_GRAVITY = 9.8  # m/s^2, the thesis's g
# The ensemble's sweep counter is int32 (hsjax.state), so no schedule may be longer.
MAX_SWEEPS = 2**31 - 1

SCHEDULE_KINDS = {
    "thesis": {"stage_lengths", "hot_fraction", "scale", "temperatures"},
    "stages": {"temperatures", "lengths", "scale"},
    "exponential": {"start", "end", "sweeps"},
    "cosine": {"start", "end", "sweeps"},
    "linear": {"start", "end", "sweeps"},
    "piecewise": {"start", "sweeps", "boundaries", "scales"},
    "constant": {"value", "sweeps"},
    "join": {"parts"},
}


class ScheduleError(ValueError):
    """An invalid schedule; the message names the parameter and its valid range."""


def _sweeps(name, value) -> int:
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ScheduleError(f"{name}: expected an integer >= 1, got {value!r}")
    if value > MAX_SWEEPS:
        raise ScheduleError(f"{name}: must be <= {MAX_SWEEPS} (the sweep counter is int32), got {value}")
    return int(value)


def _temperature(name, value, *, positive=False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ScheduleError(f"{name}: expected a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value) or value < 0 or (positive and value == 0):
        raise ScheduleError(f"{name}: must be a finite number {'> 0' if positive else '>= 0'}, got {value!r}")
    return value


@dataclasses.dataclass(frozen=True)
class Schedule:
    """A temperature schedule: ``kind``, its parameters and its length (host object).

    Build one with the module functions (:func:`thesis`, :func:`exponential`, ...),
    :func:`from_dict` or :func:`parse`. ``fn()`` is the optax schedule (a function of an int32
    count); ``table()`` its values at sweeps ``0 .. num_sweeps - 1``.

    Attributes:
        kind: one of :data:`SCHEDULE_KINDS`.
        params: JSON-friendly parameters (sorted tuple of items; see :meth:`to_dict`).
        num_sweeps: total length [sweeps].
    """

    kind: str
    params: tuple
    num_sweeps: int

    def to_dict(self) -> dict:
        """The parameters as a dict with ``kind`` (round-trips through :func:`from_dict`)."""
        out = {"kind": self.kind}
        for key, value in self.params:
            out[key] = [p.to_dict() for p in value] if key == "parts" else _plain(value)
        return out

    @property
    def label(self) -> str:
        """A short human-readable description."""
        d = self.to_dict()
        kind = d.pop("kind")
        if kind == "join":
            return "join(" + " + ".join(p.label for p in self.options["parts"]) + ")"
        return f"{kind}(" + ", ".join(f"{k}={v}" for k, v in d.items()) + ")"

    @property
    def options(self) -> dict:
        return dict(self.params)

    def fn(self):
        """The optax schedule ``count -> T*`` (jittable; count may be an int32 array)."""
        o = self.options
        if self.kind in ("thesis", "stages"):
            temps, lengths = _stage_table(self)
            parts = [optax.constant_schedule(t) for t in temps]
            return optax.join_schedules(parts, list(np.cumsum(lengths)[:-1].astype(int)))
        if self.kind == "exponential":
            start, end = o["start"], o["end"]
            if start == 0 or end == start:
                return optax.constant_schedule(start)
            # end == 0 cannot be reached by an exponential; it is approached and clipped at 0 +.
            rate = max(end, 1e-30) / start
            return optax.exponential_decay(start, transition_steps=max(1, o["sweeps"] - 1),
                                           decay_rate=rate, end_value=end)
        if self.kind == "cosine":
            start, end = o["start"], o["end"]
            if start == 0:
                return optax.constant_schedule(0.0)
            return optax.cosine_decay_schedule(start, decay_steps=max(1, o["sweeps"] - 1),
                                               alpha=end / start)
        if self.kind == "linear":
            return optax.linear_schedule(o["start"], o["end"], transition_steps=max(1, o["sweeps"] - 1))
        if self.kind == "piecewise":
            return optax.piecewise_constant_schedule(
                o["start"], {int(b): float(s) for b, s in zip(o["boundaries"], o["scales"])})
        if self.kind == "constant":
            return optax.constant_schedule(o["value"])
        if self.kind == "join":
            parts = o["parts"]
            return optax.join_schedules([p.fn() for p in parts],
                                        list(np.cumsum([p.num_sweeps for p in parts])[:-1].astype(int)))
        raise ScheduleError(f"kind: unknown {self.kind!r}")  # pragma: no cover

    def table(self, dtype=np.float64) -> np.ndarray:
        """(num_sweeps,) ``T*`` of every sweep (host array; computed once per schedule)."""
        return _table(self).astype(dtype)


@functools.lru_cache(maxsize=128)
def _table(schedule: Schedule) -> np.ndarray:
    if schedule.kind in ("thesis", "stages"):  # exact values, no float32 round trip
        temps, lengths = _stage_table(schedule)
        values = np.repeat(np.asarray(temps, np.float64), lengths)
    elif schedule.kind == "join":
        values = np.concatenate([_table(p) for p in schedule.options["parts"]])
    else:
        # one jitted evaluation of the optax schedule over every count (eager evaluation would
        # compile each primitive for each new length)
        counts = jnp.arange(schedule.num_sweeps, dtype=jnp.int32)
        values = np.asarray(jax.jit(schedule.fn())(counts), np.float64)
        values = np.maximum(np.broadcast_to(values, (schedule.num_sweeps,)), 0.0)
    values = np.array(values, np.float64)
    values.setflags(write=False)
    return values


def _plain(value):
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value


def _stage_table(schedule):
    o = schedule.options
    if schedule.kind == "stages":
        scale = o.get("scale", 1.0)
        lengths = [max(1, int(round(n * scale))) for n in o["lengths"]]
        return list(o["temperatures"]), lengths
    temps = list(o["temperatures"])
    stage = [max(1, int(round(n * o["scale"]))) for n in o["stage_lengths"]]
    hot = int(round(stage[0] * o["hot_fraction"]))
    hot = min(max(hot, 1), stage[0] - 1) if stage[0] > 1 else 0
    lengths = [hot, stage[0] - hot] + stage[1:]
    pairs = [(t, n) for t, n in zip(temps, lengths) if n > 0]
    return [t for t, _ in pairs], [n for _, n in pairs]


def _check_total(kind, num_sweeps) -> int:
    if num_sweeps > MAX_SWEEPS:
        raise ScheduleError(f"schedule ({kind}): {num_sweeps} sweeps in all, more than {MAX_SWEEPS} (the "
                            "sweep counter is int32)")
    return int(num_sweeps)


def _make(kind, num_sweeps, **params) -> Schedule:
    num_sweeps = _check_total(kind, num_sweeps)
    items = tuple(sorted((k, tuple(v) if isinstance(v, list) else v) for k, v in params.items()))
    return Schedule(kind=kind, params=items, num_sweeps=int(num_sweeps))


# --------------------------------------------------------------------------- constructors
def thesis(stage_lengths: Sequence[int] = THESIS_STAGE_LENGTHS, *, hot_fraction: float = 0.5,
           scale: float = 1.0, temperatures: Sequence[float] = THESIS_TEMPERATURES) -> Schedule:
    """The thesis's staged anneal (Park 1990, Sec. 4.6).

    Args:
        stage_lengths: sweeps of the stages ending at T* = 1.58, 0.158, 0.0158, 0.00316, 0.00211
            (cumulative 120k / 280k / 440k / 560k / 680k in the thesis). The first stage starts
            at 15.81.
        hot_fraction: part of the first stage spent at T* = 15.81 (not stated in the thesis; 0.5 is our reading).
        scale: multiplies every stage length (0.01 = a 1/100 version); lengths are rounded and
            kept >= 1.
        temperatures: the six T* values.
    """
    temps = [_temperature(f"temperatures[{i}]", t) for i, t in enumerate(temperatures)]
    if len(stage_lengths) != len(temps) - 1:
        raise ScheduleError(f"stage_lengths: expected {len(temps) - 1} lengths (one per stage after the "
                            f"first temperature), got {len(stage_lengths)}")
    lengths = [_sweeps(f"stage_lengths[{i}]", n) for i, n in enumerate(stage_lengths)]
    scale = _temperature("scale", scale, positive=True)
    if (isinstance(hot_fraction, bool) or not isinstance(hot_fraction, (int, float, np.integer, np.floating))
            or not 0.0 <= float(hot_fraction) < 1.0):
        raise ScheduleError(f"hot_fraction: must be a number in [0, 1), got {hot_fraction!r}")
    total = sum(max(1, int(round(n * scale))) for n in lengths)
    return _make("thesis", total, stage_lengths=lengths, hot_fraction=float(hot_fraction),
                 scale=scale, temperatures=temps)


def stages(temperatures: Sequence[float], lengths: Sequence[int], *, scale: float = 1.0) -> Schedule:
    """Constant stages: ``temperatures[k]`` for ``lengths[k]`` sweeps each."""
    temps = [_temperature(f"temperatures[{i}]", t) for i, t in enumerate(temperatures)]
    if not temps or len(lengths) != len(temps):
        raise ScheduleError(f"lengths: expected one length per temperature ({len(temps)}), got {len(lengths)}")
    lengths = [_sweeps(f"lengths[{i}]", n) for i, n in enumerate(lengths)]
    scale = _temperature("scale", scale, positive=True)
    total = sum(max(1, int(round(n * scale))) for n in lengths)
    return _make("stages", total, temperatures=temps, lengths=lengths, scale=scale)


def _ramp(kind, start, end, sweeps, *, allow_zero_start=True):
    start = _temperature("start", start, positive=not allow_zero_start)
    end = _temperature("end", end)
    return _make(kind, _sweeps("sweeps", sweeps), start=start, end=end, sweeps=_sweeps("sweeps", sweeps))


def exponential(start: float, end: float, sweeps: int) -> Schedule:
    """Exponential decay ``start * (end/start)^(t/(sweeps-1))`` (``optax.exponential_decay``)."""
    return _ramp("exponential", start, end, sweeps)


def cosine(start: float, end: float, sweeps: int) -> Schedule:
    """Cosine decay from ``start`` to ``end`` (``optax.cosine_decay_schedule``)."""
    return _ramp("cosine", start, end, sweeps)


def linear(start: float, end: float, sweeps: int) -> Schedule:
    """Linear ramp from ``start`` to ``end`` (``optax.linear_schedule``)."""
    return _ramp("linear", start, end, sweeps)


def piecewise(start: float, sweeps: int, boundaries: Sequence[int], scales: Sequence[float]) -> Schedule:
    """``start``, multiplied by ``scales[k]`` at sweep ``boundaries[k]`` (cumulatively, as
    ``optax.piecewise_constant_schedule`` does: scales 0.5, 0.1 give 0.5 start, then 0.05 start)."""
    start = _temperature("start", start)
    sweeps = _sweeps("sweeps", sweeps)
    if len(boundaries) != len(scales):
        raise ScheduleError("boundaries: expected as many boundaries as scales")
    b = [_boundary(f"boundaries[{i}]", v) for i, v in enumerate(boundaries)]
    if any(v < 0 or v >= sweeps for v in b) or b != sorted(b):
        raise ScheduleError(f"boundaries: expected increasing sweeps in [0, {sweeps}), got {list(boundaries)}")
    s = [_temperature(f"scales[{i}]", v) for i, v in enumerate(scales)]
    return _make("piecewise", sweeps, start=start, sweeps=sweeps, boundaries=b, scales=s)


def _boundary(name, value) -> int:
    """A sweep index: a whole number (1.5 is refused, not truncated)."""
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ScheduleError(f"{name}: expected a whole sweep number, got {value!r}")
    return int(value)


def constant(value: float, sweeps: int) -> Schedule:
    """``value`` for ``sweeps`` sweeps."""
    return _make("constant", _sweeps("sweeps", sweeps), value=_temperature("value", value),
                 sweeps=_sweeps("sweeps", sweeps))


def join(parts: Sequence[Schedule]) -> Schedule:
    """The ``parts`` one after the other (``optax.join_schedules``)."""
    parts = [p if isinstance(p, Schedule) else from_dict(p) for p in parts]
    if not parts:
        raise ScheduleError("parts: expected at least one schedule")
    return Schedule(kind="join", params=(("parts", tuple(parts)),),
                    num_sweeps=_check_total("join", sum(p.num_sweeps for p in parts)))


_BUILDERS = dict(thesis=thesis, stages=stages, exponential=exponential, cosine=cosine, linear=linear,
                 piecewise=piecewise, constant=constant)


def from_dict(spec) -> Schedule:
    """A schedule from ``{"kind": ..., parameters}`` (scene files), a :class:`Schedule`, or a
    string (:func:`parse`)."""
    if isinstance(spec, Schedule):
        return spec
    if isinstance(spec, str):
        return parse(spec)
    if not isinstance(spec, dict) or "kind" not in spec:
        raise ScheduleError(f"schedule: expected a table with a 'kind' ({sorted(SCHEDULE_KINDS)}), got {spec!r}")
    kind = spec["kind"]
    if kind not in SCHEDULE_KINDS:
        raise ScheduleError(f"schedule.kind: must be one of {sorted(SCHEDULE_KINDS)}, got {kind!r}")
    params = {k: v for k, v in spec.items() if k != "kind"}
    unknown = set(params) - SCHEDULE_KINDS[kind]
    if unknown:
        raise ScheduleError(f"schedule ({kind}): unknown key(s) {sorted(unknown)}; allowed "
                            f"{sorted(SCHEDULE_KINDS[kind])}")
    if kind == "join":
        return join([from_dict(p) for p in params.get("parts", [])])
    try:
        return _BUILDERS[kind](**params)
    except TypeError as exc:
        raise ScheduleError(f"schedule ({kind}): {exc}") from None


def parse(text: str) -> Schedule:
    """Parse ``KIND[:key=value,key=value]``; list values are separated by ``;``.

    Examples: ``thesis``, ``thesis:scale=0.01``, ``exponential:start=15.81,end=0.00211,sweeps=20000``,
    ``stages:temperatures=1;0.1;0.01,lengths=1000;1000;2000``, or a JSON object.
    """
    return from_dict(parse_spec(text))


def parse_spec(text: str) -> dict:
    """The ``{"kind": ..., parameters}`` table that :func:`parse` builds its schedule from.

    The command line needs it to see which parameters a schedule names itself (``--scale`` only
    fills in a thesis schedule's scale where the schedule gives none).
    """
    if not isinstance(text, str):
        raise ScheduleError(f"schedule: expected a string KIND[:key=value,...], got {text!r}")
    text = text.strip()
    if text.startswith("{"):
        try:
            spec = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ScheduleError(f"schedule {text!r}: not valid JSON ({exc})") from None
        if not isinstance(spec, dict):
            raise ScheduleError(f"schedule {text!r}: expected a JSON object with a 'kind'")
        return spec
    kind, _, rest = text.partition(":")
    spec = {"kind": kind.strip()}
    if rest.strip():
        for item in rest.split(","):
            key, eq, value = item.partition("=")
            if not eq:
                raise ScheduleError(f"schedule {text!r}: expected key=value, got {item!r}")
            spec[key.strip()] = _parse_value(key.strip(), value.strip(), text)
    return spec


def _parse_value(key, value, text):
    def number(v):
        try:
            f = float(v)
        except ValueError:
            raise ScheduleError(f"schedule {text!r}: {key} must be a number, got {v!r}") from None
        # counts stay floats unless whole, so the builders refuse 1.5 instead of truncating it
        return int(f) if f.is_integer() and key in COUNT_KEYS else f

    if ";" in value or key in ("temperatures", "lengths", "stage_lengths", "boundaries", "scales"):
        return [number(v) for v in value.split(";") if v]
    return number(value)


# Parameters that count sweeps (integers); the others are temperatures, scales and fractions.
COUNT_KEYS = ("sweeps", "lengths", "stage_lengths", "boundaries")


def check_equal_lengths(schedules: Sequence[Schedule], name: str = "schedules", hint: str = "") -> None:
    """Refuse schedules of unequal lengths for one anneal.

    One anneal runs every member for one number of sweeps; a shorter schedule would have to be
    padded with made-up temperatures, so this is the one rule the scene file and the command line
    share. ``name`` is what the message calls the schedules; ``hint`` says how to make them equal.

    Raises:
        ScheduleError: naming every schedule and its length.
    """
    if len({s.num_sweeps for s in schedules}) > 1:
        raise ScheduleError(f"{name}: the schedules of one anneal must have equal lengths, got "
                            + ", ".join(f"{s.label} = {s.num_sweeps} sweeps" for s in schedules)
                            + (f"; {hint}" if hint else ""))


# --------------------------------------------------------------------------- tables
def member_table(schedules: Sequence[Schedule], members: Sequence[int], dtype=np.float64) -> np.ndarray:
    """(S, B) temperature table: member ``b`` follows ``schedules[members[b]]``.

    Every schedule must have the same length S (one protocol has one length; pad a shorter
    schedule with a ``constant`` part with :func:`join`).
    """
    lengths = {s.num_sweeps for s in schedules}
    if len(lengths) != 1:
        raise ScheduleError("schedules: a batch needs schedules of equal length (sweeps); got "
                            + ", ".join(f"{s.label}: {s.num_sweeps}" for s in schedules)
                            + " (extend the shorter ones with join(..., constant(T, n)))")
    tables = [s.table(np.float64) for s in schedules]
    return np.stack([tables[int(m)] for m in members], axis=1).astype(dtype)


# --------------------------------------------------------------------------- units
def _mgd(diameter, density, length_unit, gravity):
    d = float(diameter) * float(length_unit)  # m
    mass = float(density) * 1000.0 * math.pi / 6.0 * d**3  # g/cm^3 -> kg/m^3
    return mass * float(gravity) * d


def temperature_from_beta(beta, diameter=0.75, *, density=THESIS_DENSITY, length_unit=INCH,
                          gravity=STANDARD_GRAVITY):
    """``T* = 1 / (beta m g d)`` from the thesis's ``beta`` [J^-1].

    Args:
        beta: ``1 / (k_B T)`` [J^-1].
        diameter: sphere diameter in ``length_unit`` (default inches, as in the thesis).
        density: [g/cm^3] (the thesis's implied 1.2334).
        length_unit: metres per length unit (0.0254 for inches).
        gravity: g [m/s^2].
    """
    return 1.0 / (np.asarray(beta, np.float64) * _mgd(diameter, density, length_unit, gravity))


def beta_from_temperature(temperature, diameter=0.75, *, density=THESIS_DENSITY, length_unit=INCH,
                          gravity=STANDARD_GRAVITY):
    """Inverse of :func:`temperature_from_beta`."""
    return 1.0 / (np.asarray(temperature, np.float64) * _mgd(diameter, density, length_unit, gravity))
