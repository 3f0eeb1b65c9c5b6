"""Analyse a sampler run folder: ``analysis.json``, CSV tables and PNG plots.

:func:`analyze_run` reads ``final.npz`` (:func:`load_run`: ``positions`` (B, N, 3), each
member's own ``diameters`` (B, N), ``box`` (3,), ``periodic`` (3,), ``active`` (B, N), and the
system or schedule of each member where the run has them) and writes to ``out_dir`` (default
``<run_dir>/analysis``; a previous analysis there is replaced)::

    analysis.json                 per-member results, the ensemble mean / std / sem, and per
                                  system / schedule rows (``groups``)
    ensemble/*.csv                phi_profile, g_r, g_code, coordination, nn_cdf,
                                  voronoi_local_phi: ensemble mean and spread on common grids
    *.png                         the same quantities plotted: members thin, mean with a
                                  +-1 std band
    groups.csv, phi_by_group.png  size scans and schedule sweeps: one row / point per system
                                  (labelled by N and d) or schedule, mean and std over members
    members/member_XXX/*.csv      the tables of each member
    members/member_XXX/report.png one multi-panel figure per member (see ``member_plots``)

Every member is analysed with its own diameters, over its active spheres, in units of its own
d (its mean diameter, unless ``reference_diameter`` is given).

Regions. Structure (coordination, g(r), q4 / q6, Voronoi) is measured over one height region per
member (:func:`~hsjax.analysis.packing.analysis_regions`): the bulk region
``[floor_margin d, top - top_margin d]`` where it fits the bed, otherwise a region fitted to
the middle of the bed (both margins scaled down by one factor so that ``min_region_thickness``
d remain), the whole box when z is periodic. ``members[].region`` states the region used (in
d and in length) and whether it is the default bulk region. Where the bulk region does not fit,
``bulk_packing_fraction`` is null and ``bulk_packing_fraction_note`` says why; the packing
fraction of the region used (``region_packing_fraction``) and of the whole bed ``[0, top]``
(``bed_packing_fraction``), the profile phi(z) and plane growth are always given.

``analysis.json`` is strict JSON: an undefined number is null, with a ``<name>_note`` (or a
``note`` in its section) beside it saying why.

:func:`add_analyze_command` registers the ``analyze`` sub-command (``hsjax analyze DIR``).
Plots use matplotlib's object-oriented API with the Agg canvas, so no global backend is set.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import warnings
from pathlib import Path

import numpy as np

from ..io import json_ready
from ._inputs import check_non_negative, check_positive, prepare_packings
from ._run_folder import load_run
from .coordination import THESIS_TOLERANCES, coordination_numbers
from .neighbours import corrected_packing_fraction, nearest_neighbours
from .order import steinhardt_order
from .packing import (
    analysis_regions,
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
    "min_region_thickness": 1.0,  # least bulk region that fits; fitted region thickness [d]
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


# ----------------------------------------------------------------------------- helpers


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
    for name in ("floor_margin", "top_margin"):
        check_non_negative(merged[name], name)
    check_positive(merged["min_region_thickness"], "min_region_thickness")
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
    axis.set_title("packing-fraction profile (dashed: analysis region)")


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
    axis.set_ylabel("fraction of the region's spheres")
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
    axis.set_title("Voronoi local packing fraction (analysis region, top excluded)")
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


def _unit_groups(packings, reference_diameter):
    """Members that share one unit d, as a list of ``(d [length], (b,) member indices)``.

    The unit of a member is the caller's ``reference_diameter``, or else the member's own mean
    active diameter, so that the margins, bins and cutoffs "in units of d" of a size scan's
    d = 0.5 members are not those of its d = 0.4 members. Members of one unit are analysed as
    one batch (on the analysis threads).
    """
    if reference_diameter is not None:
        return [(float(reference_diameter), np.arange(packings.num_members))]
    means = np.array([np.mean(packings.member(b).diameters) for b in range(packings.num_members)])
    units = []
    for b, mean in enumerate(means):
        for unit in units:
            if abs(unit[0] - mean) <= 1e-9 * mean:
                unit[1].append(b)
                break
        else:
            units.append((float(mean), [b]))
    return [(unit, np.asarray(members)) for unit, members in units]


def _rdf_grid(options) -> np.ndarray:
    """Bin centres [d] of the normalised g(r) (as :func:`radial_distribution` bins it)."""
    num_bins = max(1, round(options["rdf_r_max"] / options["rdf_bin_width"]))
    return (np.arange(num_bins) + 0.5) * options["rdf_r_max"] / num_bins


def _code_grid(options) -> np.ndarray:
    """Bin midpoints [d] of the thesis's g_code (as :func:`thesis_radial_distribution`)."""
    width = options["thesis_rdf_bin_width"]
    num_bins = max(1, int(np.floor(options["thesis_rdf_r_max"] / width + 1e-9)))
    return (np.arange(num_bins) + 0.5) * width


