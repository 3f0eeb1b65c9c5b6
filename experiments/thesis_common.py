"""Shared helpers of the thesis-reproduction studies (``experiments/thesis_*.py``).

The studies reproduce Park (1990) side by side with the thesis's numbers (Park 1990, Sec. 4 and Appendix C).
Each script pours / shakes / anneals an ensemble of ``--replicas`` independent packings through
the library's job runner (:func:`hsjax.jobs.execute`, :func:`hsjax.jobs.run_job`,
:func:`hsjax.studies.size_scan`, :func:`hsjax.studies.schedule_sweep`), which writes a standard
run folder under ``--out``/runs (``hsjax analyze`` reads it), then analyses every replica with
:mod:`hsjax.analysis` in the thesis's table layout and writes a JSON file (plus CSV tables) into
``--out`` (default ``experiments/results/thesis``). ``make_report.py`` reads them.

Nothing here re-implements the library: replica statistics are
:func:`hsjax.studies.group_statistics`, the overlap recheck is
:func:`hsjax.initial.check_configuration`, JSON goes through :func:`hsjax.io.write_json` (strict
JSON, NaN as null), and the height regions are those of ``hsjax analyze``
(:func:`hsjax.analysis.analysis_regions`). What stays here is the thesis's layout of the tables.

Conventions: z is vertical (the thesis's y); lengths are in inches, as the thesis (d = 0.3 in for
the pour); ratios are in units of d. "Spread" is the sample standard deviation (ddof 1) over
replicas; with one replica it is null.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
import types
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as `python3 experiments/thesis_pour.py` from anywhere
    sys.path.insert(0, str(REPO))

from hsjax import analysis as an  # noqa: E402 (after the sys.path line above)
from hsjax import initial, io, studies  # noqa: E402

DEFAULT_OUT = REPO / "experiments" / "results" / "thesis"

#: Thesis plane-growth heights (C.5/C.6: yhigh = 0.5 ... 2.9 in every 0.1 in) [in]; the thesis's
#: analysis program had them hard-coded in inches, so they are used in inches for every diameter.
THESIS_PLANE_HEIGHTS = np.arange(5, 30) / 10.0
#: Rows of the thesis's g_code tables C.7/C.8 (bin midpoints r/D).
THESIS_GCODE_ROWS = np.round(np.arange(1.1, 5.31, 0.2), 1)


# ----------------------------------------------------------------------------- command line
def use_every_core() -> int:
    """One JAX CPU device per usable core (``HSJAX_CORES=N`` chooses another count), as the
    ``hsjax`` command does, so an ensemble's members split over the cores. Called by each script's
    ``__main__`` block before any JAX work; a test calling ``main()`` keeps its own device count."""
    from hsjax import devices

    raw = os.environ.get(devices.CORES_VARIABLE)
    return devices.use_cores(int(raw) if raw else None)


def base_parser(description: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=description,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--reduced", action="store_true",
                        help="quick form (minutes on 2 cores): fewer passes, fewer replicas")
    parser.add_argument("--replicas", type=int, default=None,
                        help="independent packings (error bars = mean +- spread over them)")
    parser.add_argument("--seed", type=int, default=0, help="ensemble seed (every draw derives from it)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output directory")
    return parser


def check_positive_int(name: str, value, low: int = 1) -> int:
    if value is None or isinstance(value, bool) or int(value) != value or int(value) < low:
        raise SystemExit(f"{name}: expected an integer >= {low}, got {value!r}")
    return int(value)


def form_label(reduced: bool, used: dict, reduced_settings: dict, full_settings: dict) -> str:
    """"reduced" / "full" when the settings are exactly that form's, else "custom"."""
    base = reduced_settings if reduced else full_settings
    same = all(used.get(k) == v for k, v in base.items())
    return ("reduced" if reduced else "full") if same else ("reduced+custom" if reduced else "custom")


# ----------------------------------------------------------------------------- statistics
def _one_group(values) -> dict:
    """The library's replica statistics of ``values`` (one group; None and NaN left out)."""
    flat = [np.nan if v is None else v for v in np.ravel(np.asarray(values, dtype=object))]
    return studies.group_statistics(flat, np.zeros(len(flat), np.int64), 1)[0]


