"""The Baranau-Tallarek jammed packing (N = 10000, periodic cube) against freud / pyvoro / scipy.

Data: ../shared/data/baranau-packing relative to the repository root (not copied into the
repository). Its stored diameter is not the contact diameter (the generator does not rescale
it, see the data README), so the diameter used is the smallest centre distance, measured here
with scipy's own periodic k-d tree.
"""

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from hsjax.analysis import (
    bulk_packing_fraction,
    coordination_numbers,
    find_peaks,
    packing_fraction_profile,
    radial_distribution,
    sphere_volume,
    spherical_growth_packing_fraction,
    split_second_peak,
    steinhardt_order,
    thesis_radial_distribution,
    voronoi_cells,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "baranau-packing"
BOX_SIDE = 20.0823593086113
NFO_PACKING_FRACTION = 1 - 0.353520964812133  # packing.nfo "Final Porosity"
PERIODIC = (True, True, True)
SLAB = (True, True, False)

freud = pytest.importorskip("freud")


@pytest.fixture(scope="module")
def cube():
    path = DATA / "packing.xyzd"
    if not path.is_file():
        pytest.fail(f"Baranau packing not found at {path} (shared/ must sit beside the repository)")
    records = np.fromfile(path, dtype="<f8").reshape(-1, 4)
    positions = np.mod(records[:, :3], BOX_SIDE)
    tree = cKDTree(positions, boxsize=BOX_SIDE)
    distance, _ = tree.query(positions, k=2)
    contact = distance[:, 1].min()
    assert abs(contact - 1.0) < 1e-9 and records[0, 3] < 0.9995  # stored d is not the contact d
    return positions, np.full(len(positions), contact), np.full(3, BOX_SIDE)


@pytest.fixture(scope="module")
def slab(cube):
    """A slab cut from the cube: keep 0 < z < 12, shift up by r so spheres sit above z = 0."""
    positions, diameters, _ = cube
    keep = positions[:, 2] < 12.0
    cut = positions[keep] + [0.0, 0.0, 0.5]
    return cut, diameters[keep], np.array([BOX_SIDE, BOX_SIDE, 30.0])


def freud_system(positions):
    return freud.box.Box.cube(BOX_SIDE), (positions - BOX_SIDE / 2).astype(np.float32)


def test_packing_fraction_of_cube(cube):
    result = bulk_packing_fraction(*cube, PERIODIC)
    # The .nfo value comes from the generator's final diameter; the measured contact diameter
    # differs from it by ~1e-8 relative.
    assert result.packing_fraction == pytest.approx(NFO_PACKING_FRACTION, abs=1e-6)


def test_bulk_fraction_of_slab_matches_cube(slab):
    result = bulk_packing_fraction(*slab, SLAB)
    assert result.z_lo == pytest.approx(3.0)
    assert 12.0 < result.bed_top <= 13.0
    # The region holds ~3900 spheres; local density fluctuations of a jammed packing over
    # such a volume are ~1e-3, so 0.005 is a safe bound for "the same bulk".
    assert result.packing_fraction == pytest.approx(NFO_PACKING_FRACTION, abs=0.005)


def test_slab_profile_integrates_to_total_sphere_volume(slab):
    positions, diameters, box = slab
    profile = packing_fraction_profile(positions, diameters, box, bin_width=0.05)
    total = np.sum(profile.packing_fraction * np.diff(profile.edges)) * box[0] * box[1]
    assert total == pytest.approx(sphere_volume(diameters).sum(), rel=1e-12)
    inside = (profile.centres > 3) & (profile.centres < 10)
    assert np.mean(profile.packing_fraction[inside]) == pytest.approx(
        NFO_PACKING_FRACTION, abs=0.005
    )


@pytest.mark.parametrize("tolerance", [1.01, 1.05, 1.10])
def test_coordination_counts_match_freud(cube, tolerance):
    positions, diameters, box = cube
    result = coordination_numbers(positions, diameters, box, PERIODIC, tolerances=(tolerance,))
    query = freud.locality.AABBQuery(*freud_system(positions))
    nlist = query.query(
        freud_system(positions)[1], {"r_max": tolerance * diameters[0], "exclude_ii": True}
    ).toNeighborList()
    expected = np.bincount(nlist.query_point_indices, minlength=len(positions))
    # freud works in float32 (~2e-6 on distances ~20); no pair lies that close to these
    # tolerances in this packing, so the counts must agree exactly.
    np.testing.assert_array_equal(result.counts[0], expected)


def reference_rattlers(positions, tolerance, min_contacts=4):
    """Independent k-core rattler removal with scipy's periodic tree and Python sets."""
    tree = cKDTree(positions, boxsize=BOX_SIDE)
    neighbours = [set() for _ in range(len(positions))]
    for i, j in tree.query_pairs(tolerance, output_type="ndarray"):
        neighbours[i].add(j)
        neighbours[j].add(i)
    alive = set(range(len(positions)))
    while True:
        drop = {i for i in alive if len(neighbours[i] & alive) < min_contacts}
        if not drop:
            return np.array(sorted(set(range(len(positions))) - alive), dtype=int)
        alive -= drop


def test_rattler_removal_at_several_tolerances(cube):
    positions, diameters, box = cube
    tolerances = (1.000001, 1.0001, 1.01, 1.05)
    result = coordination_numbers(
        positions, diameters, box, PERIODIC, tolerances=tolerances, remove_rattlers=True
    )
    for t, tolerance in enumerate(tolerances):
        np.testing.assert_array_equal(
            np.flatnonzero(result.rattler[t]),
            reference_rattlers(positions, tolerance * diameters[0]),
        )
        kept = ~result.rattler[t]
        assert np.all(result.counts[t][kept] >= 4)
    # Jammed frictionless packing: non-rattlers are isostatic, Z = 2 D = 6, with ~2-3 %
    # rattlers (Donev, Torquato & Stillinger 2005). The generator stops at a finite pressure,
    # so allow 0.02 in Z and 1-4 % rattlers at the tightest tolerance.
    assert result.mean[0] == pytest.approx(6.0, abs=0.02)
    assert 0.01 < result.rattler_fraction[0] < 0.04
    assert np.all(np.diff(result.mean) > 0)  # looser shells hold more neighbours


def test_rdf_matches_freud_and_has_split_second_peak(cube):
    positions, diameters, box = cube
    # Bin edges 0.91 + 0.02 k keep the contact distance 1.0 away from an edge, where freud's
    # float32 distances could fall on the other side.
    result = radial_distribution(
        positions, diameters, box, PERIODIC, bin_width=0.02, r_min=0.91, r_max=3.01
    )
    reference = freud.density.RDF(
        bins=105, r_max=3.01, r_min=0.91, normalization_mode="finite_size"
    )
    reference.compute(freud_system(positions))
    np.testing.assert_allclose(result.centres, reference.bin_centers, atol=1e-6)
    # One pair moved between bins by float32 changes g by ~6e-4 at r ~ 1; 3e-3 allows a few.
    np.testing.assert_allclose(result.g, reference.rdf, atol=3e-3)
    second = split_second_peak(result.centres / diameters[0], result.g)
    assert second.is_split
    # Bins of 0.02 d resolve the sub-peaks to about one bin.
    assert second.sqrt3_position == pytest.approx(np.sqrt(3), abs=0.03)
    assert second.two_position == pytest.approx(2.0, abs=0.03)


def test_slab_rdf_matches_bulk_and_tends_to_one(cube, slab):
    positions, diameters, box = cube
    bulk = radial_distribution(
        positions, diameters, box, PERIODIC, bin_width=0.1, r_min=0.95, r_max=5.05
    )
    cut = radial_distribution(*slab, SLAB, bin_width=0.1, r_min=0.95, r_max=5.05)
    # The slab's origins (~3900 in the bulk region) are a subset of the cube's; with the exact
    # shell-in-region volumes its g must follow the cube's. Without the edge correction it
    # would fall ~30 % short at r = 5 d (shells leaving the region).
    np.testing.assert_allclose(cut.g, bulk.g, atol=0.04)
    far = (cut.centres > 3.0) & (cut.centres < 5.0)
    assert np.mean(cut.g[far]) == pytest.approx(1.0, abs=0.02)
    # The remaining oscillations of the structure decay: ~0.17 at 3-4 d, ~0.07 at 4-5 d.
    third = np.abs(cut.g[(cut.centres > 3.0) & (cut.centres < 4.0)] - 1).max()
    fourth = np.abs(cut.g[(cut.centres > 4.0) & (cut.centres < 5.0)] - 1).max()
    assert fourth < 0.1 and third < 0.25 and fourth < third
    # Origin restriction instead of the edge correction: origins >= 3 d from the region
    # faces (~1000 of them), full shells; the same g within the larger noise.
    restricted = radial_distribution(
        *slab, SLAB, bin_width=0.1, r_min=0.95, r_max=3.05, edge_correction=False
    )
    assert 0 < restricted.num_origins < cut.num_origins / 2
    np.testing.assert_allclose(restricted.g, bulk.g[: len(restricted.g)], atol=0.06)
    with pytest.raises(ValueError, match="r_max"):
        radial_distribution(*slab, SLAB, r_max=5.0, edge_correction=False)


def test_rdf_of_periodic_sub_slab_matches_whole_box(cube):
    # A region 5 < z < 15 of the periodic cube, with the exact shell-in-region volumes, must
    # reproduce the whole box's g (same structure, ~5000 origins; statistical 0.04).
    positions, diameters, box = cube
    whole = radial_distribution(
        positions, diameters, box, PERIODIC, bin_width=0.1, r_min=0.95, r_max=4.05
    )
    part = radial_distribution(
        positions,
        diameters,
        box,
        PERIODIC,
        bin_width=0.1,
        r_min=0.95,
        r_max=4.05,
        z_range=(5.0, 15.0),
    )
    np.testing.assert_allclose(part.g, whole.g, atol=0.04)


def test_thesis_g_code_peaks_of_slab_follow_the_literature(slab):
    # Table 4.2 style: with 0.2 d bins the local maxima of g_code fall in the bins holding the
    # random-packing peaks (Finney 1970: 1.00, 1.73 / 2.0, 2.65, 3.50, 4.35), i.e. within one
    # bin (0.2 d) of them; the first bin is (1.0, 1.2].
    positions, diameters, box = slab
    code = thesis_radial_distribution(positions, diameters, box, SLAB, r_max=6.0)
    peaks = find_peaks(code.midpoints_over_d, code.g_code, count=5)
    assert peaks[0] == pytest.approx(1.1)
    np.testing.assert_allclose(peaks[1:], [2.0, 2.65, 3.50, 4.35], atol=0.2 + 1e-9)
    # Without the bin width and density, g_code of an unbounded packing tends to
    # n d^3 * 0.2 = 0.247 (the thesis's g_code, App. B.5); in a slab of finite depth shells leave the bed, so
    # at 4-6 d it stays below that, as in the thesis's C.7 / C.8 (~0.17 for a 9 d bed).
    tail = np.mean(code.g_code[code.midpoints_over_d > 4])
    assert 0.15 < tail < 6 * NFO_PACKING_FRACTION / np.pi * 0.2


def test_steinhardt_matches_freud(cube):
    positions, diameters, box = cube
    result = steinhardt_order(positions, diameters, box, PERIODIC, degrees=(4, 6))
    for k, degree in enumerate((4, 6)):
        reference = freud.order.Steinhardt(degree)
        reference.compute(freud_system(positions), neighbors={"num_neighbors": 12})
        # freud's float32 bond vectors: ~1e-5 on q.
        np.testing.assert_allclose(result.per_sphere[k], reference.particle_order, atol=1e-4)
        averaged = freud.order.Steinhardt(degree, average=True)
        averaged.compute(freud_system(positions), neighbors={"num_neighbors": 12})
        np.testing.assert_allclose(result.averaged[k], averaged.particle_order, atol=1e-4)
        # With 12 neighbours everywhere, bond and particle averages of q_lm coincide.
        assert result.global_order[k] == pytest.approx(reference.order, abs=1e-4)
    # Random packing: global Q6 small, mean local q6 0.4-0.5 (about 0.44 within 1.2 d).
    assert result.global_order[1] < 0.05
    assert 0.40 < result.local_mean[1] < 0.50
    within = steinhardt_order(positions, diameters, box, PERIODIC, degrees=(6,), cutoff=1.2)
    assert 0.40 < within.local_mean[0] < 0.50 and within.global_order[0] < 0.05


def test_voronoi_volumes_match_freud_and_fill_the_box(cube):
    positions, diameters, box = cube
    cells = voronoi_cells(positions, diameters, box, PERIODIC)
    reference = freud.locality.Voronoi()
    reference.compute(freud_system(positions))
    assert np.sum(cells.volume) == pytest.approx(BOX_SIDE**3, rel=1e-10)
    # freud's float32 input moves the points by ~1e-6: volumes agree to ~1e-6 relative.
    np.testing.assert_allclose(cells.volume, reference.volumes, rtol=1e-4)
    freud_cells = voronoi_cells(positions, diameters, box, PERIODIC, backend="freud")
    np.testing.assert_allclose(freud_cells.volume, reference.volumes, rtol=1e-12)
    # Face counts may differ by tiny faces that float32 creates or removes.
    assert cells.mean_num_faces == pytest.approx(freud_cells.mean_num_faces, abs=0.05)
    assert 13.5 < cells.mean_num_faces < 15.0  # random packings: ~14.2-14.3 faces
    assert cells.region_packing_fraction == pytest.approx(NFO_PACKING_FRACTION, abs=1e-6)


def test_voronoi_of_slab_fills_container_and_excludes_top(slab):
    positions, diameters, box = slab
    cells = voronoi_cells(positions, diameters, box, SLAB)
    top = np.max(positions[:, 2] + 0.5 * diameters)
    assert cells.container_volume == pytest.approx(box[0] * box[1] * top, rel=1e-12)
    assert np.sum(cells.volume) == pytest.approx(cells.container_volume, rel=1e-10)
    assert cells.touches_top.any() and not np.any(cells.selected & cells.touches_top)
    assert np.all(positions[cells.touches_top, 2] > 10.0)  # only the top layer touches it
    # Bulk cells of the slab are the cube's own cells away from the cut faces.
    assert cells.region_packing_fraction == pytest.approx(NFO_PACKING_FRACTION, abs=0.005)


def test_spherical_growth_on_slab_corrected_and_thesis_mode(slab):
    positions, diameters, box = slab
    corrected = spherical_growth_packing_fraction(positions, diameters, box, SLAB)
    # Sample spheres of radius 4 d (~330 spheres) over ~2400 overlapping centres; the shell
    # structure still modulates the value by ~2e-3 at that radius.
    assert corrected.packing_fraction[-1] == pytest.approx(NFO_PACKING_FRACTION, abs=0.005)
    # Thesis mode: sample cube of half-side 2 d centred 3 d above the floor, spheres not
    # clipped. Beyond the first shells (a >= 2.5 d) the solid inside a sample sphere is the
    # integral of the layer profile phi(z) over the sphere's cross-sections, so the thesis
    # value must follow that estimate and fall with radius as the spheres leave the bed.
    # 0.01 covers the residual shell structure (~5e-3 at these radii, see the corrected mode).
    thesis = spherical_growth_packing_fraction(
        positions,
        diameters,
        box,
        SLAB,
        mode="thesis",
        sample_centre=(box[0] / 2, box[1] / 2, 3.0),
        centre_half_width=2.0,
    )
    profile = packing_fraction_profile(positions, diameters, box, bin_width=0.01)
    offset = positions - [box[0] / 2, box[1] / 2, 3.0]
    centre_z = positions[np.all(np.abs(offset) < 2.0, axis=1), 2]
    assert np.all(thesis.num_centres == len(centre_z)) and len(centre_z) > 50
    for a, value in zip(thesis.radii, thesis.packing_fraction, strict=True):
        if a < 2.5:
            continue
        area = np.pi * np.clip(a**2 - (profile.centres[None] - centre_z[:, None]) ** 2, 0, None)
        estimate = np.mean(area @ profile.packing_fraction * 0.01) / (4 / 3 * np.pi * a**3)
        assert value == pytest.approx(estimate, abs=0.01)
    assert thesis.packing_fraction[-1] < corrected.packing_fraction[-1] - 0.05
