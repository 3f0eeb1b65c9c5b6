"""Trajectory and frame files other tools open: GSD (HOOMD-blue, OVITO, freud) and extended XYZ
(ASE, OVITO).

Both formats hold one packing per frame: only the active spheres (padding slots of a size scan
are left out), with their diameters, the box and ``z`` vertical.

GSD (``gsd`` package, HOOMD schema). HOOMD boxes are centred on the origin, so positions are
stored shifted by ``-(Lx/2, Ly/2, Lz/2)``: hsjax's ``[0, Lx) x [0, Ly)`` periodic cell maps onto
HOOMD's ``[-Lx/2, Lx/2)``. The stored box height ``Lz`` is ``max(H, z_max + d_max / 2)`` per
frame (the bed has a free top; a box that contains every sphere keeps HOOMD and freud happy).
``particles.diameter`` and ``particles.mass`` are per sphere; ``particles.types`` name the
distinct diameters (``"d0.3"``). Per-frame values go in ``log``: ``hsjax/sweep``,
``hsjax/member``, ``hsjax/origin`` (the shift to add back, see :func:`read_gsd`) and
``hsjax/potential_energy`` when given. GSD stores positions as float32.

Extended XYZ. hsjax coordinates as they are (the cell's origin at 0), written with
``repr``-exact precision (9 significant digits for float32, 17 for float64), with
``Lattice="Lx 0 0 0 Ly 0 0 0 Lz"``, ``pbc="T T F"`` (periodic x, y; open z) and the columns
``species pos diameter radius``; ``species`` is ``X`` (ASE's dummy element), and a ``type``
column numbers the diameter classes. ASE reads it with ``ase.io.read(path, index=":")``
(``atoms.arrays["diameter"]``); OVITO maps ``radius`` onto its particle radius.
"""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np

__all__ = ["write_gsd", "read_gsd", "write_xyz", "read_xyz", "frame_box", "diameter_types"]


def diameter_types(diameters) -> tuple:
    """``(type_names, typeid)``: one type per distinct diameter, ``"d<diameter>"``."""
    diam = np.asarray(diameters, np.float64)
    values, typeid = np.unique(diam, return_inverse=True)
    return [f"d{v:.6g}" for v in values], typeid.astype(np.uint32)


def frame_box(positions, diameters, box) -> np.ndarray:
    """``(Lx, Ly, Lz)`` of one frame: ``Lz = max(H, z_max + d_max / 2)``."""
    box = np.asarray(box, np.float64)
    pos = np.asarray(positions, np.float64)
    diam = np.asarray(diameters, np.float64)
    top = float(np.max(pos[:, 2] + 0.5 * diam)) if len(pos) else 0.0
    return np.array([box[0], box[1], max(float(box[2]), top)])


def _frames(positions, diameters, active):
    """Normalise to lists of per-frame (positions (n, 3), diameters (n,), selection)."""
    pos = np.asarray(positions)
    if pos.ndim == 2:
        pos = pos[None]
    diam = np.asarray(diameters)
    if diam.ndim == 1:
        diam = np.broadcast_to(diam, pos.shape[:2])
    act = np.ones(pos.shape[:2], bool) if active is None else np.broadcast_to(np.asarray(active, bool), pos.shape[:2])
    return pos, diam, act


def _per_frame(value, count, name):
    if value is None:
        return [None] * count
    arr = np.asarray(value)
    if arr.ndim == 0:
        return [arr.item()] * count
    if len(arr) != count:
        raise ValueError(f"{name}: expected one value per frame ({count}), got {len(arr)}")
    return list(arr)


def write_gsd(path, positions, diameters, box, *, active=None, masses=None, sweeps=None,
              members=None, energies=None, mode: str = "w") -> None:
    """Write frames to a GSD (HOOMD schema) file.

    Args:
        path: file name (``.gsd``).
        positions: (F, N, 3) or (N, 3) [length], hsjax coordinates.
        diameters: (N,) or (F, N) [length].
        box: ``(Lx, Ly, H)`` [length].
        active: optional (N,) or (F, N) mask; only active spheres are written.
        masses: optional (N,) or (F, N) masses [m_ref].
        sweeps: optional (F,) sweep of each frame (``configuration.step``).
        members: optional (F,) ensemble member of each frame.
        energies: optional (F,) potential energy [m_ref g d_ref].
        mode: ``"w"`` (new file) or ``"a"`` (append).
    """
    import gsd.hoomd

    pos, diam, act = _frames(positions, diameters, active)
    count = pos.shape[0]
    mass = None if masses is None else np.broadcast_to(np.asarray(masses, np.float64), pos.shape[:2])
    steps = _per_frame(sweeps, count, "sweeps")
    member = _per_frame(members, count, "members")
    energy = _per_frame(energies, count, "energies")
    with gsd.hoomd.open(os.fspath(path), mode=mode) as handle:
        for f in range(count):
            sel = act[f]
            p = np.asarray(pos[f][sel], np.float64)
            d = np.asarray(diam[f][sel], np.float64)
            lengths = frame_box(p, d, box)
            names, typeid = diameter_types(d)
            frame = gsd.hoomd.Frame()
            frame.configuration.step = int(steps[f]) if steps[f] is not None else f
            frame.configuration.dimensions = 3
            frame.configuration.box = [lengths[0], lengths[1], lengths[2], 0.0, 0.0, 0.0]
            frame.particles.N = int(sel.sum())
            frame.particles.types = names
            frame.particles.typeid = typeid
            frame.particles.position = (p - 0.5 * lengths).astype(np.float32)
            frame.particles.diameter = d.astype(np.float32)
            if mass is not None:
                frame.particles.mass = mass[f][sel].astype(np.float32)
            frame.log["hsjax/origin"] = 0.5 * lengths
            frame.log["hsjax/sweep"] = np.array([frame.configuration.step], np.int64)
            if member[f] is not None:
                frame.log["hsjax/member"] = np.array([int(member[f])], np.int64)
            if energy[f] is not None:
                frame.log["hsjax/potential_energy"] = np.array([float(energy[f])])
            handle.append(frame)


