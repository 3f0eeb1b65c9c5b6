"""Analyse a sampler run directory: ``analysis.json``, CSV tables and PNG plots.

:func:`analyze_run` reads ``final.npz`` (arrays ``positions`` (B, N, 3), ``diameters`` (N,),
``box`` (3,), ``periodic`` (3,), optional ``active`` (B, N)) and writes to ``out_dir``
(default ``<run_dir>/analysis``)::

    analysis.json                 per-member results and the ensemble mean / std / sem
    ensemble/*.csv                phi_profile, g_r, g_code, coordination, nn_cdf,
                                  voronoi_local_phi: ensemble mean and spread on common grids
    *.png                         the same quantities plotted: members thin, mean with a
                                  +-1 std band
    members/member_XXX/*.csv      the tables of each member
    members/member_XXX/report.png one multi-panel figure per member (see ``member_plots``)

:func:`add_analyze_command` registers the ``analyze`` sub-command (``hsjax analyze DIR``).
Plots use matplotlib's object-oriented API with the Agg canvas, so no global backend is set.
"""

from __future__ import annotations

import argparse
import json
import math
import warnings
import zipfile
from pathlib import Path

import numpy as np

from ._inputs import prepare_packings
from .coordination import THESIS_TOLERANCES, coordination_numbers
from .neighbours import corrected_packing_fraction, nearest_neighbours
from .order import steinhardt_order
from .packing import (
    bulk_packing_fraction,
    cumulative_packing_fraction,
    packing_fraction_profile,
    spherical_growth_packing_fraction,
)
from .rdf import find_peaks, radial_distribution, split_second_peak, thesis_radial_distribution
from .segregation import segregation
from .voronoi import voronoi_cells

__all__ = ["DEFAULT_OPTIONS", "load_run", "analyze_run", "add_analyze_command", "analyze_command"]

#: Options of :func:`analyze_run`; lengths are in units of the reference diameter d.
DEFAULT_OPTIONS = {
    "tolerances": THESIS_TOLERANCES,  # coordination separation tolerances
    "remove_rattlers": True,  # also report coordination without rattlers (< min_contacts)
    "min_contacts": 4,
    "floor_margin": 3.0,  # bulk region: excluded height above the floor [d]
    "top_margin": 2.0,  # bulk region: excluded depth below the bed top [d]
    "profile_bin_width": 0.05,  # phi(z) bin [d]
    "plane_step": 1.0 / 3.0,  # plane-growth heights: multiples of this [d] (0.1 in at d=0.3 in)
    "rdf_bin_width": 0.02,  # normalised g(r) bin [d]
    "rdf_r_max": 4.0,  # [d]
    "edge_correction": True,
    "thesis_rdf_bin_width": 0.2,  # g_code bin [d]
    "thesis_rdf_r_max": 6.0,  # [d]; the thesis binned to Lx but tabulated only to 5.3 d
    "order_neighbours": 12,  # Steinhardt neighbours (ignored when order_cutoff is set)
    "order_cutoff": None,  # [d]
    "spherical_growth": True,  # corrected spherical-growth packing fraction
    "voronoi": True,
    "voronoi_bin_width": 0.01,  # local packing-fraction histogram bin
    "member_plots": "auto",  # "auto" (members <= 16), "all" or "none"
    "reference_diameter": None,  # [length]; default the mean active diameter
}

_MEMBER_PLOT_LIMIT = 16


# ----------------------------------------------------------------------------- loading


