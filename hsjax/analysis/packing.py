"""Packing fractions: bulk region, plane growth, slab profile phi(z), spherical growth.

Conventions. z is vertical with a hard floor at z = 0 for a slab (``periodic[2]`` False);
x and y are periodic or walled. Volumes are exact: a sphere cut by a horizontal plane
contributes its spherical caps (:mod:`hsjax.analysis.geometry`), and in a fully periodic box a
sphere cut by the periodic z face contributes through its images at ``z +- Lz``. Horizontal
regions always span the whole cross-section ``Lx * Ly``, so a sphere cut by a periodic x or y
face is counted whole (its image supplies the cut-off part).

Bed top. The free top surface of a slab is measured, not taken from the box height: the floor
is divided into square columns of side about ``column_width * d`` (2 d by default), and the bed
top is the **mean over non-empty columns of the highest sphere top** ``max(z_i + d_i / 2)`` in
each column. It follows the mean level of the surface spheres and, unlike a global maximum,
is not set by a single sphere sitting high. For a periodic z axis the "top" is the box height.

Bulk region. By default the region ``[floor_margin * d, top - top_margin * d]`` with margins of
3 d and 2 d, or the whole box when z is periodic; ``z_range`` overrides it, either one
``(z_lo, z_hi)`` for the whole batch or a ``(B, 2)`` array with one region per member (what
:func:`hsjax.analysis.analyze_run` passes when it fits a region to each bed). The same region
selects the "central" spheres for coordination, g(r), order parameters and Voronoi cells, whose
functions all take the same ``z_range``.

Fitted region. A bed thinner than its margins has no bulk region; :func:`analysis_regions`
then fits one to it, so that the structure analyses still see the middle of the bed:

* z periodic (no floor, no top): the whole box; the bulk region is the whole box too.
* The bulk region fits a bed of top T when ``T - (floor_margin + top_margin) d >= w``, with
  ``w = min(min_thickness d, T)`` (default ``min_thickness`` 1 d: never ask for more than the
  bed itself, so zero margins always fit). Then it is used as it is (kind ``"bulk"``).
* Otherwise both margins are scaled down by one factor
  ``s = (T - w) / ((floor_margin + top_margin) d)`` (0 <= s < 1), giving
  ``[s floor_margin d, T - s top_margin d]``: exactly ``w`` thick, placed as the margins place
  it (kind ``"fitted"``). A bed thinner than ``min_thickness`` d gets s = 0, the whole bed
  ``[0, T]`` (kind ``"whole_bed"``).
* If the region holds fewer than two sphere centres (a sparse bed), the whole bed ``[0, T]``
  is used instead (kind ``"whole_bed"``).

The bulk packing fraction is defined only where the bulk region fits; the packing fraction of
the region actually used, and of the whole bed ``[0, T]``, always are.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import numpy as np

from ._inputs import (
    Packings,
    check_non_negative,
    check_positive,
    prepare_packings,
)
from ._parallel import for_each_member
from .geometry import (
    sphere_intersection_volume,
    sphere_slab_volume,
    sphere_volume_below,
)
from .neighbours import NeighbourSearch

__all__ = [
    "THESIS_SAMPLE_CENTRE_HEIGHT",
    "AnalysisRegions",
    "BulkPackingFraction",
    "PackingProfile",
    "SphericalGrowth",
    "analysis_regions",
    "bed_top_height",
    "bulk_region",
    "bulk_packing_fraction",
    "cumulative_packing_fraction",
    "packing_fraction_profile",
    "spherical_growth_packing_fraction",
]

#: Height of the thesis's spherical-growth sample cube centre, 1.36302 in for d = 0.3 in,
#: in units of d.
THESIS_SAMPLE_CENTRE_HEIGHT = 1.36302 / 0.3


def _z_images(packings: Packings):
    """z shifts to apply so that periodic-z spheres cut by the z faces are counted whole."""
    if packings.periodic[2]:
        height = packings.box[2]
        return (-height, 0.0, height)
    return (0.0,)


def _bed_tops(packings: Packings, column_width: float) -> np.ndarray:
    """(B,) bed top heights [length] (see the module docstring)."""
    if packings.periodic[2]:
        return np.full(packings.num_members, packings.box[2])
    column = column_width * packings.reference_diameter
    counts = np.maximum(1, np.floor(packings.box[:2] / column).astype(int))
    tops = np.empty(packings.num_members)
    for b in range(packings.num_members):
        member = packings.member(b)
        cell = np.floor(member.positions[:, :2] / (packings.box[:2] / counts)).astype(int)
        cell = np.clip(cell, 0, counts - 1)  # side walls: keep edge spheres in edge columns
        column_id = cell[:, 0] * counts[1] + cell[:, 1]
        highest = np.full(counts[0] * counts[1], -np.inf)
        np.maximum.at(highest, column_id, member.positions[:, 2] + 0.5 * member.diameters)
        tops[b] = highest[np.isfinite(highest)].mean()
    return tops


def bed_top_height(
    positions,
    diameters,
    box,
    periodic=(True, True, False),
    active=None,
    column_width: float = 2.0,
    reference_diameter=None,
):
    """Height of the free top surface of a bed.

    The mean, over square floor columns of side about ``column_width * d``, of the highest
    sphere top ``z_i + d_i / 2`` in each non-empty column. For a periodic z axis it is ``box[2]``.

    Args:
        positions: ``(N, 3)`` or ``(B, N, 3)`` [length].
        diameters: ``(N,)`` or ``(B, N)`` [length].
        box: ``(Lx, Ly, H)`` [length].
        periodic: three bools.
        active: optional ``(N,)`` or ``(B, N)`` bool.
        column_width: column side [units of d].
        reference_diameter: unit d [length]; default the mean active diameter.

    Returns:
        Float [length], or ``(B,)`` for a batch.
    """
    packings = prepare_packings(positions, diameters, box, periodic, active, reference_diameter)
    column_width = check_positive(column_width, "column_width")
    return packings.unbatch(_bed_tops(packings, column_width))


def region_bounds(packings: Packings, z_range, floor_margin, top_margin, column_width=2.0):
    """(B,) lower and upper faces and (B,) bed tops of the analysed height region."""
    tops = _bed_tops(packings, column_width)
    d = packings.reference_diameter
    if z_range is not None:
        z_range = np.asarray(z_range, dtype=np.float64)
        if z_range.shape == (2,):
            z_range = np.broadcast_to(z_range, (packings.num_members, 2))
        if (
            z_range.shape != (packings.num_members, 2)
            or not np.all(np.isfinite(z_range))
            or np.any(z_range[:, 1] <= z_range[:, 0])
        ):
            raise ValueError(
                f"z_range: expected (z_lo, z_hi) or one per member, shape "
                f"({packings.num_members}, 2), with z_lo < z_hi, got {z_range!r}"
            )
        if packings.periodic[2] and (
            np.any(z_range[:, 0] < 0) or np.any(z_range[:, 1] > packings.box[2])
        ):
            raise ValueError(
                f"z_range: must lie inside [0, {packings.box[2]}] for a periodic z axis"
            )
        lower = np.array(z_range[:, 0])
        upper = np.array(z_range[:, 1])
    elif packings.periodic[2]:
        lower = np.zeros(packings.num_members)
        upper = np.full(packings.num_members, packings.box[2])
    else:
        floor_margin = check_non_negative(floor_margin, "floor_margin")
        top_margin = check_non_negative(top_margin, "top_margin")
        lower = np.full(packings.num_members, floor_margin * d)
        upper = tops - top_margin * d
        if np.any(upper <= lower):
            b = int(np.argmin(upper - lower))
            raise ValueError(
                f"floor_margin/top_margin: the bed of member {b} (top {tops[b]:.4g}, "
                f"{tops[b] / d:.3g} d) is too thin for floor_margin = {floor_margin:g} d and "
                f"top_margin = {top_margin:g} d (together they must stay below {tops[b] / d:.3g} d); "
                f"lower them (hsjax analyze: --floor-margin, --top-margin; in Python: floor_margin=, "
                f"top_margin=, or an explicit z_range=(z_lo, z_hi))"
            )
    return lower, upper, tops


def bulk_region(
    positions,
    diameters,
    box,
    periodic=(True, True, False),
    active=None,
    z_range=None,
    floor_margin: float = 3.0,
    top_margin: float = 2.0,
    reference_diameter=None,
):
    """The default "bulk" height region ``[floor_margin d, top - top_margin d]``.

    Args:
        positions: ``(N, 3)`` or ``(B, N, 3)`` [length].
        diameters: ``(N,)`` or ``(B, N)`` [length].
        box: ``(Lx, Ly, H)`` [length].
        periodic: three bools.
        active: optional bool mask.
        z_range: optional explicit ``(z_lo, z_hi)`` or ``(B, 2)`` per member [length].
        floor_margin: excluded height above the floor [units of d].
        top_margin: excluded depth below the bed top [units of d].
        reference_diameter: unit d [length].

    Returns:
        ``(z_lo, z_hi)`` [length], each a float or ``(B,)`` array.
    """
    packings = prepare_packings(positions, diameters, box, periodic, active, reference_diameter)
    lower, upper, _ = region_bounds(packings, z_range, floor_margin, top_margin)
    return packings.unbatch(lower), packings.unbatch(upper)


#: Kinds of :class:`AnalysisRegions` (see the module docstring).
REGION_KINDS = ("bulk", "fitted", "whole_bed", "whole_box")


class AnalysisRegions(NamedTuple):
    """The height region each member's structure is analysed over (see the module docstring).

    Every field is a ``(B,)`` array (a scalar for one packing).

    Attributes:
        kind: ``"bulk"``, ``"fitted"``, ``"whole_bed"`` or ``"whole_box"``.
        z_lo: lower face [length].
        z_hi: upper face [length].
        floor_margin: the margin above the floor actually used [units of d].
        top_margin: the margin below the bed top actually used [units of d].
        bulk_fits: whether the requested bulk region fits the bed (bulk quantities defined).
        bed_top: measured bed top [length] (``box[2]`` for periodic z).
        num_centres: sphere centres inside ``[z_lo, z_hi]``.
        reference_diameter: unit d [length].
    """

    kind: np.ndarray
    z_lo: np.ndarray
    z_hi: np.ndarray
    floor_margin: np.ndarray
    top_margin: np.ndarray
    bulk_fits: np.ndarray
    bed_top: np.ndarray
    num_centres: np.ndarray
    reference_diameter: float


def analysis_regions(
    positions,
    diameters,
    box,
    periodic=(True, True, False),
    active=None,
    floor_margin: float = 3.0,
    top_margin: float = 2.0,
    min_thickness: float = 1.0,
    column_width: float = 2.0,
    reference_diameter=None,
) -> AnalysisRegions:
    """The bulk region where it fits each bed, else a region fitted to the bed.

    The rule is in the module docstring ("Fitted region"). Pass ``z_range=(z_lo, z_hi)`` of
    the result, stacked to ``(B, 2)``, to the other analyses to use it.

    Args:
        positions: ``(N, 3)`` or ``(B, N, 3)`` [length].
        diameters: ``(N,)`` or ``(B, N)`` [length].
        box: ``(Lx, Ly, H)`` [length].
        periodic: three bools.
        active: optional bool mask.
        floor_margin: requested margin above the floor [units of d].
        top_margin: requested margin below the bed top [units of d].
        min_thickness: the least thickness of bulk region that counts as fitting, and the
            thickness of a fitted region [units of d].
        column_width: column side for the bed-top measurement [units of d].
        reference_diameter: unit d [length]; default the mean active diameter.

    Returns:
        :class:`AnalysisRegions`.

    Example:
        >>> import numpy as np
        >>> grid = np.stack(np.meshgrid(*[np.arange(4) + 0.5] * 3), -1).reshape(-1, 3)
        >>> three_layers = grid[grid[:, 2] < 3]  # a bed 3 d thick
        >>> regions = analysis_regions(three_layers, np.ones(48), (4, 4, 10))
        >>> str(regions.kind), round(float(regions.z_lo), 6), round(float(regions.z_hi), 6)
        ('fitted', 1.2, 2.2)
    """
    packings = prepare_packings(positions, diameters, box, periodic, active, reference_diameter)
    floor_margin = check_non_negative(floor_margin, "floor_margin")
    top_margin = check_non_negative(top_margin, "top_margin")
    min_thickness = check_positive(min_thickness, "min_thickness")
    tops = _bed_tops(packings, check_positive(column_width, "column_width"))
    d = packings.reference_diameter
    num_members = packings.num_members
    kind = np.empty(num_members, dtype=object)
    lower, upper = np.zeros(num_members), np.array(tops, dtype=np.float64)
    scale = np.ones(num_members)
    fits = np.ones(num_members, dtype=bool)
    num_centres = np.zeros(num_members, dtype=int)
    for b in range(num_members):
        z = packings.member(b).positions[:, 2]
        if packings.periodic[2]:
            kind[b], scale[b] = "whole_box", 0.0
            num_centres[b] = len(z)
            continue
        top = tops[b]
        wanted = min(min_thickness * d, top)
        margins = (floor_margin + top_margin) * d
        # A relative tolerance so that a bed exactly as thick as margins + w still fits.
        fits[b] = top - margins >= wanted * (1.0 - 1e-12)
        if not fits[b]:
            scale[b] = max(0.0, (top - wanted) / margins) if margins > 0 else 0.0
        kind[b] = "bulk" if fits[b] else ("fitted" if scale[b] > 0 else "whole_bed")
        lower[b] = scale[b] * floor_margin * d
        upper[b] = top - scale[b] * top_margin * d
        num_centres[b] = int(np.sum((z >= lower[b]) & (z <= upper[b])))
        if num_centres[b] < 2:
            kind[b], lower[b], upper[b], scale[b] = "whole_bed", 0.0, top, 0.0
            num_centres[b] = int(np.sum((z >= 0.0) & (z <= top)))
    u = packings.unbatch
    return AnalysisRegions(
        u(kind.astype(str)),
        u(lower),
        u(upper),
        u(scale * floor_margin),
        u(scale * top_margin),
        u(fits),
        u(tops),
        u(num_centres),
        d,
    )


class BulkPackingFraction(NamedTuple):
    """Packing fraction of a horizontal region (``(B,)`` arrays; floats for one packing).

    Attributes:
        packing_fraction: sphere volume inside the region over the region volume.
        z_lo: lower region face [length].
        z_hi: upper region face [length].
        bed_top: measured bed top [length] (``box[2]`` for periodic z).
        sphere_volume: sphere volume inside the region [length^3].
        region_volume: ``Lx * Ly * (z_hi - z_lo)`` [length^3].
        reference_diameter: unit d [length].
    """

    packing_fraction: np.ndarray
    z_lo: np.ndarray
    z_hi: np.ndarray
    bed_top: np.ndarray
    sphere_volume: np.ndarray
    region_volume: np.ndarray
    reference_diameter: float


def _volume_in_slabs(packings: Packings, z_lo, z_hi) -> np.ndarray:
    """(B, K) sphere volume inside slabs ``[z_lo[b, k], z_hi[b, k]]``."""
    z_lo = np.asarray(z_lo, dtype=np.float64)
    z_hi = np.asarray(z_hi, dtype=np.float64)
    volume = np.zeros(z_lo.shape)
    for b in range(packings.num_members):
        member = packings.member(b)
        radius = 0.5 * member.diameters[:, None]
        for shift in _z_images(packings):
            centre = member.positions[:, 2, None] + shift
            volume[b] += sphere_slab_volume(centre, radius, z_lo[b][None], z_hi[b][None]).sum(0)
    return volume


def bulk_packing_fraction(
    positions,
    diameters,
    box,
    periodic=(True, True, False),
    active=None,
    z_range=None,
    floor_margin: float = 3.0,
    top_margin: float = 2.0,
    reference_diameter=None,
) -> BulkPackingFraction:
    """Exact packing fraction of the bulk height region.

    Every sphere contributes its exact volume inside the region (spherical caps where the
    region's faces cut it; images across a periodic z face).

    Args:
        positions: ``(N, 3)`` or ``(B, N, 3)`` float array [length].
        diameters: ``(N,)`` or ``(B, N)`` [length].
        box: ``(Lx, Ly, H)`` [length].
        periodic: three bools.
        active: optional ``(N,)`` or ``(B, N)`` bool mask.
        z_range: optional ``(z_lo, z_hi)`` or ``(B, 2)`` per member [length]; default the bulk
            region.
        floor_margin: excluded height above the floor [units of d] (slab only).
        top_margin: excluded depth below the bed top [units of d] (slab only).
        reference_diameter: unit d [length]; default the mean active diameter.

    Returns:
        :class:`BulkPackingFraction`.

    Example:
        >>> import numpy as np
        >>> grid = np.stack(np.meshgrid(*[np.arange(4) + 0.5] * 3), -1).reshape(-1, 3)
        >>> result = bulk_packing_fraction(grid, np.ones(64), (4, 4, 4), (True,) * 3)
        >>> round(float(result.packing_fraction), 6)  # simple cubic, pi / 6
        0.523599
    """
    packings = prepare_packings(positions, diameters, box, periodic, active, reference_diameter)
    lower, upper, tops = region_bounds(packings, z_range, floor_margin, top_margin)
    volume = _volume_in_slabs(packings, lower[:, None], upper[:, None])[:, 0]
    region_volume = packings.box[0] * packings.box[1] * (upper - lower)
    u = packings.unbatch
    return BulkPackingFraction(
        u(volume / region_volume),
        u(lower),
        u(upper),
        u(tops),
        u(volume),
        u(region_volume),
        packings.reference_diameter,
    )


def cumulative_packing_fraction(
    positions, diameters, box, heights, periodic=(True, True, False), active=None
):
    """The thesis's "plane growth" fraction: sphere volume in ``[0, h]`` over ``Lx Ly h``.

    This is the cumulative fraction of the layer from the floor up to the plane ``z = h``
    (the thesis's tables C.5 / C.6), with exact spherical caps.

    Args:
        positions: ``(N, 3)`` or ``(B, N, 3)`` [length].
        diameters: ``(N,)`` or ``(B, N)`` [length].
        box: ``(Lx, Ly, H)`` [length].
        heights: ``(H,)`` plane heights ``h > 0`` [length].
        periodic: three bools.
        active: optional bool mask.

    Returns:
        ``(H,)`` or ``(B, H)`` packing fractions.
    """
    packings = prepare_packings(positions, diameters, box, periodic, active)
    heights = np.atleast_1d(np.asarray(heights, dtype=np.float64))
    if heights.ndim != 1 or not np.all(np.isfinite(heights)) or np.any(heights <= 0):
        raise ValueError("heights: expected a 1-D array of positive finite plane heights")
    lower = np.zeros((packings.num_members, len(heights)))
    upper = np.broadcast_to(heights, lower.shape)
    volume = _volume_in_slabs(packings, lower, upper)
    return packings.unbatch(volume / (packings.box[0] * packings.box[1] * heights))


class PackingProfile(NamedTuple):
    """Local slab packing fractions phi(z).

    Attributes:
        edges: ``(K + 1,)`` bin edges [length], from 0.
        centres: ``(K,)`` bin centres [length].
        packing_fraction: ``(K,)`` or ``(B, K)``: sphere volume in each bin over ``Lx Ly dz``.
        reference_diameter: unit d [length].
    """

    edges: np.ndarray
    centres: np.ndarray
    packing_fraction: np.ndarray
    reference_diameter: float


def packing_fraction_profile(
    positions,
    diameters,
    box,
    periodic=(True, True, False),
    active=None,
    bin_width: float = 0.05,
    z_max=None,
    reference_diameter=None,
) -> PackingProfile:
    """Local packing-fraction profile phi(z) from exact sphere-slab volumes.

    Bins of width ``bin_width * d`` start at the floor z = 0 and reach ``z_max`` (default: the
    highest sphere top over the batch, rounded up to a whole bin; ``Lz`` for periodic z, where
    the last bin may be narrower). With the default ``z_max`` the profile integrates exactly to
    the total sphere volume: ``sum(phi * Lx * Ly * dz) = sum(pi d_i^3 / 6)``.

    Args:
        positions: ``(N, 3)`` or ``(B, N, 3)`` [length].
        diameters: ``(N,)`` or ``(B, N)`` [length].
        box: ``(Lx, Ly, H)`` [length].
        periodic: three bools.
        active: optional bool mask.
        bin_width: bin width [units of d].
        z_max: optional top of the profile [length].
        reference_diameter: unit d [length].

    Returns:
        :class:`PackingProfile`.
    """
    packings = prepare_packings(positions, diameters, box, periodic, active, reference_diameter)
    width = check_positive(bin_width, "packing_fraction_profile bin_width") * packings.reference_diameter
    if z_max is None:
        if packings.periodic[2]:
            z_max = packings.box[2]
        else:
            highest = np.nanmax(
                np.where(
                    packings.active, packings.positions[..., 2] + 0.5 * packings.diameters, -np.inf
                )
            )
            z_max = width * np.ceil(highest / width * (1 - 1e-12))
    z_max = check_positive(z_max, "z_max")
    num_bins = max(1, int(np.ceil(z_max / width - 1e-9)))
    # Edges from integer multiples of the width (no accumulated rounding); last edge = z_max.
    edges = np.minimum(width * np.arange(num_bins + 1), z_max)
    edges[-1] = z_max
    volume = np.zeros((packings.num_members, num_bins))

    def one_member(b):
        member = packings.member(b)
        radius = 0.5 * member.diameters[:, None]
        for shift in _z_images(packings):
            below = sphere_volume_below(member.positions[:, 2, None] + shift, radius, edges[None])
            volume[b] += np.diff(below, axis=1).sum(0)

    for_each_member(one_member, packings.num_members)
    phi = volume / (packings.box[0] * packings.box[1] * np.diff(edges))
    return PackingProfile(
        edges, 0.5 * (edges[1:] + edges[:-1]), packings.unbatch(phi), packings.reference_diameter
    )


def _solid_in_sample_spheres(origin, num_origins, radius, distance, radii):
    """Solid volume of neighbour spheres inside sample spheres, for all ascending ``radii``.

    A neighbour of radius b at distance c lies wholly inside a sample sphere of radius a when
    ``c <= |a - b|`` (volume ``4/3 pi min(a, b)^3``), cuts it when ``|a - b| < c < a + b``
    and misses it otherwise. In the cutting range the lens volume is a Laurent polynomial in c,

        V = pi / 12 [c^3 - 3 (s^2 + q) c + 2 s (s^2 + 3 q) - 3 q s^2 / c],
        s = a + b,  q = (a - b)^2

    (the expansion of the formula in :mod:`hsjax.analysis.geometry`), so for each neighbour
    radius b the sum over all records of one sample centre needs only the sums of
    ``c^3, c, 1, 1/c`` over a contiguous range of that centre's records sorted by c. Those come
    from prefix sums, which makes the cost O(M log M) for M records instead of one lens
    evaluation per (record, radius). Packings with many distinct neighbour radii fall back to
    direct evaluation.

    Args:
        origin: ``(M,)`` int sample-centre slot of each neighbour record.
        num_origins: number of sample centres.
        radius: ``(M,)`` neighbour radii.
        distance: ``(M,)`` centre distances (> 0).
        radii: ``(R,)`` ascending sample radii.

    Returns:
        ``(num_origins, R)`` solid volume.
    """
    num_radii = len(radii)
    solid = np.zeros((num_origins, num_radii))
    if len(distance) == 0:
        return solid
    species = np.unique(radius)
    if len(species) > 16:
        return _solid_by_direct_evaluation(origin, num_origins, radius, distance, radii)
    # Records of one centre become one block of the sort key; K exceeds every distance and
    # boundary so blocks never mix. (Rounding of the key only moves records sitting exactly on
    # a boundary, where the volume is continuous, so it does not change the result.)
    span = float(distance.max() + radii.max() + radius.max()) + 1.0
    offsets = np.arange(num_origins)[:, None] * span
    for b in species:
        mine = radius == b
        c = distance[mine]
        key = origin[mine] * span + c
        order = np.argsort(key, kind="stable")
        key, c = key[order], c[order]
        inverse = np.divide(1.0, c, out=np.zeros_like(c), where=c > 0)
        prefix = [
            np.concatenate([[0.0], np.cumsum(power)])
            for power in (c**3, c, np.ones_like(c), inverse)
        ]
        inner = np.abs(radii - b)  # whole sphere inside (or sample inside sphere) up to here
        outer = radii + b  # no overlap from here
        first = np.searchsorted(key, offsets, side="left")  # start of each centre's block
        inside_end = np.searchsorted(key, offsets + inner, side="right")
        cut_end = np.searchsorted(key, offsets + outer, side="left")
        whole_count = inside_end - first
        solid += whole_count * (4.0 / 3.0 * np.pi * np.minimum(radii, b) ** 3)
        sums = [p[cut_end] - p[inside_end] for p in prefix]  # (num_origins, R) each
        s = radii + b
        q = (radii - b) ** 2
        solid += (
            np.pi
            / 12.0
            * (
                sums[0]
                - 3.0 * (s * s + q) * sums[1]
                + 2.0 * s * (s * s + 3.0 * q) * sums[2]
                - 3.0 * q * s * s * sums[3]
            )
        )
    return solid


def _solid_by_direct_evaluation(origin, num_origins, radius, distance, radii):
    """:func:`_solid_in_sample_spheres` by one lens evaluation per cutting (record, radius)."""
    num_radii = len(radii)
    first_whole = np.searchsorted(radii, distance + radius, side="left")
    first_cut = np.searchsorted(radii, distance - radius, side="right")
    whole = np.bincount(
        origin * (num_radii + 1) + first_whole,
        weights=4.0 / 3.0 * np.pi * radius**3,
        minlength=num_origins * (num_radii + 1),
    )
    solid = np.cumsum(whole.reshape(num_origins, num_radii + 1), axis=1)[:, :num_radii]
    cut_count = np.maximum(first_whole - first_cut, 0)
    record = np.repeat(np.arange(len(distance)), cut_count)
    offsets = np.cumsum(cut_count) - cut_count
    radius_index = first_cut[record] + np.arange(len(record)) - offsets[record]
    lens = sphere_intersection_volume(radii[radius_index], radius[record], distance[record])
    flat = np.bincount(
        origin[record] * num_radii + radius_index, weights=lens, minlength=num_origins * num_radii
    )
    return solid + flat.reshape(num_origins, num_radii)


class SphericalGrowth(NamedTuple):
    """Spherical-growth packing fractions (the thesis's sample spheres).

    Attributes:
        radii: ``(R,)`` sample-sphere radii [length].
        packing_fraction: ``(R,)`` or ``(B, R)`` mean over sample centres of the solid volume
            inside the sample sphere over its volume (NaN where no centre qualifies).
        num_centres: ``(R,)`` or ``(B, R)`` int, sample centres used at each radius.
        mean: ``()`` or ``(B,)`` mean of ``packing_fraction`` over the radii.
        std: ``()`` or ``(B,)`` sample standard deviation (n - 1) over the radii, as in the
            thesis's "0.555 +- 0.015".
        mode: ``"thesis"`` or ``"corrected"``.
        reference_diameter: unit d [length].
    """

    radii: np.ndarray
    packing_fraction: np.ndarray
    num_centres: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    mode: str
    reference_diameter: float


def spherical_growth_packing_fraction(
    positions,
    diameters,
    box,
    periodic=(True, True, False),
    active=None,
    mode: str = "corrected",
    radii=None,
    centre_half_width: float = 3.0,
    sample_centre=None,
    z_range=None,
    column_width: float = 2.0,
    reference_diameter=None,
) -> SphericalGrowth:
    """The thesis's "spherical growth" packing fraction, faithful or corrected.

    For sample spheres of radius ``a`` centred on sphere centres, the solid volume inside is
    the sum of exact lens volumes (:func:`~hsjax.analysis.geometry.sphere_intersection_volume`)
    over all spheres and their images in the periodic axes (x, y only for a slab; never z
    through the floor, unlike the thesis's program B.3).

    * ``mode="thesis"``: sample centres are the sphere centres inside the cube of half-side
      ``centre_half_width * d`` (the thesis's "centres within 2 / 3 / 4 sphere dia." columns)
      around ``sample_centre`` (default ``(Lx/2, Ly/2, THESIS_SAMPLE_CENTRE_HEIGHT * d)``), and
      the sample spheres are **not** clipped to the bed, so they lose volume to the space below
      the floor and above the free surface (which is why the thesis's values fall with radius).
    * ``mode="corrected"``: at each radius only the centres whose sample sphere lies entirely
      inside the bed, ``[0, top]`` (or ``z_range``) in z and inside any side walls, are used.

    The radii default to the thesis's ``d + k d / 6`` for k = 0..18 (0.30 ... 1.20 in steps of
    0.05 in for d = 0.3 in), built from an integer loop so that all 19 radii are present.

    Args:
        positions: ``(N, 3)`` or ``(B, N, 3)`` [length].
        diameters: ``(N,)`` or ``(B, N)`` [length].
        box: ``(Lx, Ly, H)`` [length].
        periodic: three bools.
        active: optional bool mask.
        mode: ``"thesis"`` or ``"corrected"``.
        radii: optional ``(R,)`` sample radii [length].
        centre_half_width: thesis mode: half-side of the sample-centre cube [units of d].
        sample_centre: thesis mode: centre of that cube ``(x, y, z)`` [length].
        z_range: corrected mode: optional ``(z_lo, z_hi)`` the sample spheres must stay in.
        column_width: column side for the bed-top measurement [units of d].
        reference_diameter: unit d [length].

    Returns:
        :class:`SphericalGrowth`.
    """
    if mode not in ("thesis", "corrected"):
        raise ValueError(f"mode: expected 'thesis' or 'corrected', got {mode!r}")
    packings = prepare_packings(positions, diameters, box, periodic, active, reference_diameter)
    d = packings.reference_diameter
    if radii is None:
        radii = d * (1.0 + np.arange(19) / 6.0)
    radii = np.atleast_1d(np.asarray(radii, dtype=np.float64))
    if radii.ndim != 1 or not np.all(np.isfinite(radii)) or np.any(radii <= 0):
        raise ValueError("radii: expected a 1-D array of positive sample radii")
    box_array = packings.box
    if mode == "thesis":
        half_width = check_positive(centre_half_width, "centre_half_width") * d
        if sample_centre is None:
            sample_centre = (box_array[0] / 2, box_array[1] / 2, THESIS_SAMPLE_CENTRE_HEIGHT * d)
        sample_centre = np.asarray(sample_centre, dtype=np.float64)
        if sample_centre.shape != (3,) or not np.all(np.isfinite(sample_centre)):
            raise ValueError(f"sample_centre: expected (x, y, z), got {sample_centre!r}")
        bed_lo = bed_hi = None
    else:
        if z_range is not None:
            z_range = np.asarray(z_range, dtype=np.float64)
            if z_range.shape != (2,) or not z_range[1] > z_range[0]:
                raise ValueError(
                    f"z_range: expected (z_lo, z_hi) with z_lo < z_hi, got {z_range!r}"
                )
            bed_lo = np.full(packings.num_members, z_range[0])
            bed_hi = np.full(packings.num_members, z_range[1])
        elif packings.periodic[2]:
            bed_lo = bed_hi = None  # a bulk box has no floor or top to stay away from
        else:
            bed_lo = np.zeros(packings.num_members)
            bed_hi = _bed_tops(packings, check_positive(column_width, "column_width"))

    num_radii = len(radii)
    phi = np.full((packings.num_members, num_radii), np.nan)
    num_centres = np.zeros((packings.num_members, num_radii), dtype=int)
    sample_volume = 4.0 / 3.0 * np.pi * radii**3
    order = np.argsort(radii, kind="stable")
    sorted_radii = radii[order]
    unsort = np.argsort(order)

    def one_member(b):
        member = packings.member(b)
        points = member.positions
        # Per-radius eligibility of each sphere centre as a sample centre, (n, R).
        if mode == "thesis":
            offset = points - sample_centre
            for axis in range(2):
                if packings.periodic[axis]:  # the cube is centred in a periodic box
                    length = box_array[axis]
                    offset[:, axis] -= length * np.round(offset[:, axis] / length)
            in_cube = np.all(np.abs(offset) < half_width, axis=1)
            eligible = np.repeat(in_cube[:, None], num_radii, axis=1)
        else:
            eligible = np.ones((len(points), num_radii), dtype=bool)
            if bed_lo is not None:
                eligible &= (points[:, 2, None] - radii >= bed_lo[b]) & (
                    points[:, 2, None] + radii <= bed_hi[b]
                )
            for axis in range(2):
                if not packings.periodic[axis]:
                    eligible &= (points[:, axis, None] - radii >= 0) & (
                        points[:, axis, None] + radii <= box_array[axis]
                    )
        # Eligibility is monotone in the radius (a sample sphere that fits the bed at radius a
        # fits at every smaller one), so each centre needs neighbours only out to its own
        # largest eligible radius: group the centres by that radius and query each group with
        # its own cutoff. This cuts the work several-fold in a shallow bed.
        eligible_sorted = eligible[:, order]
        largest = np.where(
            eligible_sorted.any(axis=1),
            num_radii - 1 - np.argmax(eligible_sorted[:, ::-1], axis=1),
            -1,
        )
        largest_neighbour_radius = 0.5 * member.diameters.max()
        search = NeighbourSearch(
            points, box_array, packings.periodic, sorted_radii[-1] + largest_neighbour_radius
        )
        slot_of_sphere = np.full(len(points), -1)
        solid_sum = np.zeros(num_radii)  # in sorted-radius order
        counts = np.zeros(num_radii, dtype=int)
        # Buckets of 4 radii: few queries, each with the bucket's largest radius as cutoff.
        bucket_top = np.minimum((largest // 4) * 4 + 3, num_radii - 1)
        for k in np.unique(bucket_top[largest >= 0]):
            centres = np.flatnonzero((bucket_top == k) & (largest >= 0))
            pairs = search.pairs(sorted_radii[k] + largest_neighbour_radius, query=centres)
            slot_of_sphere[centres] = np.arange(len(centres))
            solid = _solid_in_sample_spheres(
                slot_of_sphere[pairs.i],
                len(centres),
                0.5 * member.diameters[pairs.j],
                pairs.distance,
                sorted_radii[: k + 1],
            )
            # The central sphere itself (distance 0) lies inside every sample sphere >= r.
            solid += sphere_intersection_volume(
                sorted_radii[None, : k + 1], 0.5 * member.diameters[centres, None], 0.0
            )
            use = eligible_sorted[centres, : k + 1]
            solid_sum[: k + 1] += np.where(use, solid, 0.0).sum(axis=0)
            counts[: k + 1] += use.sum(axis=0)
        num_centres[b] = counts[unsort]
        with np.errstate(invalid="ignore", divide="ignore"):
            phi[b] = (solid_sum / counts)[unsort] / sample_volume

    for_each_member(one_member, packings.num_members)
    with warnings.catch_warnings():
        # Radii with no eligible centre are NaN; all-NaN rows give NaN without a warning.
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(phi, axis=1)
        std = np.nanstd(phi, axis=1, ddof=1)
    u = packings.unbatch
    return SphericalGrowth(radii, u(phi), u(num_centres), u(mean), u(std), mode, d)