def read_gsd(path):
    """Read a GSD file written by :func:`write_gsd` back into hsjax coordinates.

    Returns:
        list of dicts with ``positions`` (n, 3) float64, ``diameters`` (n,), ``box`` (3,),
        ``sweep``.
    """
    import gsd.hoomd

    out = []
    with gsd.hoomd.open(os.fspath(path), mode="r") as handle:
        for frame in handle:
            lengths = np.asarray(frame.configuration.box[:3], np.float64)
            origin = np.asarray(frame.log.get("hsjax/origin", 0.5 * lengths), np.float64)
            out.append(dict(positions=np.asarray(frame.particles.position, np.float64) + origin,
                            diameters=np.asarray(frame.particles.diameter, np.float64), box=lengths,
                            sweep=int(frame.configuration.step)))
    return out


def _format(dtype):
    return "%.17g" if np.dtype(dtype) == np.float64 else "%.9g"


def write_xyz(path, positions, diameters, box, *, periodic: Sequence[bool] = (True, True, False),
              active=None, sweeps=None, members=None, energies=None, mode: str = "w") -> None:
    """Write frames as extended XYZ (readable by ASE and OVITO).

    Args: as :func:`write_gsd`, plus ``periodic`` (three bools, the ``pbc`` flag).
    """
    pos, diam, act = _frames(positions, diameters, active)
    count = pos.shape[0]
    fmt = _format(pos.dtype)
    steps = _per_frame(sweeps, count, "sweeps")
    member = _per_frame(members, count, "members")
    energy = _per_frame(energies, count, "energies")
    pbc = " ".join("T" if p else "F" for p in periodic)
    lines = []
    for f in range(count):
        sel = act[f]
        p = pos[f][sel]
        d = np.asarray(diam[f][sel])
        lengths = frame_box(p, d, box)
        _, typeid = diameter_types(d)
        lx, ly, lz = (repr(float(v)) for v in lengths)
        info = [f'Lattice="{lx} 0 0 0 {ly} 0 0 0 {lz}"',
                "Properties=species:S:1:pos:R:3:diameter:R:1:radius:R:1:type:I:1",
                f'pbc="{pbc}"']
        if steps[f] is not None:
            info.append(f"sweep={int(steps[f])}")
        if member[f] is not None:
            info.append(f"member={int(member[f])}")
        if energy[f] is not None:
            info.append(f"potential_energy={float(energy[f])!r}")
        lines.append(str(int(sel.sum())))
        lines.append(" ".join(info))
        dfmt = _format(d.dtype)
        for row, dd, t in zip(p, d, typeid):
            lines.append("X " + " ".join(fmt % v for v in row) + " " + dfmt % dd + " " + dfmt % (0.5 * dd)
                         + f" {int(t)}")
    with open(os.fspath(path), mode + "t") as handle:
        handle.write("\n".join(lines) + "\n")


def read_xyz(path):
    """Read extended XYZ frames written by :func:`write_xyz` (plain parser, no ASE needed).

    Returns:
        list of dicts with ``positions`` (n, 3) float64, ``diameters`` (n,), ``box`` (3,).
    """
    frames = []
    with open(os.fspath(path)) as handle:
        lines = handle.read().splitlines()
    i = 0
    while i < len(lines):
        if not lines[i].strip():
            i += 1
            continue
        n = int(lines[i])
        header = lines[i + 1]
        lattice = header.split('Lattice="')[1].split('"')[0].split()
        box = np.array([float(lattice[0]), float(lattice[4]), float(lattice[8])])
        rows = [line.split() for line in lines[i + 2 : i + 2 + n]]
        frames.append(dict(positions=np.array([[float(v) for v in r[1:4]] for r in rows]).reshape(n, 3),
                           diameters=np.array([float(r[4]) for r in rows]), box=box))
        i += 2 + n
    return frames
