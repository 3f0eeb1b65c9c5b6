"""Exact geometry and packing fractions: caps, lenses, slabs, plane growth, spherical growth.

References are independent of the code under test: numerical quadrature of the defining
integrals (scipy.integrate.quad), closed forms of lattices, and the thesis's own formula.
"""

import numpy as np
import pytest
from scipy import integrate

from hsjax.analysis import (
    bed_top_height,
    bulk_packing_fraction,
    cumulative_packing_fraction,
    packing_fraction_profile,
    sphere_intersection_volume,
    sphere_slab_volume,
    sphere_volume,
    sphere_volume_below,
    spherical_cap_volume,
    spherical_growth_packing_fraction,
)

# quad reaches ~1e-12 relative on these smooth integrands; 1e-9 leaves room for the kinks.
QUADRATURE_RTOL = 1e-9


def cap_by_quadrature(radius, height):
    """Volume of {z in [r - h, r]} of a ball of radius r: integral of the disc areas."""
    height = min(max(height, 0.0), 2 * radius)
    value, _ = integrate.quad(lambda z: np.pi * (radius**2 - z**2), radius - height, radius)
    return value


def lens_by_quadrature(a, b, c):
    """Intersection of balls (0, a) and (c e_x, b): integral over x of the common disc area."""
    lo, hi = max(-a, c - b), min(a, c + b)
    if hi <= lo:
        return 0.0

    def area(x):
        return np.pi * max(0.0, min(a**2 - x**2, b**2 - (x - c) ** 2))

    kink = (a**2 - b**2 + c**2) / (2 * c) if c > 0 else None
    points = [kink] if kink is not None and lo < kink < hi else None
    value, _ = integrate.quad(area, lo, hi, points=points, limit=200, epsabs=1e-14)
    return value


@pytest.mark.parametrize("height", [0.0, 0.1, 0.37, 0.5, 0.81, 1.0, 1.3])
def test_cap_volume_matches_quadrature(height):
    radius = 0.5
    assert spherical_cap_volume(radius, height) == pytest.approx(
        cap_by_quadrature(radius, height), rel=QUADRATURE_RTOL, abs=1e-15
    )


@pytest.mark.parametrize(
    "a, b, c",
    [
        (1.0, 0.5, 1.2),  # partial overlap
        (1.0, 0.5, 0.6),  # partial, small sphere centre inside the large one
        (0.5, 0.5, 0.999),  # equal spheres nearly apart
        (4.0, 0.5, 3.7),  # large sample sphere, thin lens
        (0.3, 1.0, 0.9),  # a < b
        (1.0, 0.5, 0.4),  # small sphere entirely inside
        (1.0, 0.5, 1.6),  # apart
    ],
)
def test_lens_volume_matches_quadrature(a, b, c):
    assert sphere_intersection_volume(a, b, c) == pytest.approx(
        lens_by_quadrature(a, b, c), rel=QUADRATURE_RTOL, abs=1e-13
    )


def test_lens_volume_equals_thesis_delta_form():
    # Park 1990, App. B.3 (spherical growth): the thesis's V = (pi/3)[2a^3 + 2b^3 + c^3 - 3c(delta^2 + b^2)] with
    # delta = (a^2 + c^2 - b^2) / (2c) is the same lens for a - b < c < a + b.
    rng = np.random.default_rng(1)
    a = rng.uniform(1.0, 4.0, 200)
    b = np.full(200, 0.5)
    c = rng.uniform(a - b + 1e-3, a + b - 1e-3)
    delta = (a**2 + c**2 - b**2) / (2 * c)
    thesis = np.pi / 3 * (2 * a**3 + 2 * b**3 + c**3 - 3 * c * (delta**2 + b**2))
    # The thesis's form subtracts terms of size a^3 to get a thin lens, losing ~4 digits
    # relative to the lens itself; hence an absolute 1e-11 on volumes of order 1e-3..1.
    np.testing.assert_allclose(sphere_intersection_volume(a, b, c), thesis, rtol=1e-10, atol=1e-11)


