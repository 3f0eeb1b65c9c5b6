"""The ``Scene``: an immutable, validated description of one physical set-up.

Axes: **z is vertical** (gravity along -z, hard floor at z = 0). The thesis (Park 1990) calls its
vertical axis y; every thesis quantity quoted as "y" is hsjax's z.

Units. Lengths are in the user's unit (the thesis scene uses inches). Masses are relative to
``m_ref``, the mass of a sphere of the reference diameter ``d_ref`` (by default the largest
diameter); by default ``m_i = (d_i / d_ref)^3`` (equal density). The reduced temperature is
``T* = kT / (m_ref g d_ref)`` and the potential energy is reported in units of ``m_ref g d_ref``:

    U = gravity_strength * sum_i (m_i / m_ref) * z_i / d_ref.

``gravity_strength`` (default 1) rescales g at fixed ``T*``; an upward move ``dz`` of sphere i is
accepted with probability ``exp(-gravity_strength * (m_i/m_ref) * (dz/d_ref) / T*)``, so the
barometric decay length of species i is ``T* d_ref m_ref / (gravity_strength m_i)``.
``T* = 0`` is the athermal limit: only moves with ``dU <= 0`` are accepted, exactly the
thesis's ``beta = 1e30`` rule.

Static fields (part of the pytree structure; changing one recompiles) decide what is traced: the
gravity term, which walls exist, a scalar contact distance (monodisperse) versus per-sphere
diameters (polydisperse), acceptance randomness (thermal) versus the plain downhill test
(athermal), the dtype and the sweep strategy. Leaves are the physics values one may sweep over
without recompiling: box, diameters, masses, temperature, maximum move, gravity strength, ceiling
height.

Construct with :meth:`Scene.create`, which validates every field before anything is compiled and
raises :class:`SceneError` (a ``ValueError``) naming the field and its valid range.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import os
from typing import Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from .settings import DTYPES, NEIGHBOUR_LISTS, STRATEGIES, SamplerOptions

__all__ = ["Scene", "SceneError", "STRATEGIES", "DTYPES", "thesis_scene", "physical_memory_bytes",
           "check_allocation", "limit_cell_counts", "MAX_CELLS_PER_SPHERE", "MIN_CELL_LIMIT"]

SQRT3 = math.sqrt(3.0)
# Densest packing of equal spheres: no container holds more sphere volume than this fraction.
MAX_PACKING_FRACTION = math.pi / (3.0 * math.sqrt(2.0))


# Cell grids (insertion, neighbour list, checkerboard) hold at most max(MIN_CELL_LIMIT,
# MAX_CELLS_PER_SPHERE * N) cells: past that almost every cell is empty, and a tiny diameter in a
# large box would otherwise ask for (L / d)^3 cells (17 PiB for d = 1e-5 in a 2 x 2 x 4 box).
# Cells larger than the cutoff are still correct, only coarser.
MAX_CELLS_PER_SPHERE = 64
MIN_CELL_LIMIT = 2**18
# float32 trial moves must span at least this many representable steps of the largest coordinate.
MIN_MOVE_RESOLUTION_STEPS = 16


class SceneError(ValueError):
    """Invalid scene parameter; the message names the field and the valid range."""


def physical_memory_bytes() -> int | None:
    """This machine's physical memory [bytes], or None where the OS does not say."""
    try:
        pages, page_size = os.sysconf("SC_PHYS_PAGES"), os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):
        return None
    if pages <= 0 or page_size <= 0:
        return None
    return int(pages) * int(page_size)


def _gib(nbytes: float) -> str:
    return f"{nbytes / 2**30:.3g} GiB"


def check_allocation(field: str, nbytes: float, advice: str) -> None:
    """Raise :class:`SceneError` naming ``field`` when ``nbytes`` exceed the machine's memory.

    Called with the size estimated from the shapes *before* an array is allocated, so an
    impossible request is one clear line instead of a MemoryError (or the OS killing the run).

    Args:
        field: the parameter or structure the user can change (e.g. ``"neighbour capacity"``).
        nbytes: the estimated size [bytes].
        advice: what to change, appended to the message.
    """
    memory = physical_memory_bytes()
    if memory is not None and nbytes > memory:
        _fail(field, f"needs about {_gib(nbytes)}, more than this machine's {_gib(memory)} of memory; "
              f"{advice}")


