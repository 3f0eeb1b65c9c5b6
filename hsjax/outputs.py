"""The run folder: what a run writes, how it claims its folder, and how its files land.

A run folder is a unit: it describes exactly one run. This module owns that contract.

**Claiming.** :meth:`RunFolder.claim` refuses a folder that holds another run's files (any of
:data:`RUN_ENTRIES`) unless the caller resumes that run or asks to overwrite it; with
``overwrite`` the old run's files (and only those: a scene file or notes of the user's stay) are
removed first. Files of a user's own beside a run never block it.

**Staging.** Every output is written into a hidden staging folder inside the run folder
(``.hsjax-staging-<pid>``) and moved into place by :meth:`RunFolder.commit` only when the run has
finished, so a run that fails leaves the folder as it was (a folder that did not exist before is
removed again). Two things are written in place while the run goes on, because a run killed
hard must be resumable from them: ``checkpoints/`` and, from the first checkpoint on,
``run.json`` (the recipe) and ``progress.json`` (:meth:`RunFolder.publish`).

**Files** (all with one permission mode, :func:`file_mode`; JSON strictly standard, undefined
numbers as ``null``):

=================  ==========================================================================
``run.json``       the recipe: scene, seed, replicas, init, protocols (enough to resume)
``summary.json``   results per protocol and per member, wall time, trial moves per second;
                   ``format_version``
``final.npz``      ``format_version`` (), ``positions`` (B, N, 3), ``diameters`` (B, N) of
                   each member, ``active`` (B, N), ``box`` (3,), ``periodic`` (3,), and for a
                   study ``groups`` (B,) (system or schedule index of each member) and
                   ``labels`` (G,) (the group names)
``final.gsd``      the final packings, one frame per member (HOOMD schema)
``final.xyz``      the same as extended XYZ
``trace.csv``      per member every ``trace_every`` sweeps: energy, acceptance, z range
``cycles.csv``     shake protocols: one row per cycle and member
``samples.npz``    sample protocols: ``positions`` (B, S, N, 3), ``sweeps`` (S,)
``trajectory/``    ``member_BBB.gsd`` / ``.xyz``: frames after every protocol, cycle, sample
``checkpoints/``   orbax checkpoints; ``progress.json`` beside them
``size_scan.csv``  size scans: one row per system; ``starts.npz`` and ``system_*/`` (one run
                   folder per job) in the grouped layout
``analysis/``      what ``hsjax analyze`` writes
=================  ==========================================================================
"""

from __future__ import annotations

import fnmatch
import os
import shutil
from typing import Dict, Optional, Sequence

import numpy as np

from . import io as io_lib
from .io import OutputError, file_mode

__all__ = ["FORMAT_VERSION", "RUN_ENTRIES", "RunFolder", "file_mode", "run_entries", "write_final",
           "read_final", "OutputError"]

#: Version of the run-folder format (``final.npz`` and ``summary.json`` carry it).
FORMAT_VERSION = 1

#: Names (shell patterns) of everything a run or its analysis writes into its folder.
RUN_ENTRIES = ("run.json", "summary.json", "final.npz", "final.gsd", "final.xyz", "trace.csv",
               "cycles.csv", "samples.npz", "trajectory", "checkpoints", "progress.json",
               "size_scan.csv", "starts.npz", "system_*", "analysis", ".hsjax-staging-*")

#: Written in place while the run goes on (resumability), not staged.
LIVE_ENTRIES = ("run.json", "progress.json", "starts.npz")

STAGING_PREFIX = ".hsjax-staging-"


def _dir_mode() -> int:
    return 0o777 & ~io_lib.current_umask()


def run_entries(path) -> list:
    """The names in ``path`` that belong to a run (sorted); [] for a missing folder."""
    path = os.fspath(path)
    if not os.path.isdir(path):
        return []
    return sorted(name for name in os.listdir(path)
                  if any(fnmatch.fnmatchcase(name, pattern) for pattern in RUN_ENTRIES))


def _remove(path):
    if os.path.isdir(path) and not os.path.islink(path):
        shutil.rmtree(path)
    elif os.path.lexists(path):
        os.unlink(path)


def _chmod_tree(path, mode, dmode):
    if os.path.isdir(path) and not os.path.islink(path):
        os.chmod(path, dmode)
        for root, dirs, files in os.walk(path):
            for name in dirs:
                os.chmod(os.path.join(root, name), dmode)
            for name in files:
                os.chmod(os.path.join(root, name), mode)
    elif os.path.isfile(path):
        os.chmod(path, mode)