def spread(values) -> dict:
    """Mean, sample std (ddof 1) and range over replicas, NaN/None ignored.

    The statistics are :func:`hsjax.studies.group_statistics`'s; this only renames them to the
    keys of the thesis tables (``spread`` for the std, ``n`` for the count, plus ``min`` /
    ``max``), which the stored results and ``make_report.py`` read.
    """
    st = _one_group(values)
    v = st["values"]
    return {"mean": st["mean"], "spread": st["std"], "min": min(v) if v else None,
            "max": max(v) if v else None, "n": st["count"]}


def elementwise(rows) -> dict:
    """Mean and spread of equal-length lists over replicas, entry by entry (NaN/None ignored),
    by :func:`hsjax.studies.group_statistics` per entry."""
    table = np.asarray([[np.nan if x is None else x for x in r] for r in rows], np.float64)
    columns = [_one_group(table[:, j]) for j in range(table.shape[1])]
    return {"mean": [c["mean"] for c in columns], "spread": [c["std"] for c in columns],
            "n": int(table.shape[0])}


def replica_stats(values) -> dict:
    """Mean, sample standard deviation, standard error and count of the defined ``values``
    (:func:`hsjax.studies.group_statistics`, keys ``mean``, ``std``, ``sem``, ``count``).

    An undefined statistic is NaN here, not None: the callers' tables and plots do arithmetic
    on them (NaN propagates); their JSON files still hold null (:func:`hsjax.io.write_json`).
    """
    st = _one_group(values)
    return {key: math.nan if st[key] is None else st[key] for key in ("mean", "std", "sem", "count")}


def format_stat(st, digits=3) -> str:
    """``mean ± sem`` of a :func:`replica_stats` dict (``n/a`` without finite values)."""
    if not math.isfinite(st["mean"]):
        return "n/a"
    return f"{st['mean']:.{digits}f} ± {st['sem']:.{digits}f}" if math.isfinite(st["sem"]) else f"{st['mean']:.{digits}f}"