def _region_description(regions, k: int, floor_margin: float, top_margin: float, d: float):
    """One sentence saying which height region member ``k`` was analysed over, and why."""
    kind = str(regions.kind[k])
    thickness = (regions.z_hi[k] - regions.z_lo[k]) / d
    if kind == "whole_box":
        return "the whole periodic box (z is periodic: no floor and no top)"
    if kind == "bulk":
        return (
            f"the bulk region: {floor_margin:g} d above the floor to {top_margin:g} d below "
            f"the bed top ({thickness:.3g} d)"
        )
    if kind == "fitted":
        return (
            f"fitted to the bed: the {floor_margin:g} d and {top_margin:g} d margins scaled "
            f"down to {regions.floor_margin[k]:.3g} d and {regions.top_margin[k]:.3g} d so that "
            f"{thickness:.3g} d of the {regions.bed_top[k] / d:.3g} d bed remains"
        )
    return f"the whole bed, floor to top ({thickness:.3g} d): too thin or sparse for less"


def _thin_bed_note(regions, k: int, options: dict, d: float) -> str:
    return (
        f"bed {regions.bed_top[k] / d:.3g} d thick, thinner than the "
        f"{options['floor_margin']:g} d + {options['top_margin']:g} d margins plus "
        f"{min(options['min_region_thickness'], regions.bed_top[k] / d):.3g} d of bulk region"
    )


