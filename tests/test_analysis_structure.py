"""Coordination, g(r), nearest neighbours, order, Voronoi and segregation on exact cases.

Reference values: closed forms for lattices (simple cubic q4 = sqrt(7/12), q6 = sqrt(1/8);
fcc / hcp q values with 12 neighbours as freud computes them), exact radical-plane
positions, and hand-counted synthetic configurations.
"""

import numpy as np
import pytest
from scipy import special

from hsjax.analysis import (
    bulk_packing_fraction,
    coordination_numbers,
    corrected_packing_fraction,
    find_peaks,
    find_rattlers,
    nearest_neighbour_cdf,
    nearest_neighbours,
    radial_distribution,
    segregation,
    species_of,
    spherical_harmonics,
    split_second_peak,
    steinhardt_order,
    thesis_radial_distribution,
    voronoi_cells,
)

PERIODIC = (True, True, True)
Q_TOL = 1e-5  # perfect lattices: q to 1e-5


def simple_cubic(cells=5, spacing=1.0):
    grid = np.stack(np.meshgrid(*[np.arange(cells)] * 3, indexing="ij"), -1).reshape(-1, 3)
    return (grid + 0.5) * spacing, np.full(3, cells * spacing)


def fcc(cells=4):
    """fcc with nearest-neighbour distance 1 (cubic cell a = sqrt 2)."""
    a = np.sqrt(2.0)
    basis = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]])
    grid = np.stack(np.meshgrid(*[np.arange(cells)] * 3, indexing="ij"), -1).reshape(-1, 1, 3)
    return ((grid + basis).reshape(-1, 3) + 0.25) * a, np.full(3, cells * a)


def hcp(nx=4, ny=3, nz=3):
    """Ideal hcp (c/a = sqrt(8/3)), nearest-neighbour distance 1, orthorhombic cell."""
    cell = np.array([1.0, np.sqrt(3.0), np.sqrt(8.0 / 3.0)])
    basis = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 1 / 6, 0.5], [0, 2 / 3, 0.5]])
    grid = np.stack(
        np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1
    ).reshape(-1, 1, 3)
    positions = ((grid + basis).reshape(-1, 3) + 0.1) * cell
    return positions, cell * [nx, ny, nz]


LATTICES = {
    # name: (builder, packing fraction, contacts, q4, q6)
    "sc": (simple_cubic, np.pi / 6, 6, np.sqrt(7 / 12), np.sqrt(1 / 8)),
    "fcc": (fcc, np.pi / (3 * np.sqrt(2)), 12, 0.190941, 0.574524),
    "hcp": (hcp, np.pi / (3 * np.sqrt(2)), 12, 0.097221, 0.484761),
}


@pytest.mark.parametrize("name", list(LATTICES))
def test_lattice_packing_fraction_coordination_and_order(name):
    builder, phi, contacts, q4, q6 = LATTICES[name]
    positions, box = builder()
    diameters = np.ones(len(positions))
    assert bulk_packing_fraction(
        positions, diameters, box, PERIODIC
    ).packing_fraction == pytest.approx(phi, rel=1e-12)
    coordination = coordination_numbers(
        positions, diameters, box, PERIODIC, tolerances=(1.01, 1.05, 1.10), remove_rattlers=True
    )
    # The next shell is at sqrt(2) d (all three lattices), beyond every tolerance.
    assert np.all(coordination.counts == contacts)
    np.testing.assert_array_equal(coordination.mean, contacts)
    assert np.all(coordination.distribution[:, contacts] == len(positions))
    order = steinhardt_order(positions, diameters, box, PERIODIC, num_neighbours=contacts)
    np.testing.assert_allclose(order.per_sphere[0], q4, atol=Q_TOL)
    np.testing.assert_allclose(order.per_sphere[1], q6, atol=Q_TOL)
    # Every environment is the same (up to inversion, which even l cannot see): the global
    # and the averaged values equal the per-sphere ones.
    np.testing.assert_allclose(order.global_order, [q4, q6], atol=Q_TOL)
    np.testing.assert_allclose(order.averaged[1], q6, atol=Q_TOL)