def load_run(run_dir) -> dict:
    """Read and validate ``final.npz`` of a run directory.

    Args:
        run_dir: path of the run directory.

    Returns:
        Dict with ``positions`` (B, N, 3), ``diameters``, ``box``, ``periodic`` (tuple) and
        ``active`` (B, N) or None, plus ``summary`` (the parsed ``summary.json`` or None).

    Raises:
        ValueError: naming ``run_dir`` or the array, for a missing directory or file, missing
            arrays, wrong shapes or NaN.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ValueError(f"run_dir: {str(run_dir)!r} is not a directory")
    path = run_dir / "final.npz"
    if not path.is_file():
        raise ValueError(f"run_dir: {str(run_dir)!r} has no final.npz")
    # numpy takes a file that is not a zip for a pickle and calls it "pickled data".
    if not zipfile.is_zipfile(path):
        raise ValueError(f"run_dir: {str(path)!r} is not a valid .npz archive (not a zip file)")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
    except Exception as error:  # a truncated or foreign file
        raise ValueError(f"run_dir: cannot read {str(path)!r} ({error})") from None
    for key in ("positions", "diameters", "box", "periodic"):
        if key not in arrays:
            raise ValueError(f"final.npz: missing array {key!r} (has {sorted(arrays)})")
    positions = np.asarray(arrays["positions"], dtype=np.float64)
    if positions.ndim == 2:
        positions = positions[None]
    if positions.ndim != 3 or positions.shape[-1] != 3:
        raise ValueError(
            f"positions: expected shape (B, N, 3) in final.npz, got {arrays['positions'].shape}"
        )
    active = arrays.get("active")
    if active is not None and active.ndim == 1:
        active = np.broadcast_to(active, positions.shape[:2])
    # Full validation (shapes against each other, NaN, signs) with the parameter names.
    prepare_packings(positions, arrays["diameters"], arrays["box"], arrays["periodic"], active)
    summary = None
    summary_path = run_dir / "summary.json"
    if summary_path.is_file():
        try:
            summary = json.loads(summary_path.read_text())
        except (OSError, ValueError):
            summary = None  # the summary is informative only; analysis does not need it
    return {
        "positions": positions,
        "diameters": np.asarray(arrays["diameters"], dtype=np.float64),
        "box": np.asarray(arrays["box"], dtype=np.float64),
        "periodic": tuple(bool(flag) for flag in np.asarray(arrays["periodic"])),
        "active": None if active is None else np.asarray(active, dtype=bool),
        "summary": summary,
    }


# ----------------------------------------------------------------------------- helpers


def _json_ready(value):
    """Convert NumPy values to JSON types; NaN and inf become null (strict JSON)."""
    if isinstance(value, dict):
        return {str(key): _json_ready(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(item) for item in value]
    if isinstance(value, np.ndarray):
        return _json_ready(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        value = float(value)
        return value if math.isfinite(value) else None
    return value


def _ensemble(values: list):
    """Mean / std / sem / n over members of nested dicts of numbers (lists: elementwise).

    None (a NaN member value) is skipped in the statistics; strings and ragged lists are not
    summarised; booleans give the fraction of members where they are true.
    """
    if all(isinstance(v, dict) for v in values):
        out = {}
        for key in values[0]:
            if all(key in v for v in values):
                summary = _ensemble([v[key] for v in values])
                if summary is not None:
                    out[key] = summary
        return out or None
    if any(isinstance(v, (str, dict)) for v in values):
        return None
    if all(isinstance(v, bool) for v in values):
        return {"fraction_true": float(np.mean(values)), "n": len(values)}
    try:
        array = np.asarray(values, dtype=np.float64)  # None -> NaN
    except (TypeError, ValueError):
        return None  # ragged lists (e.g. peak lists of different lengths)
    mean, std = _mean_std(array)
    count = np.sum(np.isfinite(array), axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        sem = std / np.sqrt(count)
    return {"mean": mean, "std": std, "sem": sem, "n": count}


def _write_csv(path: Path, columns: dict):
    names = list(columns)
    table = np.column_stack([np.asarray(columns[name], dtype=np.float64) for name in names])
    np.savetxt(path, table, delimiter=",", header=",".join(names), comments="", fmt="%.10g")


def _mean_std(array: np.ndarray):
    """Mean and sample std (n - 1) over axis 0, ignoring NaN (std NaN for one member)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns stay NaN
        mean = np.nanmean(array, axis=0)
        std = np.nanstd(array, axis=0, ddof=1) if array.shape[0] > 1 else np.full_like(mean, np.nan)
    return mean, std


