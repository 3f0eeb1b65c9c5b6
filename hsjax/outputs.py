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

import contextlib
import fnmatch
import json
import os
import shutil
import zipfile
from typing import Dict, Optional, Sequence

import numpy as np

from . import io as io_lib
from .io import OutputError, file_mode

__all__ = ["FORMAT_VERSION", "RUN_ENTRIES", "RunFolder", "file_mode", "run_entries", "write_final",
           "read_final", "OutputError", "checkpointed_folders", "holds_checkpoints", "is_grouped_scan",
           "read_recipe", "aborting", "TRACE_COLUMNS", "write_trace", "write_final_frames"]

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


def _remove_stale_staging(path) -> None:
    """Remove the staging folders of runs killed hard (their process is gone): they hold no
    complete output and nothing resumes from them."""
    if not os.path.isdir(path):
        return
    for name in os.listdir(path):
        if not name.startswith(STAGING_PREFIX):
            continue
        try:
            pid = int(name[len(STAGING_PREFIX):])
        except ValueError:
            continue
        if pid == os.getpid() or not _alive(pid):
            shutil.rmtree(os.path.join(path, name), ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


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
        _remove_stale_staging(self.path)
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
        return os.path.join(self.path, CHECKPOINT_FOLDER)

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


@contextlib.contextmanager
def aborting(folder: Optional[RunFolder]):
    """Run a block; on any exception (Ctrl-C included) drop ``folder``'s staged files, so that a
    failed run leaves its folder as it was (apart from checkpoints it can resume from). ``None``
    (a run without outputs): nothing to drop."""
    try:
        yield folder
    except BaseException:
        if folder is not None:
            folder.abort()
        raise


# ----------------------------------------------------------------------------- trace, frames
#: The columns of ``trace.csv``: one row per member every ``trace_every`` sweeps of a protocol.
TRACE_COLUMNS = ("protocol", "kind", "member", "sweep", "potential_energy", "acceptance", "z_min", "z_max")


def write_trace(path, rows) -> None:
    """``trace.csv``: ``rows`` of :data:`TRACE_COLUMNS` (protocol index and kind, member, sweep,
    potential energy U / (m_ref g d_ref), acceptance over the interval, lowest and highest centre)."""
    io_lib.write_csv(path, list(TRACE_COLUMNS), rows)


def write_final_frames(gsd_path, xyz_path, positions, diameters, box, periodic, *, active=None, masses=None,
                       sweeps=None, members=None, energies=None) -> None:
    """``final.gsd`` and ``final.xyz`` (or a member's trajectory): one frame per row of
    ``positions`` (F, N, 3), each frame with its active spheres only (see :mod:`hsjax.trajectory`),
    both written atomically."""
    from . import trajectory

    io_lib.atomic_write_with(gsd_path, lambda p: trajectory.write_gsd(
        p, positions, diameters, box, active=active, masses=masses, sweeps=sweeps, members=members,
        energies=energies))
    io_lib.atomic_write_with(xyz_path, lambda p: trajectory.write_xyz(
        p, positions, diameters, box, periodic=periodic, active=active, sweeps=sweeps, members=members,
        energies=energies))


# ----------------------------------------------------------------------------- what a folder holds
CHECKPOINT_FOLDER = "checkpoints"


def holds_checkpoints(folder) -> bool:
    """Whether ``folder/checkpoints`` holds a complete checkpoint (a numbered step folder)."""
    inner = os.path.join(os.fspath(folder), CHECKPOINT_FOLDER)
    return os.path.isdir(inner) and any(name.isdigit() and os.path.isdir(os.path.join(inner, name))
                                        for name in os.listdir(inner))


def checkpointed_folders(run_dir) -> list:
    """``run_dir`` and those of its immediate sub-folders (a grouped scan's job folders) that hold
    checkpoints."""
    run_dir = os.fspath(run_dir)
    if not os.path.isdir(run_dir):
        return []
    folders = [run_dir] + sorted(os.path.join(run_dir, f) for f in os.listdir(run_dir))
    return [f for f in folders if os.path.isdir(f) and holds_checkpoints(f)]


def read_recipe(run_dir) -> Optional[dict]:
    """The parsed ``run.json`` of a run folder (None if missing or unreadable)."""
    path = os.path.join(os.fspath(run_dir), "run.json")
    try:
        with open(path) as handle:
            recipe = json.load(handle)
    except (OSError, ValueError):
        return None
    return recipe if isinstance(recipe, dict) else None


def is_grouped_scan(run_dir) -> bool:
    """Whether ``run_dir`` is the top folder of a size scan in the grouped layout (its jobs' run
    folders inside it, resumed by :func:`hsjax.studies.resume_size_scan`)."""
    study = (read_recipe(run_dir) or {}).get("study")
    return isinstance(study, dict) and study.get("kind") == "size_scan" and study.get("layout") == "grouped"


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


_REQUIRED = ("positions", "box", "periodic")


def _read_arrays(path: str) -> dict:
    """Every array of ``path``; an optional array that cannot be read (a pickled one, say) is
    left out rather than failing the whole file."""
    arrays = {}
    try:
        with np.load(path, allow_pickle=False) as data:
            for key in data.files:
                try:
                    arrays[key] = data[key]
                except ValueError:
                    if key in _REQUIRED or key in ("diameters", "member_diameters"):
                        raise
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as error:
        reason = "not a valid .npz archive (not a zip file)" if isinstance(error, zipfile.BadZipFile) or "pickle" in str(
            error) else str(error)
        raise ValueError(f"run_dir: cannot read {path!r} ({reason})") from None
    return arrays


def _member_diameters(arrays: dict, num_members: int, num_slots: int) -> np.ndarray:
    """(B, N) diameters of each member: format 1's ``diameters`` (B, N), or before versions
    ``member_diameters`` (B, N) where present (padded scans stored per-slot diameters of the
    largest system, grouped scans one per system, under ``diameters``), else ``diameters`` (N,)."""
    shapes = ((num_slots,), (num_members, num_slots))
    if "member_diameters" in arrays:
        name = "member_diameters"
    elif "diameters" in arrays:
        name = "diameters"
    else:
        raise ValueError(f"final.npz: missing array 'diameters' (has {sorted(arrays)})")
    diameters = np.asarray(arrays[name], dtype=np.float64)
    if diameters.shape not in shapes:
        raise ValueError(f"{name}: expected shape ({num_slots},) or ({num_members}, {num_slots}) to match "
                         f"positions ({num_members}, {num_slots}, 3), got {diameters.shape}")
    return np.array(np.broadcast_to(diameters, (num_members, num_slots)))


def _groups(arrays: dict, num_members: int):
    """``(groups (B,) int or None, labels: one name per member or None)`` of ``final.npz``:
    ``labels`` is (G,), one name per group (format 1), or (B,), one per member."""
    groups = arrays.get("groups", arrays.get("members"))  # before versions: grouped scans' "members"
    if groups is not None:
        name = "groups" if "groups" in arrays else "members"
        groups = np.asarray(groups)
        if groups.shape != (num_members,) or groups.dtype.kind not in "iu" or (num_members and groups.min() < 0):
            raise ValueError(f"{name}: expected ({num_members},) non-negative ints (the group of each member), "
                             f"got shape {groups.shape} dtype {groups.dtype}")
        groups = groups.astype(np.int64)
    labels = arrays.get("labels")
    if labels is None:
        return groups, None
    labels = [str(label) for label in np.atleast_1d(labels)]
    if groups is not None and len(labels) == int(groups.max()) + 1:
        return groups, [labels[g] for g in groups]
    if len(labels) == num_members:
        if groups is None:  # group the members by name, in order of first appearance
            names = list(dict.fromkeys(labels))
            groups = np.array([names.index(label) for label in labels], dtype=np.int64)
        return groups, labels
    raise ValueError(f"labels: expected one name per group ({0 if groups is None else int(groups.max()) + 1}) "
                     f"or per member ({num_members}), got {len(labels)}")


def read_final(path) -> dict:
    """Read a ``final.npz`` of this format or an older one.

    Returns:
        ``format_version`` (0: before versions), ``positions`` (B, N, 3) float64, ``diameters``
        (B, N) of each member, ``active`` (B, N) or None, ``box`` (3,), ``periodic`` (3,)
        array, ``groups`` (B,) or None, ``labels`` (one name per member) or None.

    Raises:
        ValueError: naming the file or the array and what is wrong with it, or a format newer
            than :data:`FORMAT_VERSION`.
    """
    path = os.fspath(path)
    arrays = _read_arrays(path)
    for key in _REQUIRED:
        if key not in arrays:
            raise ValueError(f"final.npz: missing array {key!r} (has {sorted(arrays)})")
    version = 0
    if "format_version" in arrays:
        try:
            version = int(np.asarray(arrays["format_version"]).reshape(()))
        except (TypeError, ValueError):
            raise ValueError(f"format_version: expected an integer scalar, got {arrays['format_version']!r}") \
                from None
        if version > FORMAT_VERSION:
            raise ValueError(f"format_version: final.npz is in format {version}; this hsjax reads formats up to "
                             f"{FORMAT_VERSION}")
    positions = np.asarray(arrays["positions"], dtype=np.float64)
    if positions.ndim == 2:
        positions = positions[None]
    if positions.ndim != 3 or positions.shape[-1] != 3:
        raise ValueError(f"positions: expected shape (B, N, 3) in final.npz, got {arrays['positions'].shape}")
    batch, n = positions.shape[:2]
    active = arrays.get("active")
    if active is not None and np.ndim(active) == 1:
        active = np.broadcast_to(active, (batch, n))
    groups, labels = _groups(arrays, batch)
    return dict(format_version=version, positions=positions, diameters=_member_diameters(arrays, batch, n),
                active=None if active is None else np.asarray(active), box=np.asarray(arrays["box"], np.float64),
                periodic=np.asarray(arrays["periodic"]), groups=groups, labels=labels)
