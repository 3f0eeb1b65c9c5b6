"""The O(N^2) reference sweep the kernels are checked against (NumPy, float64, no list, no cells).

It applies the move rules of ``hsjax.rules`` in the plainest way: visit the spheres in the given
order, test each trial against the walls and against every other sphere by minimum image, then
the Metropolis energy test. The kernels must reproduce it bit for bit on float64 scenes
(``test_metropolis.test_kernel_matches_reference_trajectory``).
"""

import numpy as np

from hsjax import rules, space
from hsjax.state import default_params


def reference_sweep(scene, order, displacement, log_u, positions, active=None, params=None):
    """Plain O(N^2) NumPy float64 sequential sweep with given random numbers.

    Checks each trial against every other sphere by minimum image; no neighbour list, no cells.

    Returns:
        ``(new_positions (N, 3), accepted)``.
    """
    pos = np.array(positions, dtype=np.float64, copy=True)
    n = pos.shape[0]
    act = np.ones(n, bool) if active is None else np.asarray(active, bool)
    params = params or default_params(scene)
    diam = np.asarray(scene.diameters, np.float64)
    weights = np.asarray(scene.masses, np.float64) / float(scene.reference_diameter)
    box = np.asarray(scene.box, np.float64)
    t_star = float(params.temperature)
    g = float(params.gravity_strength)
    ceiling = float(scene.ceiling_height)
    accepted = 0
    for step, i in enumerate(np.asarray(order)):
        if not act[i] or bool(params.frozen):
            continue
        old = pos[i].copy()
        trial = space.wrap_numpy(old + np.asarray(displacement[step], np.float64), box, scene.periodic)
        r = 0.5 * diam[i]
        if scene.has_floor and trial[2] < r:
            continue
        if scene.has_ceiling and trial[2] > ceiling - r:
            continue
        if any((not scene.periodic[a]) and (trial[a] < r or trial[a] > box[a] - r) for a in range(2)):
            continue
        dr = space.minimum_image_numpy(pos - trial, box, scene.periodic)
        r2 = np.sum(dr * dr, axis=1)
        contact = 0.5 * (diam[i] + diam)
        clash = (r2 < contact * contact * (1.0 + rules.CONTACT_MARGIN["float64"])) & act
        clash[i] = False
        if clash.any():
            continue
        if scene.has_gravity:
            d_energy = g * weights[i] * (trial[2] - old[2])
            if d_energy > 0:
                if not scene.thermal or not (d_energy < -t_star * float(log_u[step])):
                    continue
        pos[i] = trial
        accepted += 1
    return pos, accepted