def test_spherical_harmonics_match_scipy():
    rng = np.random.default_rng(0)
    vectors = rng.normal(size=(500, 3))
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    polar, azimuth = np.arccos(vectors[:, 2]), np.arctan2(vectors[:, 1], vectors[:, 0])
    for degree in (0, 1, 4, 6, 8):
        orders = np.arange(-degree, degree + 1)
        reference = special.sph_harm_y(degree, orders[None], polar[:, None], azimuth[:, None])
        np.testing.assert_allclose(spherical_harmonics(degree, vectors), reference, atol=1e-12)


def test_polydisperse_tolerance_and_rattler_in_octahedral_hole():
    # A sphere of diameter 0.3 in an octahedral hole of fcc (hole centre to neighbours:
    # sqrt(2)/2 = 0.7071; contact distance (0.3 + 1) / 2 = 0.65, ratio 1.088).
    positions, box = fcc(3)
    hole = positions[0] + np.array([np.sqrt(2) / 2, 0, 0])
    positions = np.vstack([positions, hole])
    diameters = np.append(np.ones(len(positions) - 1), 0.3)
    result = coordination_numbers(
        positions, diameters, box, PERIODIC, tolerances=(1.05, 1.10), remove_rattlers=True
    )
    assert result.counts[0, -1] == 0 and result.rattler[0, -1]  # 1.05: no contact, rattler
    assert result.counts[1, -1] == 6 and not result.rattler[1, -1]  # 1.10: six contacts
    assert result.rattler[0].sum() == 1  # the lattice spheres keep their 12 contacts
    raw = coordination_numbers(positions, diameters, box, PERIODIC, tolerances=(1.10,))
    assert raw.counts[0, 0] == 13  # the lattice sphere next to the hole: 12 + the small one


def test_rattler_removal_is_recursive():
    # Triangular bipyramid: base spheres have 4 contacts, the two apexes 3. The apexes go in
    # the first pass; then the base spheres drop to 2 contacts and go in the second.
    s3 = np.sqrt(3.0)
    base = np.array([[0, 0, 0], [1, 0, 0], [0.5, s3 / 2, 0]])
    apex_height = np.sqrt(2 / 3)
    centroid = np.array([0.5, s3 / 6, 0])
    positions = np.vstack([base, centroid + [0, 0, apex_height], centroid - [0, 0, apex_height]])
    positions += 5.0
    result = coordination_numbers(
        positions,
        np.ones(5),
        (10.0, 10.0, 10.0),
        PERIODIC,
        tolerances=(1.01,),
        remove_rattlers=True,
    )
    np.testing.assert_array_equal(result.rattler[0], True)
    one_pass = coordination_numbers(
        positions, np.ones(5), (10.0, 10.0, 10.0), PERIODIC, tolerances=(1.01,)
    )
    np.testing.assert_array_equal(one_pass.counts[0], [4, 4, 4, 3, 3])
    # find_rattlers respects the candidate set: fixed base spheres are never removed.
    i = np.array([0, 1, 0, 2, 1, 2, 0, 3, 1, 3, 2, 3, 0, 4, 1, 4, 2, 4])
    j = np.array([1, 0, 2, 0, 2, 1, 3, 0, 3, 1, 3, 2, 4, 0, 4, 1, 4, 2])
    rattler, counts = find_rattlers(i, j, 5, candidates=[False, False, False, True, True])
    np.testing.assert_array_equal(rattler, [False, False, False, True, True])
    np.testing.assert_array_equal(counts, [2, 2, 2, 0, 0])