def _analyse_unit(full, index, d: float, options: dict):
    """Analyse the members ``index`` of ``full`` (one unit d); return (member dicts, tables)."""
    positions = full.positions[index]
    diameters = full.diameters[index]
    active = full.active[index]
    num_members = len(index)
    box, periodic = full.box, full.periodic
    args = (positions, diameters, box, periodic)
    common = {"active": active, "reference_diameter": d}
    failures = {}  # analysis name -> why it could not be done for these members

    def attempt(name, function, *positional, **keywords):
        try:
            return function(*positional, **keywords)
        except ValueError as error:
            failures[name] = str(error)
            return None

    regions = analysis_regions(
        *args,
        **common,
        floor_margin=options["floor_margin"],
        top_margin=options["top_margin"],
        min_thickness=options["min_region_thickness"],
    )
    tops = regions.bed_top
    z_range = np.stack([regions.z_lo, regions.z_hi], axis=1)
    bed_range = np.stack([np.zeros(num_members), tops], axis=1)
    if periodic[2]:
        bulk_range = bed_range
    else:
        bulk_range = np.where(
            regions.bulk_fits[:, None],
            np.stack(
                [
                    np.full(num_members, options["floor_margin"] * d),
                    tops - options["top_margin"] * d,
                ],
                axis=1,
            ),
            bed_range,  # a placeholder: the bulk value of these members is not reported
        )
    in_region = {"z_range": z_range}
    region_phi = bulk_packing_fraction(*args, **common, **in_region).packing_fraction
    bed_phi = bulk_packing_fraction(*args, **common, z_range=bed_range).packing_fraction
    bulk_phi = np.where(
        regions.bulk_fits,
        bulk_packing_fraction(*args, **common, z_range=bulk_range).packing_fraction,
        np.nan,
    )
    profile = packing_fraction_profile(*args, **common, bin_width=options["profile_bin_width"])
    top_over_d = np.max(tops) / d
    plane_heights = (
        d
        * options["plane_step"]
        * np.arange(1, int(np.floor(top_over_d / options["plane_step"] + 1e-9)) + 1)
    )
    plane = (
        cumulative_packing_fraction(*args[:3], plane_heights, periodic=periodic, active=active)
        if len(plane_heights)
        else np.zeros((num_members, 0))
    )
    tolerances = tuple(float(t) for t in np.atleast_1d(options["tolerances"]))
    raw = coordination_numbers(*args, **common, **in_region, tolerances=tolerances)
    cleaned = (
        coordination_numbers(
            *args,
            **common,
            **in_region,
            tolerances=tolerances,
            remove_rattlers=True,
            min_contacts=options["min_contacts"],
        )
        if options["remove_rattlers"]
        else None
    )
    rdf = attempt(
        "rdf",
        radial_distribution,
        *args,
        **common,
        **in_region,
        bin_width=options["rdf_bin_width"],
        r_max=options["rdf_r_max"],
        edge_correction=options["edge_correction"],
    )
    code = attempt(
        "rdf",
        thesis_radial_distribution,
        *args,
        **common,
        bin_width=options["thesis_rdf_bin_width"],
        r_max=options["thesis_rdf_r_max"],
    )
    nn = nearest_neighbours(*args, active=active)
    order = attempt(
        "order",
        steinhardt_order,
        *args,
        **common,
        **in_region,
        num_neighbours=options["order_neighbours"],
        cutoff=options["order_cutoff"],
    )
    seg = segregation(*args, active=active)
    growth = (
        attempt(
            "spherical_growth",
            spherical_growth_packing_fraction,
            *args,
            **common,
            mode="corrected",
        )
        if options["spherical_growth"]
        else None
    )
    cells = (
        attempt("voronoi", voronoi_cells, *args, **common, **in_region)
        if options["voronoi"]
        else None
    )

    rdf_r_over_d = _rdf_grid(options) if rdf is None else rdf.centres / d
    rdf_g = np.full((num_members, len(rdf_r_over_d)), np.nan) if rdf is None else rdf.g
    code_r_over_d = _code_grid(options) if code is None else code.midpoints_over_d
    code_g, code_neighbours = (
        (np.full((num_members, len(code_r_over_d)), np.nan),) * 2
        if code is None
        else (code.g_code, code.mean_neighbours)
    )
    coordination = cleaned if cleaned is not None else raw
    with np.errstate(invalid="ignore", divide="ignore"):
        coordination_fraction = coordination.distribution / coordination.num_spheres[..., None]
    tables = {
        "profile_z_over_d": profile.centres / d,
        "profile_phi": profile.packing_fraction,
        "rdf_r_over_d": rdf_r_over_d,
        "rdf_g": rdf_g,
        "code_r_over_d": code_r_over_d,
        "code_g": code_g,
        "code_mean_neighbours": code_neighbours,
        "coordination_raw": raw.distribution,
        "coordination_clean": None if cleaned is None else cleaned.distribution,
        "coordination_fraction": coordination_fraction,
        "nn_ratio": nn.ratio,
        "nn_unique": nn.unique,
        "region_over_d": z_range / d,
    }
    if options["voronoi"]:
        edges = np.arange(0.0, 1.0 + 1e-9, options["voronoi_bin_width"])
        tables["voronoi_phi_centres"] = 0.5 * (edges[1:] + edges[:-1])
        tables["voronoi_density"] = np.array(
            [
                np.histogram(
                    cells.local_packing_fraction[k][cells.selected[k]], bins=edges, density=True
                )[0]
                if cells is not None and cells.selected[k].any()
                else np.full(len(edges) - 1, np.nan)
                for k in range(num_members)
            ]
        )

    contact_bin = None if code is None else int(np.searchsorted(code.edges / d, 1.1) - 1)
    members = []
    for k, b in enumerate(index):
        kind = str(regions.kind[k])
        bulk_fits = bool(regions.bulk_fits[k])
        member = {
            "member": int(b),
            "num_spheres": int(active[k].sum()),
            "reference_diameter": d,
            "bed_top": tops[k],
            "bed_top_over_d": tops[k] / d,
            "region": {
                "kind": kind,
                "is_default_bulk_region": kind in ("bulk", "whole_box"),
                "description": _region_description(
                    regions, k, options["floor_margin"], options["top_margin"], d
                ),
                "z_lo": regions.z_lo[k],
                "z_hi": regions.z_hi[k],
                "z_lo_over_d": regions.z_lo[k] / d,
                "z_hi_over_d": regions.z_hi[k] / d,
                "thickness_over_d": (regions.z_hi[k] - regions.z_lo[k]) / d,
                "floor_margin_over_d": regions.floor_margin[k],
                "top_margin_over_d": regions.top_margin[k],
                "num_sphere_centres": regions.num_centres[k],
            },
            "bulk_region_over_d": list(bulk_range[k] / d) if bulk_fits else None,
            "bulk_packing_fraction": bulk_phi[k],
            "region_packing_fraction": region_phi[k],
            "bed_packing_fraction": bed_phi[k],
            "plane_growth": {
                "heights_over_d": plane_heights / d,
                "packing_fraction": plane[k],
                "mean": float(np.mean(plane[k])) if plane.shape[1] else None,
                "std": float(np.std(plane[k], ddof=1)) if plane.shape[1] > 1 else None,
            },
            "coordination": {
                f"{tol:g}": {
                    "mean": raw.mean[k, t],
                    "num_spheres": raw.num_spheres[k, t],
                    "distribution": raw.distribution[k, t],
                }
                for t, tol in enumerate(tolerances)
            },
        }
        if not bulk_fits:
            note = _thin_bed_note(regions, k, options, d)
            member["bulk_region_over_d_note"] = note
            member["bulk_packing_fraction_note"] = note
        if cleaned is not None:
            member["coordination_without_rattlers"] = {
                f"{tol:g}": {
                    "mean": cleaned.mean[k, t],
                    "num_spheres": cleaned.num_spheres[k, t],
                    "rattler_fraction": cleaned.rattler_fraction[k, t],
                    "distribution": cleaned.distribution[k, t],
                }
                for t, tol in enumerate(tolerances)
            }
            for entry in member["coordination_without_rattlers"].values():
                if entry["num_spheres"] == 0:
                    entry["mean_note"] = "every sphere of the region is a rattler"
        if rdf is None or code is None:
            member["rdf"] = None
            member["rdf_note"] = failures["rdf"]
        else:
            try:
                second = split_second_peak(rdf_r_over_d, rdf.g[k])._asdict()
            except ValueError:
                second = None  # r_max or the bins do not cover the second peak
            member["rdf"] = {
                "num_origins": rdf.num_origins[k],
                "density_d3": rdf.density[k] * d**3,
                "peaks_over_d": find_peaks(rdf_r_over_d, rdf.g[k], count=8),
                "split_second_peak": second,
                # The thesis's headline g value "at r/D = 1" is its bin (1.0, 1.2] d (C.7/C.8).
                "thesis_g_code_bin_at_1.1": code.g_code[k][contact_bin],
                "thesis_peaks_over_d": find_peaks(code.midpoints_over_d, code.g_code[k], count=5),
            }
            if second is None:
                member["rdf"]["split_second_peak_note"] = "g(r) does not reach the second peak"
            if rdf.num_origins[k] == 0:
                member["rdf"]["note"] = "no sphere of the region qualifies as an origin"
        median = nn.median_ratio[k]
        member["nearest_neighbours"] = {
            "median_over_contact": median,
            "median_unique_over_contact": nn.median_ratio_unique[k],
            "num_unique": nn.num_unique[k],
            "min_over_contact": np.nanmin(nn.ratio[k]),
            "max_over_contact": np.nanmax(nn.ratio[k]),
            "corrected_bulk_packing_fraction": corrected_packing_fraction(bulk_phi[k], median),
            "corrected_region_packing_fraction": corrected_packing_fraction(region_phi[k], median),
        }
        if not bulk_fits:
            member["nearest_neighbours"]["corrected_bulk_packing_fraction_note"] = member[
                "bulk_packing_fraction_note"
            ]
        if order is None:
            member["order"] = None
            member["order_note"] = failures["order"]
        else:
            member["order"] = {
                f"q{degree}_local_mean": order.local_mean[k, j]
                for j, degree in enumerate(order.degrees)
            }
            member["order"].update(
                {
                    f"Q{degree}_global": order.global_order[k, j]
                    for j, degree in enumerate(order.degrees)
                }
            )
            if not np.isfinite(order.local_mean[k]).all():
                member["order"]["note"] = "no sphere of the region has neighbours"
        member["segregation"] = {
            "species_diameters": seg.species_diameters,
            "counts": seg.counts[k],
            "mean_height_over_d": seg.mean_height[k] / d,
            "index": seg.index[k],
        }
        if not np.isfinite(seg.index[k]):
            member["segregation"]["index_note"] = (
                f"needs two sphere sizes; this packing has {len(seg.species_diameters)} species"
            )
        if options["spherical_growth"]:
            if growth is None:
                member["spherical_growth"] = None
                member["spherical_growth_note"] = failures["spherical_growth"]
            else:
                member["spherical_growth"] = {
                    "radii_over_d": growth.radii / d,
                    "packing_fraction": growth.packing_fraction[k],
                    "num_centres": growth.num_centres[k],
                    "mean": growth.mean[k],
                    "std": growth.std[k],
                }
                if not np.isfinite(growth.mean[k]):
                    member["spherical_growth"]["note"] = (
                        "no sample sphere of radius >= d fits inside the bed"
                    )
                elif not np.isfinite(growth.std[k]):
                    member["spherical_growth"]["std_note"] = (
                        "sample spheres fit inside the bed at one radius only"
                    )
        if options["voronoi"]:
            if cells is None:
                member["voronoi"] = None
                member["voronoi_note"] = failures["voronoi"]
            else:
                used = int(cells.selected[k].sum())
                member["voronoi"] = {
                    "mean_local_packing_fraction": cells.mean_local_packing_fraction[k],
                    "region_packing_fraction": cells.region_packing_fraction[k],
                    "mean_num_faces": cells.mean_num_faces[k],
                    "num_cells_used": used,
                    "num_cells_touching_top": int(cells.touches_top[k].sum()),
                    "volume_sum": np.nansum(cells.volume[k]),
                    "container_volume": cells.container_volume[k],
                }
                if used == 0:
                    member["voronoi"]["note"] = (
                        "every Voronoi cell of the region reaches the bed top (cells bounded "
                        "by the container, not by neighbours, are left out)"
                    )
        members.append(member)
    return members, tables