def test_slab_volume_is_difference_of_caps_and_sums_to_sphere():
    radius, centre = 0.5, 2.3
    edges = np.linspace(1.0, 3.5, 26)
    pieces = sphere_slab_volume(centre, radius, edges[:-1], edges[1:])
    assert pieces.sum() == pytest.approx(sphere_volume(1.0), rel=1e-12)
    # One piece against quadrature of disc areas over the same z interval.
    lo, hi = 2.0, 2.1
    expected, _ = integrate.quad(lambda z: np.pi * (radius**2 - (z - centre) ** 2), lo, hi)
    assert sphere_slab_volume(centre, radius, lo, hi) == pytest.approx(expected, rel=1e-10)


def test_sphere_cut_by_floor_plane_counts_half():
    # A sphere resting on the floor (centre at z = r): the plane z = r halves it, and the
    # cumulative fraction of [0, r] is half a sphere over Lx * Ly * r.
    positions = np.array([[1.0, 1.0, 0.5]])
    phi = cumulative_packing_fraction(positions, [1.0], (2.0, 2.0, 5.0), [0.5, 1.0, 2.0])
    expected = sphere_volume(1.0) * np.array([0.5, 1.0, 1.0]) / (4.0 * np.array([0.5, 1.0, 2.0]))
    np.testing.assert_allclose(phi, expected, rtol=1e-12)
    assert sphere_volume_below(0.5, 0.5, 0.0) == 0.0


def test_sphere_cut_by_periodic_z_face_is_counted_through_its_image():
    # Fully periodic box, sphere centre 0.2 above the z = 0 face: its lower cap (height 0.3)
    # sticks out below 0 and re-enters at the top.
    box = (3.0, 3.0, 4.0)
    positions = np.array([[1.5, 1.5, 0.2]])
    whole = bulk_packing_fraction(positions, [1.0], box, (True, True, True))
    assert whole.sphere_volume == pytest.approx(sphere_volume(1.0), rel=1e-12)
    top = bulk_packing_fraction(positions, [1.0], box, (True, True, True), z_range=(3.6, 4.0))
    assert top.sphere_volume == pytest.approx(cap_by_quadrature(0.5, 0.3), rel=1e-10)
    # The profile over the whole periodic box integrates to the sphere volume.
    profile = packing_fraction_profile(positions, [1.0], box, (True, True, True), bin_width=0.1)
    total = np.sum(profile.packing_fraction * np.diff(profile.edges)) * 9.0
    assert total == pytest.approx(sphere_volume(1.0), rel=1e-12)


def test_sphere_cut_by_periodic_x_face_counts_whole_in_a_horizontal_region():
    positions = np.array([[0.1, 1.5, 0.5], [2.95, 0.02, 0.5]])  # both cross periodic faces
    result = bulk_packing_fraction(positions, [1.0, 1.0], (3.0, 3.0, 5.0), z_range=(0.0, 1.0))
    assert result.packing_fraction == pytest.approx(2 * sphere_volume(1.0) / 9.0, rel=1e-12)


def simple_cubic_slab(layers=10, side=6):
    """Simple cubic stack on the floor (spacing d = 1): centres at z = 0.5, 1.5, ..."""
    grid = np.stack(
        np.meshgrid(
            np.arange(side) + 0.5, np.arange(side) + 0.5, np.arange(layers) + 0.5, indexing="ij"
        ),
        -1,
    ).reshape(-1, 3)
    return grid, np.ones(len(grid)), (float(side), float(side), 40.0)


def test_simple_cubic_slab_bulk_fraction_and_bed_top():
    positions, diameters, box = simple_cubic_slab()
    # Every column's highest sphere top is at z = 10 exactly.
    assert bed_top_height(positions, diameters, box) == pytest.approx(10.0, abs=1e-12)
    result = bulk_packing_fraction(positions, diameters, box)
    # Default region [3 d, 10 - 2 d] spans 5 whole lattice periods: exactly pi / 6.
    assert (result.z_lo, result.z_hi) == pytest.approx((3.0, 8.0))
    assert result.packing_fraction == pytest.approx(np.pi / 6, rel=1e-12)


