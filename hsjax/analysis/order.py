"""Steinhardt bond-orientational order parameters q_l (Steinhardt, Nelson & Ronchetti 1983).

For sphere i with neighbours j = 1..n_i (the 12 nearest, or all within a cutoff) and bond
directions u_ij,

    q_lm(i) = (1 / n_i) sum_j Y_lm(u_ij),    q_l(i) = sqrt(4 pi / (2l + 1) sum_m |q_lm(i)|^2).

Reported are

* ``per_sphere``: q_l(i);
* ``averaged``: the Lechner-Dellago (2008) neighbour-averaged qbar_l(i), from
  qbar_lm(i) = (q_lm(i) + sum_j q_lm(j)) / (1 + n_i);
* ``local_mean``: the mean of q_l(i) over the selected spheres ("mean local q6", ~0.44-0.5 in a
  random packing, 0.5745 in fcc);
* ``global_order``: the bond-averaged Q_l, from Q_lm = sum of Y_lm over all bonds of the
  selected spheres / number of bonds (~0.01-0.02 for a random packing, the crystal value for a
  perfect crystal). freud's ``Steinhardt.order`` instead averages q_lm(i) over particles; the
  two agree when every sphere has the same number of neighbours (e.g. 12 nearest).

Perfect lattices with 12 nearest neighbours give fcc q6 = 0.574524, q4 = 0.190941 and hcp
q6 = 0.484761, q4 = 0.097221 (as freud computes them).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ._inputs import check_positive, prepare_packings
from ._parallel import for_each_member
from .neighbours import k_nearest_neighbours, neighbour_pairs
from .packing import region_bounds

__all__ = ["Steinhardt", "steinhardt_order", "spherical_harmonics"]


def spherical_harmonics(degree: int, unit_vectors) -> np.ndarray:
    """Complex spherical harmonics Y_lm (Condon-Shortley phase) for m = -l..l.

    Uses the standard stable recurrence for the orthonormal associated Legendre functions,
    written for ``P_lm / sin^m(theta)`` so that the azimuthal factor becomes the power
    ``(x + i y)^m = sin^m(theta) e^{i m phi}`` and no trigonometric function is evaluated
    (several times faster than ``scipy.special.sph_harm_y``; checked against it in the tests):

        Y_mm = (-1)^m sqrt((2m + 1) / (4 pi) prod_{k=1..m} (2k - 1) / (2k)) (x + i y)^m,
        Y_{m+1,m} = sqrt(2m + 3) z Y_mm,
        Y_lm = sqrt((4l^2 - 1) / (l^2 - m^2)) (z Y_{l-1,m}
               - sqrt(((l - 1)^2 - m^2) / (4 (l - 1)^2 - 1)) Y_{l-2,m}),

    and Y_{l,-m} = (-1)^m conj(Y_lm).

    Args:
        degree: l >= 0.
        unit_vectors: ``(M, 3)`` unit vectors.

    Returns:
        ``(M, 2l + 1)`` complex array, column ``m + l`` holding Y_lm.
    """
    degree = int(degree)
    unit_vectors = np.asarray(unit_vectors, dtype=np.float64)
    z = unit_vectors[:, 2]
    planar = unit_vectors[:, 0] + 1j * unit_vectors[:, 1]
    out = np.empty((len(z), 2 * degree + 1), dtype=complex)
    diagonal = np.full(len(z), np.sqrt(1.0 / (4.0 * np.pi)), dtype=complex)  # Y_00
    for m in range(degree + 1):
        if m > 0:
            diagonal = -np.sqrt((2 * m + 1) / (2.0 * m)) * planar * diagonal
        previous, current = None, diagonal
        for ell in range(m + 1, degree + 1):
            if ell == m + 1:
                following = np.sqrt(2 * m + 3) * z * current
            else:
                a = np.sqrt((4 * ell**2 - 1) / (ell**2 - m**2))
                b = np.sqrt(((ell - 1) ** 2 - m**2) / (4 * (ell - 1) ** 2 - 1))
                following = a * (z * current - b * previous)
            previous, current = current, following
        out[:, degree + m] = current
        if m > 0:
            out[:, degree - m] = (-1) ** m * np.conj(current)
    return out


class Steinhardt(NamedTuple):
    """Steinhardt order parameters. A single packing drops the leading ``B``.

    Attributes:
        degrees: ``(L,)`` int degrees l.
        per_sphere: ``(B, L, N)`` q_l(i) (NaN for inactive spheres or spheres without
            neighbours).
        averaged: ``(B, L, N)`` Lechner-Dellago qbar_l(i).
        local_mean: ``(B, L)`` mean q_l(i) over the selected spheres.
        global_order: ``(B, L)`` bond-averaged Q_l over the selected spheres.
        selected: ``(B, N)`` bool, spheres in the analysed region.
        num_neighbours: ``(B, N)`` int neighbours used per sphere (-1 inactive).
    """

    degrees: np.ndarray
    per_sphere: np.ndarray
    averaged: np.ndarray
    local_mean: np.ndarray
    global_order: np.ndarray
    selected: np.ndarray
    num_neighbours: np.ndarray


def _sum_by_origin(values: np.ndarray, origin: np.ndarray, num: int) -> np.ndarray:
    """Sum rows ``values (M, C)`` into ``(num, C)`` by ``origin``, which must be sorted.

    ``np.add.reduceat`` over contiguous runs is much faster than ``np.add.at``.
    """
    out = np.zeros((num, values.shape[1]), dtype=values.dtype)
    if len(origin) == 0:
        return out
    starts = np.flatnonzero(np.concatenate([[True], origin[1:] != origin[:-1]]))
    out[origin[starts]] = np.add.reduceat(values, starts, axis=0)
    return out


def _q_from_qlm(qlm: np.ndarray, degree: int) -> np.ndarray:
    return np.sqrt(4.0 * np.pi / (2 * degree + 1) * np.sum(np.abs(qlm) ** 2, axis=-1))


def steinhardt_order(
    positions,
    diameters,
    box,
    periodic=(True, True, False),
    active=None,
    degrees=(4, 6),
    num_neighbours: int | None = 12,
    cutoff=None,
    z_range=None,
    floor_margin: float = 3.0,
    top_margin: float = 2.0,
    reference_diameter=None,
) -> Steinhardt:
    """Per-sphere, neighbour-averaged, mean local and global Steinhardt q_l.

    Args:
        positions: ``(N, 3)`` or ``(B, N, 3)`` [length].
        diameters: ``(N,)`` or ``(B, N)`` [length].
        box: ``(Lx, Ly, H)`` [length].
        periodic: three bools.
        active: optional bool mask.
        degrees: the l values.
        num_neighbours: use this many nearest neighbours (default 12); ignored with ``cutoff``.
        cutoff: optional neighbour cutoff [units of d] instead of a fixed count (e.g. 1.2).
        z_range: optional region ``(z_lo, z_hi)``, or ``(B, 2)`` one per member, [length]
            for the averages; default the bulk
            region (the whole box when z is periodic).
        floor_margin: bulk region margin above the floor [units of d].
        top_margin: bulk region margin below the bed top [units of d].
        reference_diameter: unit d [length].

    Returns:
        :class:`Steinhardt`.

    Example:
        >>> import numpy as np
        >>> grid = np.stack(np.meshgrid(*[np.arange(4) + 0.5] * 3), -1).reshape(-1, 3)
        >>> result = steinhardt_order(grid, np.ones(64), (4, 4, 4), (True,) * 3, num_neighbours=6)
        >>> np.round(result.global_order, 6).tolist()  # simple cubic: sqrt(7/12), sqrt(1/8)
        [0.763763, 0.353553]
    """
    packings = prepare_packings(
        positions, diameters, box, periodic, active, reference_diameter, min_spheres=2
    )
    degrees = np.atleast_1d(np.asarray(degrees))
    if degrees.ndim != 1 or degrees.dtype.kind not in "iu" or np.any(degrees < 0):
        raise ValueError(f"degrees: expected non-negative integers, got {degrees!r}")
    if cutoff is None:
        if num_neighbours is None or int(num_neighbours) != num_neighbours or num_neighbours < 1:
            raise ValueError(f"num_neighbours: expected a positive integer, got {num_neighbours!r}")
    else:
        cutoff = check_positive(cutoff, "cutoff") * packings.reference_diameter
    lower, upper, _ = region_bounds(packings, z_range, floor_margin, top_margin)
    num_members, num_slots, num_degrees = packings.num_members, packings.num_slots, len(degrees)
    per_sphere = np.full((num_members, num_degrees, num_slots), np.nan)
    averaged = np.full((num_members, num_degrees, num_slots), np.nan)
    local_mean = np.full((num_members, num_degrees), np.nan)
    global_order = np.full((num_members, num_degrees), np.nan)
    selected = np.zeros((num_members, num_slots), dtype=bool)
    neighbour_count = np.full((num_members, num_slots), -1)

    def one_member(b):
        member = packings.member(b)
        n = len(member.index)
        if cutoff is None:
            index, distance, displacement = k_nearest_neighbours(
                member.positions, packings.box, packings.periodic, int(num_neighbours)
            )
            origin = np.repeat(np.arange(n), index.shape[1])
            neighbour = index.ravel()
            bond = displacement.reshape(-1, 3) / distance.reshape(-1, 1)
        else:
            pairs = neighbour_pairs(member.positions, packings.box, packings.periodic, cutoff)
            by_origin = np.argsort(pairs.i, kind="stable")  # _sum_by_origin needs runs
            origin, neighbour = pairs.i[by_origin], pairs.j[by_origin]
            bond = pairs.displacement[by_origin] / pairs.distance[by_origin, None]
        bonds_per_sphere = np.bincount(origin, minlength=n)
        z = member.positions[:, 2]
        chosen = (z >= lower[b]) & (z <= upper[b])
        selected[b, member.index] = chosen
        neighbour_count[b, member.index] = bonds_per_sphere
        has_bonds = bonds_per_sphere > 0
        for k, degree in enumerate(degrees):
            harmonics = spherical_harmonics(int(degree), bond)
            qlm_sum = _sum_by_origin(harmonics, origin, n)
            with np.errstate(invalid="ignore", divide="ignore"):
                qlm = qlm_sum / bonds_per_sphere[:, None]
            q = np.where(has_bonds, _q_from_qlm(qlm, int(degree)), np.nan)
            # Lechner-Dellago: average q_lm over the sphere and its neighbours.
            qlm_filled = np.where(has_bonds[:, None], qlm, 0.0)
            neighbour_sum = _sum_by_origin(qlm_filled[neighbour], origin, n)
            qbar = _q_from_qlm(
                (qlm_filled + neighbour_sum) / (1 + bonds_per_sphere[:, None]), int(degree)
            )
            per_sphere[b, k, member.index] = q
            averaged[b, k, member.index] = np.where(has_bonds, qbar, np.nan)
            use = chosen & has_bonds
            if use.any():
                local_mean[b, k] = np.mean(q[use])
                bond_used = use[origin]
                global_qlm = harmonics[bond_used].sum(axis=0) / bond_used.sum()
                global_order[b, k] = _q_from_qlm(global_qlm, int(degree))

    for_each_member(one_member, num_members)
    u = packings.unbatch
    return Steinhardt(
        degrees,
        u(per_sphere),
        u(averaged),
        u(local_mean),
        u(global_order),
        u(selected),
        u(neighbour_count),
    )