class RunFolder:
    """One run's output folder (see the module notes).

    Args:
        path: the folder.
        option: the name the user gave it by (``--out``), used in messages.
        overwrite: remove another run's files from ``path`` instead of refusing it.
        resuming: ``path`` holds this very run (``--resume``): its files are replaced at commit.
        parent: the folder of a study this one is a job of (its files stage and commit with it).

    Example:
        >>> folder = RunFolder("runs/pour").claim()                    # doctest: +SKIP
        >>> io.write_json(folder.stage("summary.json"), {"ok": True})  # doctest: +SKIP
        >>> folder.commit()                                            # doctest: +SKIP
    """

    def __init__(self, path, *, option: str = "--out", overwrite: bool = False, resuming: bool = False,
                 parent: Optional["RunFolder"] = None, name: Optional[str] = None):
        self.path = os.path.abspath(os.fspath(path))
        self.option = option
        self.overwrite = bool(overwrite)
        self.resuming = bool(resuming)
        self.parent = parent
        self.name = name
        self.published = resuming or (parent is not None and parent.published)
        self._created = False
        self._claimed = parent is not None
        if parent is not None:
            self.staging = os.path.join(parent.staging, name)
        else:
            self.staging = os.path.join(self.path, f"{STAGING_PREFIX}{os.getpid()}")

    # -- claiming
    def claim(self) -> "RunFolder":
        """Check that the folder may take this run, clear an overwritten run, create the staging
        folder and prove it writable.

        Raises:
            OutputError: the folder holds another run (and neither ``overwrite`` nor
                ``resuming``), or it cannot be written.
        """
        if self.parent is not None:
            os.makedirs(self.staging, exist_ok=True)
            return self
        if os.path.lexists(self.path) and not os.path.isdir(self.path):
            raise OutputError(f"{self.option}: cannot write to {self.path!r} (it exists and is not a folder)")
        held = run_entries(self.path)
        if held and not self.resuming:
            if not self.overwrite:
                raise OutputError(self._held_message(held))
            for name in held:
                _remove(os.path.join(self.path, name))
        self._created = not os.path.exists(self.path)
        io_lib.ensure_writable_dir(self.path, option=self.option)
        try:
            os.makedirs(self.staging, exist_ok=True)
        except OSError as exc:
            raise OutputError(f"{self.option}: cannot write to {self.path!r} ({exc.strerror or exc})") from None
        self._claimed = True
        return self

    def _held_message(self, held) -> str:
        shown = ", ".join(held[:4]) + (", ..." if len(held) > 4 else "")
        resumable = any(n == "checkpoints" or n.startswith("system_") for n in held) and \
            "summary.json" not in held
        how = (f"continue it with: hsjax run --resume {self.path}; or " if resumable else "") + \
            "choose a new folder, or pass --overwrite to remove that run's files first"
        return f"{self.option}: {self.path!r} already holds a run ({shown}); {how}"

    def child(self, name: str) -> "RunFolder":
        """The run folder of one job of a study, ``<path>/<name>``, staged and committed with
        this one."""
        sub = RunFolder(os.path.join(self.path, name), option=self.option, parent=self, name=name,
                        resuming=self.resuming)
        return sub.claim()

    # -- writing
    def stage(self, name: str) -> str:
        """Where to write the output ``name`` (a path relative to the run folder) now."""
        path = os.path.join(self.staging, name)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        return path

    def live(self, name: str) -> str:
        """Where to write a file that must be readable during the run: in place once the run is
        published (:meth:`publish`), staged until then."""
        if self.published:
            os.makedirs(self.path, exist_ok=True)
            return os.path.join(self.path, name)
        return self.stage(name)

    @property
    def checkpoint_dir(self) -> str:
        """Checkpoints are written in place: a run killed hard resumes from them."""
        return os.path.join(self.path, "checkpoints")

    def publish(self) -> None:
        """Move the live files (``run.json``, ``progress.json``, ``starts.npz``) into place: the
        folder now holds a resumable run. Called when the first checkpoint has been saved; a
        study's job publishes its study's folder with it."""
        if self.parent is not None:
            self.parent.publish()
        if self.published:
            return
        self.published = True
        os.makedirs(self.path, exist_ok=True)
        for name in LIVE_ENTRIES:
            staged = os.path.join(self.staging, name)
            if os.path.isfile(staged):
                os.chmod(staged, file_mode())
                os.replace(staged, os.path.join(self.path, name))

    # -- landing
    def commit(self) -> None:
        """Move every staged file into place (replacing this run's older versions) and remove the
        staging folder. A study's job folders commit with their study."""
        if self.parent is not None:
            return
        mode, dmode = file_mode(), _dir_mode()
        _chmod_tree(self.staging, mode, dmode)
        self._merge(self.staging, self.path)
        shutil.rmtree(self.staging, ignore_errors=True)
        self.published = True

    def _merge(self, source, target):
        for name in sorted(os.listdir(source)):
            src, dst = os.path.join(source, name), os.path.join(target, name)
            if os.path.isdir(src) and os.path.isdir(dst) and (
                    fnmatch.fnmatchcase(name, "system_*") or os.path.isdir(os.path.join(dst, "checkpoints"))):
                self._merge(src, dst)  # a job folder holding checkpoints in place: merge into it
                continue
            if os.path.isdir(dst) and not os.path.islink(dst):
                shutil.rmtree(dst)
            os.replace(src, dst)

    def abort(self) -> None:
        """Remove the staged files; a folder this run created and left empty is removed too.
        Checkpoints already in place (and the recipe published with them) stay: they resume."""
        if self.parent is not None or not self._claimed:
            return
        shutil.rmtree(self.staging, ignore_errors=True)
        if self._created and os.path.isdir(self.path) and not os.listdir(self.path):
            os.rmdir(self.path)

    def __enter__(self) -> "RunFolder":
        return self

    def __exit__(self, kind, value, traceback) -> None:
        if kind is not None:
            self.abort()