def limit_cell_counts(counts, num_spheres: int):
    """Cells per axis with their product cut to ``max(MIN_CELL_LIMIT, MAX_CELLS_PER_SPHERE N)``.

    The largest count is halved until the grid fits, so cells only grow (never below the side the
    caller asked for): a cell list stays exact, it just offers more candidates per cell. Grids
    already within the limit come back unchanged (existing scenes keep their grids).
    """
    counts = [max(1, int(c)) for c in counts]
    limit = max(MIN_CELL_LIMIT, MAX_CELLS_PER_SPHERE * int(num_spheres))
    while math.prod(counts) > limit:
        axis = counts.index(max(counts))
        counts[axis] = max(1, counts[axis] // 2)
    return counts


def _fail(field: str, message: str):
    raise SceneError(f"{field}: {message}")


def _finite_number(field: str, value, *, low=None, low_inclusive=True, high=None, high_inclusive=True):
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        _fail(field, f"expected a real number, got {value!r} ({type(value).__name__})")
    value = float(value)
    if not math.isfinite(value):
        _fail(field, f"must be finite, got {value!r}")
    if low is not None and (value < low or (value == low and not low_inclusive)):
        bracket = "[" if low_inclusive else "("
        _fail(field, f"must be in {bracket}{low:g}, {'inf' if high is None else f'{high:g}'}), got {value:g}")
    if high is not None and (value > high or (value == high and not high_inclusive)):
        bracket = "]" if high_inclusive else ")"
        _fail(field, f"must be <= {high:g}{'' if high_inclusive else ' (strictly)'} {bracket}, got {value:g}")
    return value


@dataclasses.dataclass(frozen=True)
class Scene:
    """A validated physical set-up (build it with :meth:`Scene.create`).

    Leaves (traced; vmappable; changing them does not recompile):
        box: (3,) ``(Lx, Ly, H)`` [length]; ``H`` bounds the initial insertion (the top is free
            unless there is a ceiling).
        diameters: (N,) [length].
        masses: (N,) mass relative to ``m_ref`` [1].
        temperature: () reduced temperature ``T* = kT / (m_ref g d_ref)``.
        max_move: () half-side ``delta`` of the cubic trial displacement [length].
        gravity_strength: () multiplies g at fixed ``T*`` [1].
        ceiling_height: () height of the hard ceiling [length] (ignored without a ceiling).
        reference_diameter: () ``d_ref`` [length].

    Static fields (compile-time switches):
        num_spheres, periodic, has_ceiling, has_gravity, thermal, monodisperse, dtype, strategy,
        neighbour_skin (Verlet skin [length]), cell_grid (checkerboard cells per axis),
        neighbour_list (``"auto"``, ``"verlet"`` or ``"all_pairs"``: how the sequential kernel
        finds the spheres a trial may hit; see :func:`hsjax.neighbours.allocate`).
    """

    box: jax.Array
    diameters: jax.Array
    masses: jax.Array
    temperature: jax.Array
    max_move: jax.Array
    gravity_strength: jax.Array
    ceiling_height: jax.Array
    reference_diameter: jax.Array
    num_spheres: int = dataclasses.field(metadata=dict(static=True), default=1)
    periodic: Tuple[bool, bool, bool] = dataclasses.field(
        metadata=dict(static=True), default=(True, True, False)
    )
    has_ceiling: bool = dataclasses.field(metadata=dict(static=True), default=False)
    has_gravity: bool = dataclasses.field(metadata=dict(static=True), default=True)
    thermal: bool = dataclasses.field(metadata=dict(static=True), default=False)
    monodisperse: bool = dataclasses.field(metadata=dict(static=True), default=True)
    dtype: str = dataclasses.field(metadata=dict(static=True), default="float32")
    strategy: str = dataclasses.field(metadata=dict(static=True), default="sequential")
    neighbour_skin: float = dataclasses.field(metadata=dict(static=True), default=0.0)
    cell_grid: Tuple[int, int, int] = dataclasses.field(metadata=dict(static=True), default=(1, 1, 1))
    neighbour_list: str = dataclasses.field(metadata=dict(static=True), default="auto")

    # ------------------------------------------------------------------ construction
    @classmethod
    def create(
        cls,
        n: int,
        box: Sequence[float],
        diameter: Optional[float] = None,
        *,
        diameters: Optional[Sequence[float]] = None,
        periodic: Sequence[bool] = (True, True, False),
        ceiling=None,
        gravity: bool = True,
        gravity_strength: float = 1.0,
        temperature: float = 0.0,
        thermal: Optional[bool] = None,
        max_move: Optional[float] = None,
        masses: Optional[Sequence[float]] = None,
        reference_diameter: Optional[float] = None,
        dtype: str = "float32",
        strategy: str = "sequential",
        neighbour_skin: Optional[float] = None,
        neighbour_list: str = "auto",
    ) -> "Scene":
        """Validate the parameters and build a scene.

        Args:
            n: number of spheres, >= 1.
            box: ``(Lx, Ly, H)`` [length], each finite and > 0.
            diameter: one diameter for all spheres (monodisperse) [length].
            diameters: (n,) per-sphere diameters (polydisperse); exclusive with ``diameter``.
            periodic: ``(x, y, z)`` booleans. A non-periodic x or y has hard side walls at 0 and L;
                a non-periodic z has the hard floor at 0. ``z`` periodic is the bulk box: no floor,
                no gravity, no ceiling.
            ceiling: ``None``/``False`` (free top) or the height of a hard ceiling [length].
            gravity: compile the gravity term in.
            gravity_strength: >= 0, rescales g at fixed ``T*``.
            temperature: ``T* >= 0``; 0 is athermal (accept only ``dU <= 0``).
            thermal: force acceptance randomness on (needed to anneal from T* > 0 down to 0 in
                one compiled scene); default ``temperature > 0``.
            max_move: ``delta`` in ``(0, d_min / 2]``; default ``d_ref / 6`` (the thesis).
            masses: (n,) masses relative to ``m_ref``; default ``(d_i / d_ref)^3``.
            reference_diameter: ``d_ref``; default the largest diameter.
            dtype: ``"float32"`` (default) or ``"float64"`` (needs ``jax_enable_x64``).
            strategy: ``"sequential"`` (the thesis's sphere-by-sphere sweep) or ``"checkerboard"``.
            neighbour_skin: Verlet skin [length], > ``2 sqrt(3) delta (1 + 1e-4)``; default
                ``2 sqrt(3) delta + 0.3 d_max`` with gravity, ``+ 1.0 d_max`` without (a fluid).
            neighbour_list: ``"verlet"`` (a Verlet list through a cell list), ``"all_pairs"`` (no
                list: every trial is tested against every sphere, nothing is ever rebuilt;
                sequential only) or ``"auto"`` (default: all pairs for small sequential scenes
                that are mobile or batched, :func:`hsjax.neighbours.auto_all_pairs`).

        Raises:
            SceneError: naming the offending field and its valid range.
        """
        if isinstance(n, bool) or not isinstance(n, numbers.Integral):
            _fail("n", f"expected an integer >= 1, got {n!r}")
        n = int(n)
        if n < 1:
            _fail("n", f"must be >= 1, got {n}")
        # Diameters and masses are built in float64 on the host, then copied to the device.
        check_allocation("n", 32.0 * n, f"{n} spheres cannot be described on this machine; use fewer")

        box = _vector3("box", box)

        if isinstance(periodic, (str, bytes)) or len(tuple(periodic)) != 3:
            _fail("periodic", f"expected three booleans (x, y, z), got {periodic!r}")
        periodic = tuple(periodic)
        for axis, flag in zip("xyz", periodic):
            if not isinstance(flag, (bool, np.bool_)):
                _fail("periodic", f"entry for {axis} must be true/false, got {flag!r}")
        periodic = tuple(bool(p) for p in periodic)

        if diameter is not None and diameters is not None:
            _fail("diameter", "give either diameter (one value) or diameters (one per sphere), not both")
        if diameter is None and diameters is None:
            _fail("diameter", "missing: give diameter (one value) or diameters (one per sphere)")
        if diameters is None:
            d = _finite_number("diameter", diameter, low=0.0, low_inclusive=False)
            diam = np.full(n, d, dtype=np.float64)
        else:
            diam = _array("diameters", diameters, n)
            if np.any(diam <= 0):
                _fail("diameters", f"every entry must be > 0; smallest is {diam.min():g}")
        d_max = float(diam.max())
        d_min = float(diam.min())
        monodisperse = bool(np.all(diam == diam[0]))

        if reference_diameter is None:
            d_ref = d_max
        else:
            d_ref = _finite_number("reference_diameter", reference_diameter, low=0.0, low_inclusive=False)

        if masses is None:
            mass = (diam / d_ref) ** 3
        else:
            mass = _array("masses", masses, n)
            if np.any(mass <= 0):
                _fail("masses", f"every entry must be > 0; smallest is {mass.min():g}")
        if monodisperse and not np.all(mass == mass[0]):
            monodisperse = False

        if not isinstance(gravity, (bool, np.bool_)):
            _fail("gravity", f"expected true or false, got {gravity!r}")
        gravity = bool(gravity)
        g_strength = _finite_number("gravity_strength", gravity_strength, low=0.0)
        t_star = _finite_number("temperature", temperature, low=0.0)
        if thermal is None:
            thermal = t_star > 0.0
        elif not isinstance(thermal, (bool, np.bool_)):
            _fail("thermal", f"expected true or false, got {thermal!r}")
        thermal = bool(thermal)
        if not thermal and t_star > 0.0:
            _fail("thermal", f"an athermal scene needs temperature 0, got temperature={t_star:g}")

        if ceiling is None or ceiling is False:
            has_ceiling, ceiling_h = False, float(box[2])
        elif ceiling is True:
            has_ceiling, ceiling_h = True, float(box[2])
        else:
            has_ceiling = True
            ceiling_h = _finite_number("ceiling", ceiling, low=0.0, low_inclusive=False)

        if periodic[2]:
            if gravity:
                _fail("gravity", "a box periodic in z has no floor to carry weight: set gravity = false "
                      "or periodic = [x, y, false]")
            if has_ceiling:
                _fail("ceiling", "a box periodic in z cannot have a ceiling: set ceiling = false or "
                      "periodic = [x, y, false]")
        if has_ceiling and ceiling_h < d_max:
            _fail("ceiling", f"must be >= the largest diameter {d_max:g} so a sphere fits between floor "
                  f"and ceiling, got {ceiling_h:g}")

        if max_move is None:
            delta = d_ref / 6.0
        else:
            delta = _finite_number("max_move", max_move, low=0.0, low_inclusive=False)
        if delta > 0.5 * d_min:
            _fail("max_move", f"must be in (0, {0.5 * d_min:g}] (half the smallest diameter), got {delta:g}")

        if dtype == "float32":
            # A float32 coordinate near L is stored to spacing(L); a trial move spanning only a few
            # such steps is rounded to a handful of values (or to nothing), silently changing
            # the dynamics. Refuse it before anything is built.
            extent = max(max(box), ceiling_h if has_ceiling else 0.0)
            resolution = float(np.spacing(np.float32(extent)))
            if delta < MIN_MOVE_RESOLUTION_STEPS * resolution:
                _fail("max_move", f"{delta:g} is under {MIN_MOVE_RESOLUTION_STEPS} float32 steps of the "
                      f"coordinates (a coordinate near {extent:g} is stored to {resolution:.3g}), so trial "
                      f"moves would be rounded away; use dtype float64, a larger diameter/max_move, or a "
                      f"smaller box")
        for axis, name in enumerate("xyz"):
            if box[axis] < d_max:
                _fail("box", f"L{name} = {box[axis]:g} is narrower than the largest sphere (d = {d_max:g})")

        # The Verlet list must stay valid over a whole sweep: 2 * (drift) + 2 sqrt(3) delta <= skin.
        # No box-size condition is needed beyond L >= d_max: the minimum-image distance is a metric
        # on the torus, so the Verlet argument holds for any periodic side, and the closest image
        # is the one that can overlap.
        # (A relative margin of 1e-4 above the bound keeps the in-sweep check free of rounding.)
        minimum_skin = 2.0 * SQRT3 * delta * (1.0 + 1e-4)
        if neighbour_skin is None:
            # A bed under gravity drifts slowly: 0.3 d_max of slack keeps K small. A scene without
            # gravity is a fluid whose spheres keep diffusing: with 0.3 d_max it rebuilds before
            # every sweep (a build costs ~50 sweeps' worth of trials), and 1.0 d_max measured
            # ~3.7x faster per trial at packing fraction 0.5 (experiments/bench_suite.py).
            skin = 2.0 * SQRT3 * delta + (0.3 if gravity else 1.0) * d_max
        else:
            skin = _finite_number("neighbour_skin", neighbour_skin, low=minimum_skin, low_inclusive=False)

        if dtype not in DTYPES:
            _fail("dtype", f"must be one of {DTYPES}, got {dtype!r}")
        if dtype == "float64" and not jax.config.read("jax_enable_x64"):
            _fail("dtype", "float64 needs 64-bit JAX: call hsjax.enable_x64() (or set JAX_ENABLE_X64=1) "
                  "before building the scene")
        if strategy not in STRATEGIES:
            _fail("strategy", f"must be one of {STRATEGIES}, got {strategy!r}")
        if strategy == "checkerboard":
            for axis in range(3):
                if periodic[axis] and box[axis] < 2.0 * d_max:
                    _fail("strategy", f"checkerboard needs L{'xyz'[axis]} >= 2 d_max = {2 * d_max:g} on "
                          f"periodic axes, got {box[axis]:g}")

        if neighbour_list not in NEIGHBOUR_LISTS:
            _fail("neighbour_list", f"must be one of {NEIGHBOUR_LISTS}, got {neighbour_list!r}")
        if neighbour_list == "all_pairs" and strategy != "sequential":
            _fail("neighbour_list", f"'all_pairs' exists for strategy 'sequential' only, got strategy {strategy!r}")
        cell_grid = _cell_grid(box, periodic, d_max, has_ceiling, ceiling_h, n)

        insertion_height = min(box[2], ceiling_h) if has_ceiling else box[2]
        box_volume = box[0] * box[1] * insertion_height
        sphere_volume = float(np.sum(np.pi / 6.0 * diam**3))
        if sphere_volume > MAX_PACKING_FRACTION * box_volume:
            _fail("n", f"{n} spheres have volume {sphere_volume:g}, more than a box of volume "
                  f"{box_volume:g} can hold (at most {MAX_PACKING_FRACTION:.4f} of it)")

        fdtype = jnp.float64 if dtype == "float64" else jnp.float32
        return cls(
            box=jnp.asarray(box, fdtype),
            diameters=jnp.asarray(diam, fdtype),
            masses=jnp.asarray(mass, fdtype),
            temperature=jnp.asarray(t_star, fdtype),
            max_move=jnp.asarray(delta, fdtype),
            gravity_strength=jnp.asarray(g_strength, fdtype),
            ceiling_height=jnp.asarray(ceiling_h, fdtype),
            reference_diameter=jnp.asarray(d_ref, fdtype),
            num_spheres=n,
            periodic=periodic,
            has_ceiling=has_ceiling,
            has_gravity=gravity,
            thermal=thermal,
            monodisperse=monodisperse,
            dtype=dtype,
            strategy=strategy,
            neighbour_skin=float(skin),
            cell_grid=cell_grid,
            neighbour_list=neighbour_list,
        )

    # ------------------------------------------------------------------ helpers
    @property
    def float_dtype(self):
        """The JAX float dtype of this scene's arrays."""
        return jnp.float64 if self.dtype == "float64" else jnp.float32

    @property
    def max_diameter(self) -> float:
        """Largest diameter (host float) [length]."""
        return float(np.max(np.asarray(self.diameters)))

    @property
    def has_floor(self) -> bool:
        """A hard floor at z = 0 exists unless z is periodic."""
        return not self.periodic[2]

    @property
    def insertion_height(self) -> float:
        """Height of the region used for the initial configuration [length]."""
        height = float(self.box[2])
        if self.has_ceiling:
            height = min(height, float(self.ceiling_height))
        return height

    def to_dict(self) -> dict:
        """JSON-friendly description (used in outputs and checkpoints)."""
        diam = np.asarray(self.diameters, dtype=np.float64)
        out = dict(
            n=self.num_spheres,
            box=[float(v) for v in np.asarray(self.box)],
            periodic=list(self.periodic),
            ceiling=float(self.ceiling_height) if self.has_ceiling else False,
            gravity=self.has_gravity,
            gravity_strength=float(self.gravity_strength),
            temperature=float(self.temperature),
            thermal=self.thermal,
            max_move=float(self.max_move),
            reference_diameter=float(self.reference_diameter),
            dtype=self.dtype,
            strategy=self.strategy,
            neighbour_skin=self.neighbour_skin,
            neighbour_list=self.neighbour_list,
        )
        if self.monodisperse:
            out["diameter"] = float(diam[0])
        else:
            out["diameters"] = [float(v) for v in diam]
            out["masses"] = [float(v) for v in np.asarray(self.masses, dtype=np.float64)]
        return out

    # The sampler's choices (hsjax.settings.SamplerOptions): what runs the physics, not the physics.
    SAMPLER_FIELDS = ("strategy", "dtype", "neighbour_list", "neighbour_skin")

    def physics_dict(self) -> dict:
        """:meth:`to_dict` without the sampler's choices (:meth:`sampler_options`)."""
        return {k: v for k, v in self.to_dict().items() if k not in self.SAMPLER_FIELDS}

    def sampler_options(self):
        """The sampler's choices: a :class:`hsjax.settings.SamplerOptions`."""
        return SamplerOptions(strategy=self.strategy, dtype=self.dtype, neighbour_list=self.neighbour_list,
                              neighbour_skin=self.neighbour_skin)

    def with_options(self, options) -> "Scene":
        """The same physics run by other sampler options (a :class:`~hsjax.settings.SamplerOptions`,
        or a dict of some of its keys); a skin of None is the default for the scene's ``max_move``."""
        changes = options.to_dict() if hasattr(options, "to_dict") else dict(options)
        unknown = set(changes) - set(self.SAMPLER_FIELDS)
        if unknown:
            _fail(sorted(unknown)[0], f"not a sampler option; those are {list(self.SAMPLER_FIELDS)}")
        return self.replace(**changes)

    def replace(self, **changes) -> "Scene":
        """A new validated scene with some constructor arguments changed (``Scene.create`` names)."""
        spec = self.to_dict()
        spec.update(changes)
        if "diameters" in changes and "diameter" not in changes:
            spec.pop("diameter", None)
        if "diameter" in changes:
            spec.pop("diameters", None)
            spec.pop("masses", None)
        if "max_move" in changes and "neighbour_skin" not in changes:
            spec.pop("neighbour_skin")
        if "temperature" in changes and "thermal" not in changes:
            spec.pop("thermal")
        n = spec.pop("n")
        box = spec.pop("box")
        return Scene.create(n, box, **spec)


jax.tree_util.register_dataclass(
    Scene,
    data_fields=[
        "box",
        "diameters",
        "masses",
        "temperature",
        "max_move",
        "gravity_strength",
        "ceiling_height",
        "reference_diameter",
    ],
    meta_fields=[
        "num_spheres",
        "periodic",
        "has_ceiling",
        "has_gravity",
        "thermal",
        "monodisperse",
        "dtype",
        "strategy",
        "neighbour_skin",
        "cell_grid",
        "neighbour_list",
    ],
)


def _cell_grid(box, periodic, d_max, has_ceiling, ceiling_h, num_spheres):
    """Checkerboard cells per axis: side >= d_max (with a margin), an even count on periodic axes.

    Same-colour active cells are then at least one full cell (>= d_max) apart, so spheres that stay
    inside their active cells cannot touch each other. On a non-periodic axis the end cells are
    open-ended (everything below the first boundary or above the last belongs to the end cell).
    At most :func:`limit_cell_counts` cells (larger cells keep that guarantee).
    """
    counts = []
    for axis in range(3):
        length = box[axis]
        if axis == 2 and not periodic[2]:
            length = min(box[2], ceiling_h) if has_ceiling else box[2]
        counts.append(max(1, int(math.floor(length / (d_max * (1.0 + 1e-6))))))
    grid = []
    for axis, count in enumerate(limit_cell_counts(counts, num_spheres)):
        if periodic[axis]:
            count -= count % 2
            count = max(count, 2)
        grid.append(int(count))
    return tuple(grid)


def _vector3(field, value):
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 3:
        _fail(field, f"expected three numbers (Lx, Ly, H), got {value!r}")
    return [
        _finite_number(f"{field}[{i}]", v, low=0.0, low_inclusive=False) for i, v in enumerate(value)
    ]


def _array(field, value, n):
    if isinstance(value, (str, bytes)):
        _fail(field, f"expected {n} numbers, got a string")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        _fail(field, f"expected {n} numbers, got {value!r}")
    if arr.shape != (n,):
        _fail(field, f"expected shape ({n},) (one per sphere), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        _fail(field, "every entry must be finite (no NaN or inf)")
    return arr


def thesis_scene(**overrides) -> Scene:
    """The thesis's default pour scene (Park 1990, Table 3.1; docs/thesis.md).

    N = 1000 spheres of d = 0.3 (inches) on a 3.0 x 3.0 floor, insertion height 5.0, periodic in
    x and y, hard floor, free top, ``delta = d / 6``, athermal (``beta = 1e30`` in the thesis).
    """
    spec = dict(n=1000, box=(3.0, 3.0, 5.0), diameter=0.3, max_move=0.05, temperature=0.0)
    spec.update(overrides)
    n = spec.pop("n")
    box = spec.pop("box")
    return Scene.create(n, box, **spec)
