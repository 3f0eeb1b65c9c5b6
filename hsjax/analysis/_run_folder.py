"""Read a run folder for analysis: ``final.npz`` of either layout, and the members' groups.

Two layouts of ``final.npz`` are read:

* **Format 1** (``format_version`` 1): ``positions`` (B, N, 3), ``diameters`` (B, N) of each
  member, ``active`` (B, N), ``box`` (3,), ``periodic`` (3,), and optionally ``groups`` (B,)
  int (the system or schedule index of each member) and ``labels``, the group names: (G,)
  indexed by ``groups``, or (B,), one per member.
* **Before versions** (no ``format_version``): the same, except that ``diameters`` may be
  (N,) (shared), or of another shape when ``member_diameters`` (B, N) holds each member's own
  diameters (padded size scans wrote the per-slot diameters of the largest system, grouped scans
  one per system); grouped scans stored the system of each member as ``members`` (B,).

Where ``final.npz`` has no groups, they come from ``summary.json``: a size scan's
``study.members`` (system of each member) with ``study.systems`` ((N, d) pairs) for the labels,
or the last anneal's ``schedule_of_member`` with its ``schedules[].label``.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

from ._inputs import prepare_packings

__all__ = ["SUPPORTED_FORMAT_VERSION", "load_run"]

#: The newest ``final.npz`` format this module reads.
SUPPORTED_FORMAT_VERSION = 1

_REQUIRED = ("positions", "box", "periodic")


def _read_arrays(path: Path) -> dict:
    """Every array of ``path``; an optional array that cannot be read (say, a pickled
    ``labels``) is left out rather than failing the whole run."""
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
        # a truncated or foreign file
        raise ValueError(f"run_dir: cannot read {str(path)!r} ({error})") from None
    return arrays


def _member_diameters(arrays: dict, num_members: int, num_slots: int) -> np.ndarray:
    """(B, N) diameters of each member (see the module docstring for the accepted layouts)."""
    shapes = ((num_slots,), (num_members, num_slots))
    if "member_diameters" in arrays:
        name = "member_diameters"
    elif "diameters" in arrays:
        name = "diameters"
    else:
        raise ValueError(f"final.npz: missing array 'diameters' (has {sorted(arrays)})")
    diameters = np.asarray(arrays[name], dtype=np.float64)
    if diameters.shape not in shapes:
        raise ValueError(
            f"{name}: expected shape ({num_slots},) or ({num_members}, {num_slots}) to match "
            f"positions ({num_members}, {num_slots}, 3), got {diameters.shape}"
        )
    return np.array(np.broadcast_to(diameters, (num_members, num_slots)))


def _groups_from_arrays(arrays: dict, num_members: int):
    """(groups (B,) int or None, labels list of B strings or None) from ``final.npz``."""
    groups = arrays.get("groups", arrays.get("members"))
    if groups is not None:
        name = "groups" if "groups" in arrays else "members"
        groups = np.asarray(groups)
        if (
            groups.shape != (num_members,)
            or groups.dtype.kind not in "iu"
            or (num_members and groups.min() < 0)
        ):
            raise ValueError(
                f"{name}: expected ({num_members},) non-negative ints (the group of each "
                f"member), got shape {groups.shape} dtype {groups.dtype}"
            )
        groups = groups.astype(np.int64)
    labels = arrays.get("labels")
    if labels is None:
        return groups, None
    labels = [str(label) for label in np.atleast_1d(labels)]
    if groups is not None and len(labels) == int(groups.max()) + 1:
        return groups, [labels[g] for g in groups]  # one name per group (format 1)
    if len(labels) == num_members:
        if groups is None:  # group the members by name, in order of first appearance
            names = list(dict.fromkeys(labels))
            groups = np.array([names.index(label) for label in labels], dtype=np.int64)
        return groups, labels
    raise ValueError(
        f"labels: expected one name per group ({0 if groups is None else int(groups.max()) + 1}) "
        f"or per member ({num_members}), got {len(labels)}"
    )


def _last_anneal(summary: dict):
    protocols = summary.get("protocols") if isinstance(summary, dict) else None
    anneals = [p for p in protocols or [] if isinstance(p, dict) and p.get("kind") == "anneal"]
    return anneals[-1] if anneals else None


def _groups_from_summary(summary, num_members: int):
    """(groups (B,) or None, names of the groups or None, kind or None) from ``summary.json``."""
    if not isinstance(summary, dict):
        return None, None, None
    study = summary.get("study")
    if isinstance(study, dict) and study.get("kind") == "size_scan" and study.get("systems"):
        names = [f"N = {int(n)}, d = {float(d):g}" for n, d in study["systems"]]
        return _valid_groups(study.get("members"), names, num_members), names, "system"
    anneal = _last_anneal(summary)
    if anneal is not None and anneal.get("schedules"):
        names = [
            str(s.get("label") or s.get("kind") or f"schedule {k}")
            for k, s in enumerate(anneal["schedules"])
        ]
        return (
            _valid_groups(anneal.get("schedule_of_member"), names, num_members),
            names,
            "schedule",
        )
    return None, None, None


def _valid_groups(members, names, num_members: int):
    """``members`` as (B,) ints when it is one index into ``names`` per member, else None."""
    if members is None or len(members) != num_members:
        return None
    groups = np.asarray(members, dtype=np.int64)
    if num_members and (groups.min() < 0 or groups.max() >= len(names)):
        return None
    return groups


def load_run(run_dir) -> dict:
    """Read and validate a run folder's ``final.npz`` (either layout) and ``summary.json``.

    Args:
        run_dir: path of the run folder.

    Returns:
        Dict with ``positions`` (B, N, 3) float64 [length], ``diameters`` (B, N) float64, each
        member's own [length], ``box`` (3,), ``periodic`` (tuple of 3 bools), ``active`` (B, N)
        bool, ``format_version`` (0 before versions), ``groups`` ((B,) int or None: the
        system or schedule of each member), ``labels`` (list of B names or None),
        ``group_kind`` (``"system"``, ``"schedule"``, ``"group"`` or None) and ``summary``
        (the parsed ``summary.json`` or None).

    Raises:
        ValueError: naming ``run_dir`` or the array, for a missing folder or file, missing
            arrays, wrong shapes, NaN, or a format newer than this version reads.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ValueError(f"run_dir: {str(run_dir)!r} is not a directory")
    path = run_dir / "final.npz"
    if not path.is_file():
        raise ValueError(f"run_dir: {str(run_dir)!r} has no final.npz")
    arrays = _read_arrays(path)
    for key in _REQUIRED:
        if key not in arrays:
            raise ValueError(f"final.npz: missing array {key!r} (has {sorted(arrays)})")
    version = 0
    if "format_version" in arrays:
        try:
            version = int(np.asarray(arrays["format_version"]).reshape(()))
        except (TypeError, ValueError):
            raise ValueError(
                f"format_version: expected an integer scalar, got {arrays['format_version']!r}"
            ) from None
        if version > SUPPORTED_FORMAT_VERSION:
            raise ValueError(
                f"format_version: final.npz is in format {version}; this hsjax reads formats "
                f"up to {SUPPORTED_FORMAT_VERSION}"
            )
    positions = np.asarray(arrays["positions"], dtype=np.float64)
    if positions.ndim == 2:
        positions = positions[None]
    if positions.ndim != 3 or positions.shape[-1] != 3:
        raise ValueError(
            f"positions: expected shape (B, N, 3) in final.npz, got {arrays['positions'].shape}"
        )
    num_members, num_slots = positions.shape[:2]
    diameters = _member_diameters(arrays, num_members, num_slots)
    active = arrays.get("active")
    if active is not None and np.ndim(active) == 1:
        active = np.broadcast_to(active, (num_members, num_slots))
    # Full validation (shapes against each other, NaN, signs) with the parameter names.
    packings = prepare_packings(positions, diameters, arrays["box"], arrays["periodic"], active)

    summary = None
    summary_path = run_dir / "summary.json"
    if summary_path.is_file():
        try:
            summary = json.loads(summary_path.read_text())
        except (OSError, ValueError):
            summary = None  # the summary is informative only; analysis does not need it
    groups, labels = _groups_from_arrays(arrays, num_members)
    summary_groups, names, summary_kind = _groups_from_summary(summary, num_members)
    if groups is None:
        groups = summary_groups
    kind = None
    if groups is not None:
        kind = summary_kind or "group"
        if labels is None:
            known = names is not None and int(groups.max()) < len(names)
            labels = [names[g] if known else f"{kind} {g}" for g in groups]
    return {
        "positions": positions,
        "diameters": diameters,
        "box": np.asarray(arrays["box"], dtype=np.float64),
        "periodic": packings.periodic,
        "active": np.array(packings.active),
        "format_version": version,
        "groups": groups,
        "labels": labels,
        "group_kind": kind,
        "summary": summary,
    }
