"""Initial configurations: random sequential insertion, a loose lattice, the thesis's layered start,
and positions from an array or a file.

All of them run on the host in NumPy (they run once per packing) and return float64 arrays of shape
(N, 3). Randomness comes from a JAX key (:func:`hsjax.rng.numpy_generator`), so the same seed gives
the same start.

Random sequential insertion is vectorised: each round proposes one candidate for each of the next
``batch`` unplaced spheres, rejects candidates that overlap an already placed sphere (a cell grid
makes that O(candidates)), then accepts the survivors greedily in index order against each other.
That is exactly sequential insertion with the candidates in that order. After ``max_attempts``
candidates in total it stops with :class:`InsertionError`, which says how many spheres fitted.
"""

from __future__ import annotations

import math
import os
import zipfile
from typing import Optional, Sequence, Tuple

import numpy as np

from . import rng as rng_lib
from . import space
from .scene import check_allocation, limit_cell_counts

__all__ = [
    "InsertionError",
    "random_insertion",
    "lattice",
    "layered",
    "from_array",
    "load_positions",
    "allowed_bounds",
    "check_configuration",
]


class InsertionError(ValueError):
    """The initial configuration could not be built; the message says how many spheres fitted."""


def allowed_bounds(scene, diameters=None) -> Tuple[np.ndarray, np.ndarray]:
    """Per-sphere lower and upper bounds of the centre on each axis, (N, 3) each [length].

    Periodic axes get (-inf, inf) (coordinates wrap); walled x/y get (r, L - r); a non-periodic z
    gets (r, ceiling - r) or (r, inf) with a free top. Touching a wall is allowed.
    """
    diam = np.asarray(scene.diameters if diameters is None else diameters, dtype=np.float64)
    r = 0.5 * diam
    box = np.asarray(scene.box, dtype=np.float64)
    lo = np.full((diam.size, 3), -np.inf)
    hi = np.full((diam.size, 3), np.inf)
    for axis in range(2):
        if not scene.periodic[axis]:
            lo[:, axis] = r
            hi[:, axis] = box[axis] - r
    if not scene.periodic[2]:
        lo[:, 2] = r
        if scene.has_ceiling:
            hi[:, 2] = float(scene.ceiling_height) - r
    return lo, hi


def _insertion_bounds(scene, diam, z_low=None):
    """Sampling box per sphere for insertion: like allowed_bounds but finite, inside [0, H]."""
    box = np.asarray(scene.box, dtype=np.float64)
    r = 0.5 * diam
    lo = np.zeros((diam.size, 3))
    hi = np.zeros((diam.size, 3))
    height = scene.insertion_height
    for axis in range(3):
        length = box[axis] if axis < 2 else height
        if scene.periodic[axis]:
            lo[:, axis], hi[:, axis] = 0.0, length
        else:
            lo[:, axis], hi[:, axis] = r, length - r
    if z_low is not None and not scene.periodic[2]:
        lo[:, 2] = np.maximum(lo[:, 2], z_low + r)
    return lo, hi


class _Grid:
    """A host-side cell grid over placed spheres (cell side >= largest diameter)."""

    def __init__(self, scene, d_max):
        self.box = np.asarray(scene.box, dtype=np.float64)
        self.periodic = scene.periodic
        height = scene.insertion_height
        extent = np.array([self.box[0], self.box[1], height if not scene.periodic[2] else self.box[2]])
        # At most limit_cell_counts cells: a tiny diameter in a large box gets coarser cells (the
        # same overlaps found, more candidates per cell) instead of an (L / d)^3 table.
        counts = np.maximum(1, np.floor(extent / d_max)).astype(np.int64)
        self.count = np.asarray(limit_cell_counts(counts, scene.num_spheres), dtype=np.int64)
        for axis in range(3):
            if self.periodic[axis] and self.count[axis] < 3:
                self.count[axis] = 1
        self.side = extent / self.count

    def coords(self, pos):
        c = np.floor(space.wrap_numpy(pos, self.box, self.periodic) / self.side).astype(np.int64)
        for axis in range(3):
            if self.periodic[axis]:
                c[:, axis] %= self.count[axis]
            else:
                c[:, axis] = np.clip(c[:, axis], 0, self.count[axis] - 1)
        return c

    def flat(self, c):
        return (c[:, 0] * self.count[1] + c[:, 1]) * self.count[2] + c[:, 2]