def _check_options(options: dict) -> dict:
    unknown = sorted(set(options) - set(DEFAULT_OPTIONS))
    if unknown:
        raise ValueError(f"options: unknown option(s) {unknown}; known: {sorted(DEFAULT_OPTIONS)}")
    merged = {**DEFAULT_OPTIONS, **options}
    # Four analyses take a bin width; each message names its own option (and its flag, where
    # hsjax analyze has one), not the analysis functions' shared keyword "bin_width".
    for name, flag, high in (("rdf_bin_width", "--rdf-bin-width", None),
                             ("profile_bin_width", "--profile-bin-width", None),
                             ("thesis_rdf_bin_width", None, None),
                             ("voronoi_bin_width", None, 1.0)):
        label = name if flag is None else f"{name} ({flag})"
        value = merged[name]
        try:
            width = float(value)
        except (TypeError, ValueError):
            width = math.nan
        if not (math.isfinite(width) and width > 0) or (high is not None and width > high):
            valid = "a positive number" + ("" if high is None else f" <= {high:g}")
            raise ValueError(f"{label}: expected {valid} [units of d], got {value!r}")
    if merged["member_plots"] not in ("auto", "all", "none"):
        raise ValueError(
            f"member_plots: expected 'auto', 'all' or 'none', got {merged['member_plots']!r}"
        )
    return merged


# ----------------------------------------------------------------------------- plots


def _figure(rows=1, columns=1, size=(5.0, 3.8)):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(size[0] * columns, size[1] * rows), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(rows, columns, squeeze=False)
    return figure, axes


def _band(axis, x, curves, label, horizontal=False):
    """Members thin, mean thick, +-1 std band. ``curves`` is (B, K)."""
    mean, std = _mean_std(curves)
    if len(curves) > 1:
        for curve in curves[:50]:
            (
                axis.plot(curve, x, lw=0.4, color="0.7")
                if horizontal
                else axis.plot(x, curve, lw=0.4, color="0.7")
            )
        if horizontal:
            axis.fill_betweenx(x, mean - std, mean + std, color="C0", alpha=0.3, lw=0)
        else:
            axis.fill_between(x, mean - std, mean + std, color="C0", alpha=0.3, lw=0)
    (
        axis.plot(mean, x, color="C0", lw=1.2, label=label)
        if horizontal
        else axis.plot(x, mean, color="C0", lw=1.2, label=label)
    )


def _plot_profile(axis, tables, members, region=()):
    _band(
        axis,
        tables["profile_z_over_d"],
        tables["profile_phi"][members],
        "mean" if len(members) > 1 else "phi(z)",
        horizontal=True,
    )
    for height in region:
        axis.axhline(height, color="C3", lw=0.6, ls="--")
    axis.set_xlabel("local packing fraction phi(z)")
    axis.set_ylabel("z / d")
    axis.set_title("packing-fraction profile (dashed: bulk region)")


def _plot_rdf(axis, tables, members, region=()):
    _band(axis, tables["rdf_r_over_d"], tables["rdf_g"][members], "g(r)")
    axis.axhline(1.0, color="0.3", lw=0.6, ls=":")
    for position in (np.sqrt(3.0), 2.0):
        axis.axvline(position, color="C3", lw=0.5, ls="--")
    # The contact peak of a jammed packing is very tall; scale to the rest of the curve.
    r, curves = tables["rdf_r_over_d"], tables["rdf_g"][members]
    beyond_contact = curves[:, r > 1.1]
    if beyond_contact.size and np.isfinite(beyond_contact).any():
        axis.set_ylim(0.0, max(3.0, 1.3 * float(np.nanmax(beyond_contact))))
    axis.set_xlabel("r / d")
    axis.set_ylabel("g(r) (contact peak clipped)")
    axis.set_title("radial distribution (dashed: sqrt(3) d, 2 d)")


def _plot_coordination(axis, tables, members, region=()):
    contacts = np.arange(tables["coordination_fraction"].shape[-1])
    count = len(tables["tolerances"])
    width = 0.8 / count
    for t, tolerance in enumerate(tables["tolerances"]):
        mean, std = _mean_std(tables["coordination_fraction"][members, t])
        axis.bar(
            contacts + (t - (count - 1) / 2) * width,
            mean,
            width,
            yerr=std if len(members) > 1 else None,
            label=f"r <= {tolerance:g} d_ij",
        )
    axis.set_xlabel("contacts")
    axis.set_ylabel("fraction of bulk spheres")
    axis.set_title("coordination" + (" (rattlers removed)" if tables["rattlers_removed"] else ""))
    axis.legend(fontsize=7)


def _plot_nn(axis, tables, members, region=()):
    _band(axis, tables["nn_gap_grid"], tables["nn_cdf"][members], "P")
    axis.set_xscale("log")
    axis.set_xlabel("r_nn / d_ij - 1")
    axis.set_ylabel("cumulative probability")
    axis.set_title("nearest-neighbour distance")


