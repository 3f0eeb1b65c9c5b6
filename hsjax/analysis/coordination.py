"""Coordination numbers within separation tolerances, with optional rattler removal.

Sphere j is a neighbour ("contact") of sphere i at tolerance ``t`` when their centre distance
is at most ``t * (d_i + d_j) / 2`` (polydisperse-aware; ``t d`` for equal spheres). The thesis
used 1.01, 1.05 and 1.10; its histogram dropped spheres with 0 or more than
12 contacts, whereas here the full distribution is returned.

Counts run over all spheres and periodic images (x, y for a slab; z too for a periodic box);
statistics are taken over the spheres whose centres lie in the analysed height region
(default: the bulk region of :mod:`hsjax.analysis.packing`).

Rattlers. With ``remove_rattlers=True`` spheres with fewer than ``min_contacts`` (4) contacts
are removed, their contacts no longer count for their neighbours, and this is repeated until no
sphere changes. Only spheres inside the analysed region can be removed: in a slab the spheres
outside it (near the floor and the free surface) form a fixed frame, because a free surface
always has under-coordinated spheres and removing them would peel the bed layer by layer. For a
fully periodic box the region is the whole box and the procedure is the usual one.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ._inputs import prepare_packings
from ._parallel import for_each_member
from .neighbours import neighbour_pairs
from .packing import region_bounds

__all__ = ["Coordination", "coordination_numbers", "find_rattlers", "THESIS_TOLERANCES"]

#: The thesis's separation tolerances, in units of the contact distance.
THESIS_TOLERANCES = (1.01, 1.05, 1.10)


class Coordination(NamedTuple):
    """Coordination statistics. A single packing drops the leading ``B`` axis.

    Attributes:
        tolerances: ``(T,)`` separation tolerances.
        counts: ``(B, T, N)`` int contacts of each sphere (among non-rattlers when rattlers are
            removed; 0 for rattlers); -1 for inactive slots.
        selected: ``(B, N)`` bool, spheres whose centres lie in the analysed region.
        rattler: ``(B, T, N)`` bool rattlers (all False without rattler removal).
        mean: ``(B, T)`` mean contacts over the selected non-rattler spheres.
        distribution: ``(B, T, K + 1)`` int, number of selected non-rattler spheres with
            0, 1, ..., K contacts (K >= 12).
        num_spheres: ``(B, T)`` int, selected non-rattler spheres.
        rattler_fraction: ``(B, T)`` rattlers over selected spheres.
        z_lo: ``(B,)`` lower face of the region [length].
        z_hi: ``(B,)`` upper face of the region [length].
    """

    tolerances: np.ndarray
    counts: np.ndarray
    selected: np.ndarray
    rattler: np.ndarray
    mean: np.ndarray
    distribution: np.ndarray
    num_spheres: np.ndarray
    rattler_fraction: np.ndarray
    z_lo: np.ndarray
    z_hi: np.ndarray


def find_rattlers(i, j, num_spheres: int, candidates=None, min_contacts: int = 4):
    """Recursive rattler removal on a contact graph.

    Args:
        i: ``(M,)`` int origins of directed contact records (each contact listed from both
            spheres).
        j: ``(M,)`` int neighbours.
        num_spheres: number of spheres.
        candidates: optional ``(num_spheres,)`` bool, spheres that may be removed (default all).
        min_contacts: spheres with fewer contacts than this are rattlers.

    Returns:
        ``(rattler (num_spheres,) bool, counts (num_spheres,) int)``, the counts being contacts
        among non-rattlers after the removal has converged.
    """
    i = np.asarray(i, dtype=int)
    j = np.asarray(j, dtype=int)
    candidates = (
        np.ones(num_spheres, dtype=bool)
        if candidates is None
        else np.asarray(candidates, dtype=bool)
    )
    rattler = np.zeros(num_spheres, dtype=bool)
    while True:
        kept = ~rattler[i] & ~rattler[j]
        counts = np.bincount(i[kept], minlength=num_spheres)
        new = candidates & ~rattler & (counts < min_contacts)
        if not new.any():
            counts[rattler] = 0
            return rattler, counts
        rattler |= new


def coordination_numbers(
    positions,
    diameters,
    box,
    periodic=(True, True, False),
    active=None,
    tolerances=THESIS_TOLERANCES,
    z_range=None,
    floor_margin: float = 3.0,
    top_margin: float = 2.0,
    remove_rattlers: bool = False,
    min_contacts: int = 4,
    reference_diameter=None,
) -> Coordination:
    """Neighbour counts within separation tolerances and their distributions.

    Args:
        positions: ``(N, 3)`` or ``(B, N, 3)`` [length].
        diameters: ``(N,)`` or ``(B, N)`` [length].
        box: ``(Lx, Ly, H)`` [length].
        periodic: three bools.
        active: optional bool mask.
        tolerances: separation tolerances ``t`` (contact when ``r <= t (d_i + d_j) / 2``).
        z_range: optional ``(z_lo, z_hi)``, or ``(B, 2)`` one per member, [length]
            selecting the "central" spheres by centre
            height; default the bulk region.
        floor_margin: bulk region margin above the floor [units of d].
        top_margin: bulk region margin below the bed top [units of d].
        remove_rattlers: remove rattlers recursively (see the module docstring).
        min_contacts: rattler threshold.
        reference_diameter: unit d [length].

    Returns:
        :class:`Coordination`.

    Example:
        >>> import numpy as np
        >>> grid = np.stack(np.meshgrid(*[np.arange(4) + 0.5] * 3), -1).reshape(-1, 3)
        >>> result = coordination_numbers(grid, np.ones(64), (4, 4, 4), (True,) * 3)
        >>> result.mean.tolist()  # simple cubic: 6 contacts at every tolerance
        [6.0, 6.0, 6.0]
    """
    packings = prepare_packings(positions, diameters, box, periodic, active, reference_diameter)
    tolerances = np.atleast_1d(np.asarray(tolerances, dtype=np.float64))
    if (
        tolerances.ndim != 1
        or len(tolerances) == 0
        or not np.all(np.isfinite(tolerances) & (tolerances > 0))
    ):
        raise ValueError(f"tolerances: expected positive numbers, got {tolerances!r}")
    if int(min_contacts) != min_contacts or min_contacts < 1:
        raise ValueError(f"min_contacts: expected a positive integer, got {min_contacts!r}")
    lower, upper, _ = region_bounds(packings, z_range, floor_margin, top_margin)
    num_members, num_slots, num_tol = packings.num_members, packings.num_slots, len(tolerances)
    counts = np.full((num_members, num_tol, num_slots), -1)
    rattler = np.zeros((num_members, num_tol, num_slots), dtype=bool)
    selected = np.zeros((num_members, num_slots), dtype=bool)

    def one_member(b):
        member = packings.member(b)
        z = member.positions[:, 2]
        in_region = (z >= lower[b]) & (z <= upper[b])
        selected[b, member.index] = in_region
        cutoff = tolerances.max() * member.diameters.max()
        pairs = neighbour_pairs(member.positions, packings.box, packings.periodic, cutoff)
        contact_distance = 0.5 * (member.diameters[pairs.i] + member.diameters[pairs.j])
        for t, tolerance in enumerate(tolerances):
            touching = pairs.distance <= tolerance * contact_distance
            i, j = pairs.i[touching], pairs.j[touching]
            if remove_rattlers:
                is_rattler, member_counts = find_rattlers(
                    i, j, len(z), candidates=in_region, min_contacts=int(min_contacts)
                )
            else:
                is_rattler = np.zeros(len(z), dtype=bool)
                member_counts = np.bincount(i, minlength=len(z))
            counts[b, t, member.index] = member_counts
            rattler[b, t, member.index] = is_rattler

    for_each_member(one_member, num_members)
    use = selected[:, None, :] & ~rattler
    largest = max(12, int(np.max(np.where(use, counts, 0))))
    distribution = np.zeros((num_members, num_tol, largest + 1), dtype=int)
    for b in range(num_members):
        for t in range(num_tol):
            distribution[b, t] = np.bincount(counts[b, t][use[b, t]], minlength=largest + 1)
    num_spheres = use.sum(axis=2)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(use, counts, 0).sum(axis=2) / num_spheres
        rattler_fraction = (rattler & selected[:, None, :]).sum(axis=2) / selected.sum(axis=1)[
            :, None
        ]
    u = packings.unbatch
    return Coordination(
        tolerances,
        u(counts),
        u(selected),
        u(rattler),
        u(mean),
        u(distribution),
        u(num_spheres),
        u(rattler_fraction),
        u(lower),
        u(upper),
    )
