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
from pathlib import Path

import numpy as np

from ..outputs import FORMAT_VERSION, read_final
from ._inputs import prepare_packings

__all__ = ["SUPPORTED_FORMAT_VERSION", "load_run"]

#: The newest ``final.npz`` format this module reads (that of :mod:`hsjax.outputs`).
SUPPORTED_FORMAT_VERSION = FORMAT_VERSION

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
    final = read_final(path)  # the run-folder contract's reader (both layouts)
    positions, diameters, active = final["positions"], final["diameters"], final["active"]
    num_members = positions.shape[0]
    version = final["format_version"]
    # Full validation (shapes against each other, NaN, signs) with the parameter names.
    packings = prepare_packings(positions, diameters, final["box"], final["periodic"], active)

    summary = None
    summary_path = run_dir / "summary.json"
    if summary_path.is_file():
        try:
            summary = json.loads(summary_path.read_text())
        except (OSError, ValueError):
            summary = None  # the summary is informative only; analysis does not need it
    groups, labels = final["groups"], final["labels"]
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
        "box": final["box"],
        "periodic": packings.periodic,
        "active": np.array(packings.active),
        "format_version": version,
        "groups": groups,
        "labels": labels,
        "group_kind": kind,
        "summary": summary,
    }
