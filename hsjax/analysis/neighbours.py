"""Neighbour search and nearest-neighbour statistics.

Neighbour search
----------------
``scipy.spatial.cKDTree`` supports periodic boxes only on all axes at once, and only with the
minimum image (one image per pair). Instead of embedding the open z axis in a large artificial
period, this module builds the tree over the spheres **plus explicit halo images**: every
periodic axis of length L gets copies shifted by ``k L`` (k = ±1, ±2, ... as needed) that lie
within ``cutoff`` of the box. A plain (non-periodic) tree over these points then finds every
neighbour within ``cutoff``, including several images of one sphere when the cutoff exceeds
L / 2, and never wraps the open z axis of a slab. The same code serves slabs (periodic x, y),
side walls (no periodic axis) and the fully periodic bulk box.

Pair *counts* in distance bins (g(r)) use ``cKDTree.count_neighbors`` instead, which counts in
C without listing pairs: there the tree is periodic on all axes, the open z axis being embedded
in a period longer than twice its extent plus the cutoff (so it never wraps), which is exact
with the minimum image for cutoffs up to L / 2; larger cutoffs fall back to the halo records.

Nearest neighbours
------------------
The thesis's program B.6 took the minimum over a hard-coded 999 partners, sorted the values
and dropped repeated ones (the two members of a mutual nearest-neighbour pair give the same
distance), and took the 360th value as the "median". Here the minimum is over all partners for
any N, the median is the true median of all per-sphere values, and the de-duplicated variant
keeps one value per mutual pair (identified by the pair, not by float equality), which is what
the thesis's sorted-unique list amounted to (its C.9 / C.10 have 710 / 714 entries for N = 1000).
The thesis's "corrected packing density" is ``pd_corr = pd (D_mnn / d)^3``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from ._inputs import check_positive, prepare_packings, scatter
from ._parallel import for_each_member

__all__ = [
    "NeighbourPairs",
    "NearestNeighbours",
    "NeighbourSearch",
    "neighbour_pairs",
    "cumulative_pair_counts",
    "k_nearest_neighbours",
    "nearest_neighbours",
    "unique_nearest_neighbour_mask",
    "nearest_neighbour_cdf",
    "corrected_packing_fraction",
]


class NeighbourPairs(NamedTuple):
    """Directed neighbour records of one packing (each unordered pair appears twice).

    Attributes:
        i: ``(M,)`` int, index of the origin sphere.
        j: ``(M,)`` int, index of the neighbour sphere (may equal ``i`` for a periodic image of
            itself in a box smaller than the cutoff).
        distance: ``(M,)`` float [length].
        displacement: ``(M, 3)`` float [length], from sphere ``i`` to the image of ``j``.
    """

    i: np.ndarray
    j: np.ndarray
    distance: np.ndarray
    displacement: np.ndarray


def _halo_images(points: np.ndarray, box: np.ndarray, periodic, skin: float):
    """Return ``points`` followed by their periodic images lying within ``skin`` of the box.

    Args:
        points: ``(n, 3)`` positions, wrapped into ``[0, L)`` on periodic axes.
        box: ``(3,)`` box lengths.
        periodic: three bools.
        skin: images farther than ``skin`` outside the box on a periodic axis are dropped.

    Returns:
        ``(image_points (m, 3), image_index (m,))``; the first ``n`` rows are ``points``.
    """
    image_points = points
    image_index = np.arange(len(points))
    for axis in range(3):
        if not periodic[axis]:
            continue
        length = box[axis]
        max_shift = int(np.ceil(skin / length))
        new_points = [image_points]
        new_index = [image_index]
        for shift in range(-max_shift, max_shift + 1):
            if shift == 0:
                continue
            coordinate = image_points[:, axis] + shift * length
            keep = (coordinate >= -skin) & (coordinate < length + skin)
            if keep.any():
                moved = image_points[keep].copy()
                moved[:, axis] = coordinate[keep]
                new_points.append(moved)
                new_index.append(image_index[keep])
        image_points = np.concatenate(new_points)
        image_index = np.concatenate(new_index)
    return image_points, image_index


class NeighbourSearch:
    """A reusable halo-image k-d tree for repeated neighbour queries on one packing.

    Args:
        points: ``(n, 3)`` positions [length], wrapped into ``[0, L)`` on periodic axes.
        box: ``(3,)`` box lengths [length].
        periodic: three bools.
        max_cutoff: the largest cutoff [length] that :meth:`pairs` will be asked for.
    """

    def __init__(self, points, box, periodic, max_cutoff: float):
        self.points = np.asarray(points, dtype=np.float64)
        self.box = np.asarray(box, dtype=np.float64)
        self.periodic = tuple(bool(p) for p in periodic)
        self.max_cutoff = check_positive(max_cutoff, "cutoff")
        self.image_points, self.image_index = _halo_images(
            self.points, self.box, self.periodic, self.max_cutoff
        )
        self.tree = cKDTree(self.image_points) if len(self.points) else None

    def pairs(self, cutoff: float | None = None, query=None) -> NeighbourPairs:
        """Directed records within ``cutoff`` (default ``max_cutoff``) from the ``query`` spheres.

        Args:
            cutoff: largest centre distance [length] (inclusive), at most ``max_cutoff``.
            query: optional int array or bool mask of origin spheres (default all).

        Returns:
            :class:`NeighbourPairs` (not sorted).
        """
        cutoff = self.max_cutoff if cutoff is None else check_positive(cutoff, "cutoff")
        if cutoff > self.max_cutoff * (1 + 1e-12):
            raise ValueError(f"cutoff: {cutoff} exceeds the search's max_cutoff {self.max_cutoff}")
        num_points = len(self.points)
        if query is None:
            query_index = np.arange(num_points)
        else:
            query = np.asarray(query)
            query_index = np.flatnonzero(query) if query.dtype == bool else query.astype(int)
        if num_points == 0 or len(query_index) == 0:
            return NeighbourPairs(np.zeros(0, int), np.zeros(0, int), np.zeros(0), np.zeros((0, 3)))
        query_tree = cKDTree(self.points[query_index])
        records = query_tree.sparse_distance_matrix(self.tree, cutoff, output_type="ndarray")
        origin = query_index[records["i"]]
        image = records["j"]
        # The unshifted copy of a sphere has image id equal to its own index: that is the
        # self-pair. Other images of the same sphere are genuine neighbours.
        keep = image != origin
        origin = origin[keep]
        image = image[keep]
        displacement = self.image_points[image] - self.points[origin]
        return NeighbourPairs(origin, self.image_index[image], records["v"][keep], displacement)


def neighbour_pairs(points, box, periodic, cutoff: float, query=None) -> NeighbourPairs:
    """All directed neighbour records within ``cutoff``, with all periodic images.

    Args:
        points: ``(n, 3)`` positions [length] of one packing, wrapped into ``[0, L)`` on
            periodic axes.
        box: ``(3,)`` box lengths [length].
        periodic: three bools.
        cutoff: largest centre distance [length] (inclusive).
        query: optional int array or bool mask of origin spheres (default all).

    Returns:
        :class:`NeighbourPairs` (not sorted).
    """
    return NeighbourSearch(points, box, periodic, cutoff).pairs(cutoff, query)


def cumulative_pair_counts(origins, neighbours, box, periodic, radii) -> np.ndarray:
    """Number of (origin, neighbour) pairs with centre distance ``<= r`` for each ``r``.

    Counts ordered pairs, including an origin with itself (distance 0) when it is also among
    the neighbours. Uses ``cKDTree.count_neighbors`` (dual-tree counting in C) with the
    **minimum image** on periodic axes, the open axes being embedded in a period longer than
    twice their extent plus the largest radius so that they never wrap. This is exact for
    radii up to half the shortest periodic length; beyond that (several images in range) the
    halo-image records are histogrammed instead.

    Args:
        origins: ``(n, 3)`` positions [length], wrapped on periodic axes.
        neighbours: ``(m, 3)`` positions [length], wrapped on periodic axes.
        box: ``(3,)`` box lengths [length].
        periodic: three bools.
        radii: ``(K,)`` ascending radii [length].

    Returns:
        ``(K,)`` float counts.
    """
    origins = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    neighbours = np.asarray(neighbours, dtype=np.float64).reshape(-1, 3)
    radii = np.asarray(radii, dtype=np.float64)
    box = np.asarray(box, dtype=np.float64)
    if len(origins) == 0 or len(neighbours) == 0:
        return np.zeros(len(radii))
    periodic = np.asarray(periodic, dtype=bool)
    if np.all(radii[-1] <= 0.5 * box[periodic]):
        lowest = np.minimum(origins.min(axis=0), neighbours.min(axis=0))
        highest = np.maximum(origins.max(axis=0), neighbours.max(axis=0))
        boxsize = np.where(periodic, box, 2.0 * (highest - lowest) + radii[-1] + 1.0)
        shift = np.where(periodic, 0.0, lowest)
        origin_tree = cKDTree(origins - shift, boxsize=boxsize)
        neighbour_tree = cKDTree(neighbours - shift, boxsize=boxsize)
        # cumulative=False (per-bin counts, then summed here) is several times faster than
        # cumulative=True for tens to hundreds of radii.
        per_bin = origin_tree.count_neighbors(neighbour_tree, radii, cumulative=False)
        return np.cumsum(per_bin).astype(np.float64)
    # Several images within range: explicit halo records. The origins are appended as extra
    # points, so an origin's record to its own copy among the neighbours (distance 0) is kept,
    # as count_neighbors counts it; records to the appended origins are dropped.
    points = np.vstack([neighbours, origins])
    search = NeighbourSearch(points, box, periodic, max(radii[-1], 1e-12))
    records = search.pairs(query=np.arange(len(neighbours), len(points)))
    distance = np.sort(records.distance[records.j < len(neighbours)])
    return np.searchsorted(distance, radii, side="right").astype(np.float64)


def k_nearest_neighbours(points, box, periodic, k: int, initial_radius: float | None = None):
    """The ``k`` nearest neighbours of every sphere, with all periodic images.

    The search radius starts at ``initial_radius`` (default: a few times the radius that holds
    ``k`` spheres at the packing's mean density) and doubles for the spheres whose ``k``-th
    neighbour lies beyond it (e.g. spheres at the free top of a slab), so the result is exact.

    Args:
        points: ``(n, 3)`` positions [length], wrapped into ``[0, L)`` on periodic axes.
        box: ``(3,)`` box lengths [length].
        periodic: three bools.
        k: number of neighbours.
        initial_radius: optional first search radius [length].

    Returns:
        ``(neighbour_index (n, k) int, distance (n, k) float, displacement (n, k, 3) float)``,
        sorted by distance.

    Raises:
        ValueError: if the packing has fewer than ``k`` other spheres or images.
    """
    points = np.asarray(points, dtype=np.float64)
    box = np.asarray(box, dtype=np.float64)
    num_points = len(points)
    if int(k) != k or k < 1:
        raise ValueError(f"k: expected a positive integer, got {k!r}")
    k = int(k)
    if not any(periodic) and num_points - 1 < k:
        raise ValueError(f"k: {k} neighbours requested but the packing has {num_points} spheres")
    if initial_radius is None:
        extent = points.max(axis=0) - points.min(axis=0)
        volume = np.prod(np.where(periodic, box, np.maximum(extent, 1e-12 * box.max())))
        initial_radius = 2.0 * (3.0 * (k + 1) * volume / (4.0 * np.pi * num_points)) ** (1 / 3)
    radius = float(initial_radius)
    neighbour_index = np.zeros((num_points, k), dtype=int)
    distance = np.zeros((num_points, k))
    displacement = np.zeros((num_points, k, 3))
    pending = np.arange(num_points)
    largest_span = np.linalg.norm(np.where(periodic, 0.0, points.max(0) - points.min(0)))
    while len(pending):
        image_points, image_index = _halo_images(points, box, periodic, radius)
        if len(image_points) - 1 < k:
            radius *= 2.0
            continue
        tree = cKDTree(image_points)
        found_distance, found_image = tree.query(points[pending], k=k + 1)
        # Drop the self entry (image id == own index); it need not be first when spheres
        # coincide, so remove it by identity and keep the k closest of the rest.
        is_self = found_image == pending[:, None]
        order = np.argsort(is_self, axis=1, kind="stable")[:, :k]
        found_distance = np.take_along_axis(found_distance, order, axis=1)
        found_image = np.take_along_axis(found_image, order, axis=1)
        # A result is complete when its k-th neighbour is within the halo skin; otherwise an
        # image outside the halo could be closer. Without periodic axes the halo is empty
        # and every result is complete.
        complete = found_distance[:, -1] <= radius
        if not any(periodic):
            complete[:] = True
        done = pending[complete]
        neighbour_index[done] = image_index[found_image[complete]]
        distance[done] = found_distance[complete]
        displacement[done] = image_points[found_image[complete]] - points[done, None, :]
        pending = pending[~complete]
        radius *= 2.0
        if radius > 4.0 * (np.linalg.norm(box) + largest_span) * (k + 1):
            raise ValueError(f"k: could not find {k} neighbours")  # pragma: no cover
    return neighbour_index, distance, displacement


class NearestNeighbours(NamedTuple):
    """Per-sphere nearest-neighbour distances and their statistics.

    Shapes are for a batch; a single packing drops the leading ``B``. Inactive slots hold NaN
    (floats) or -1 (ints).

    Attributes:
        distance: ``(B, N)`` nearest centre distance [length].
        ratio: ``(B, N)`` distance over the contact distance ``(d_i + d_j) / 2`` of the pair
            (``r / d`` for equal spheres).
        neighbour: ``(B, N)`` int slot of the nearest neighbour.
        unique: ``(B, N)`` bool, True for the spheres kept by the de-duplication (one per
            mutual nearest-neighbour pair, every sphere whose nearest neighbour is not mutual).
        median_ratio: ``(B,)`` median of ``ratio`` over all active spheres (``D_mnn / d``).
        median_ratio_unique: ``(B,)`` median over the de-duplicated values (thesis C.9/C.10).
        num_unique: ``(B,)`` int, number of de-duplicated values.
        num_spheres: ``(B,)`` int, number of active spheres.
    """

    distance: np.ndarray
    ratio: np.ndarray
    neighbour: np.ndarray
    unique: np.ndarray
    median_ratio: np.ndarray
    median_ratio_unique: np.ndarray
    num_unique: np.ndarray
    num_spheres: np.ndarray


def unique_nearest_neighbour_mask(neighbour) -> np.ndarray:
    """De-duplicate nearest-neighbour distances of one packing.

    Two spheres that are each other's nearest neighbour have the same nearest distance; the
    thesis's sorted-unique list kept it once. This keeps the lower-indexed sphere of every
    mutual pair and every sphere whose nearest neighbour is not mutual.

    Args:
        neighbour: ``(n,)`` int, index of each sphere's nearest neighbour (0..n-1).

    Returns:
        ``(n,)`` bool mask of the kept spheres.
    """
    neighbour = np.asarray(neighbour, dtype=int)
    own = np.arange(len(neighbour))
    mutual = neighbour[neighbour] == own
    return ~mutual | (own < neighbour) | (neighbour == own)


def nearest_neighbours(
    positions, diameters, box, periodic=(True, True, False), active=None
) -> NearestNeighbours:
    """Nearest-neighbour distance of every sphere (minimum over all partners and images).

    Args:
        positions: ``(N, 3)`` or ``(B, N, 3)`` float array [length].
        diameters: ``(N,)`` or ``(B, N)`` float array [length].
        box: ``(Lx, Ly, H)`` [length].
        periodic: three bools; z of a slab is never wrapped.
        active: optional ``(N,)`` or ``(B, N)`` bool mask.

    Returns:
        :class:`NearestNeighbours`.

    Example:
        >>> import numpy as np
        >>> p = np.array([[0.5, 0.5, 0.5], [1.5, 0.5, 0.5], [3.0, 0.5, 0.5]])
        >>> nn = nearest_neighbours(p, np.ones(3), (10, 10, 10), (False, False, False))
        >>> nn.ratio.tolist(), int(nn.num_unique)
        ([1.0, 1.0, 1.5], 2)
    """
    packings = prepare_packings(positions, diameters, box, periodic, active, min_spheres=2)
    num_members, num_slots = packings.num_members, packings.num_slots
    distance = np.full((num_members, num_slots), np.nan)
    ratio = np.full((num_members, num_slots), np.nan)
    neighbour = np.full((num_members, num_slots), -1)
    unique = np.zeros((num_members, num_slots), dtype=bool)
    median_ratio = np.full(num_members, np.nan)
    median_ratio_unique = np.full(num_members, np.nan)
    num_unique = np.zeros(num_members, dtype=int)
    num_spheres = packings.active.sum(axis=1)

    def one_member(b):
        member = packings.member(b)
        index, dist, _ = k_nearest_neighbours(
            member.positions,
            packings.box,
            packings.periodic,
            1,
            initial_radius=2.0 * member.diameters.max(),
        )
        index, dist = index[:, 0], dist[:, 0]
        member_ratio = dist / (0.5 * (member.diameters + member.diameters[index]))
        keep = unique_nearest_neighbour_mask(index)
        distance[b] = scatter(dist, member.index, num_slots)
        ratio[b] = scatter(member_ratio, member.index, num_slots)
        neighbour[b] = scatter(member.index[index], member.index, num_slots, fill=-1)
        unique[b] = scatter(keep, member.index, num_slots, fill=False)
        median_ratio[b] = np.median(member_ratio)
        median_ratio_unique[b] = np.median(member_ratio[keep])
        num_unique[b] = int(keep.sum())

    for_each_member(one_member, num_members)
    u = packings.unbatch
    return NearestNeighbours(
        u(distance),
        u(ratio),
        u(neighbour),
        u(unique),
        u(median_ratio),
        u(median_ratio_unique),
        u(num_unique),
        u(num_spheres),
    )


def nearest_neighbour_cdf(
    values, bin_width: float | None = None, num_bins: int | None = None, start: float = 1.0
):
    """Cumulative distribution of nearest-neighbour ratios ``r / d``.

    Without ``bin_width`` this is the exact empirical CDF: the sorted values and
    ``P = rank / n``. With ``bin_width`` it is the thesis's table B.6(c) form: bins of width
    ``bin_width`` starting at ``start`` (the thesis histogrammed ``r / d - 1``), reporting each
    bin's upper edge ``start + j * bin_width`` (j = 1..num_bins), the cumulative count of values
    ``<=`` that edge, and ``P = count / n`` where ``n`` counts **all** values (values past the
    last bin still count in ``n``, as in the thesis).

    Args:
        values: 1-D float array of ratios (NaN entries are ignored).
        bin_width: optional bin width [units of d], e.g. 2e-6 (C.9) or 1e-5 (C.10).
        num_bins: number of bins (default: enough to reach the largest value).
        start: lower edge of the first bin.

    Returns:
        ``(x, cumulative_count, probability)``, three 1-D arrays.
    """
    values = np.asarray(values, dtype=np.float64).ravel()
    values = np.sort(values[np.isfinite(values)])
    count = len(values)
    if count == 0:
        raise ValueError("values: no finite nearest-neighbour ratios")
    if bin_width is None:
        ranks = np.arange(1, count + 1)
        return values, ranks, ranks / count
    bin_width = check_positive(bin_width, "nearest_neighbour_cdf bin_width")
    if num_bins is None:
        num_bins = max(1, int(np.ceil((values[-1] - start) / bin_width)))
    # Integer multiples of the bin width: an accumulated float sum can drop the last edge.
    upper_edges = start + bin_width * np.arange(1, int(num_bins) + 1)
    cumulative = np.searchsorted(values, upper_edges, side="right")
    return upper_edges, cumulative, cumulative / count


def corrected_packing_fraction(packing_fraction, median_ratio):
    """The thesis's "corrected packing density" ``pd_corr = pd * (D_mnn / d)^3``.

    The thesis (Sec. 4.5) used the median nearest-neighbour distance ``D_mnn`` as an effective
    diameter; ``median_ratio`` is ``D_mnn / d``.

    Args:
        packing_fraction: float or array.
        median_ratio: float or array, ``D_mnn / d``.

    Returns:
        ``packing_fraction * median_ratio**3``.
    """
    return np.asarray(packing_fraction, dtype=np.float64) * np.asarray(median_ratio) ** 3
