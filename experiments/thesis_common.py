"""Shared helpers of the thesis-reproduction studies (``experiments/thesis_*.py``).

The studies reproduce Park (1990) side by side with the thesis's numbers (Park 1990, Sec. 4 and Appendix C).
Each script pours / shakes / anneals an ensemble of ``--replicas`` independent packings in one
jitted call, analyses every replica with :mod:`hsjax.analysis`, and writes a JSON file (plus CSV
tables) into ``--out`` (default ``experiments/results/thesis``). ``make_report.py`` reads them.

Conventions: z is vertical (the thesis's y); lengths are in inches, as the thesis (d = 0.3 in for
the pour); ratios are in units of d. "Spread" is the sample standard deviation (ddof 1) over
replicas; with one replica it is null.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as `python3 experiments/thesis_pour.py` from anywhere
    sys.path.insert(0, str(REPO))

from hsjax import analysis as an

DEFAULT_OUT = REPO / "experiments" / "results" / "thesis"

#: Thesis plane-growth heights (C.5/C.6: yhigh = 0.5 ... 2.9 in every 0.1 in) [in]; the thesis's
#: analysis program had them hard-coded in inches, so they are used in inches for every diameter.
THESIS_PLANE_HEIGHTS = np.arange(5, 30) / 10.0
#: Rows of the thesis's g_code tables C.7/C.8 (bin midpoints r/D).
THESIS_GCODE_ROWS = np.round(np.arange(1.1, 5.31, 0.2), 1)


# ----------------------------------------------------------------------------- command line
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
def spread(values) -> dict:
    """Mean, sample std (ddof 1) and range over replicas, NaN/None ignored."""
    v = np.asarray([np.nan if x is None else x for x in np.ravel(values)], np.float64)
    v = v[np.isfinite(v)]
    if not len(v):
        return {"mean": None, "spread": None, "min": None, "max": None, "n": 0}
    return {"mean": float(v.mean()), "spread": float(v.std(ddof=1)) if len(v) > 1 else None,
                "min": float(v.min()), "max": float(v.max()), "n": int(len(v))}


def elementwise(rows) -> dict:
    """Mean and spread of equal-length lists over replicas (NaN-aware)."""
    a = np.asarray([[np.nan if x is None else x for x in r] for r in rows], np.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(a, axis=0)
        std = np.nanstd(a, axis=0, ddof=1) if a.shape[0] > 1 else np.full(a.shape[1], np.nan)
    return {"mean": clean(mean), "spread": clean(std), "n": int(a.shape[0])}


def clean(value):
    """JSON-ready copy: arrays to lists, NaN/inf to None, numpy scalars to Python."""
    if isinstance(value, dict):
        return {str(k): clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [clean(v) for v in value]
    if isinstance(value, np.ndarray):
        return clean(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(float(value)) else None
    return value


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


def replica_stats(values) -> dict:
    """Mean, sample standard deviation, standard error and count of the finite ``values``."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    std = float(np.std(v, ddof=1)) if len(v) > 1 else math.nan
    return dict(mean=float(np.mean(v)) if len(v) else math.nan, std=std,
                sem=std / math.sqrt(len(v)) if len(v) > 1 else math.nan, count=len(v))


def format_stat(st, digits=3) -> str:
    """``mean ± sem`` of a :func:`replica_stats` dict (``n/a`` without finite values)."""
    if not math.isfinite(st["mean"]):
        return "n/a"
    return f"{st['mean']:.{digits}f} ± {st['sem']:.{digits}f}" if math.isfinite(st["sem"]) else f"{st['mean']:.{digits}f}"


def load_average() -> list:
    """The 1, 5 and 15 minute load averages ([] where the platform has none)."""
    try:
        return [float(v) for v in os.getloadavg()]
    except OSError:  # pragma: no cover
        return []


def command_line() -> str:
    return "python3 " + " ".join([os.path.relpath(sys.argv[0], REPO)] + sys.argv[1:])


def write_json(out_dir: Path, name: str, payload: dict) -> Path:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / name
    path.write_text(json.dumps(clean(payload), indent=1))
    return path


def write_csv(path: Path, columns: dict):
    names = list(columns)
    table = np.column_stack([np.asarray(columns[n], np.float64) for n in names])
    np.savetxt(path, table, delimiter=",", header=",".join(names), comments="", fmt="%.10g")


# ----------------------------------------------------------------------------- checks
def overlap_check(positions, diameters, box, periodic=(True, True, False), active=None) -> dict:
    """Float64 recheck of every packing: overlapping pairs and centres below the floor.

    Uses the float64 nearest-neighbour search of :mod:`hsjax.analysis` (the nearest partner over
    all spheres and periodic images): a packing has an overlap iff some sphere's nearest
    neighbour is closer than contact, so ``min_gap = min(r / d_ij) - 1 >= 0`` is the test.
    """
    pos = np.asarray(positions, np.float64)
    diam = np.broadcast_to(np.asarray(diameters, np.float64), pos.shape[:2])
    act = np.ones(pos.shape[:2], bool) if active is None else np.broadcast_to(active, pos.shape[:2])
    nn = an.nearest_neighbours(pos, diam, box, periodic, act)
    ratio = np.where(act, nn.ratio, np.inf)
    below = np.sum(act & (pos[..., 2] < 0.5 * diam - 1e-12), axis=1)
    return {"min_gap": clean(np.min(ratio, axis=1) - 1.0),
                "overlapping_spheres": clean(np.sum(ratio < 1.0, axis=1)),
                "centres_below_floor": clean(below)}


# ----------------------------------------------------------------------------- analysis
def _try(fn, *args, **kwargs):
    try:
        return fn(*args, **kwargs)
    except ValueError:  # a bed too thin for the requested region
        return None


def bed_packing_fraction(positions, diameters, box, periodic=(True, True, False), active=None):
    """(B,) solid volume below the measured bed top over ``Lx Ly top`` (whole-bed fraction).

    Used where the bed is too thin for the 3 d / 2 d bulk margins (the 64-sphere systems): it is
    the plane-growth fraction evaluated at the bed top.
    """
    pos = np.asarray(positions, np.float64)
    diam = np.broadcast_to(np.asarray(diameters, np.float64), pos.shape[:2])
    tops = np.atleast_1d(an.bed_top_height(pos, diam, box, periodic, active))
    return np.array([float(an.cumulative_packing_fraction(pos[b], diam[b], box, [tops[b]], periodic,
                                                          None if active is None else active[b])[0])
                     for b in range(len(pos))]), tops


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
    bulk = _try(an.bulk_packing_fraction, *args)
    phi_bed, tops = bed_packing_fraction(*args)
    # The central region of the coordination / g / q6 statistics: the bulk region, or the whole
    # bed when it is too thin for the 3 d / 2 d margins.
    region = {} if bulk is not None else {"z_range": (0.0, float(np.max(tops)) + d)}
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
            "bulk_packing_fraction": None if bulk is None else bulk.packing_fraction[b],
            "bulk_region": None if bulk is None else [bulk.z_lo[b], bulk.z_hi[b]],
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
        reps.append(clean(rep))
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
    "checks/overlapping_spheres",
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