def _plot_voronoi(axis, tables, members, region=()):
    if tables.get("voronoi_density") is None:
        axis.set_axis_off()
        axis.set_title("Voronoi: not computed")
        return
    _band(axis, tables["voronoi_phi_centres"], tables["voronoi_density"][members], "density")
    axis.set_xlabel("local packing fraction (Voronoi)")
    axis.set_ylabel("probability density")
    axis.set_title("Voronoi local packing fraction (bulk, top excluded)")
    populated = np.flatnonzero(np.nansum(tables["voronoi_density"][members], axis=0) > 0)
    if len(populated):
        centres = tables["voronoi_phi_centres"]
        axis.set_xlim(centres[populated[0]] - 0.02, centres[populated[-1]] + 0.02)


_PLOTS = {
    "phi_profile": _plot_profile,
    "g_r": _plot_rdf,
    "coordination": _plot_coordination,
    "nn_cdf": _plot_nn,
    "voronoi_local_phi": _plot_voronoi,
}


# ----------------------------------------------------------------------------- analysis


def _analyse(packing: dict, options: dict):
    """Run every analysis on the batch; return (member dicts, tables for CSV and plots)."""
    positions, diameters = packing["positions"], packing["diameters"]
    box, periodic, active = packing["box"], packing["periodic"], packing["active"]
    packings = prepare_packings(
        positions, diameters, box, periodic, active, options["reference_diameter"], min_spheres=2
    )
    d = packings.reference_diameter
    common = dict(active=packings.active, reference_diameter=d)
    region = dict(floor_margin=options["floor_margin"], top_margin=options["top_margin"])
    args = (packings.positions, packings.diameters, packings.box, packings.periodic)
    num_members = packings.num_members

    bulk = bulk_packing_fraction(*args, **common, **region)
    profile = packing_fraction_profile(*args, **common, bin_width=options["profile_bin_width"])
    top_over_d = np.nanmax(bulk.bed_top) / d
    plane_heights = (
        d
        * options["plane_step"]
        * np.arange(1, int(np.floor(top_over_d / options["plane_step"])) + 1)
    )
    plane = (
        cumulative_packing_fraction(
            *args[:3], plane_heights, periodic=packings.periodic, active=packings.active
        )
        if len(plane_heights)
        else np.zeros((num_members, 0))
    )
    tolerances = tuple(float(t) for t in np.atleast_1d(options["tolerances"]))
    raw = coordination_numbers(*args, **common, **region, tolerances=tolerances)
    cleaned = (
        coordination_numbers(
            *args,
            **common,
            **region,
            tolerances=tolerances,
            remove_rattlers=True,
            min_contacts=options["min_contacts"],
        )
        if options["remove_rattlers"]
        else None
    )
    rdf = radial_distribution(
        *args,
        **common,
        **region,
        bin_width=options["rdf_bin_width"],
        r_max=options["rdf_r_max"],
        edge_correction=options["edge_correction"],
    )
    code = thesis_radial_distribution(
        *args,
        **common,
        bin_width=options["thesis_rdf_bin_width"],
        r_max=options["thesis_rdf_r_max"],
    )
    nn = nearest_neighbours(*args, active=packings.active)
    order = steinhardt_order(
        *args,
        **common,
        **region,
        num_neighbours=options["order_neighbours"],
        cutoff=options["order_cutoff"],
    )
    seg = segregation(*args, active=packings.active)
    growth = (
        spherical_growth_packing_fraction(*args, **common, mode="corrected")
        if options["spherical_growth"]
        else None
    )
    cells = voronoi_cells(*args, **common, **region) if options["voronoi"] else None

    # Common grids for the ensemble tables.
    rdf_r_over_d = rdf.centres / d
    coordination = cleaned if cleaned is not None else raw
    with np.errstate(invalid="ignore", divide="ignore"):
        coordination_fraction = coordination.distribution / coordination.num_spheres[..., None]
    gaps = nn.ratio[packings.active] - 1.0
    positive = gaps[gaps > 0]
    low = max(positive.min(), 1e-16) if len(positive) else 1e-12
    high = max(gaps.max(), low * 10)
    nn_gap_grid = np.logspace(np.log10(low), np.log10(high), 200)
    nn_cdf = np.array(
        [
            np.searchsorted(np.sort(row[np.isfinite(row)] - 1.0), nn_gap_grid, side="right")
            / np.isfinite(row).sum()
            for row in nn.ratio
        ]
    )
    tables = {
        "reference_diameter": d,
        "profile_z_over_d": profile.centres / d,
        "profile_phi": profile.packing_fraction,
        "rdf_r_over_d": rdf_r_over_d,
        "rdf_g": rdf.g,
        "code_r_over_d": code.midpoints_over_d,
        "code_g": code.g_code,
        "code_mean_neighbours": code.mean_neighbours,
        "tolerances": tolerances,
        "rattlers_removed": cleaned is not None,
        "coordination_raw": raw.distribution,
        "coordination_clean": None if cleaned is None else cleaned.distribution,
        "coordination_fraction": coordination_fraction,
        "nn_gap_grid": nn_gap_grid,
        "nn_cdf": nn_cdf,
        "nn_ratio": nn.ratio,
        "nn_unique": nn.unique,
        "active": packings.active,
    }
    if cells is not None:
        edges = np.arange(0.0, 1.0 + 1e-9, options["voronoi_bin_width"])
        density = np.array(
            [
                np.histogram(
                    cells.local_packing_fraction[b][cells.selected[b]], bins=edges, density=True
                )[0]
                if cells.selected[b].any()
                else np.full(len(edges) - 1, np.nan)
                for b in range(num_members)
            ]
        )
        tables["voronoi_phi_centres"] = 0.5 * (edges[1:] + edges[:-1])
        tables["voronoi_density"] = density

    contact_bin = int(np.searchsorted(code.edges / d, 1.1) - 1)
    members = []
    for b in range(num_members):
        n_spheres = int(packings.active[b].sum())
        member = {
            "member": b,
            "num_spheres": n_spheres,
            "bed_top": bulk.bed_top[b],
            "bed_top_over_d": bulk.bed_top[b] / d,
            "bulk_region_over_d": [bulk.z_lo[b] / d, bulk.z_hi[b] / d],
            "bulk_packing_fraction": bulk.packing_fraction[b],
            "plane_growth": {
                "heights_over_d": plane_heights / d,
                "packing_fraction": plane[b],
                "mean": float(np.mean(plane[b])) if plane.shape[1] else None,
                "std": float(np.std(plane[b], ddof=1)) if plane.shape[1] > 1 else None,
            },
            "coordination": {
                f"{tol:g}": {
                    "mean": raw.mean[b, t],
                    "num_spheres": raw.num_spheres[b, t],
                    "distribution": raw.distribution[b, t],
                }
                for t, tol in enumerate(tolerances)
            },
        }
        if cleaned is not None:
            member["coordination_without_rattlers"] = {
                f"{tol:g}": {
                    "mean": cleaned.mean[b, t],
                    "num_spheres": cleaned.num_spheres[b, t],
                    "rattler_fraction": cleaned.rattler_fraction[b, t],
                    "distribution": cleaned.distribution[b, t],
                }
                for t, tol in enumerate(tolerances)
            }
        try:
            second = split_second_peak(rdf_r_over_d, rdf.g[b])._asdict()
        except ValueError:
            second = None  # r_max or the bins do not cover the second peak
        code_peaks = find_peaks(code.midpoints_over_d, code.g_code[b], count=5)
        member["rdf"] = {
            "num_origins": rdf.num_origins[b],
            "density_d3": rdf.density[b] * d**3,
            "peaks_over_d": find_peaks(rdf_r_over_d, rdf.g[b], count=8),
            "split_second_peak": second,
            # The thesis's headline g value "at r/D = 1" is its bin (1.0, 1.2] d (C.7/C.8).
            "thesis_g_code_bin_at_1.1": code.g_code[b][contact_bin],
            "thesis_peaks_over_d": code_peaks,
        }
        median = nn.median_ratio[b]
        member["nearest_neighbours"] = {
            "median_over_contact": median,
            "median_unique_over_contact": nn.median_ratio_unique[b],
            "num_unique": nn.num_unique[b],
            "min_over_contact": np.nanmin(nn.ratio[b]),
            "max_over_contact": np.nanmax(nn.ratio[b]),
            "corrected_bulk_packing_fraction": corrected_packing_fraction(
                bulk.packing_fraction[b], median
            ),
        }
        member["order"] = {
            f"q{degree}_local_mean": order.local_mean[b, k]
            for k, degree in enumerate(order.degrees)
        }
        member["order"].update(
            {
                f"Q{degree}_global": order.global_order[b, k]
                for k, degree in enumerate(order.degrees)
            }
        )
        member["segregation"] = {
            "species_diameters": seg.species_diameters,
            "counts": seg.counts[b],
            "mean_height_over_d": seg.mean_height[b] / d,
            "index": seg.index[b],
        }
        if growth is not None:
            member["spherical_growth"] = {
                "radii_over_d": growth.radii / d,
                "packing_fraction": growth.packing_fraction[b],
                "num_centres": growth.num_centres[b],
                "mean": growth.mean[b],
                "std": growth.std[b],
            }
        if cells is not None:
            member["voronoi"] = {
                "mean_local_packing_fraction": cells.mean_local_packing_fraction[b],
                "region_packing_fraction": cells.region_packing_fraction[b],
                "mean_num_faces": cells.mean_num_faces[b],
                "num_cells_used": int(cells.selected[b].sum()),
                "num_cells_touching_top": int(cells.touches_top[b].sum()),
                "volume_sum": np.nansum(cells.volume[b]),
                "container_volume": cells.container_volume[b],
            }
        members.append(member)
    return members, tables, packings


