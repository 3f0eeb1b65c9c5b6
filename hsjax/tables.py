"""Study tables: statistics of groups of members (the systems of a size scan, the schedules of
a schedule sweep) from a run summary, and the size scan's CSV table.

Shared by the job runner (:mod:`hsjax.jobs`, which writes a summary's tables) and the studies
(:mod:`hsjax.studies`); it imports neither.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from . import io as io_lib
from .estimates import from_replicas

ONE_MEMBER = "one member: no spread (run more replicas for an error bar)"

__all__ = ["group_statistics", "size_scan_table", "schedule_table", "write_size_scan_csv"]


def group_statistics(values, groups, num_groups: int) -> list:
    """Per group: mean, standard deviation (ddof 1), standard error, count, values (undefined
    member values ignored), from :func:`hsjax.estimates.from_replicas` (the one replica
    statistic of the library).

    A statistic the group's values cannot define is None, and ``note`` says why (no defined
    value; one value has no spread), so that JSON outputs stay strict.
    """
    values = np.asarray([np.nan if v is None else v for v in values], np.float64)
    out = []
    for g in range(num_groups):
        v = values[np.asarray(groups) == g]
        v = v[~np.isnan(v)]
        est = from_replicas(v, one_note=ONE_MEMBER)
        entry = dict(mean=est.value, std=float(np.std(v, ddof=1)) if est.stderr is not None else None,
                     sem=est.stderr, count=est.n, values=v.tolist())
        if est.note:
            entry["note"] = est.note
        out.append(entry)
    return out


def size_scan_table(summary, systems, members) -> list:
    """Per-system statistics from a scan's summary."""
    phi = summary.get("bulk_packing_fraction") or [None] * len(members)
    stats = group_statistics(phi, members, len(systems))
    pours = [p for p in summary["protocols"] if p["kind"] == "pour"]
    table = []
    for s, (n, d) in enumerate(systems):
        row = dict(n=int(n), diameter=float(d), bulk_packing_fraction=stats[s])
        if pours:
            row["passes"] = [pours[-1]["passes"][b] for b in np.nonzero(np.asarray(members) == s)[0]]
        table.append(row)
    return table


def schedule_table(summary, packing_fractions=None, region=None) -> Optional[list]:
    """Per-schedule final packing fraction of the last anneal of a run summary (None if the run
    had no anneal).

    Args:
        summary: the run summary.
        packing_fractions: (B,) values (default the summary's bulk packing fraction).
        region: description of the height region they were measured in.
    """
    anneals = [p for p in summary.get("protocols", []) if p["kind"] == "anneal"]
    if not anneals:
        return None
    anneal = anneals[-1]
    members = np.asarray(anneal["schedule_of_member"])
    phi = packing_fractions if packing_fractions is not None else summary.get("bulk_packing_fraction")
    phi = phi or [None] * len(members)
    stats = group_statistics(phi, members, len(anneal["schedules"]))
    return [dict(label=s["label"], schedule={k: v for k, v in s.items() if k != "label"},
                 bulk_packing_fraction=dict(st, region=region)) for s, st in zip(anneal["schedules"], stats)]


def write_size_scan_csv(path, table):
    """``size_scan.csv``: one row per system of a size scan's table."""
    rows = []
    for row in table:
        st = row["bulk_packing_fraction"]
        passes = row.get("passes")
        cells = ["" if st[k] is None else f"{st[k]:.6g}" for k in ("mean", "std", "sem")]  # empty: undefined
        rows.append([row["n"], f"{row['diameter']:.6g}", st["count"], *cells,
                     "" if passes is None else " ".join(str(p) for p in passes)])
    io_lib.write_csv(path,
                     ["n", "diameter", "members", "bulk_packing_fraction_mean", "bulk_packing_fraction_std",
                      "bulk_packing_fraction_sem", "passes"], rows)