def test_profile_integrates_to_total_sphere_volume_polydisperse():
    rng = np.random.default_rng(3)
    diameters = rng.uniform(0.6, 1.4, 300)
    positions = np.column_stack(
        [rng.uniform(0, 8, 300), rng.uniform(0, 8, 300), diameters / 2 + rng.uniform(0, 9, 300)]
    )
    profile = packing_fraction_profile(positions, diameters, (8.0, 8.0, 20.0), bin_width=0.07)
    total = np.sum(profile.packing_fraction * np.diff(profile.edges)) * 64.0
    assert total == pytest.approx(sphere_volume(diameters).sum(), rel=1e-12)
    assert profile.edges[0] == 0.0 and profile.edges[-1] >= np.max(positions[:, 2] + diameters / 2)


def test_plane_growth_of_simple_cubic_stack():
    positions, diameters, box = simple_cubic_slab(layers=10)
    # At every integer height the layer [0, h] holds h whole lattice layers: pi / 6.
    phi = cumulative_packing_fraction(positions, diameters, box, [1.0, 2.0, 5.0, 10.0])
    np.testing.assert_allclose(phi, np.pi / 6, rtol=1e-12)
    # Above the bed the cumulative fraction falls as 10 / h.
    assert cumulative_packing_fraction(positions, diameters, box, [20.0]) == pytest.approx(
        np.pi / 6 * 10 / 20, rel=1e-12
    )


def test_spherical_growth_two_spheres_against_quadrature():
    # Two unit spheres 1.3 apart in a large periodic box; both are sample centres.
    positions = np.array([[5.0, 5.0, 5.0], [6.3, 5.0, 5.0]])
    radii = np.array([1.0, 1.2, 1.6, 2.0])
    result = spherical_growth_packing_fraction(
        positions,
        [1.0, 1.0],
        (20.0, 20.0, 20.0),
        (True, True, True),
        mode="thesis",
        radii=radii,
        centre_half_width=3.0,
        sample_centre=(5.6, 5.0, 5.0),
    )
    own = sphere_volume(1.0)
    expected = [(own + lens_by_quadrature(a, 0.5, 1.3)) / (4 / 3 * np.pi * a**3) for a in radii]
    np.testing.assert_allclose(result.packing_fraction, expected, rtol=1e-9)
    np.testing.assert_array_equal(result.num_centres, 2)


def test_spherical_growth_counts_images_across_periodic_x_face():
    # The neighbour sits across the x = 0 face; only its image is 1.3 away.
    positions = np.array([[0.4, 5.0, 5.0], [19.1, 5.0, 5.0]])
    result = spherical_growth_packing_fraction(
        positions,
        [1.0, 1.0],
        (20.0, 20.0, 20.0),
        (True, True, False),
        mode="thesis",
        radii=[1.5],
        centre_half_width=1.0,
        sample_centre=(0.4, 5.0, 5.0),
    )
    expected = (sphere_volume(1.0) + lens_by_quadrature(1.5, 0.5, 1.3)) / (4 / 3 * np.pi * 1.5**3)
    assert result.num_centres[0] == 1
    assert result.packing_fraction[0] == pytest.approx(expected, rel=1e-9)


def test_spherical_growth_default_radii_follow_the_thesis_integer_loop():
    positions, diameters, box = simple_cubic_slab()
    result = spherical_growth_packing_fraction(
        positions, diameters, box, mode="thesis", sample_centre=(3.0, 3.0, 5.0)
    )
    # 19 radii d, d + d/6, ..., 4 d (a float-accumulated loop would give 18).
    assert len(result.radii) == 19
    assert result.radii[-1] == pytest.approx(4.0, abs=1e-12)


def test_spherical_growth_corrected_keeps_sample_spheres_inside_the_bed():
    positions, diameters, box = simple_cubic_slab(layers=10)
    result = spherical_growth_packing_fraction(positions, diameters, box, radii=[1.0, 2.0, 4.0])
    z = positions[:, 2]
    for a, count in zip([1.0, 2.0, 4.0], result.num_centres, strict=True):
        assert count == np.sum((z - a >= 0) & (z + a <= 10.0))