# ----------------------------------------------------------------------------- machine / output
def machine_info() -> dict:
    import jax

    try:
        load = os.getloadavg()
    except OSError:
        load = None
    return {"host": platform.node(), "platform": platform.platform(), "python": platform.python_version(),
                "cpus": os.cpu_count(), "jax": jax.__version__, "backend": jax.default_backend(),
                "devices": [str(d) for d in jax.devices()], "load_average": load,
                "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def load_average() -> list:
    """The 1, 5 and 15 minute load averages ([] where the platform has none)."""
    try:
        return [float(v) for v in os.getloadavg()]
    except OSError:  # pragma: no cover
        return []


def command_line() -> str:
    return "python3 " + " ".join([os.path.relpath(sys.argv[0], REPO)] + sys.argv[1:])


def write_json(out_dir: Path, name: str, payload: dict) -> Path:
    """``payload`` as ``out_dir/name`` by :func:`hsjax.io.write_json` (strict JSON, NaN as
    null, atomic); the folder is created first."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / name
    io.write_json(path, payload)
    return path


def run_folder(out_dir: Path, name: str) -> Path:
    """Where a study writes its library run folder: ``<out>/runs/<name>`` (``hsjax analyze``
    reads it). The study's own outputs beside it are rewritten on every run, so its run folder
    is too (the callers pass ``overwrite=True``)."""
    return Path(out_dir) / "runs" / name


def write_csv(path: Path, columns: dict):
    names = list(columns)
    table = np.column_stack([np.asarray(columns[n], np.float64) for n in names])
    np.savetxt(path, table, delimiter=",", header=",".join(names), comments="", fmt="%.10g")


# ----------------------------------------------------------------------------- checks
def overlap_check(positions, diameters, box, periodic=(True, True, False), active=None) -> dict:
    """Float64 recheck of every packing by :func:`hsjax.initial.check_configuration`, member by
    member over its active spheres (a slab with a free top: the thesis's scenes have no ceiling).

    Returns (B,) lists: ``min_gap`` (smallest ``r / d_ij - 1``; >= 0 means no overlap),
    ``overlapping_pairs`` and ``centres_outside_walls`` (centres past the floor or a wall).
    """
    pos = np.asarray(positions, np.float64)
    diam = np.broadcast_to(np.asarray(diameters, np.float64), pos.shape[:2])
    act = np.ones(pos.shape[:2], bool) if active is None else np.broadcast_to(active, pos.shape[:2])
    out = {"min_gap": [], "overlapping_pairs": [], "centres_outside_walls": []}
    for p, d, a in zip(pos, diam, act):
        view = types.SimpleNamespace(diameters=d[a], box=box, periodic=tuple(periodic), has_ceiling=False,
                                     ceiling_height=None)
        check = initial.check_configuration(view, p[a])
        out["min_gap"].append(check["min_gap"])
        out["overlapping_pairs"].append(check["overlaps"])
        out["centres_outside_walls"].append(check["outside"])
    return out


# ----------------------------------------------------------------------------- analysis
def _try(fn, *args, **kwargs):
    try:
        return fn(*args, **kwargs)
    except ValueError:  # a bed too thin for the requested region
        return None


def batch_args(positions, diameters, box, periodic=(True, True, False)):
    """``(args, d)``: the analysis arguments ``(positions (B, N, 3), diameters (B, N), box,
    periodic, active (B, N) all True)`` of a batch of full beds in float64, and their mean diameter."""
    pos = np.asarray(positions, np.float64)
    batch, n = pos.shape[:2]
    diam = np.broadcast_to(np.asarray(diameters, np.float64), (batch, n))
    return (pos, diam, box, periodic, np.ones((batch, n), bool)), float(diam.mean())


def bed_packing_fraction(positions, diameters, box, periodic=(True, True, False), active=None):
    """(B,) whole-bed packing fraction and (B,) bed tops, as ``hsjax analyze`` measures them:
    :func:`hsjax.analysis.bulk_packing_fraction` over ``[0, top]`` with ``top`` the measured bed
    top (solid volume below the top over ``Lx Ly top``).

    Used where the bed is too thin for the 3 d / 2 d bulk margins (the 64-sphere systems).
    """
    pos = np.asarray(positions, np.float64)
    diam = np.broadcast_to(np.asarray(diameters, np.float64), pos.shape[:2])
    tops = np.atleast_1d(an.bed_top_height(pos, diam, box, periodic, active))
    bed = np.stack([np.zeros_like(tops), tops], axis=1)
    phi = an.bulk_packing_fraction(pos, diam, box, periodic, active, z_range=bed).packing_fraction
    return np.atleast_1d(phi), tops


def thesis_tables(positions, diameters, box, periodic=(True, True, False), active=None, *,
                  nn_bin_width=2e-6, voronoi=True, spherical=True) -> dict:
    """Every thesis analysis (Park 1990, App. B.2-B.6) of a batch of packings: per replica and over replicas.

    Args:
        positions: ``(B, N, 3)`` [in].
        diameters: ``(N,)`` or ``(B, N)`` [in] (monodisperse in the thesis studies).
        box: ``(Lx, Ly, H)`` [in].
        periodic: three bools.
        active: optional ``(B, N)`` mask.
        nn_bin_width: NN-CDF bin [d] (2e-6 for the pour's C.9, 1e-5 for the shake's C.10).
        voronoi, spherical: include the (slower) Voronoi and spherical-growth analyses.

    Returns:
        dict with ``replicas`` (one dict per packing) and ``summary`` (mean / spread of every
        headline number over the replicas).
    """
    pos = np.asarray(positions, np.float64)
    batch, n = pos.shape[:2]
    diam = np.broadcast_to(np.asarray(diameters, np.float64), (batch, n))
    act = np.ones((batch, n), bool) if active is None else np.asarray(active, bool)
    args = (pos, diam, box, periodic, act)
    d = float(np.mean(diam[act]))
    # The height regions of hsjax analyze (the same function): the coordination / g / q6 /
    # Voronoi statistics use each member's bulk region (3 d above the floor to 2 d below the
    # top) where it fits the bed, else a region fitted to the middle of the bed; the bulk packing
    # fraction is reported only where the bulk region fits.
    regions = an.analysis_regions(*args)
    tops = regions.bed_top
    region = {"z_range": np.stack([regions.z_lo, regions.z_hi], axis=1)}
    bulk_range = np.stack([np.full(batch, 3.0 * d), tops - 2.0 * d], axis=1)
    bulk_range = np.where(regions.bulk_fits[:, None], bulk_range, np.stack([np.zeros(batch), tops], axis=1))
    bulk_phi = np.where(regions.bulk_fits,
                        an.bulk_packing_fraction(*args, z_range=bulk_range).packing_fraction, np.nan)
    phi_bed, _ = bed_packing_fraction(*args)
    coord = an.coordination_numbers(*args, tolerances=an.THESIS_TOLERANCES, **region)
    coord_r = an.coordination_numbers(*args, tolerances=an.THESIS_TOLERANCES, remove_rattlers=True,
                                      **region)
    code = an.thesis_radial_distribution(*args, bin_width=0.2, r_max=6.0)
    rdf = _try(an.radial_distribution, *args, bin_width=0.02, r_max=4.0, **region)
    nn = an.nearest_neighbours(*args)
    order = an.steinhardt_order(*args, **region)
    cells = _try(an.voronoi_cells, *args, **region) if voronoi else None
    grow_t = {w: an.spherical_growth_packing_fraction(*args, mode="thesis", centre_half_width=w)
              for w in (2.0, 3.0, 4.0)} if spherical else {}
    grow_c = an.spherical_growth_packing_fraction(*args, mode="corrected") if spherical else None
    checks = overlap_check(*args)
    rows = [int(np.argmin(np.abs(code.midpoints_over_d - r))) for r in THESIS_GCODE_ROWS]
    reps = []
    for b in range(batch):
        heights = THESIS_PLANE_HEIGHTS
        heights = heights[heights <= tops[b]]
        plane = an.cumulative_packing_fraction(pos[b], diam[b], box, heights, periodic, act[b]) \
            if len(heights) else np.zeros(0)
        rep = {
            "num_spheres": int(act[b].sum()),
            "bed_top": tops[b], "bed_top_over_d": tops[b] / d,
            "mean_height": float(np.mean(pos[b][act[b], 2])),
            "bulk_packing_fraction": bulk_phi[b] if regions.bulk_fits[b] else None,
            "bulk_region": list(bulk_range[b]) if regions.bulk_fits[b] else None,
            "analysis_region": {"kind": str(regions.kind[b]), "z_lo": regions.z_lo[b], "z_hi": regions.z_hi[b]},
            "bed_packing_fraction": phi_bed[b],
            "plane_growth": {"heights": heights, "packing_fraction": plane,
                              "mean": float(np.mean(plane)) if len(plane) else None,
                              "std": float(np.std(plane, ddof=1)) if len(plane) > 1 else None},
            "coordination": {f"{t:g}": {"mean": coord.mean[b, k], "num_spheres": coord.num_spheres[b, k],
                                         "percent": 100.0 * coord.distribution[b, k, :13]
                                         / max(coord.num_spheres[b, k], 1),
                                         "mean_without_rattlers": coord_r.mean[b, k],
                                         "rattler_fraction": coord_r.rattler_fraction[b, k]}
                          for k, t in enumerate(coord.tolerances)},
            "g_code": {"r_over_d": code.midpoints_over_d[rows], "g": code.g_code[b][rows],
                        "peaks": an.find_peaks(code.midpoints_over_d, code.g_code[b], count=5)},
            "nearest_neighbours": {
                "median_over_d": nn.median_ratio[b], "median_unique_over_d": nn.median_ratio_unique[b],
                "num_unique": nn.num_unique[b], "min_over_d": np.nanmin(nn.ratio[b]),
                "max_over_d": np.nanmax(nn.ratio[b]), "max_unique_over_d": np.nanmax(nn.ratio[b][nn.unique[b]]),
                "quantiles_unique": np.quantile(nn.ratio[b][nn.unique[b]], [0.1, 0.25, 0.5, 0.75, 0.9])},
            "order": {"q4_local": order.local_mean[b, 0], "q6_local": order.local_mean[b, 1],
                       "Q4_global": order.global_order[b, 0], "Q6_global": order.global_order[b, 1]},
            "checks": {k: v[b] for k, v in checks.items()},
        }
        if rdf is not None:
            r = rdf.centres / d
            rep["rdf"] = {"peaks": an.find_peaks(r, rdf.g[b], count=6, min_r=0.9)}
            second = _try(an.split_second_peak, r, rdf.g[b])
            rep["rdf"]["split_second_peak"] = None if second is None else second._asdict()
        nn_vals = nn.ratio[b][nn.unique[b]]
        x, cum, prob = an.nearest_neighbour_cdf(nn_vals, bin_width=nn_bin_width,
                                                num_bins=min(2000, max(1, int(np.ceil(
                                                    (np.nanmax(nn_vals) - 1.0) / nn_bin_width)))))
        rep["nn_cdf"] = {"bin_width": nn_bin_width, "upper_edge": x, "count": cum, "probability": prob}
        for key, phi in (("bulk", rep["bulk_packing_fraction"]),
                         ("spherical_growth_3d", grow_t[3.0].mean[b] if grow_t else None)):
            rep["nearest_neighbours"][f"corrected_{key}"] = (
                None if phi is None else float(an.corrected_packing_fraction(phi, nn.median_ratio[b])))
        if cells is not None:
            faces = cells.num_faces[b][cells.selected[b]]
            rep["voronoi"] = {"mean_num_faces": cells.mean_num_faces[b],
                                  "face_distribution_percent": 100.0 * np.bincount(faces, minlength=25)[:25]
                                  / max(len(faces), 1),
                                  "region_packing_fraction": cells.region_packing_fraction[b],
                                  "mean_local_packing_fraction": cells.mean_local_packing_fraction[b],
                                  "num_cells": int(cells.selected[b].sum())}
        if grow_t:
            rep["spherical_growth"] = {
                f"thesis_{int(w)}d": {"radii": g.radii, "packing_fraction": g.packing_fraction[b],
                                          "num_centres": g.num_centres[b], "mean": g.mean[b], "std": g.std[b]}
                for w, g in grow_t.items()}
            rep["spherical_growth"]["corrected"] = {
                "radii": grow_c.radii, "packing_fraction": grow_c.packing_fraction[b],
                "num_centres": grow_c.num_centres[b], "mean": grow_c.mean[b], "std": grow_c.std[b]}
        reps.append(io.json_ready(rep))
    return {"replicas": reps, "summary": summarise(reps), "reference_diameter": d}


def _get(rep, path):
    for key in path.split("/"):
        if rep is None:
            return None
        rep = rep.get(key) if isinstance(rep, dict) else None
    return rep


#: Headline scalars summarised over replicas (path in a replica dict).
SCALARS = (
    "bulk_packing_fraction", "bed_packing_fraction", "bed_top", "mean_height", "plane_growth/mean",
    "coordination/1.01/mean", "coordination/1.05/mean", "coordination/1.1/mean",
    "coordination/1.05/mean_without_rattlers", "voronoi/mean_num_faces",
    "voronoi/region_packing_fraction", "spherical_growth/thesis_2d/mean",
    "spherical_growth/thesis_3d/mean", "spherical_growth/thesis_4d/mean",
    "spherical_growth/corrected/mean", "nearest_neighbours/median_over_d",
    "nearest_neighbours/median_unique_over_d", "nearest_neighbours/num_unique",
    "nearest_neighbours/min_over_d", "nearest_neighbours/max_over_d",
    "nearest_neighbours/corrected_bulk", "nearest_neighbours/corrected_spherical_growth_3d",
    "order/q6_local", "order/Q6_global", "order/q4_local", "checks/min_gap",
    "checks/overlapping_pairs", "checks/centres_outside_walls",
)
#: Equal-length lists summarised elementwise.
LISTS = ("coordination/1.01/percent", "coordination/1.05/percent", "coordination/1.1/percent",
         "g_code/g", "voronoi/face_distribution_percent",
         "spherical_growth/thesis_2d/packing_fraction", "spherical_growth/thesis_3d/packing_fraction",
         "spherical_growth/thesis_4d/packing_fraction", "spherical_growth/corrected/packing_fraction")


def summarise(reps: list) -> dict:
    out = {}
    for path in SCALARS:
        values = [_get(r, path) for r in reps]
        if any(v is not None for v in values):
            out[path] = spread(values)
    for path in LISTS:
        values = [_get(r, path) for r in reps]
        if all(v is not None for v in values) and len({len(v) for v in values}) == 1:
            out[path] = elementwise(values)
    # plane growth: heights differ with the bed top; summarise on the common heights
    heights = [r["plane_growth"]["heights"] for r in reps]
    k = min(len(h) for h in heights)
    if k:
        out["plane_growth/packing_fraction"] = dict(
            heights=heights[0][:k], **elementwise([r["plane_growth"]["packing_fraction"][:k] for r in reps]))
    out["g_code/r_over_d"] = reps[0]["g_code"]["r_over_d"]
    return out


class Timer:
    """Wall-time bookkeeping of a study's phases (seconds, ``time.perf_counter``)."""

    def __init__(self):
        self.start = time.perf_counter()
        self.phases = {}

    def mark(self, name: str, since: float) -> float:
        now = time.perf_counter()
        self.phases[name] = now - since
        return now

    def total(self) -> float:
        return time.perf_counter() - self.start