def _member_tables(tables: dict, b: int) -> dict:
    """The CSV tables of member ``b`` (name -> columns)."""
    out = {
        "phi_profile": {"z_over_d": tables["profile_z_over_d"], "phi": tables["profile_phi"][b]},
        "g_r": {"r_over_d": tables["rdf_r_over_d"], "g": tables["rdf_g"][b]},
        "g_code": {
            "r_over_d": tables["code_r_over_d"],
            "g_code": tables["code_g"][b],
            "mean_neighbours": tables["code_mean_neighbours"][b],
        },
    }
    contacts = np.arange(tables["coordination_raw"].shape[-1])
    columns = {"contacts": contacts}
    for t, tol in enumerate(tables["tolerances"]):
        columns[f"count_{tol:g}"] = tables["coordination_raw"][b, t]
        if tables["coordination_clean"] is not None:
            columns[f"count_no_rattlers_{tol:g}"] = tables["coordination_clean"][b, t]
    out["coordination"] = columns
    ratio = tables["nn_ratio"][b][tables["active"][b]]
    unique = tables["nn_unique"][b][tables["active"][b]]
    order = np.argsort(ratio, kind="stable")
    out["nn_cdf"] = {
        "ratio": ratio[order],
        "gap": ratio[order] - 1.0,
        "probability": np.arange(1, len(ratio) + 1) / len(ratio),
        "unique": unique[order],
    }
    if "voronoi_density" in tables:
        out["voronoi_local_phi"] = {
            "phi": tables["voronoi_phi_centres"],
            "density": tables["voronoi_density"][b],
        }
    return out