def _padded(rows: list, fill) -> np.ndarray:
    """Stack arrays whose last axis differs, padding it with ``fill``."""
    width = max(row.shape[-1] for row in rows)
    out = []
    for row in rows:
        pad = [(0, 0)] * (row.ndim - 1) + [(0, width - row.shape[-1])]
        out.append(np.pad(row.astype(np.float64), pad, constant_values=fill))
    return out


def _merge_tables(parts: list, num_members: int, packings, options: dict) -> dict:
    """One set of (B, ...) tables from the tables of each unit group ``(index, tables)``.

    The grids are in units of d, so the units' g(r), g_code and Voronoi grids coincide; the
    phi(z) grids share their bins and differ only in length (padded with 0 above a slab's bed,
    where there is no sphere, and NaN for a periodic box); the contact histograms are padded
    with zero counts.
    """
    tolerances = tuple(float(t) for t in np.atleast_1d(options["tolerances"]))
    longest = max(parts, key=lambda part: len(part[1]["profile_z_over_d"]))[1]
    merged = {
        "tolerances": tolerances,
        "rattlers_removed": bool(options["remove_rattlers"]),
        "active": packings.active,
        "profile_z_over_d": longest["profile_z_over_d"],
        "rdf_r_over_d": parts[0][1]["rdf_r_over_d"],
        "code_r_over_d": parts[0][1]["code_r_over_d"],
    }
    if "voronoi_phi_centres" in parts[0][1]:
        merged["voronoi_phi_centres"] = parts[0][1]["voronoi_phi_centres"]
    profile_fill = np.nan if packings.periodic[2] else 0.0
    fills = {
        "profile_phi": profile_fill,
        "coordination_raw": 0,
        "coordination_clean": 0,
        "coordination_fraction": 0.0,
    }
    for key in (
        "profile_phi",
        "rdf_g",
        "code_g",
        "code_mean_neighbours",
        "coordination_raw",
        "coordination_clean",
        "coordination_fraction",
        "nn_ratio",
        "nn_unique",
        "region_over_d",
        "voronoi_density",
    ):
        if key not in parts[0][1]:
            continue
        if parts[0][1][key] is None:
            merged[key] = None
            continue
        rows = [part[key] for _, part in parts]
        if key in fills:
            rows = _padded(rows, fills[key])
        shape = (num_members,) + rows[0].shape[1:]
        array = np.empty(shape, dtype=np.result_type(*rows))
        for (index, _), row in zip(parts, rows, strict=True):
            array[index] = row
        merged[key] = array
    # Nearest-neighbour CDFs on one grid over all members.
    ratio = merged["nn_ratio"]
    gaps = ratio[packings.active] - 1.0
    positive = gaps[gaps > 0]
    low = max(positive.min(), 1e-16) if len(positive) else 1e-12
    high = max(gaps.max(), low * 10)
    merged["nn_gap_grid"] = np.logspace(np.log10(low), np.log10(high), 200)
    merged["nn_cdf"] = np.array(
        [
            np.searchsorted(np.sort(row[np.isfinite(row)] - 1.0), merged["nn_gap_grid"], "right")
            / np.isfinite(row).sum()
            for row in ratio
        ]
    )
    return merged


