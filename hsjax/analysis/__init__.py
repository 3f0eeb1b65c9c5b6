"""Analysis of hard-sphere packings: one packing ``(N, 3)`` or a batch ``(B, N, 3)``.

Conventions: z is vertical; a slab (``periodic = (True, True, False)``) has a hard floor at
z = 0 and a free top measured from the positions; ``periodic = (True, True, True)`` is a bulk
box. Lengths are in the unit of the diameters; options such as margins, bin widths and cutoffs
are in units of the reference diameter d (default the mean active diameter). An optional
``active`` mask removes padding slots from every analysis.

Modules: :mod:`~hsjax.analysis.geometry` (cap, slab and lens volumes),
:mod:`~hsjax.analysis.packing` (bulk, plane-growth, profile and spherical-growth packing
fractions; the bulk region, or one fitted to a thin bed), :mod:`~hsjax.analysis.coordination`,
:mod:`~hsjax.analysis.rdf`, :mod:`~hsjax.analysis.neighbours`, :mod:`~hsjax.analysis.voronoi`,
:mod:`~hsjax.analysis.order`, :mod:`~hsjax.analysis.segregation`, and
:mod:`~hsjax.analysis.report` (``analyze_run`` and the ``analyze`` command).

Batches are analysed member by member on a few threads (``HSJAX_ANALYSIS_THREADS``,
default the CPU count; :func:`set_analysis_threads`).
"""

from ._parallel import analysis_threads, set_analysis_threads
from .coordination import THESIS_TOLERANCES, Coordination, coordination_numbers, find_rattlers
from .geometry import (
    lens_volume,
    sphere_intersection_volume,
    sphere_slab_volume,
    sphere_volume,
    sphere_volume_below,
    spherical_cap_volume,
)
from .neighbours import (
    NearestNeighbours,
    NeighbourPairs,
    corrected_packing_fraction,
    k_nearest_neighbours,
    nearest_neighbour_cdf,
    nearest_neighbours,
    neighbour_pairs,
    unique_nearest_neighbour_mask,
)
from .order import Steinhardt, spherical_harmonics, steinhardt_order
from .packing import (
    THESIS_SAMPLE_CENTRE_HEIGHT,
    AnalysisRegions,
    BulkPackingFraction,
    PackingProfile,
    SphericalGrowth,
    analysis_regions,
    bed_top_height,
    bulk_packing_fraction,
    bulk_region,
    cumulative_packing_fraction,
    packing_fraction_profile,
    spherical_growth_packing_fraction,
)
from .rdf import (
    RadialDistribution,
    SecondPeak,
    ThesisRadialDistribution,
    find_peaks,
    radial_distribution,
    split_second_peak,
    thesis_radial_distribution,
)
from .report import DEFAULT_OPTIONS, add_analyze_command, analyze_command, analyze_run, load_run
from .segregation import Segregation, segregation, species_of
from .voronoi import VoronoiCells, voronoi_cells

__all__ = [
    # geometry
    "sphere_volume",
    "spherical_cap_volume",
    "sphere_volume_below",
    "sphere_slab_volume",
    "sphere_intersection_volume",
    "lens_volume",
    # packing fractions
    "THESIS_SAMPLE_CENTRE_HEIGHT",
    "AnalysisRegions",
    "BulkPackingFraction",
    "PackingProfile",
    "SphericalGrowth",
    "analysis_regions",
    "bed_top_height",
    "bulk_region",
    "bulk_packing_fraction",
    "cumulative_packing_fraction",
    "packing_fraction_profile",
    "spherical_growth_packing_fraction",
    # coordination
    "THESIS_TOLERANCES",
    "Coordination",
    "coordination_numbers",
    "find_rattlers",
    # radial distribution
    "RadialDistribution",
    "ThesisRadialDistribution",
    "SecondPeak",
    "radial_distribution",
    "thesis_radial_distribution",
    "find_peaks",
    "split_second_peak",
    # neighbours
    "NeighbourPairs",
    "NearestNeighbours",
    "neighbour_pairs",
    "k_nearest_neighbours",
    "nearest_neighbours",
    "unique_nearest_neighbour_mask",
    "nearest_neighbour_cdf",
    "corrected_packing_fraction",
    # Voronoi
    "VoronoiCells",
    "voronoi_cells",
    # order
    "Steinhardt",
    "steinhardt_order",
    "spherical_harmonics",
    # segregation
    "Segregation",
    "segregation",
    "species_of",
    # threads for batches
    "set_analysis_threads",
    "analysis_threads",
    # report and command
    "DEFAULT_OPTIONS",
    "load_run",
    "analyze_run",
    "add_analyze_command",
    "analyze_command",
]