def _ensemble_tables(tables: dict) -> dict:
    out = {}
    mean, std = _mean_std(tables["profile_phi"])
    out["phi_profile"] = {"z_over_d": tables["profile_z_over_d"], "phi_mean": mean, "phi_std": std}
    mean, std = _mean_std(tables["rdf_g"])
    out["g_r"] = {"r_over_d": tables["rdf_r_over_d"], "g_mean": mean, "g_std": std}
    mean, std = _mean_std(tables["code_g"])
    out["g_code"] = {"r_over_d": tables["code_r_over_d"], "g_code_mean": mean, "g_code_std": std}
    columns = {"contacts": np.arange(tables["coordination_fraction"].shape[-1])}
    for t, tol in enumerate(tables["tolerances"]):
        mean, std = _mean_std(tables["coordination_fraction"][:, t])
        columns[f"fraction_mean_{tol:g}"] = mean
        columns[f"fraction_std_{tol:g}"] = std
    out["coordination"] = columns
    mean, std = _mean_std(tables["nn_cdf"])
    out["nn_cdf"] = {
        "gap": tables["nn_gap_grid"],
        "ratio": 1.0 + tables["nn_gap_grid"],
        "probability_mean": mean,
        "probability_std": std,
    }
    if "voronoi_density" in tables:
        mean, std = _mean_std(tables["voronoi_density"])
        out["voronoi_local_phi"] = {
            "phi": tables["voronoi_phi_centres"],
            "density_mean": mean,
            "density_std": std,
        }
    return out