# Random sequential addition of equal spheres jams at a packing fraction of 0.3841 (Torquato, Uche
# and Stillinger, Phys. Rev. E 74, 061308, 2006): no amount of attempts inserts more.
RSA_JAMMING_FRACTION = 0.3841
# Host scratch for one block of candidates tested against the placed spheres [bytes].
_INSERTION_BLOCK_BYTES = 256 * 2**20


def _height_bound(scene) -> tuple[str, str]:
    """(what limits the insertion height, what to change to raise it), in the scene's key names."""
    box_h = float(scene.box[2])
    if scene.has_ceiling and not scene.periodic[2]:
        ceiling = float(scene.ceiling_height)
        if ceiling < box_h:
            return (f"the ceiling at {ceiling:g} (below box[2] = {box_h:g})",
                    "raise ceiling (a larger box[2] does not help)")
        if ceiling == box_h:
            return (f"box[2] = ceiling = {box_h:g}", "raise both box[2] and ceiling")
    return f"box[2] = {box_h:g}", f"enlarge box[2] (now {box_h:g})"


def _diameter_text(diam) -> str:
    return f"d = {diam[0]:g}" if np.all(diam == diam[0]) else f"d = {diam.min():g} to {diam.max():g}"


def _insertion_limit(scene, diam, z_low) -> tuple[int, str]:
    """(about the most spheres random insertion can place, the region) for spheres ``diam``.

    The region is the floor area times the insertion height (above ``z_low`` when given); the
    bound is :data:`RSA_JAMMING_FRACTION` of its volume over the mean sphere volume.
    """
    box = np.asarray(scene.box, dtype=np.float64)
    top = scene.insertion_height
    bottom = 0.0 if z_low is None or scene.periodic[2] else float(z_low)
    volume = box[0] * box[1] * max(top - bottom, 0.0)
    mean_volume = float(np.mean(np.pi / 6.0 * diam**3)) if diam.size else 1.0
    fit = math.floor(RSA_JAMMING_FRACTION * volume / mean_volume)
    region = f"{box[0]:g} x {box[1]:g} x {top - bottom:g}" + (f" above z = {bottom:g}" if bottom else "")
    return fit, region


