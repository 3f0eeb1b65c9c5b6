"""Validation and batch handling shared by every analysis function.

Every public analysis function accepts one packing or a batch of packings:

* ``positions``: ``(N, 3)`` or ``(B, N, 3)`` float array [length]; z is vertical.
* ``diameters``: ``(N,)`` (shared by all members) or ``(B, N)`` float array [length].
* ``box``: ``(Lx, Ly, H)`` [length]. For a slab (``periodic[2]`` False) ``H`` only bounded the
  initial insertion; the bed top is measured from the positions.
* ``periodic``: three booleans. ``(True, True, False)`` is the slab on a hard floor at z = 0;
  ``(True, True, True)`` is a fully periodic bulk box.
* ``active``: optional ``(N,)`` or ``(B, N)`` bool mask. Inactive (padding) slots are ignored
  everywhere; they may hold NaN.

Bad input raises ``ValueError`` whose message starts with the offending parameter's name.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = [
    "Member",
    "Packings",
    "check_non_negative",
    "check_positive",
    "prepare_packings",
    "scatter",
    "wrap_periodic",
]


class Member(NamedTuple):
    """The active spheres of one batch member.

    Attributes:
        positions: ``(n, 3)`` float64 [length], wrapped into ``[0, L)`` on periodic axes.
        diameters: ``(n,)`` float64 [length].
        index: ``(n,)`` int, the slot of each sphere in the padded ``(N,)`` arrays.
    """

    positions: np.ndarray
    diameters: np.ndarray
    index: np.ndarray


class Packings(NamedTuple):
    """A validated batch of packings (always with a leading batch axis).

    Attributes:
        positions: ``(B, N, 3)`` float64 [length] (periodic axes wrapped into ``[0, L)``).
        diameters: ``(B, N)`` float64 [length].
        box: ``(3,)`` float64 [length].
        periodic: three Python bools.
        active: ``(B, N)`` bool.
        batched: whether the caller passed a batch (results keep the batch axis only then).
        reference_diameter: the unit d [length] used for options and outputs "in units of d":
            the caller's value, or the mean diameter of all active spheres.
    """

    positions: np.ndarray
    diameters: np.ndarray
    box: np.ndarray
    periodic: tuple
    active: np.ndarray
    batched: bool
    reference_diameter: float

    @property
    def num_members(self) -> int:
        return self.positions.shape[0]

    @property
    def num_slots(self) -> int:
        return self.positions.shape[1]

    @property
    def is_slab(self) -> bool:
        """True when z is not periodic (hard floor at z = 0, free top)."""
        return not self.periodic[2]

    def member(self, b: int) -> Member:
        """Return the active spheres of member ``b``."""
        index = np.flatnonzero(self.active[b])
        return Member(self.positions[b, index], self.diameters[b, index], index)

    def unbatch(self, value):
        """Drop the leading batch axis when the caller passed a single packing."""
        return value if self.batched else value[0]


def _as_float_array(value, name: str) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name}: cannot convert to a float array ({error})") from None
    return array


def wrap_periodic(positions: np.ndarray, box: np.ndarray, periodic) -> np.ndarray:
    """Wrap coordinates on periodic axes into ``[0, L)``.

    Args:
        positions: ``(..., 3)`` float array [length].
        box: ``(3,)`` box lengths [length].
        periodic: three bools.

    Returns:
        A wrapped copy of ``positions``.
    """
    wrapped = np.array(positions, dtype=np.float64, copy=True)
    for axis in range(3):
        if periodic[axis]:
            length = box[axis]
            coordinate = np.mod(wrapped[..., axis], length)
            # np.mod can return exactly L for tiny negative inputs; [0, L) is needed by the
            # cell-based consumers (pyvoro, column binning).
            coordinate[coordinate >= length] -= length
            wrapped[..., axis] = coordinate
    return wrapped


def prepare_packings(
    positions,
    diameters,
    box,
    periodic=(True, True, False),
    active=None,
    reference_diameter=None,
    min_spheres: int = 1,
) -> Packings:
    """Validate the common inputs and bring them to batch form.

    Args:
        positions: ``(N, 3)`` or ``(B, N, 3)`` float array [length].
        diameters: ``(N,)`` or ``(B, N)`` float array [length].
        box: ``(3,)`` box lengths [length].
        periodic: three bools.
        active: optional ``(N,)`` or ``(B, N)`` bool mask.
        reference_diameter: optional unit d [length]; default the mean active diameter.
        min_spheres: the fewest active spheres each member must have.

    Returns:
        A :class:`Packings`.

    Raises:
        ValueError: naming the parameter, for wrong shapes, NaN/inf, non-positive sizes.
    """
    positions = _as_float_array(positions, "positions")
    if positions.ndim not in (2, 3) or positions.shape[-1] != 3:
        raise ValueError(f"positions: expected shape (N, 3) or (B, N, 3), got {positions.shape}")
    batched = positions.ndim == 3
    if not batched:
        positions = positions[None]
    num_members, num_slots, _ = positions.shape
    if num_slots == 0 or num_members == 0:
        raise ValueError(f"positions: empty array of shape {positions.shape}")

    diameters = _as_float_array(diameters, "diameters")
    if diameters.shape == (num_slots,):
        diameters = np.broadcast_to(diameters, (num_members, num_slots))
    elif diameters.shape != (num_members, num_slots):
        raise ValueError(
            f"diameters: expected shape ({num_slots},) or ({num_members}, {num_slots}) "
            f"to match positions {positions.shape}, got {diameters.shape}"
        )

    box = _as_float_array(box, "box")
    if box.shape != (3,) or not np.all(np.isfinite(box)) or np.any(box <= 0):
        raise ValueError(f"box: expected 3 positive finite lengths (Lx, Ly, H), got {box!r}")

    periodic_array = np.asarray(periodic)
    if periodic_array.shape != (3,) or periodic_array.dtype.kind not in "bi":
        raise ValueError(f"periodic: expected 3 booleans, got {periodic!r}")
    if periodic_array.dtype.kind == "i" and not np.all(np.isin(periodic_array, (0, 1))):
        raise ValueError(f"periodic: expected 3 booleans, got {periodic!r}")
    periodic = tuple(bool(flag) for flag in periodic_array)

    if active is None:
        active = np.ones((num_members, num_slots), dtype=bool)
    else:
        active = np.asarray(active)
        if active.dtype.kind not in "bi" or (
            active.dtype.kind == "i" and not np.all(np.isin(active, (0, 1)))
        ):
            raise ValueError(f"active: expected a boolean mask, got dtype {active.dtype}")
        active = active.astype(bool)
        if active.shape == (num_slots,):
            active = np.broadcast_to(active, (num_members, num_slots))
        elif active.shape != (num_members, num_slots):
            raise ValueError(
                f"active: expected shape ({num_slots},) or ({num_members}, {num_slots}), "
                f"got {active.shape}"
            )
        active = np.array(active, dtype=bool)

    bad_positions = active & ~np.all(np.isfinite(positions), axis=-1)
    if bad_positions.any():
        b, i = np.argwhere(bad_positions)[0]
        raise ValueError(
            f"positions: NaN or inf in {int(bad_positions.sum())} active slot(s), "
            f"first at member {b}, slot {i}"
        )
    bad_diameters = active & ~(np.isfinite(diameters) & (diameters > 0))
    if bad_diameters.any():
        b, i = np.argwhere(bad_diameters)[0]
        raise ValueError(
            f"diameters: must be positive and finite for active spheres; "
            f"member {b}, slot {i} has {diameters[b, i]!r}"
        )
    counts = active.sum(axis=1)
    if np.any(counts < min_spheres):
        b = int(np.argmin(counts))
        raise ValueError(
            f"active: member {b} has {int(counts[b])} active sphere(s); "
            f"this analysis needs at least {min_spheres}"
        )

    if reference_diameter is None:
        reference_diameter = float(np.mean(diameters[active]))
    else:
        try:
            reference_diameter = float(reference_diameter)
        except (TypeError, ValueError):
            raise ValueError(
                f"reference_diameter: expected a positive number, got {reference_diameter!r}"
            ) from None
        if not np.isfinite(reference_diameter) or reference_diameter <= 0:
            raise ValueError(
                f"reference_diameter: expected a positive number, got {reference_diameter!r}"
            )

    positions = wrap_periodic(np.where(active[..., None], positions, 0.0), box, periodic)
    diameters = np.where(active, diameters, np.nan)
    return Packings(positions, diameters, box, periodic, active, batched, reference_diameter)


def scatter(values: np.ndarray, index: np.ndarray, num_slots: int, fill=np.nan) -> np.ndarray:
    """Place per-active-sphere ``values`` (n, ...) back into padded ``(num_slots, ...)``."""
    values = np.asarray(values)
    out = np.full((num_slots,) + values.shape[1:], fill, dtype=np.result_type(values, fill))
    out[index] = values
    return out


def check_positive(value, name: str) -> float:
    """Return ``value`` as a float, or raise ValueError naming ``name`` unless positive."""
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a positive number, got {value!r}") from None
    if not np.isfinite(value) or value <= 0:
        raise ValueError(f"{name}: expected a positive number, got {value!r}")
    return value


def check_non_negative(value, name: str) -> float:
    """Return ``value`` as a float, or raise ValueError naming ``name`` if negative."""
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a non-negative number, got {value!r}") from None
    if not np.isfinite(value) or value < 0:
        raise ValueError(f"{name}: expected a non-negative number, got {value!r}")
    return value
