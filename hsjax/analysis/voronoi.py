"""Voronoi / radical (Laguerre) tessellation: local packing fraction and face neighbours.

Backends
--------
* ``"pyvoro"`` (default, voro++ through ``pyvoro.compute_voronoi``): any periodicity. For a slab
  the container is ``[0, Lx] x [0, Ly] x [0, H_top]`` with ``periodic = [px, py, False]``, where
  ``H_top`` is the highest sphere top ``max(z_i + d_i / 2)``; the floor z = 0 and the plane
  ``H_top`` are walls. With ``radical=True`` (default) the sphere radii are passed, giving the
  radical (Laguerre) tessellation, which is the right one for polydisperse packings and equals
  the ordinary Voronoi tessellation for equal spheres.
* ``"freud"`` (``freud.locality.Voronoi``): fully periodic boxes only, ordinary Voronoi only
  (it takes no radii). Use it as the independent cross-check.

In every case the cell volumes sum to the container volume. The cells of spheres at the free
surface reach up to the ``H_top`` wall and are far too large; they are flagged ``touches_top``
and excluded from the statistics, as are spheres outside the analysed height region (default:
the bulk region). Cells touching the floor are real (the floor is the container wall).

The local packing fraction of sphere i is ``(pi d_i^3 / 6) / V_cell(i)``; the face-sharing
neighbour count is the number of cell faces shared with other cells (walls excluded).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ._inputs import prepare_packings
from ._parallel import for_each_member
from .geometry import sphere_volume
from .packing import region_bounds

__all__ = ["VoronoiCells", "voronoi_cells"]

# voro++ wall ids in pyvoro's face lists: -1/-2 x low/high, -3/-4 y, -5/-6 z.
_TOP_WALL = -6
_FLOOR_WALL = -5


class VoronoiCells(NamedTuple):
    """Per-sphere Voronoi cells. A single packing drops the leading ``B``.

    Attributes:
        volume: ``(B, N)`` cell volume [length^3] (NaN inactive).
        local_packing_fraction: ``(B, N)`` sphere volume over cell volume.
        num_faces: ``(B, N)`` int faces shared with other cells (-1 inactive).
        touches_top: ``(B, N)`` bool, cell has a face on the top wall.
        touches_floor: ``(B, N)`` bool, cell has a face on the floor.
        selected: ``(B, N)`` bool, in the analysed region and not touching the top.
        container_volume: ``(B,)`` [length^3].
        mean_local_packing_fraction: ``(B,)`` mean local fraction over the selected cells.
        region_packing_fraction: ``(B,)`` total sphere volume / total cell volume of the
            selected cells.
        mean_num_faces: ``(B,)`` mean face count over the selected cells.
    """

    volume: np.ndarray
    local_packing_fraction: np.ndarray
    num_faces: np.ndarray
    touches_top: np.ndarray
    touches_floor: np.ndarray
    selected: np.ndarray
    container_volume: np.ndarray
    mean_local_packing_fraction: np.ndarray
    region_packing_fraction: np.ndarray
    mean_num_faces: np.ndarray


def _pyvoro_cells(points, radii, box, periodic, top):
    import pyvoro

    limits = [
        [0.0, float(box[0])],
        [0.0, float(box[1])],
        [0.0, float(box[2]) if periodic[2] else float(top)],
    ]
    for axis in range(2):
        if not periodic[axis] and (points[:, axis].min() < 0 or points[:, axis].max() > box[axis]):
            raise ValueError(f"positions: centres outside the side walls on axis {'xy'[axis]}")
    # voro++'s block size: about two spheres per block edge is efficient.
    dispersion = float(2.0 * np.mean(2.0 * radii)) if radii is not None else 2.0
    cells = pyvoro.compute_voronoi(
        points.tolist(),
        limits,
        dispersion,
        radii=[] if radii is None else radii.tolist(),
        periodic=[bool(p) for p in periodic],
    )
    if len(cells) != len(points):
        raise ValueError("positions: voro++ lost spheres (centres outside the container?)")
    volume = np.array([cell["volume"] for cell in cells])
    faces = [[face["adjacent_cell"] for face in cell["faces"]] for cell in cells]
    num_faces = np.array([sum(1 for f in fs if f >= 0) for fs in faces])
    touches_top = np.array([_TOP_WALL in fs for fs in faces])
    touches_floor = np.array([_FLOOR_WALL in fs for fs in faces])
    return volume, num_faces, touches_top, touches_floor, limits


def _freud_cells(points, box):
    import freud

    freud_box = freud.box.Box(*box)
    centred = (points - 0.5 * box).astype(np.float32)  # freud wants [-L/2, L/2)
    voronoi = freud.locality.Voronoi()
    voronoi.compute((freud_box, centred))
    volume = np.asarray(voronoi.volumes, dtype=np.float64)
    num_faces = np.bincount(voronoi.nlist.query_point_indices, minlength=len(points))
    none = np.zeros(len(points), dtype=bool)
    return volume, num_faces, none, none.copy()


def voronoi_cells(
    positions,
    diameters,
    box,
    periodic=(True, True, False),
    active=None,
    backend: str = "pyvoro",
    radical: bool = True,
    z_range=None,
    floor_margin: float = 3.0,
    top_margin: float = 2.0,
    reference_diameter=None,
) -> VoronoiCells:
    """Voronoi or radical tessellation of each packing.

    Args:
        positions: ``(N, 3)`` or ``(B, N, 3)`` [length].
        diameters: ``(N,)`` or ``(B, N)`` [length].
        box: ``(Lx, Ly, H)`` [length].
        periodic: three bools.
        active: optional bool mask.
        backend: ``"pyvoro"`` or ``"freud"`` (fully periodic, equal-weight Voronoi only).
        radical: radical (Laguerre) tessellation with the sphere radii (pyvoro only).
        z_range: optional ``(z_lo, z_hi)``, or ``(B, 2)`` one per member, [length] for the
            statistics; default bulk region.
        floor_margin: bulk region margin above the floor [units of d].
        top_margin: bulk region margin below the bed top [units of d].
        reference_diameter: unit d [length].

    Returns:
        :class:`VoronoiCells`.

    Example:
        >>> import numpy as np
        >>> grid = np.stack(np.meshgrid(*[np.arange(4) + 0.5] * 3), -1).reshape(-1, 3)
        >>> cells = voronoi_cells(grid, np.ones(64), (4, 4, 4), (True,) * 3)
        >>> float(np.round(cells.mean_local_packing_fraction, 6))  # unit cubes: pi / 6
        0.523599
    """
    if backend not in ("pyvoro", "freud"):
        raise ValueError(f"backend: expected 'pyvoro' or 'freud', got {backend!r}")
    packings = prepare_packings(
        positions, diameters, box, periodic, active, reference_diameter, min_spheres=2
    )
    if backend == "freud" and not all(packings.periodic):
        raise ValueError("backend: freud's Voronoi needs a fully periodic box; use 'pyvoro'")
    lower, upper, _ = region_bounds(packings, z_range, floor_margin, top_margin)
    num_members, num_slots = packings.num_members, packings.num_slots
    volume = np.full((num_members, num_slots), np.nan)
    num_faces = np.full((num_members, num_slots), -1)
    touches_top = np.zeros((num_members, num_slots), dtype=bool)
    touches_floor = np.zeros((num_members, num_slots), dtype=bool)
    selected = np.zeros((num_members, num_slots), dtype=bool)
    container_volume = np.zeros(num_members)

    def one_member(b):
        member = packings.member(b)
        points, member_diameters = member.positions, member.diameters
        if backend == "freud":
            cells = _freud_cells(points, packings.box)
            container_volume[b] = np.prod(packings.box)
        else:
            top = float(np.max(points[:, 2] + 0.5 * member_diameters))
            if packings.is_slab and points[:, 2].min() < 0:
                raise ValueError("positions: sphere centres below the floor z = 0")
            *cells, limits = _pyvoro_cells(
                points,
                0.5 * member_diameters if radical else None,
                packings.box,
                packings.periodic,
                top,
            )
            container_volume[b] = np.prod([hi - lo for lo, hi in limits])
        cell_volume, faces, top_flag, floor_flag = cells
        index = member.index
        volume[b, index] = cell_volume
        num_faces[b, index] = faces
        touches_top[b, index] = top_flag
        touches_floor[b, index] = floor_flag
        z = points[:, 2]
        selected[b, index] = (z >= lower[b]) & (z <= upper[b]) & ~top_flag

    for_each_member(one_member, num_members)
    local = sphere_volume(packings.diameters) / volume
    with np.errstate(invalid="ignore", divide="ignore"):
        count = selected.sum(axis=1)
        mean_local = np.where(selected, local, 0.0).sum(axis=1) / count
        region_fraction = np.where(selected, sphere_volume(packings.diameters), 0.0).sum(
            axis=1
        ) / np.where(selected, volume, 0.0).sum(axis=1)
        mean_faces = np.where(selected, num_faces, 0).sum(axis=1) / count
    u = packings.unbatch
    return VoronoiCells(
        u(volume),
        u(local),
        u(num_faces),
        u(touches_top),
        u(touches_floor),
        u(selected),
        u(container_volume),
        u(mean_local),
        u(region_fraction),
        u(mean_faces),
    )