def test_coordination_distribution_keeps_zero_and_more_than_twelve():
    # A small sphere touched by 20 large ones (they overlap each other; counting does not
    # care), plus an isolated sphere.
    rng = np.random.default_rng(4)
    directions = rng.normal(size=(20, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    centre = np.array([10.0, 10.0, 10.0])
    positions = np.vstack([centre, centre + 0.6 * directions, [2.0, 2.0, 2.0]])
    diameters = np.concatenate([[0.2], np.ones(20), [1.0]])
    result = coordination_numbers(
        positions, diameters, (20.0, 20.0, 20.0), PERIODIC, tolerances=(1.001,)
    )
    assert result.counts[0, 0] == 20 and result.counts[0, -1] == 0
    assert result.distribution.shape[-1] == 21
    assert result.distribution[0, 20] == 1 and result.distribution[0, 0] == 1


def test_thesis_g_code_normalisation_on_simple_cubic():
    # Simple cubic spacing 1.1 d, d = 1: each sphere has 6 neighbours at 1.1 (bin (1.0, 1.2],
    # midpoint 1.1) and 12 at 1.1 sqrt 2 = 1.556 (bin (1.4, 1.6], midpoint 1.5).
    positions, box = simple_cubic(cells=8, spacing=1.1)
    result = thesis_radial_distribution(
        positions, np.ones(len(positions)), box, PERIODIC, bin_width=0.2, r_max=4.0
    )
    np.testing.assert_allclose(
        result.midpoints_over_d[:8], [0.1, 0.3, 0.5, 0.7, 0.9, 1.1, 1.3, 1.5], atol=1e-12
    )
    assert result.mean_neighbours[5] == pytest.approx(6.0)
    assert result.g_code[5] == pytest.approx(6.0 / (4 * np.pi * 1.1**2), rel=1e-12)
    assert result.g_code[7] == pytest.approx(12.0 / (4 * np.pi * 1.5**2), rel=1e-12)
    assert result.g_code[6] == 0.0 and np.all(result.g_code[:5] == 0.0)


def test_thesis_g_code_bins_are_closed_on_the_right_and_use_no_vertical_image():
    # A pair exactly 1.0 apart falls in bin (0.8, 1.0] as in the thesis's ceil(r / D); a pair
    # separated by 4.8 vertically in a slab is not folded by a vertical image.
    positions = np.array([[1.0, 1.0, 0.5], [2.0, 1.0, 0.5], [1.0, 1.0, 5.3]])
    result = thesis_radial_distribution(
        positions, np.ones(3), (10.0, 10.0, 6.0), bin_width=0.2, r_max=6.0
    )
    assert result.mean_neighbours[4] == pytest.approx(2 / 3)  # (0.8, 1.0]: one pair
    far = np.searchsorted(result.edges, 4.8) - 1
    near_far = np.searchsorted(result.edges, np.hypot(1.0, 4.8)) - 1
    assert result.mean_neighbours[far] == pytest.approx(2 / 3)
    assert result.mean_neighbours[near_far] == pytest.approx(2 / 3)
    assert result.mean_neighbours.sum() == pytest.approx(2.0)  # 3 pairs * 2 / 3 spheres


def test_normalised_g_of_ideal_gas_is_one():
    # Uniform random points in a periodic box: g = 1 within Poisson noise.
    rng = np.random.default_rng(5)
    positions = rng.uniform(0, 12, size=(4000, 3))
    result = radial_distribution(
        positions, np.ones(4000), (12.0, 12.0, 12.0), PERIODIC, bin_width=0.25, r_max=3.0, r_min=0.5
    )
    # Each bin holds >= 4000 * 2.3 * 4 pi 0.5^2 0.25 / 2 ~ 1e4 pairs: 3 sigma ~ 0.03.
    np.testing.assert_allclose(result.g, 1.0, atol=0.04)


def test_normalised_g_counts_every_image_beyond_half_the_box():
    # r_max = 3 > L / 2 = 2: pairs are counted with all their images (not just the minimum
    # image), so an ideal gas still gives g = 1 out to r_max.
    rng = np.random.default_rng(7)
    positions = rng.uniform(0, 4, size=(400, 3))
    result = radial_distribution(
        positions, np.ones(400), (4.0, 4.0, 4.0), PERIODIC, bin_width=0.5, r_max=3.0, r_min=1.0
    )
    # >= 400 * 6.2 * 4 pi 1.25^2 0.5 ~ 2.4e4 records per bin: 3 sigma ~ 0.02.
    np.testing.assert_allclose(result.g, 1.0, atol=0.03)


def test_find_peaks_and_split_second_peak_on_synthetic_curve():
    r = np.arange(0.9, 3.0, 0.01)
    g = (
        1
        + 3 * np.exp(-(((r - 1.0) / 0.02) ** 2))
        + 0.6 * np.exp(-(((r - 1.73) / 0.04) ** 2))
        + 0.8 * np.exp(-(((r - 2.0) / 0.04) ** 2))
    )
    np.testing.assert_allclose(find_peaks(r, g), [1.0, 1.73, 2.0], atol=1e-9)
    second = split_second_peak(r, g)
    assert second.is_split
    assert second.sqrt3_position == pytest.approx(1.73, abs=1e-9)
    assert second.two_position == pytest.approx(2.0, abs=1e-9)
    assert 1.73 < second.dip_position < 2.0
    merged = 1 + np.exp(-(((r - 1.85) / 0.2) ** 2))  # one broad peak: not split
    assert not split_second_peak(r, merged).is_split


def test_nearest_neighbour_de_duplication_counts():
    # Line of spheres: 0-1 mutual at 1.0, 2 -> 1 at 1.5 (not mutual), 3-4 mutual at 1.2.
    x = np.array([0.0, 1.0, 2.5, 10.0, 11.2])
    positions = np.column_stack([x + 1, np.full(5, 5.0), np.full(5, 5.0)])
    result = nearest_neighbours(positions, np.ones(5), (20.0, 10.0, 10.0), (False,) * 3)
    np.testing.assert_allclose(result.ratio, [1.0, 1.0, 1.5, 1.2, 1.2])
    np.testing.assert_array_equal(result.neighbour, [1, 0, 1, 4, 3])
    assert result.num_unique == 3
    np.testing.assert_array_equal(result.unique, [True, False, True, True, False])
    assert result.median_ratio == pytest.approx(1.2)
    assert result.median_ratio_unique == pytest.approx(1.2)  # of {1.0, 1.5, 1.2}


def test_nearest_neighbour_unique_count_equals_thesis_sorted_unique_list():
    # Without periodic images the distance i->j is bitwise equal to j->i, so the thesis's
    # "drop repeated values of the sorted list" gives the same count as the pair rule.
    rng = np.random.default_rng(6)
    positions = rng.uniform(0, 10, size=(600, 3))
    result = nearest_neighbours(positions, np.ones(600), (10.0, 10.0, 10.0), (False,) * 3)
    assert result.num_unique == len(np.unique(result.distance))
    assert 0 < result.num_unique < 600


def test_nearest_neighbour_across_periodic_face_and_slab_z_not_wrapped():
    positions = np.array([[0.2, 1.0, 0.5], [4.7, 1.0, 0.5], [0.2, 1.0, 4.6]])
    slab = nearest_neighbours(positions, np.ones(3), (5.0, 5.0, 5.0))
    assert slab.distance[0] == pytest.approx(0.5)  # across the periodic x face
    assert slab.distance[2] == pytest.approx(4.1)  # z is not wrapped (straight above sphere 0)
    bulk = nearest_neighbours(positions, np.ones(3), (5.0, 5.0, 5.0), PERIODIC)
    assert bulk.distance[2] == pytest.approx(0.9)  # fully periodic: z wraps


def test_nearest_neighbour_cdf_thesis_histogram_form():
    values = np.array([1.0000005, 1.0000015, 1.0000015, 1.0000031, 1.5])
    edges, count, probability = nearest_neighbour_cdf(values, bin_width=1e-6, num_bins=4)
    np.testing.assert_allclose(edges - 1, [1e-6, 2e-6, 3e-6, 4e-6], rtol=1e-6)
    np.testing.assert_array_equal(count, [1, 3, 3, 4])
    # Values beyond the last bin (1.5) still count in n, as in the thesis.
    np.testing.assert_allclose(probability, np.array([1, 3, 3, 4]) / 5)
    x, count, probability = nearest_neighbour_cdf(values)
    np.testing.assert_array_equal(x, np.sort(values))
    assert probability[-1] == 1.0


def test_corrected_packing_fraction_reproduces_thesis_percentages():
    # Sec. 4.5: D_mnn / d = 1.000006586507291 (pour) -> +0.002 %, 1.000096933545690 (shake)
    # -> +0.029 %.
    pour = corrected_packing_fraction(0.5335, 1.000006586507291) / 0.5335 - 1
    shake = corrected_packing_fraction(0.579, 1.000096933545690) / 0.579 - 1
    assert pour == pytest.approx(1.98e-5, rel=1e-2)
    assert shake == pytest.approx(2.91e-4, rel=1e-2)


def test_radical_tessellation_places_the_plane_at_equal_power():
    # Two spheres per periodic row along x, 2 apart both ways; the radical plane lies at
    # x = (c^2 + r1^2 - r2^2) / (2 c) from sphere 1, so cell 1 has volume 2 x (cross-section 1).
    positions = np.array([[0.5, 0.5, 0.5], [2.5, 0.5, 0.5]])
    diameters = np.array([1.2, 0.6])
    cells = voronoi_cells(positions, diameters, (4.0, 1.0, 1.0), PERIODIC)
    x = (4.0 + 0.36 - 0.09) / 4.0
    np.testing.assert_allclose(cells.volume, [2 * x, 4 - 2 * x], rtol=1e-9)
    plain = voronoi_cells(positions, diameters, (4.0, 1.0, 1.0), PERIODIC, radical=False)
    np.testing.assert_allclose(plain.volume, [2.0, 2.0], rtol=1e-9)


def test_voronoi_of_simple_cubic_slab_flags_top_and_floor():
    positions, _ = simple_cubic(cells=6)  # layers at z = 0.5 .. 5.5, resting on the floor
    cells = voronoi_cells(
        positions,
        np.ones(len(positions)),
        (6.0, 6.0, 30.0),
        (True, True, False),
        z_range=(0.0, 6.0),
    )
    # Container [0, 6] x [0, 6] x [0, 6]: every cell is a unit cube.
    np.testing.assert_allclose(cells.volume, 1.0, rtol=1e-9)
    assert cells.container_volume == pytest.approx(216.0)
    top, floor = positions[:, 2] > 5, positions[:, 2] < 1
    np.testing.assert_array_equal(cells.touches_top, top)
    np.testing.assert_array_equal(cells.touches_floor, floor)
    np.testing.assert_array_equal(cells.selected, ~top)
    np.testing.assert_array_equal(cells.num_faces[~top & ~floor], 6)
    assert cells.mean_local_packing_fraction == pytest.approx(np.pi / 6)


def layered_binary(large_at_bottom=True):
    """A layer of large spheres (d = 2) and a layer of small ones (d = 1), 6 x 6 base."""
    small = np.stack(
        np.meshgrid(np.arange(6) + 0.5, np.arange(6) + 0.5, indexing="ij"), -1
    ).reshape(-1, 2)
    large = np.stack(
        np.meshgrid(np.arange(3) * 2 + 1.0, np.arange(3) * 2 + 1.0, indexing="ij"), -1
    ).reshape(-1, 2)
    if large_at_bottom:
        z_large, z_small = np.full(9, 1.0), np.full(36, 2.5)
    else:
        z_small, z_large = np.full(36, 0.5), np.full(9, 2.0)
    positions = np.vstack([np.column_stack([large, z_large]), np.column_stack([small, z_small])])
    diameters = np.concatenate([np.full(9, 2.0), np.ones(36)])
    return positions, diameters, (6.0, 6.0, 20.0)


def test_segregation_index_sign_on_layered_packings():
    bottom = segregation(*layered_binary(large_at_bottom=True))
    top = segregation(*layered_binary(large_at_bottom=False))
    np.testing.assert_allclose(bottom.species_diameters, [1.0, 2.0])
    np.testing.assert_array_equal(bottom.counts, [36, 9])
    # Heights above the lowest position h = z - d/2: large at bottom h = 0, small h = 2.
    np.testing.assert_allclose(bottom.mean_height, [2.0, 0.0])
    assert bottom.index == pytest.approx(-2.0)
    np.testing.assert_allclose(top.mean_height, [0.0, 1.0])
    assert top.index == pytest.approx(2.0)
    mono = segregation(np.array([[1.0, 1.0, 0.5], [3.0, 1.0, 0.5]]), [1.0, 1.0], (6, 6, 6))
    assert np.isnan(mono.index)


def test_species_grouping_uses_relative_tolerance():
    species, labels = species_of([1.0, 1.0 + 1e-9, 1.4, 1.4, 1.0 - 1e-9], tolerance=1e-6)
    np.testing.assert_allclose(species, [1.0, 1.4])
    np.testing.assert_array_equal(labels, [0, 0, 1, 1, 0])
