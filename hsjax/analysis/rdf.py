"""Radial distribution functions: normalised g(r) for slabs and bulk, and the thesis's g_code.

Normalised g(r)
---------------
Origins are the spheres whose centres lie in the analysed height region ``[z_lo, z_hi]``
(default the bulk region), neighbours are the spheres of that region, with all periodic images
(x, y only for a slab). For a shell ``r1 < r <= r2``

    g = sum_i n_i(r1, r2) / (rho * sum_i V_i(r1, r2)),    rho = (N_region - 1) / V_region,

where ``n_i`` counts neighbours of origin i in the shell and ``V_i`` is the shell volume that
lies inside the region. Two ways of handling the region's z faces are offered:

* ``edge_correction=True`` (default): ``V_i`` is the exact volume of the shell inside the slab
  ``[z_lo, z_hi]``, ``(4 pi / 3) (r2^3 - r1^3)`` minus the spherical caps cut off by the faces
  (difference of two sphere-slab volumes). Every origin in the region contributes at every r.
  This assumes only that the density is uniform inside the region, which is what the margins
  from the floor and the free surface are for.
* ``edge_correction=False``: only origins farther than ``r_max`` from both faces are used and
  ``V_i = (4 pi / 3)(r2^3 - r1^3)``, so no shell ever leaves the region.

Using ``N_region - 1`` (the other spheres) makes g tend to 1 at large r, as freud's
``normalization_mode="finite_size"``. In a fully periodic box with the whole box as region there
are no faces and both ways coincide. With side walls (non-periodic x or y), origins closer than
``r_max`` to a wall are dropped.

The thesis's g_code
-------------------
Program B.5 binned all pairs (minimum image) in bins ``((j - 1) D, j D]`` of width
``D = 0.2 d`` up to ``r_max = Lx`` and printed, at the bin midpoint r_j,

    g_code(r_j) = Nbar_j / (4 pi (r_j / d)^2),    Nbar_j = 2 pairs_j / N,

i.e. without the bin width and without the number density. :func:`thesis_radial_distribution`
reproduces that (minimum image in the periodic axes only; the thesis also wrapped its vertical
axis, which is not copied), for comparison with tables C.7 / C.8.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from ._inputs import check_positive, prepare_packings
from ._parallel import for_each_member
from .geometry import sphere_slab_volume
from .neighbours import cumulative_pair_counts
from .packing import region_bounds

__all__ = [
    "RadialDistribution",
    "ThesisRadialDistribution",
    "SecondPeak",
    "radial_distribution",
    "thesis_radial_distribution",
    "find_peaks",
    "split_second_peak",
]


class RadialDistribution(NamedTuple):
    """Normalised g(r). A single packing drops the leading ``B``.

    Attributes:
        edges: ``(K + 1,)`` bin edges [length].
        centres: ``(K,)`` bin centres [length].
        g: ``(B, K)`` g(r) (NaN where no shell volume was sampled).
        num_origins: ``(B,)`` int.
        density: ``(B,)`` number density of the region used for normalisation [1/length^3].
        z_lo: ``(B,)`` region lower face [length].
        z_hi: ``(B,)`` region upper face [length].
        reference_diameter: unit d [length].
    """

    edges: np.ndarray
    centres: np.ndarray
    g: np.ndarray
    num_origins: np.ndarray
    density: np.ndarray
    z_lo: np.ndarray
    z_hi: np.ndarray
    reference_diameter: float


def radial_distribution(
    positions,
    diameters,
    box,
    periodic=(True, True, False),
    active=None,
    bin_width: float = 0.02,
    r_max: float = 4.0,
    r_min: float = 0.0,
    edge_correction: bool = True,
    z_range=None,
    floor_margin: float = 3.0,
    top_margin: float = 2.0,
    reference_diameter=None,
) -> RadialDistribution:
    """Properly normalised radial distribution function (see the module docstring).

    Args:
        positions: ``(N, 3)`` or ``(B, N, 3)`` [length].
        diameters: ``(N,)`` or ``(B, N)`` [length].
        box: ``(Lx, Ly, H)`` [length].
        periodic: three bools.
        active: optional bool mask.
        bin_width: bin width [units of d].
        r_max: largest distance [units of d].
        r_min: smallest distance [units of d].
        edge_correction: exact shell-in-region volumes (True) or origin restriction (False).
        z_range: optional region ``(z_lo, z_hi)``, or ``(B, 2)`` one per member, [length];
            default the bulk region.
        floor_margin: bulk region margin above the floor [units of d].
        top_margin: bulk region margin below the bed top [units of d].
        reference_diameter: unit d [length].

    Returns:
        :class:`RadialDistribution`.
    """
    packings = prepare_packings(
        positions, diameters, box, periodic, active, reference_diameter, min_spheres=2
    )
    d = packings.reference_diameter
    width = check_positive(bin_width, "radial_distribution bin_width") * d
    r_max = check_positive(r_max, "r_max") * d
    r_min = float(r_min) * d
    if not 0 <= r_min < r_max:
        raise ValueError(f"r_min: expected 0 <= r_min < r_max, got {r_min / d} d")
    num_bins = max(1, int(round((r_max - r_min) / width)))
    edges = r_min + (r_max - r_min) * np.arange(num_bins + 1) / num_bins
    lower, upper, _ = region_bounds(packings, z_range, floor_margin, top_margin)
    box_array = packings.box
    full_box = packings.periodic[2] and lower[0] <= 0 and upper[0] >= box_array[2]
    shell_volume = 4.0 / 3.0 * np.pi * np.diff(edges**3)
    g = np.full((packings.num_members, num_bins), np.nan)
    num_origins = np.zeros(packings.num_members, dtype=int)
    density = np.full(packings.num_members, np.nan)

    def one_member(b):
        member = packings.member(b)
        points = member.positions
        z = points[:, 2]
        in_region = (z >= lower[b]) & (z <= upper[b])
        region_volume = box_array[0] * box_array[1] * (upper[b] - lower[b])
        density[b] = (in_region.sum() - 1) / region_volume
        origins = in_region.copy()
        for axis in range(2):
            if not packings.periodic[axis]:
                origins &= (points[:, axis] >= r_max) & (points[:, axis] <= box_array[axis] - r_max)
        if not edge_correction and not full_box:
            origins &= (z >= lower[b] + r_max) & (z <= upper[b] - r_max)
        num_origins[b] = int(origins.sum())
        if num_origins[b] == 0 or density[b] <= 0:
            return
        # Neighbours are the region's spheres. The region is one interval [z_lo, z_hi] inside
        # [0, Lz], so for a sub-slab of a periodic box no image across a z face can lie in it:
        # z is then treated as open (never wrapped) for the pair counts.
        neighbours = points if full_box else points[in_region]
        count_periodic = packings.periodic if full_box else packings.periodic[:2] + (False,)
        cumulative = cumulative_pair_counts(
            points[origins], neighbours, box_array, count_periodic, edges
        )
        histogram = np.diff(cumulative)
        if edge_correction and not full_box:
            origin_z = z[origins][:, None]
            ball_in_region = sphere_slab_volume(origin_z, edges[None], lower[b], upper[b])
            expected_volume = np.diff(ball_in_region, axis=1).sum(axis=0)
        else:
            expected_volume = num_origins[b] * shell_volume
        with np.errstate(invalid="ignore", divide="ignore"):
            g[b] = np.where(expected_volume > 0, histogram / (density[b] * expected_volume), np.nan)

    for_each_member(one_member, packings.num_members)
    if not np.any(num_origins):
        raise ValueError(
            "r_max: no sphere of the region qualifies as an origin"
            + (
                ""
                if edge_correction
                else " (without edge correction origins must lie r_max "
                "from both region faces; use edge_correction=True or a smaller r_max)"
            )
        )
    u = packings.unbatch
    return RadialDistribution(
        edges,
        0.5 * (edges[1:] + edges[:-1]),
        u(g),
        u(num_origins),
        u(density),
        u(lower),
        u(upper),
        d,
    )


class ThesisRadialDistribution(NamedTuple):
    """The thesis's un-normalised g_code. A single packing drops the leading ``B``.

    Attributes:
        edges: ``(K + 1,)`` bin edges [length]; bin j is ``(edges[j], edges[j + 1]]``.
        midpoints_over_d: ``(K,)`` bin midpoints in units of d (the tables' "r/D" column).
        mean_neighbours: ``(B, K)`` Nbar, mean neighbours per sphere in each bin.
        g_code: ``(B, K)`` ``Nbar / (4 pi (r / d)^2)``.
        reference_diameter: unit d [length].
    """

    edges: np.ndarray
    midpoints_over_d: np.ndarray
    mean_neighbours: np.ndarray
    g_code: np.ndarray
    reference_diameter: float


def _minimum_image_cumulative_counts(points, box, periodic, edges):
    """Ordered pairs (self pairs included) with minimum-image distance ``<= edges``."""
    periodic = np.asarray(periodic, dtype=bool)
    lowest, highest = points.min(axis=0), points.max(axis=0)
    # Open axes are embedded in a period longer than twice their extent so they never wrap;
    # periodic axes keep their own period, so distances are minimum-image there even for
    # r > L / 2 (the thesis's r_max = Lx).
    boxsize = np.where(periodic, box, 2.0 * (highest - lowest) + edges[-1] + 1.0)
    tree = cKDTree(points - np.where(periodic, 0.0, lowest), boxsize=boxsize)
    # cumulative=False is several times faster than cumulative=True for many bins.
    return np.cumsum(tree.count_neighbors(tree, edges, cumulative=False)).astype(np.float64)


def thesis_radial_distribution(
    positions,
    diameters,
    box,
    periodic=(True, True, False),
    active=None,
    bin_width: float = 0.2,
    r_max=None,
    reference_diameter=None,
) -> ThesisRadialDistribution:
    """The thesis's un-normalised radial distribution g_code.

    Args:
        positions: ``(N, 3)`` or ``(B, N, 3)`` [length].
        diameters: ``(N,)`` or ``(B, N)`` [length].
        box: ``(Lx, Ly, H)`` [length].
        periodic: three bools (minimum image on the periodic axes only).
        active: optional bool mask.
        bin_width: bin width [units of d]; the thesis used 0.2.
        r_max: largest distance [units of d]; default ``Lx / d`` (the thesis's ``dmax = xlng``).
        reference_diameter: the thesis's ``dia`` [length]; default the mean active diameter.

    Returns:
        :class:`ThesisRadialDistribution`.

    Example:
        >>> import numpy as np
        >>> pair = np.array([[1.0, 1.0, 0.5], [2.1, 1.0, 0.5]])  # 1.1 d apart
        >>> code = thesis_radial_distribution(pair, [1.0, 1.0], (10.0, 10.0, 10.0))
        >>> round(float(code.g_code[5]), 6)  # bin (1.0, 1.2]: 1 / (4 pi 1.1^2)
        0.065767
    """
    packings = prepare_packings(
        positions, diameters, box, periodic, active, reference_diameter, min_spheres=2
    )
    d = packings.reference_diameter
    width = check_positive(bin_width, "thesis_radial_distribution bin_width") * d
    r_max = packings.box[0] if r_max is None else check_positive(r_max, "r_max") * d
    num_bins = int(np.floor(r_max / width + 1e-9))  # the thesis's kbmax = dmax / delbin
    if num_bins < 1:
        raise ValueError("r_max: must be at least one bin width")
    edges = width * np.arange(num_bins + 1)  # integer multiples: bin j is (edges[j], edges[j+1]]
    pair_counts = np.zeros((packings.num_members, num_bins))
    num_spheres = packings.active.sum(axis=1)

    def one_member(b):
        points = packings.member(b).positions
        # One minimum image per pair (as the thesis), counted with r <= edge so that bin j is
        # (edges[j], edges[j + 1]] like the thesis's ceil(r / D); ordered pairs -> / 2.
        cumulative = _minimum_image_cumulative_counts(
            points, packings.box, packings.periodic, edges
        )
        pair_counts[b] = np.diff(cumulative) / 2.0

    for_each_member(one_member, packings.num_members)
    mean_neighbours = 2.0 * pair_counts / num_spheres[:, None]
    midpoints_over_d = (edges[1:] - 0.5 * width) / d
    g_code = mean_neighbours / (4.0 * np.pi * midpoints_over_d**2)
    u = packings.unbatch
    return ThesisRadialDistribution(edges, midpoints_over_d, u(mean_neighbours), u(g_code), d)


def find_peaks(r, g, count: int | None = None, min_r: float | None = None):
    """Positions of the local maxima of a sampled curve (Table 4.2 style).

    A sample is a peak when it is larger than its left neighbour and not smaller than its right
    neighbour (so a flat-topped pair of equal bins reports its first bin); NaN samples are
    skipped.

    Args:
        r: ``(K,)`` sample positions.
        g: ``(K,)`` values.
        count: optional number of peaks to return (the first ones).
        min_r: optional smallest position considered.

    Returns:
        ``(P,)`` peak positions, ascending.
    """
    r = np.asarray(r, dtype=np.float64)
    g = np.asarray(g, dtype=np.float64)
    if r.shape != g.shape or r.ndim != 1:
        raise ValueError(f"g: expected the same 1-D shape as r {r.shape}, got {g.shape}")
    keep = np.isfinite(g)
    if min_r is not None:
        keep &= r >= min_r
    r, g = r[keep], g[keep]
    if len(g) < 3:
        return np.zeros(0)
    is_peak = (g[1:-1] > g[:-2]) & (g[1:-1] >= g[2:])
    peaks = r[1:-1][is_peak]
    return peaks if count is None else peaks[:count]


class SecondPeak(NamedTuple):
    """The split second peak of a dense random packing (units of d).

    Attributes:
        sqrt3_position: position of the maximum near sqrt(3) d.
        sqrt3_height: g there.
        two_position: position of the maximum near 2 d.
        two_height: g there.
        dip_position: position of the minimum between the two.
        dip_height: g there.
        is_split: both maxima are interior local maxima of their windows, above the dip.
    """

    sqrt3_position: float
    sqrt3_height: float
    two_position: float
    two_height: float
    dip_position: float
    dip_height: float
    is_split: bool


def split_second_peak(r_over_d, g, sqrt3_window=(1.55, 1.85), two_window=(1.9, 2.15)):
    """Locate the two sub-peaks of the split second peak at sqrt(3) d and 2 d.

    The maximum of g is taken in each window; the dip is the minimum of g between the two
    maxima. The peak counts as split when each maximum is not on its window's edge and is
    higher than the dip. Use bins of about 0.02 d or finer.

    Args:
        r_over_d: ``(K,)`` positions in units of d.
        g: ``(K,)`` g(r).
        sqrt3_window: search window for the sqrt(3) d sub-peak [units of d].
        two_window: search window for the 2 d sub-peak [units of d].

    Returns:
        :class:`SecondPeak`.
    """
    r = np.asarray(r_over_d, dtype=np.float64)
    g = np.asarray(g, dtype=np.float64)
    if r.shape != g.shape or r.ndim != 1:
        raise ValueError(f"g: expected the same 1-D shape as r_over_d {r.shape}, got {g.shape}")

    def window_maximum(window):
        inside = np.flatnonzero((r >= window[0]) & (r <= window[1]) & np.isfinite(g))
        if len(inside) < 3:
            raise ValueError(f"r_over_d: fewer than 3 samples in the window {window}")
        best = inside[np.argmax(g[inside])]
        interior = inside[0] < best < inside[-1]
        return best, interior

    first, first_interior = window_maximum(sqrt3_window)
    second, second_interior = window_maximum(two_window)
    between = np.arange(first, second + 1)
    dip = between[np.nanargmin(g[between])]
    is_split = bool(first_interior and second_interior and g[dip] < g[first] and g[dip] < g[second])
    return SecondPeak(
        float(r[first]),
        float(g[first]),
        float(r[second]),
        float(g[second]),
        float(r[dip]),
        float(g[dip]),
        is_split,
    )