def analyze_run(run_dir, out_dir=None, **options) -> dict:
    """Analyse every member of a run and write ``analysis.json``, CSVs and PNGs.

    Args:
        run_dir: run directory containing ``final.npz``.
        out_dir: output directory (default ``<run_dir>/analysis``); created if needed.
        **options: see :data:`DEFAULT_OPTIONS` (lengths in units of d).

    Returns:
        The dict written to ``analysis.json`` (NaN as None): ``members`` (one dict per
        member), ``ensemble`` (mean / std / sem / n of every numeric member entry), ``files``.

    Raises:
        ValueError: naming the parameter, for a missing run directory or file, bad arrays or
            unknown options.

    Example:
        >>> result = analyze_run("runs/pour", voronoi=False)  # doctest: +SKIP
        >>> result["ensemble"]["bulk_packing_fraction"]["mean"]  # doctest: +SKIP
    """
    options = _check_options(options)
    packing = load_run(run_dir)
    out_dir = Path(run_dir) / "analysis" if out_dir is None else Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    members, tables, packings = _analyse(packing, options)
    num_members = packings.num_members
    files = []

    def write(path: Path, columns: dict):
        path.parent.mkdir(parents=True, exist_ok=True)
        _write_csv(path, columns)
        files.append(str(path.relative_to(out_dir)))

    for b in range(num_members):
        for name, columns in _member_tables(tables, b).items():
            write(out_dir / "members" / f"member_{b:03d}" / f"{name}.csv", columns)
    for name, columns in _ensemble_tables(tables).items():
        write(out_dir / "ensemble" / f"{name}.csv", columns)

    d = packings.reference_diameter
    region = (
        np.nanmean([m["bulk_region_over_d"][0] for m in members]),
        np.nanmean([m["bulk_region_over_d"][1] for m in members]),
    )
    all_members = np.arange(num_members)
    for name in _PLOTS:
        figure, axes = _figure()
        _PLOTS[name](axes[0, 0], tables, all_members, region)
        path = out_dir / f"{name}.png"
        figure.savefig(path, dpi=110)
        files.append(path.name)
    plot_members = options["member_plots"] == "all" or (
        options["member_plots"] == "auto" and num_members <= _MEMBER_PLOT_LIMIT
    )
    if plot_members:
        for b in range(num_members):
            figure, axes = _figure(2, 3, size=(4.2, 3.4))
            for axis, name in zip(axes.ravel()[: len(_PLOTS)], _PLOTS, strict=True):
                _PLOTS[name](axis, tables, np.array([b]), tuple(members[b]["bulk_region_over_d"]))
            axes.ravel()[-1].set_axis_off()
            figure.suptitle(
                f"member {b}: N = {members[b]['num_spheres']}, bulk phi = "
                f"{members[b]['bulk_packing_fraction']:.4f}"
            )
            path = out_dir / "members" / f"member_{b:03d}" / "report.png"
            figure.savefig(path, dpi=90)
            files.append(str(path.relative_to(out_dir)))

    member_dicts = _json_ready(members)
    ensemble = _ensemble([{k: v for k, v in m.items() if k != "member"} for m in member_dicts])
    result = {
        "run_dir": str(Path(run_dir)),
        "num_members": num_members,
        "reference_diameter": d,
        "box": packings.box,
        "periodic": list(packings.periodic),
        "options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in options.items()},
        "members": member_dicts,
        "ensemble": ensemble,
        "run_summary": packing["summary"],
        "files": files + ["analysis.json"],
    }
    result = _json_ready(result)
    (out_dir / "analysis.json").write_text(json.dumps(result, indent=1, allow_nan=False))
    return result


# ----------------------------------------------------------------------------- CLI


def _float_list(text: str):
    try:
        values = tuple(float(part) for part in text.replace(" ", ",").split(",") if part)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, got {text!r}"
        ) from None
    if not values or any(v <= 0 for v in values):
        raise argparse.ArgumentTypeError(f"expected positive numbers, got {text!r}")
    return values