# ----------------------------------------------------------------------------- final.npz
def write_final(path, positions, diameters, box, periodic, active=None, *, groups=None,
                labels: Optional[Sequence[str]] = None) -> None:
    """Write ``final.npz`` (format :data:`FORMAT_VERSION`, see the module notes).

    Args:
        path: the file.
        positions: (B, N, 3) [length].
        diameters: (B, N), or (N,) shared by every member [length].
        box: (3,) [length]; periodic: (3,) bools.
        active: (B, N) mask of the spheres that exist (padded members; default all).
        groups: (B,) ints, the system or schedule each member belongs to.
        labels: (G,) names of the groups.
    """
    positions = np.asarray(positions)
    batch, n = positions.shape[:2]
    diameters = np.broadcast_to(np.asarray(diameters, np.float64), (batch, n))
    active = np.ones((batch, n), bool) if active is None else np.asarray(active, bool)
    arrays: Dict[str, np.ndarray] = dict(
        format_version=np.asarray(FORMAT_VERSION), positions=positions, diameters=np.array(diameters),
        active=active, box=np.asarray(box, np.float64), periodic=np.asarray(periodic, bool))
    if groups is not None:
        arrays["groups"] = np.asarray(groups, np.int64)
    if labels is not None:
        arrays["labels"] = np.asarray([str(v) for v in labels])
    io_lib.write_npz(path, **arrays)


def read_final(path) -> dict:
    """Read a ``final.npz`` of this format or an older one: ``positions`` (B, N, 3) float64,
    ``diameters`` (B, N), ``active`` (B, N), ``box`` (3,), ``periodic`` (3,) tuple,
    ``groups`` (B,) or None, ``labels`` list or None, ``format_version`` (0: before versions).

    Raises:
        ValueError: naming the file and what is wrong with it.
    """
    path = os.fspath(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
    except (OSError, ValueError, EOFError) as exc:
        reason = "not a valid .npz (zip) archive" if "pickle" in str(exc) or "zip" in str(exc).lower() \
            else str(exc)
        raise ValueError(f"{path!r}: cannot read final.npz ({reason})") from None
    missing = [k for k in ("positions", "diameters", "box", "periodic") if k not in arrays]
    if missing:
        raise ValueError(f"{path!r}: final.npz lacks {missing} (has {sorted(arrays)})")
    positions = np.asarray(arrays["positions"], np.float64)
    if positions.ndim == 2:
        positions = positions[None]
    if positions.ndim != 3 or positions.shape[-1] != 3:
        raise ValueError(f"{path!r}: positions: expected shape (B, N, 3), got {arrays['positions'].shape}")
    batch, n = positions.shape[:2]
    version = int(arrays["format_version"]) if "format_version" in arrays else 0
    diameters = arrays.get("member_diameters", arrays["diameters"])  # version 0 kept them there
    diameters = np.asarray(diameters, np.float64)
    if diameters.shape not in ((n,), (batch, n)):
        raise ValueError(f"{path!r}: diameters: expected shape ({n},) or ({batch}, {n}) to match positions "
                         f"{positions.shape}, got {diameters.shape}")
    active = arrays.get("active")
    active = np.ones((batch, n), bool) if active is None else np.broadcast_to(np.asarray(active, bool), (batch, n))
    groups = arrays.get("groups", arrays.get("members"))  # version 0 grouped scans: "members"
    labels = arrays.get("labels")
    return dict(format_version=version, positions=positions,
                diameters=np.array(np.broadcast_to(diameters, (batch, n))), active=np.array(active),
                box=np.asarray(arrays["box"], np.float64),
                periodic=tuple(bool(v) for v in np.asarray(arrays["periodic"])),
                groups=None if groups is None else np.asarray(groups, np.int64),
                labels=None if labels is None else [str(v) for v in labels])