def _analyse(packing: dict, options: dict):
    """Run every analysis on the batch; return (member dicts, tables, packings, units)."""
    packings = prepare_packings(
        packing["positions"],
        packing["diameters"],
        packing["box"],
        packing["periodic"],
        packing["active"],
        options["reference_diameter"],
        min_spheres=2,
    )
    units = _unit_groups(packings, options["reference_diameter"])
    members = [None] * packings.num_members
    parts = []
    for d, index in units:
        unit_members, tables = _analyse_unit(packings, index, d, options)
        for b, member in zip(index, unit_members, strict=True):
            members[b] = member
        parts.append((index, tables))
    tables = _merge_tables(parts, packings.num_members, packings, options)
    return members, tables, packings, units


def _member_tables(tables: dict, b: int) -> dict:
    """The CSV tables of member ``b`` (name -> columns)."""
    profile = tables["profile_phi"][b]
    kept = np.isfinite(profile)  # a periodic box's padding bins
    out = {
        "phi_profile": {"z_over_d": tables["profile_z_over_d"][kept], "phi": profile[kept]},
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


def _ensemble_tables(tables: dict, members=None) -> dict:
    """Mean and std over ``members`` (default all) on the common grids (name -> columns)."""
    members = slice(None) if members is None else members
    out = {}
    mean, std = _mean_std(tables["profile_phi"][members])
    out["phi_profile"] = {"z_over_d": tables["profile_z_over_d"], "phi_mean": mean, "phi_std": std}
    mean, std = _mean_std(tables["rdf_g"][members])
    out["g_r"] = {"r_over_d": tables["rdf_r_over_d"], "g_mean": mean, "g_std": std}
    mean, std = _mean_std(tables["code_g"][members])
    out["g_code"] = {"r_over_d": tables["code_r_over_d"], "g_code_mean": mean, "g_code_std": std}
    columns = {"contacts": np.arange(tables["coordination_fraction"].shape[-1])}
    for t, tol in enumerate(tables["tolerances"]):
        mean, std = _mean_std(tables["coordination_fraction"][members, t])
        columns[f"fraction_mean_{tol:g}"] = mean
        columns[f"fraction_std_{tol:g}"] = std
    out["coordination"] = columns
    mean, std = _mean_std(tables["nn_cdf"][members])
    out["nn_cdf"] = {
        "gap": tables["nn_gap_grid"],
        "ratio": 1.0 + tables["nn_gap_grid"],
        "probability_mean": mean,
        "probability_std": std,
    }
    if "voronoi_density" in tables:
        mean, std = _mean_std(tables["voronoi_density"][members])
        out["voronoi_local_phi"] = {
            "phi": tables["voronoi_phi_centres"],
            "density_mean": mean,
            "density_std": std,
        }
    return out


def _collect_notes(member_dicts: list):
    """Notes of undefined member values, gathered for the ensemble (same nesting).

    Every ``<key>_note`` (or ``note``) found in some members becomes one line naming them.
    """
    out = {}
    keys = dict.fromkeys(key for m in member_dicts if isinstance(m, dict) for key in m)
    for key in keys:
        values = [(b, m.get(key)) for b, m in enumerate(member_dicts) if isinstance(m, dict)]
        if key == "note" or key.endswith("_note"):
            texts = {}
            for b, text in values:
                if isinstance(text, str):
                    texts.setdefault(text, []).append(b)
            if len(texts) <= 2:
                out[key] = "; ".join(f"members {ids}: {text}" for text, ids in texts.items())
            else:  # say it once: the texts differ only in each member's numbers
                ids = sorted(b for group in texts.values() for b in group)
                first, where = next(iter(texts.items()))
                out[key] = (
                    f"members {ids}: e.g. member {where[0]}: {first} "
                    f"(each member's own under members[])"
                )
        elif any(isinstance(v, dict) for _, v in values):
            nested = _collect_notes([v if isinstance(v, dict) else {} for _, v in values])
            if nested:
                out[key] = nested
    return out


def _merge_notes(ensemble: dict, notes: dict) -> dict:
    """Put ``notes`` (as from :func:`_collect_notes`) into the ensemble dict, in place."""
    for key, value in notes.items():
        if isinstance(value, dict):
            if isinstance(ensemble.get(key), dict):
                _merge_notes(ensemble[key], value)
            else:
                ensemble[key + "_note" if key != "note" else key] = "; ".join(
                    f"{inner}: {text}" for inner, text in _flatten_notes(value)
                )
        else:
            ensemble[key] = value
    return ensemble


def _flatten_notes(notes: dict, prefix: str = ""):
    for key, value in notes.items():
        if isinstance(value, dict):
            yield from _flatten_notes(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


def _summarise(member_dicts: list) -> dict:
    """Ensemble mean / std / sem / n of the members' numbers, with the notes of undefined ones."""
    stripped = [
        {k: v for k, v in m.items() if k not in ("member", "group", "label")} for m in member_dicts
    ]
    ensemble = _ensemble(stripped) or {}
    return _merge_notes(ensemble, _collect_notes(stripped))


def _group_rows(member_dicts: list, packing: dict) -> list:
    """One row per system or schedule: its members, N, d and the ensemble over them."""
    groups, labels = packing["groups"], packing["labels"]
    rows = []
    for group in dict.fromkeys(int(g) for g in groups):
        index = np.flatnonzero(groups == group)
        chosen = [member_dicts[b] for b in index]
        sizes = sorted({m["num_spheres"] for m in chosen})
        units = sorted({m["reference_diameter"] for m in chosen})
        rows.append(
            {
                "group": group,
                "label": labels[index[0]],
                "members": index,
                "num_members": len(index),
                "num_spheres": sizes[0] if len(sizes) == 1 else sizes,
                "diameter": units[0] if len(units) == 1 else units,
                "ensemble": _summarise(chosen),
            }
        )
    return rows


def _stat(row: dict, *keys):
    entry = row["ensemble"]
    for key in keys:
        entry = entry.get(key) if isinstance(entry, dict) else None
    if not isinstance(entry, dict):
        return None, None
    return entry.get("mean"), entry.get("std")


_GROUP_QUANTITIES = {
    "bulk_packing_fraction": ("bulk_packing_fraction",),
    "region_packing_fraction": ("region_packing_fraction",),
    "bed_packing_fraction": ("bed_packing_fraction",),
    "q6_local_mean": ("order", "q6_local_mean"),
    "voronoi_mean_local_packing_fraction": ("voronoi", "mean_local_packing_fraction"),
}


def _write_group_csv(path: Path, rows: list, tolerances):
    """``groups.csv``: one line per system / schedule, mean and std over its members."""
    quantities = dict(_GROUP_QUANTITIES)
    for tol in tolerances:
        quantities[f"coordination_{tol:g}"] = ("coordination", f"{tol:g}", "mean")
    header = ["group", "label", "num_members", "num_spheres", "diameter"]
    for name in quantities:
        header += [f"{name}_mean", f"{name}_std"]
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        for row in rows:
            line = [row["group"], row["label"], row["num_members"]]
            for value in (row["num_spheres"], row["diameter"]):
                line.append(" ".join(f"{v:g}" for v in np.atleast_1d(value)))
            for keys in quantities.values():
                line += ["" if v is None else f"{v:.10g}" for v in _stat(row, *keys)]
            writer.writerow(line)


def _plot_groups(axis, rows: list, kind: str):
    """Packing fractions per system / schedule: mean +- std over its members."""
    x = np.arange(len(rows))
    styles = (
        ("bulk_packing_fraction", "bulk region", "o"),
        ("region_packing_fraction", "analysis region", "s"),
        ("bed_packing_fraction", "whole bed", "^"),
    )
    for offset, (key, label, marker) in zip((-0.15, 0.0, 0.15), styles, strict=True):
        stats = [_stat(row, key) for row in rows]
        mean = np.array([np.nan if m is None else m for m, _ in stats], dtype=float)
        std = np.array([0.0 if s is None else s for _, s in stats], dtype=float)
        if np.isfinite(mean).any():
            axis.errorbar(x + offset, mean, yerr=std, fmt=marker, capsize=3, label=label)
    names = [row["label"] if len(row["label"]) <= 28 else row["label"][:26] + ".." for row in rows]
    axis.set_xticks(x, names, rotation=20, ha="right", fontsize=7)
    axis.set_xlim(-0.6, len(rows) - 0.4)
    axis.set_ylabel("packing fraction (mean +- std)")
    axis.set_title(f"packing fraction per {kind}")
    axis.legend(fontsize=7)


_ANALYSIS_NAMES = ("analysis.json", "groups.csv", "phi_by_group.png") + tuple(
    f"{name}.png" for name in _PLOTS
)


def _check_out_dir(out_dir: Path, name: str) -> None:
    """Raise ValueError naming ``name`` unless ``out_dir`` is a folder or does not exist."""
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(
            f"{name}: {str(out_dir)!r} exists and is not a folder; it must be a folder (the "
            "analysis writes analysis.json, CSV tables and PNG plots into it)"
        )


def _prepare_out_dir(out_dir: Path, name: str) -> None:
    """Create ``out_dir``, or clear a previous analysis there (only the files it wrote).

    A previous analysis is known by its ``analysis.json``'s file list; member folders
    ``members/member_*`` and ``ensemble/`` CSVs of an analysis whose list is lost are removed too,
    so that re-running over fewer members leaves no stale member. Nothing else is touched.
    """
    _check_out_dir(out_dir, name)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise ValueError(f"{name}: cannot create the folder {str(out_dir)!r} ({error})") from None
    previous = []
    try:
        previous = json.loads((out_dir / "analysis.json").read_text()).get("files") or []
    except (OSError, ValueError, AttributeError):
        previous = []
    root = out_dir.resolve()
    candidates = [out_dir / str(p) for p in previous if isinstance(p, str)]
    candidates += [out_dir / n for n in _ANALYSIS_NAMES]
    candidates += list((out_dir / "ensemble").glob("*.csv"))
    candidates += [
        p for p in (out_dir / "members").glob("member_*/*") if p.suffix in (".csv", ".png")
    ]
    for path in candidates:
        try:
            inside = path.resolve().is_relative_to(root)
        except OSError:
            continue
        if inside and path.is_file():
            path.unlink()
    for folder in sorted((out_dir / "members").glob("member_*")) + [
        out_dir / "members",
        out_dir / "ensemble",
    ]:
        try:
            folder.rmdir()  # only when empty: a user's own files stay
        except OSError:
            pass


def analyze_run(run_dir, out_dir=None, **options) -> dict:
    """Analyse every member of a run and write ``analysis.json``, CSVs and PNGs.

    Args:
        run_dir: run folder containing ``final.npz`` (either layout, see :func:`load_run`).
        out_dir: output folder (default ``<run_dir>/analysis``); created if needed. A previous
            analysis there is replaced (its files removed first).
        **options: see :data:`DEFAULT_OPTIONS` (lengths in units of d).

    Returns:
        The dict written to ``analysis.json`` (NaN as None, each with a ``*_note`` saying
        why): ``members`` (one dict per member), ``ensemble`` (mean / std / sem / n of every
        numeric member entry), ``groups`` (per system or schedule, or None), ``files``.

    Raises:
        ValueError: naming the parameter, for a missing run folder or file, bad arrays,
            unknown options, or an ``out_dir`` that is not a folder.

    Example:
        >>> result = analyze_run("runs/pour", voronoi=False)  # doctest: +SKIP
        >>> result["ensemble"]["bulk_packing_fraction"]["mean"]  # doctest: +SKIP
    """
    options = _check_options(options)
    out_dir = Path(run_dir) / "analysis" if out_dir is None else Path(out_dir)
    _check_out_dir(out_dir, "out_dir")  # before the work, which a bad folder would waste
    packing = load_run(run_dir)
    members, tables, packings, units = _analyse(packing, options)
    _prepare_out_dir(out_dir, "out_dir")
    num_members = packings.num_members
    grouped = packing["groups"] is not None
    if grouped:
        for b, member in enumerate(members):
            member["group"] = int(packing["groups"][b])
            member["label"] = packing["labels"][b]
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

    region = tuple(_mean_std(tables["region_over_d"])[0])
    all_members = np.arange(num_members)
    for name, plot in _PLOTS.items():
        figure, axes = _figure()
        plot(axes[0, 0], tables, all_members, region)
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
                _PLOTS[name](axis, tables, np.array([b]), tuple(tables["region_over_d"][b]))
            axes.ravel()[-1].set_axis_off()
            figure.suptitle(_member_title(members[b]))
            path = out_dir / "members" / f"member_{b:03d}" / "report.png"
            figure.savefig(path, dpi=90)
            files.append(str(path.relative_to(out_dir)))

    member_dicts = json_ready(members)
    groups = None
    if grouped:
        rows = json_ready(_group_rows(member_dicts, packing))
        groups = {"kind": packing["group_kind"], "rows": rows}
        _write_group_csv(out_dir / "groups.csv", rows, tables["tolerances"])
        files.append("groups.csv")
        figure, axes = _figure(size=(max(5.0, 0.9 * len(rows) + 2.0), 4.2))
        _plot_groups(axes[0, 0], rows, packing["group_kind"])
        figure.savefig(out_dir / "phi_by_group.png", dpi=110)
        files.append("phi_by_group.png")
    single_unit = len(units) == 1
    result = {
        "run_dir": str(Path(run_dir)),
        "format_version": packing["format_version"],
        "num_members": num_members,
        "reference_diameter": units[0][0] if single_unit else None,
        "box": packings.box,
        "periodic": list(packings.periodic),
        "options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in options.items()},
        "region_rule": _REGION_RULE,
        "members": member_dicts,
        "ensemble": _summarise(member_dicts),
        "groups": groups,
        "run_summary": packing["summary"],
        "files": files + ["analysis.json"],
    }
    if not single_unit:
        result["reference_diameter_note"] = (
            "the members differ in diameter: each member's unit d is its own mean diameter "
            "(members[].reference_diameter)"
        )
    if not grouped:
        result["groups_note"] = (
            "no groups: final.npz has no groups or labels, and summary.json names no size-scan "
            "systems or anneal schedules"
        )
    result = json_ready(result)
    text = json.dumps(result, indent=1, allow_nan=False)
    temporary = out_dir / ".analysis.json.tmp"
    temporary.write_text(text)
    os.replace(temporary, out_dir / "analysis.json")
    return result


_REGION_RULE = (
    "Structure (coordination, g(r), q4/q6, Voronoi) is measured over each member's region. "
    "z periodic: the whole box. Otherwise the bulk region [floor_margin d, top - top_margin d] "
    "when it leaves at least w = min(min_region_thickness d, top) of the bed; else both margins "
    "are scaled down by one factor so that exactly w remains (kind 'fitted'); a region with "
    "fewer than 2 sphere centres becomes the whole bed [0, top]. Bulk quantities are null "
    "(with a note) where the bulk region does not fit; region_packing_fraction (the region "
    "used) and bed_packing_fraction ([0, top]) are always given."
)


def _member_title(member: dict) -> str:
    phi = member["bulk_packing_fraction"]
    label = f" ({member['label']})" if "label" in member else ""
    if phi is not None and np.isfinite(phi):
        value = f"bulk phi = {phi:.4f}"
    else:
        value = (
            f"bulk phi undefined; {member['region']['kind']} region phi = "
            f"{member['region_packing_fraction']:.4f}"
        )
    return f"member {member['member']}{label}: N = {member['num_spheres']}, {value}"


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
        "--min-region-thickness",
        type=float,
        default=DEFAULT_OPTIONS["min_region_thickness"],
        help="least bulk region [d] a bed must leave; a thinner bed gets a region of this "
        "thickness fitted to its middle (default 1)",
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
    """Handler of ``hsjax analyze``: run :func:`analyze_run` and print a short summary.

    Raises:
        ValueError: with a one-line message (the CLI prints it), e.g. for an ``--out`` that
            exists and is not a folder.
    """
    out_dir = Path(args.out) if args.out is not None else Path(args.run_dir) / "analysis"
    _check_out_dir(out_dir, "--out")
    try:
        result = analyze_run(
            args.run_dir,
            args.out,
            voronoi=not args.no_voronoi,
            spherical_growth=not args.no_spherical_growth,
            remove_rattlers=not args.no_rattler_removal,
            tolerances=args.tolerances,
            floor_margin=args.floor_margin,
            top_margin=args.top_margin,
            min_region_thickness=args.min_region_thickness,
            rdf_r_max=args.rdf_r_max,
            rdf_bin_width=args.rdf_bin_width,
            profile_bin_width=args.profile_bin_width,
            member_plots=args.member_plots,
        )
    except OSError as error:  # writing the outputs (a full disk, a read-only folder)
        raise ValueError(
            f"--out: cannot write the analysis to {str(out_dir)!r} ({error})"
        ) from None
    ensemble = result["ensemble"]

    def line(label, entry, digits=4, note=None):
        if entry is None or entry.get("mean") is None:
            return f"  {label}: n/a" + (f" ({note})" if note else "")
        std = entry.get("std")
        spread = f" +- {std:.{digits}f}" if std is not None else ""
        return f"  {label}: {entry['mean']:.{digits}f}{spread}"

    print(f"analysed {result['num_members']} packing(s) from {result['run_dir']}")
    print(
        line(
            "bulk packing fraction",
            ensemble.get("bulk_packing_fraction"),
            note=ensemble.get("bulk_packing_fraction_note"),
        )
    )
    kinds = sorted({m["region"]["kind"] for m in result["members"]})
    if not set(kinds) <= {"bulk", "whole_box"}:
        print(
            line(
                f"packing fraction, {'/'.join(kinds)} region",
                ensemble.get("region_packing_fraction"),
            )
        )
    print(line("whole-bed packing fraction", ensemble.get("bed_packing_fraction")))
    for tol in result["options"]["tolerances"]:
        key = f"{float(tol):g}"
        entry = ensemble.get("coordination", {}).get(key, {}).get("mean")
        print(line(f"coordination (r <= {key} d)", entry, 3))
    print(line("q6 local mean", (ensemble.get("order") or {}).get("q6_local_mean")))
    if "voronoi" in ensemble:
        print(
            line(
                "Voronoi local packing fraction",
                ensemble["voronoi"].get("mean_local_packing_fraction"),
            )
        )
    if result["groups"] is not None:
        kind = result["groups"]["kind"]
        print(f"  per {kind} (bulk / region / whole-bed packing fraction, mean over members):")
        for row in result["groups"]["rows"]:
            values = [_stat(row, key)[0] for key in _GROUP_QUANTITIES][:3]
            text = " / ".join("n/a" if v is None else f"{v:.4f}" for v in values)
            label = row["label"] if len(row["label"]) <= 60 else row["label"][:58] + ".."
            print(f"    {label} ({row['num_members']} members): {text}")
    print(f"wrote {len(result['files'])} files to {out_dir}")
    return 0
