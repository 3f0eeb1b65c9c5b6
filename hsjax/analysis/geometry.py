"""Exact volumes of spheres cut by planes and by other spheres.

All functions broadcast over NumPy arrays and work in any length unit.

* A **spherical cap** of height ``h`` cut from a sphere of radius ``r`` has volume
  ``pi h^2 (3 r - h) / 3`` for ``0 <= h <= 2 r``.
* The part of a sphere (centre height ``z``, radius ``r``) **below a plane** ``z = p`` is the cap
  of height ``clip(p - (z - r), 0, 2 r)``; the part inside a **slab** ``[z_lo, z_hi]`` is the
  difference of two such volumes.
* Two spheres of radii ``a`` and ``b`` whose centres are ``c`` apart intersect in a **lens** of
  volume (e.g. Weisstein, "Sphere-Sphere Intersection")

      V = pi (a + b - c)^2 (c^2 + 2 c b - 3 b^2 + 2 c a + 6 a b - 3 a^2) / (12 c)

  for ``|a - b| < c < a + b``; the smaller sphere's full volume for ``c <= |a - b|``; 0 for
  ``c >= a + b``.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "sphere_volume",
    "spherical_cap_volume",
    "sphere_volume_below",
    "sphere_slab_volume",
    "sphere_intersection_volume",
    "lens_volume",
]


def sphere_volume(diameter):
    """Volume of a sphere, ``pi d^3 / 6``.

    Args:
        diameter: float or array [length].

    Returns:
        Volume [length^3], same shape as ``diameter``.
    """
    diameter = np.asarray(diameter, dtype=np.float64)
    return np.pi * diameter**3 / 6.0


def spherical_cap_volume(radius, cap_height):
    """Volume of a spherical cap, ``pi h^2 (3 r - h) / 3``.

    ``cap_height`` is clipped to ``[0, 2 r]``: a negative height is an empty cap, a height of
    ``2 r`` or more is the whole sphere.

    Args:
        radius: sphere radius ``r`` [length], float or array.
        cap_height: cap height ``h`` [length], broadcastable against ``radius``.

    Returns:
        Cap volume [length^3].
    """
    radius = np.asarray(radius, dtype=np.float64)
    height = np.clip(np.asarray(cap_height, dtype=np.float64), 0.0, 2.0 * radius)
    return np.pi * height**2 * (3.0 * radius - height) / 3.0


def sphere_volume_below(centre_z, radius, plane_z):
    """Volume of the part of a sphere below the horizontal plane ``z = plane_z``.

    Args:
        centre_z: sphere centre height [length].
        radius: sphere radius [length].
        plane_z: plane height [length]. All three broadcast together.

    Returns:
        Volume [length^3].
    """
    centre_z = np.asarray(centre_z, dtype=np.float64)
    radius = np.asarray(radius, dtype=np.float64)
    return spherical_cap_volume(radius, np.asarray(plane_z) - (centre_z - radius))


def sphere_slab_volume(centre_z, radius, z_lo, z_hi):
    """Volume of the part of a sphere inside the horizontal slab ``z_lo <= z <= z_hi``.

    Args:
        centre_z: sphere centre height [length].
        radius: sphere radius [length].
        z_lo: lower slab face [length].
        z_hi: upper slab face [length]. All four broadcast together.

    Returns:
        Volume [length^3] (0 when ``z_hi <= z_lo``).
    """
    volume = sphere_volume_below(centre_z, radius, z_hi) - sphere_volume_below(
        centre_z, radius, z_lo
    )
    return np.maximum(volume, 0.0)


def lens_volume(radius_a, radius_b, distance):
    """The lens formula alone, for ``|a - b| < c < a + b`` (no range checks).

    ``c^2 + 2cb - 3b^2 + 2ca + 6ab - 3a^2 = c^2 + 2c(a + b) - 3(a - b)^2``, which is cheaper
    to evaluate on the millions of (neighbour, radius) combinations of spherical growth.

    Args:
        radius_a: radius ``a`` [length].
        radius_b: radius ``b`` [length].
        distance: centre distance ``c`` [length], strictly positive.

    Returns:
        Lens volume [length^3].
    """
    a = np.asarray(radius_a, dtype=np.float64)
    b = np.asarray(radius_b, dtype=np.float64)
    c = np.asarray(distance, dtype=np.float64)
    gap = a + b - c
    return np.pi / 12.0 * gap * gap * (c * c + 2.0 * c * (a + b) - 3.0 * (a - b) ** 2) / c


def sphere_intersection_volume(radius_a, radius_b, distance):
    """Volume of the intersection (lens) of two spheres.

    Args:
        radius_a: radius ``a`` of the first sphere [length].
        radius_b: radius ``b`` of the second sphere [length].
        distance: centre-to-centre distance ``c`` [length]. All three broadcast together.

    Returns:
        Intersection volume [length^3]: the smaller sphere's volume when one sphere lies
        inside the other, 0 when they are apart, otherwise the lens formula in the module
        docstring.
    """
    a = np.asarray(radius_a, dtype=np.float64)
    b = np.asarray(radius_b, dtype=np.float64)
    c = np.asarray(distance, dtype=np.float64)
    a, b, c = np.broadcast_arrays(a, b, c)
    inside = c <= np.abs(a - b)
    apart = c >= a + b
    # Evaluate the lens formula only where it applies (c > 0 there), avoiding 0/0.
    lens = lens_volume(a, b, np.where(inside | apart, 1.0, c))
    smaller = np.minimum(a, b)
    whole = 4.0 / 3.0 * np.pi * smaller**3
    return np.where(apart, 0.0, np.where(inside, whole, lens))