def random_insertion(
    scene,
    key,
    *,
    fixed: Optional[np.ndarray] = None,
    z_low: Optional[float] = None,
    max_attempts: Optional[int] = None,
    batch: Optional[int] = None,
) -> np.ndarray:
    """Random sequential insertion of all (remaining) spheres, overlaps rejected.

    Args:
        scene: the :class:`~hsjax.scene.Scene`.
        key: JAX key or int seed.
        fixed: optional (M, 3) positions of spheres ``0..M-1`` already in place (not moved).
        z_low: optional lowest floor of the insertion region for the remaining spheres [length].
        max_attempts: total candidate budget; default ``max(200 N, 100000)``.
        batch: candidates proposed per round; default ``max(512, N // 8)``.

    Returns:
        (N, 3) float64 positions.

    Raises:
        InsertionError: when the budget runs out, with the number of spheres that fitted and about
            how many can fit.
    """
    n = scene.num_spheres
    diam = np.asarray(scene.diameters, dtype=np.float64)
    d_max = float(diam.max())
    gen = rng_lib.numpy_generator(rng_lib.as_key(key))
    lo, hi = _insertion_bounds(scene, diam, z_low)
    if np.any(hi < lo):
        bound, change = _height_bound(scene)
        floor = "" if z_low is None else f" above z_low = {z_low:g}"
        raise InsertionError(f"init: the insertion region{floor} is thinner than a sphere ({_diameter_text(diam)}); "
                             f"its height is set by {bound}: {change}")
    budget = max(200 * n, 100_000) if max_attempts is None else int(max_attempts)
    batch = max(512, n // 8) if batch is None else int(batch)
    if batch < 1:
        raise InsertionError(f"batch: expected an integer >= 1, got {batch}")
    # Candidate coordinates, their cells and distances to each other: a few (batch, 3) and
    # (block, batch) float64 arrays per round; the pairwise test below is done in blocks.
    check_allocation("batch", 200.0 * batch, f"{batch} candidates per insertion round; pass a smaller batch")
    grid = _Grid(scene, d_max)
    box = grid.box
    positions = np.zeros((n, 3))
    placed = np.zeros(n, dtype=bool)
    if fixed is not None:
        fixed = np.asarray(fixed, dtype=np.float64)
        positions[: len(fixed)] = fixed
        placed[: len(fixed)] = True
    num_fixed = 0 if fixed is None else len(fixed)
    attempts = 0
    offsets = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)])
    while not placed.all():
        if attempts >= budget:
            todo = diam[num_fixed:]
            fit, region = _insertion_limit(scene, todo, z_low)
            bound, change = _height_bound(scene)
            requested = n - num_fixed
            there = "" if num_fixed == 0 else f" (above the {num_fixed} fixed spheres; {requested} requested there)"
            if requested > fit:
                where = "" if num_fixed == 0 else " there"
                advice = f"Use at most about {fit} spheres{where}, {change}, or use init method 'lattice'."
            else:
                advice = (f"{requested} is near that limit, where insertion slows down: raise "
                          f"init.max_attempts, {change}, or use init method 'lattice'.")
            raise InsertionError(
                f"init: random insertion placed {int(placed.sum())} of {n} spheres in {attempts} "
                f"attempts (init.max_attempts = {budget}). Random sequential addition fills at most "
                f"about {RSA_JAMMING_FRACTION:.2f} of the volume: about {fit} spheres of "
                f"{_diameter_text(todo)} fit in the insertion region {region}{there}, whose height is "
                f"set by {bound}. {advice}"
            )
        unplaced = np.nonzero(~placed)[0][:batch]
        # Several candidates per remaining sphere late in the insertion, so every round proposes
        # about `batch` candidates (rounds, not candidates, are what costs here).
        repeats = max(1, batch // len(unplaced))
        todo = np.tile(unplaced, repeats)
        attempts += len(todo)
        cand = lo[todo] + (hi[todo] - lo[todo]) * gen.random((len(todo), 3))
        cand_d = diam[todo]
        # --- against placed spheres, through the grid
        ok = np.ones(len(todo), dtype=bool)
        idx_placed = np.nonzero(placed)[0]
        if idx_placed.size:
            pc = grid.flat(grid.coords(positions[idx_placed]))
            order = np.argsort(pc, kind="stable")
            sorted_cells = pc[order]
            num_cells = int(np.prod(grid.count))
            starts = np.searchsorted(sorted_cells, np.arange(num_cells + 1))
            cap = int(np.max(starts[1:] - starts[:-1]))
            # (block, 27, cap) slots of about 80 bytes each (index, gathered position, distance):
            # blocks of candidates keep that bounded; each candidate's answer is its own.
            block = max(1, int(_INSERTION_BLOCK_BYTES // (80 * 27 * cap)))
            for first in range(0, len(todo), block):
                rows = slice(first, first + block)
                ok[rows] = _clear_of_placed(grid, offsets, starts, order, idx_placed, positions, diam,
                                            cand[rows], cand_d[rows], cap)
        # --- among this round's survivors: keep a candidate only if it clashes with no earlier
        # survivor (a conservative, vectorised form of sequential acceptance: still random
        # sequential addition, with candidates that clash with an earlier proposal discarded).
        surv = np.nonzero(ok)[0]
        if surv.size > 1:
            surv = surv[_first_clear(cand[surv], cand_d[surv], box, grid.periodic)]
        # One candidate per sphere: the first surviving one.
        _, first = np.unique(todo[surv], return_index=True)
        surv = surv[first]
        positions[todo[surv]] = cand[surv]
        placed[todo[surv]] = True
    return space.wrap_numpy(positions, box, scene.periodic)


def _clear_of_placed(grid, offsets, starts, order, idx_placed, positions, diam, cand, cand_d, cap):
    """(m,) True for candidates that overlap no placed sphere in their 27 neighbouring cells."""
    cc = grid.coords(cand)
    neigh = cc[:, None, :] + offsets[None]
    inside = np.ones(neigh.shape[:2], dtype=bool)
    for axis in range(3):
        if grid.periodic[axis]:
            neigh[..., axis] %= grid.count[axis]
        else:
            inside &= (neigh[..., axis] >= 0) & (neigh[..., axis] < grid.count[axis])
            neigh[..., axis] = np.clip(neigh[..., axis], 0, grid.count[axis] - 1)
    cell_ids = grid.flat(neigh.reshape(-1, 3)).reshape(neigh.shape[:2])
    cell_ids = np.where(inside, cell_ids, -1)
    # Deduplicate cells per candidate (small grids repeat cells).
    cell_ids = np.sort(cell_ids, axis=1)
    dup = np.zeros_like(cell_ids, dtype=bool)
    dup[:, 1:] = cell_ids[:, 1:] == cell_ids[:, :-1]
    cell_ids = np.where(dup, -1, cell_ids)
    slot = np.arange(cap)
    start = np.where(cell_ids >= 0, starts[np.maximum(cell_ids, 0)], 0)
    count = np.where(cell_ids >= 0, starts[np.maximum(cell_ids, 0) + 1] - start, 0)
    member = start[..., None] + slot  # (m, 27, cap)
    valid = slot < count[..., None]
    member = np.where(valid, member, 0)
    j = idx_placed[order[np.minimum(member, len(order) - 1)]]
    dr = space.minimum_image_numpy(cand[:, None, None, :] - positions[j], grid.box, grid.periodic)
    r2 = np.sum(dr * dr, axis=-1)
    contact = 0.5 * (cand_d[:, None, None] + diam[j])
    return ~np.any(valid & (r2 < contact * contact), axis=(1, 2))


def _first_clear(cand, cand_d, box, periodic):
    """(s,) True for each candidate that clashes with no earlier one (in index order).

    Column blocks of the (s, s) pair test: candidate j needs only rows i < j, so memory stays at
    about ``s x block`` entries however many candidates a round proposes.
    """
    s = len(cand)
    block = max(1, int(_INSERTION_BLOCK_BYTES // (48 * s)))
    keep = np.ones(s, dtype=bool)
    for first in range(0, s, block):
        cols = np.arange(first, min(s, first + block))
        rows = slice(0, cols[-1] + 1)
        dr = space.minimum_image_numpy(cand[rows, None, :] - cand[None, cols, :], box, periodic)
        r2 = np.sum(dr * dr, axis=-1)
        contact = 0.5 * (cand_d[rows, None] + cand_d[None, cols])
        earlier = np.arange(cols[-1] + 1)[:, None] < cols[None, :]
        keep[cols] = ~np.any(earlier & (r2 < contact * contact), axis=0)
    return keep


def lattice(scene, *, spacing: Optional[float] = None) -> np.ndarray:
    """A loose simple-cubic lattice filled layer by layer from the floor.

    Args:
        scene: the scene.
        spacing: lattice constant [length]; default ``1.1 d_max``. Periodic sides are divided into a
            whole number of sites at least ``spacing`` apart.

    Raises:
        InsertionError: when N sites do not fit below the insertion height.
    """
    n = scene.num_spheres
    diam = np.asarray(scene.diameters, dtype=np.float64)
    d_max = float(diam.max())
    a = 1.1 * d_max if spacing is None else float(spacing)
    if a < d_max:
        raise InsertionError(f"init.spacing: must be >= the largest diameter {d_max:g}, got {a:g}")
    box = np.asarray(scene.box, dtype=np.float64)
    sites_axis = []
    for axis in range(2):
        if scene.periodic[axis]:
            count = int(math.floor(box[axis] / a))
            sites_axis.append((np.arange(count) + 0.5) * box[axis] / max(count, 1))
        else:
            count = int(math.floor((box[axis] - d_max) / a)) + 1
            sites_axis.append(0.5 * d_max + a * np.arange(count))
    per_layer = len(sites_axis[0]) * len(sites_axis[1])
    if per_layer == 0:
        raise InsertionError(f"init: no lattice site of spacing {a:g} fits in the box {box.tolist()}")
    layers = int(math.ceil(n / per_layer))
    height = scene.insertion_height
    if scene.periodic[2]:
        z_sites = (np.arange(layers) + 0.5) * box[2] / layers
        if layers > 1 and box[2] / layers < a:
            raise InsertionError(f"init: {n} spheres need {layers} lattice layers of spacing {a:g}; "
                                 f"only {int(box[2] // a) * per_layer} fit in box[2] = {box[2]:g}")
    else:
        z_sites = 0.5 * d_max + a * np.arange(layers)
        if z_sites[-1] + 0.5 * d_max > height + 1e-12:
            fit = (int(math.floor((height - d_max) / a)) + 1) * per_layer
            bound, change = _height_bound(scene)
            raise InsertionError(f"init: {n} spheres need {layers} lattice layers of spacing {a:g}; "
                                 f"only {fit} fit below the insertion height {height:g}, set by {bound}: "
                                 f"use at most {fit} spheres or {change}")
    zz, xx, yy = np.meshgrid(z_sites, sites_axis[0], sites_axis[1], indexing="ij")
    sites = np.stack([xx.ravel(), yy.ravel(), zz.ravel()], axis=1)
    return sites[:n].copy()


def layered(scene, key, layers: Sequence[int], *, max_attempts: Optional[int] = None) -> np.ndarray:
    """The thesis's two-species start (its program's 'layer' option, App. B.1): large spheres on a simple-cubic lattice on the
    floor, small spheres inserted at random above them.

    The first ``nv * nh * nw`` spheres of the scene must all have the largest diameter ``d_big``;
    ``layers = (nv, nh, nw)`` = (layers up, columns along x, columns along y). Large sphere (i, j, k)
    sits at ``(r + d_big j, r + d_big k, r + d_big i)``. Small spheres go in above ``z = nv d_big``.
    """
    if len(layers) != 3 or any((not isinstance(v, (int, np.integer))) or v < 1 for v in layers):
        raise InsertionError(f"init.layers: expected three integers >= 1 (nv, nh, nw), got {layers!r}")
    nv, nh, nw = (int(v) for v in layers)
    nbig = nv * nh * nw
    diam = np.asarray(scene.diameters, dtype=np.float64)
    if nbig > scene.num_spheres:
        raise InsertionError(f"init.layers: {nbig} large spheres exceed n = {scene.num_spheres}")
    d_big = float(diam.max())
    if not np.all(diam[:nbig] == d_big):
        raise InsertionError(f"init.layers: the first {nbig} spheres must have the largest diameter {d_big:g}")
    box = np.asarray(scene.box, dtype=np.float64)
    r = 0.5 * d_big
    # Exact test on the stored (float32) values: 5 spheres of d = fl32(0.6) do NOT fit in 3.0,
    # they would overlap their periodic images by 1e-7 d.
    if nh * d_big > box[0] or nw * d_big > box[1]:
        raise InsertionError(f"init.layers: {nh} x {nw} large spheres of d = {d_big:.9g} need a floor of "
                             f"{nh * d_big:.9g} x {nw * d_big:.9g}; the floor is {box[0]:g} x {box[1]:g}")
    i, j, k = np.meshgrid(np.arange(nv), np.arange(nh), np.arange(nw), indexing="ij")
    big = np.stack([r + d_big * j.ravel(), r + d_big * k.ravel(), r + d_big * i.ravel()], axis=1)
    return random_insertion(scene, key, fixed=big, z_low=nv * d_big, max_attempts=max_attempts)


def from_array(scene, positions) -> np.ndarray:
    """Validate user positions: shape (N, 3), finite, inside the allowed region, no overlaps."""
    pos = np.asarray(positions, dtype=np.float64)
    n = scene.num_spheres
    if pos.shape != (n, 3):
        raise InsertionError(f"init.positions: expected shape ({n}, 3), got {pos.shape}")
    if not np.all(np.isfinite(pos)):
        raise InsertionError("init.positions: every coordinate must be finite (no NaN or inf)")
    pos = space.wrap_numpy(pos, np.asarray(scene.box, np.float64), scene.periodic)
    # The scene stores float32 diameters (0.3 is not exact): a user's "touching" pair or "floor
    # contact" in decimal must not be refused for a rounding of the stored diameter.
    report = check_configuration(scene, pos, tolerance=1e-6 if scene.dtype == "float32" else 1e-12)
    if report["outside"]:
        raise InsertionError(f"init.positions: {report['outside']} sphere(s) outside the allowed region "
                             "(below the floor, through a wall or ceiling)")
    if report["overlaps"]:
        raise InsertionError(f"init.positions: {report['overlaps']} overlapping pair(s) "
                             f"(worst overlap {report['worst_overlap']:.3g})")
    return pos


def load_positions(path) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """Read positions (and diameters if present) from ``.npz``, ``.npy``, ``.xyz`` or text.

    ``.npz``: arrays ``positions`` (N, 3) or (B, N, 3) (member 0 is used, its ``active`` spheres
    only) and optional ``diameters`` ((N,), or (B, N) as a run folder's ``final.npz`` holds them).
    ``.xyz``: (extended) XYZ; columns after the species name are x y z [and a diameter].
    Text (``.csv``, ``.txt``, ``.dat``): rows ``x y z [d]`` separated by spaces or commas.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise InsertionError(f"init.file: no such file {path!r}")
    ext = os.path.splitext(path)[1].lower()
    diam = None
    # numpy reads a file that is neither a zip nor an .npy header as a pickle, and refuses it as
    # "pickled data": name what is actually wrong with the file instead.
    if os.path.isdir(path):
        raise InsertionError(f"init.file: {path!r} is a folder, not a positions file")
    if ext == ".npz" and not zipfile.is_zipfile(path):
        raise InsertionError(f"init.file: {path!r} (the [init] path, or shake --from) is not a valid .npz "
                             "archive (not a zip file); save it with numpy.savez")
    if ext == ".npy" and not _has_npy_header(path):
        raise InsertionError(f"init.file: {path!r} (the [init] path, or shake --from) is not a valid .npy "
                             "file (no NumPy header); save it with numpy.save")
    try:
        if ext == ".npz":
            with np.load(path, allow_pickle=False) as data:
                if "positions" not in data:
                    raise InsertionError(f"init.file: {path!r} has no array 'positions'")
                pos = np.asarray(data["positions"], dtype=np.float64)
                active = None
                if pos.ndim == 3:  # a run folder's final.npz: member 0, its own spheres
                    pos = pos[0]
                    if "active" in data:
                        active = np.asarray(data["active"], bool)
                        active = active[0] if active.ndim == 2 else active
                key = "member_diameters" if "member_diameters" in data else "diameters"  # before format 1
                if key in data:
                    diam = np.asarray(data[key], dtype=np.float64)
                    diam = diam[0] if diam.ndim == 2 else diam  # format 1: (B, N), one row per member
                if active is not None and active.shape == pos.shape[:1]:
                    pos = pos[active]
                    diam = diam[active] if diam is not None and diam.shape == active.shape else diam
        elif ext == ".npy":
            pos = np.load(path, allow_pickle=False).astype(np.float64)
        elif ext in (".xyz", ".extxyz"):
            with open(path) as handle:
                lines = handle.read().splitlines()
            count = int(lines[0].split()[0])
            rows = [line.split() for line in lines[2 : 2 + count]]
            values = np.array([[float(v) for v in row[1:]] for row in rows])
            pos = values[:, :3]
            if values.shape[1] >= 4:
                diam = values[:, 3]
        else:
            with open(path) as handle:
                text = handle.read().replace(",", " ")
            values = np.array(
                [[float(v) for v in line.split()] for line in text.splitlines()
                 if line.strip() and not line.lstrip().startswith("#")]
            )
            pos = values[:, :3]
            if values.shape[1] >= 4:
                diam = values[:, 3]
    except InsertionError:
        raise
    except Exception as exc:  # noqa: BLE001 - any parse problem is the file's fault
        raise InsertionError(f"init.file: could not read positions from {path!r}: {exc}") from exc
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise InsertionError(f"init.file: expected (N, 3) positions in {path!r}, got shape {pos.shape}")
    return pos, diam


def _has_npy_header(path) -> bool:
    """True when the file starts with the NumPy ``.npy`` magic string."""
    try:
        with open(path, "rb") as handle:
            return handle.read(6) == b"\x93NUMPY"
    except OSError:
        return False


def check_configuration(scene, positions, *, tolerance: float = 0.0) -> dict:
    """Count overlaps and wall violations in float64 (host; O(N^2) in blocks).

    A pair overlaps when its minimum-image distance is below ``(d_i + d_j)/2 * (1 - tolerance)``;
    a centre is outside when it passes a wall by more than ``tolerance * d_max``.

    Returns:
        dict with ``overlaps`` (pairs), ``worst_overlap`` (largest ``(d_ij - r)/d_ij``),
        ``min_gap`` (smallest ``r/d_ij - 1``), ``outside`` (spheres outside their bounds),
        ``nonfinite`` (non-finite coordinates).
    """
    pos = np.asarray(positions, dtype=np.float64)
    diam = np.asarray(scene.diameters, dtype=np.float64)
    box = np.asarray(scene.box, dtype=np.float64)
    n = pos.shape[0]
    nonfinite = int(np.sum(~np.isfinite(pos)))
    overlaps, worst, min_gap = 0, 0.0, np.inf
    for start in range(0, n, 1024):
        stop = min(n, start + 1024)
        dr = space.minimum_image_numpy(pos[start:stop, None, :] - pos[None, :, :], box, scene.periodic)
        r = np.sqrt(np.sum(dr * dr, axis=-1))
        contact = 0.5 * (diam[start:stop, None] + diam[None, :])
        gap = r / contact - 1.0
        rows = np.arange(start, stop)
        # Count each pair once (j > i); the diagonal is the sphere itself.
        gap = np.where(np.arange(n)[None, :] <= rows[:, None], np.inf, gap)
        overlaps += int(np.sum(gap < -tolerance))
        if gap.size:
            min_gap = min(min_gap, float(np.min(gap)))
            worst = max(worst, float(-np.min(gap)))
    lo, hi = allowed_bounds(scene, diam)
    slack = tolerance * float(diam.max())  # the same relative tolerance, applied to the walls
    outside = int(np.sum(np.any((pos < lo - slack) | (pos > hi + slack), axis=1)))
    return dict(overlaps=overlaps, worst_overlap=max(worst, 0.0), min_gap=min_gap, outside=outside,
                nonfinite=nonfinite)
