"""Size segregation in polydisperse and layered packings.

Species are the distinct diameters (values within a relative ``tolerance`` of each other are
one species). For each species the mean height ``h = z - d_i / 2`` of the centres above their
lowest possible position (a sphere resting on the floor has h = 0; this removes the trivial
offset that makes large spheres' centres sit higher even in a perfectly mixed monolayer) is
reported.

Segregation index
-----------------
    S = 2 (h_large - h_small) / (h_large + h_small),

the difference of the mean heights of the largest and the smallest species, normalised by
their average. S > 0: large spheres on top (Brazil-nut effect); S < 0: large spheres at the
bottom (e.g. the thesis's "layer" initial state); S ~ 0: mixed. |S| <= 2. S is NaN for a
single species.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ._inputs import check_positive, prepare_packings

__all__ = ["Segregation", "species_of", "segregation"]


def species_of(diameters, tolerance: float = 1e-6):
    """Group diameters into species.

    Args:
        diameters: ``(N,)`` positive diameters [length] (NaN entries get label -1).
        tolerance: relative tolerance for "the same diameter".

    Returns:
        ``(species_diameters (S,) ascending, labels (N,) int)``.
    """
    diameters = np.asarray(diameters, dtype=np.float64)
    tolerance = check_positive(tolerance, "tolerance")
    finite = np.isfinite(diameters)
    values = np.sort(diameters[finite])
    if len(values) == 0:
        return np.zeros(0), np.full(diameters.shape, -1)
    new_group = np.concatenate([[True], np.diff(values) > tolerance * values[1:]])
    group_of_sorted = np.cumsum(new_group) - 1
    species_diameters = np.array(
        [values[group_of_sorted == g].mean() for g in range(group_of_sorted[-1] + 1)]
    )
    labels = np.full(diameters.shape, -1)
    # Each value belongs to the last group starting at or below it.
    starts = values[new_group]
    labels[finite] = np.searchsorted(starts, diameters[finite], side="right") - 1
    return species_diameters, labels


class Segregation(NamedTuple):
    """Per-species heights and the segregation index. A single packing drops ``B``.

    Attributes:
        species_diameters: ``(S,)`` ascending [length].
        counts: ``(B, S)`` int spheres per species.
        mean_height: ``(B, S)`` mean ``z - d/2`` per species [length] (NaN if absent).
        index: ``(B,)`` segregation index S (see the module docstring).
    """

    species_diameters: np.ndarray
    counts: np.ndarray
    mean_height: np.ndarray
    index: np.ndarray


def segregation(
    positions, diameters, box, periodic=(True, True, False), active=None, tolerance: float = 1e-6
) -> Segregation:
    """Mean height per species and the segregation index.

    Args:
        positions: ``(N, 3)`` or ``(B, N, 3)`` [length].
        diameters: ``(N,)`` or ``(B, N)`` [length].
        box: ``(Lx, Ly, H)`` [length].
        periodic: three bools.
        active: optional bool mask.
        tolerance: relative tolerance grouping diameters into species.

    Returns:
        :class:`Segregation`.

    Example:
        >>> import numpy as np
        >>> positions = np.array([[1.0, 1.0, 1.0], [3.0, 1.0, 2.5]])  # large below small
        >>> result = segregation(positions, [2.0, 1.0], (4.0, 4.0, 10.0))
        >>> float(result.index)  # h_large = 0, h_small = 2: S = 2 (0 - 2) / 2
        -2.0
    """
    packings = prepare_packings(positions, diameters, box, periodic, active)
    species_diameters, labels = species_of(
        np.where(packings.active, packings.diameters, np.nan), tolerance
    )
    num_species = len(species_diameters)
    height = packings.positions[..., 2] - 0.5 * packings.diameters
    counts = np.zeros((packings.num_members, num_species), dtype=int)
    mean_height = np.full((packings.num_members, num_species), np.nan)
    for s in range(num_species):
        mask = packings.active & (labels == s)
        counts[:, s] = mask.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean_height[:, s] = np.where(mask, height, 0.0).sum(axis=1) / counts[:, s]
    if num_species >= 2:
        large, small = mean_height[:, -1], mean_height[:, 0]
        with np.errstate(invalid="ignore", divide="ignore"):
            index = 2.0 * (large - small) / (large + small)
    else:
        index = np.full(packings.num_members, np.nan)
    u = packings.unbatch
    return Segregation(species_diameters, u(counts), u(mean_height), u(index))