def add_analyze_command(subparsers) -> argparse.ArgumentParser:
    """Register the ``analyze`` sub-command on an ``argparse`` sub-parsers object.

    Args:
        subparsers: the object returned by ``parser.add_subparsers()``.

    Returns:
        The new sub-parser; its ``func`` default is :func:`analyze_command`.
    """
    parser = subparsers.add_parser(
        "analyze",
        help="analyse a run directory (packing fraction, coordination, g(r), ...)",
        description="Analyse DIR/final.npz and write analysis.json, CSV tables and PNG plots.",
    )
    parser.add_argument("run_dir", metavar="DIR", help="run directory containing final.npz")
    parser.add_argument("--out", default=None, help="output directory (default DIR/analysis)")
    parser.add_argument("--no-voronoi", action="store_true", help="skip the Voronoi analysis")
    parser.add_argument(
        "--no-spherical-growth",
        action="store_true",
        help="skip the spherical-growth packing fraction",
    )
    parser.add_argument(
        "--no-rattler-removal",
        action="store_true",
        help="do not report coordination without rattlers",
    )
    parser.add_argument(
        "--tolerances",
        type=_float_list,
        default=THESIS_TOLERANCES,
        help="contact tolerances, comma-separated (default 1.01,1.05,1.1)",
    )
    parser.add_argument(
        "--floor-margin",
        type=float,
        default=DEFAULT_OPTIONS["floor_margin"],
        help="bulk region: excluded height above the floor [d] (default 3)",
    )
    parser.add_argument(
        "--top-margin",
        type=float,
        default=DEFAULT_OPTIONS["top_margin"],
        help="bulk region: excluded depth below the bed top [d] (default 2)",
    )
    parser.add_argument(
        "--rdf-r-max",
        type=float,
        default=DEFAULT_OPTIONS["rdf_r_max"],
        help="g(r) range [d] (default 4)",
    )
    parser.add_argument(
        "--rdf-bin-width",
        type=float,
        default=DEFAULT_OPTIONS["rdf_bin_width"],
        help="g(r) bin [d] (default 0.02)",
    )
    parser.add_argument(
        "--profile-bin-width",
        type=float,
        default=DEFAULT_OPTIONS["profile_bin_width"],
        help="phi(z) bin [d] (default 0.05)",
    )
    parser.add_argument(
        "--member-plots",
        choices=("auto", "all", "none"),
        default="auto",
        help="per-member report figures (auto: when at most 16 members)",
    )
    parser.set_defaults(func=analyze_command)
    return parser


def analyze_command(args: argparse.Namespace) -> int:
    """Handler of ``hsjax analyze``: run :func:`analyze_run` and print a short summary."""
    result = analyze_run(
        args.run_dir,
        args.out,
        voronoi=not args.no_voronoi,
        spherical_growth=not args.no_spherical_growth,
        remove_rattlers=not args.no_rattler_removal,
        tolerances=args.tolerances,
        floor_margin=args.floor_margin,
        top_margin=args.top_margin,
        rdf_r_max=args.rdf_r_max,
        rdf_bin_width=args.rdf_bin_width,
        profile_bin_width=args.profile_bin_width,
        member_plots=args.member_plots,
    )
    ensemble = result["ensemble"]

    def line(label, entry, digits=4):
        if entry is None or entry.get("mean") is None:
            return f"  {label}: n/a"
        std = entry.get("std")
        spread = f" +- {std:.{digits}f}" if std is not None else ""
        return f"  {label}: {entry['mean']:.{digits}f}{spread}"

    print(f"analysed {result['num_members']} packing(s) from {result['run_dir']}")
    print(line("bulk packing fraction", ensemble.get("bulk_packing_fraction")))
    for tol in result["options"]["tolerances"]:
        key = f"{float(tol):g}"
        entry = ensemble.get("coordination", {}).get(key, {}).get("mean")
        print(line(f"coordination (r <= {key} d)", entry, 3))
    print(line("q6 local mean", ensemble.get("order", {}).get("q6_local_mean")))
    if "voronoi" in ensemble:
        print(
            line(
                "Voronoi local packing fraction",
                ensemble["voronoi"].get("mean_local_packing_fraction"),
            )
        )
    out_dir = args.out if args.out is not None else str(Path(args.run_dir) / "analysis")
    print(f"wrote {len(result['files'])} files to {out_dir}")
    return 0
