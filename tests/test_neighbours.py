import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hsjax import initial, neighbours
from hsjax.scene import Scene, thesis_scene
from hsjax.state import ERROR_CELL_OVERFLOW, ERROR_NEIGHBOUR_OVERFLOW


def _as_sets(table, n):
    return [set(int(j) for j in row if j < n) for row in np.asarray(table)]


def _exact_sets(scene, pos, active=None):
    n = len(pos)
    act = np.ones(n, bool) if active is None else active
    diam = np.asarray(scene.diameters, np.float64)
    out = []
    for i in range(n):
        dr = pos - pos[i]
        for a in range(3):
            if scene.periodic[a]:
                L = float(scene.box[a])
                dr[:, a] -= L * np.round(dr[:, a] / L)
        r = np.sqrt((dr**2).sum(1))
        cut = 0.5 * (diam[i] + diam) + scene.neighbour_skin
        close = (r < cut) & act & act[i]
        close[i] = False
        out.append(set(np.nonzero(close)[0].tolist()))
    return out


@pytest.mark.parametrize("poly", [False, True])
def test_cell_build_equals_exact_pairs(poly):
    if poly:
        diam = np.where(np.arange(300) % 3 == 0, 0.5, 0.3)
        scene = Scene.create(300, (3.0, 3.0, 5.0), diameters=diam, max_move=0.05)
    else:
        scene = Scene.create(300, (3.0, 3.0, 5.0), 0.3)
    pos = initial.random_insertion(scene, 7)
    active = np.ones(300, bool)
    active[::17] = False
    spec = neighbours.allocate(scene, pos, active)
    assert spec.cell_capacity > 0  # the cell path, not brute force
    table, error = neighbours.build(scene, jnp.asarray(pos, jnp.float32), jnp.asarray(active), spec)
    assert int(error) == 0
    assert _as_sets(table, 300) == _exact_sets(scene, pos, active)
    brute, _ = neighbours.build_brute_force(scene, jnp.asarray(pos, jnp.float32), jnp.asarray(active),
                                            spec.capacity)
    assert _as_sets(brute, 300) == _as_sets(table, 300)


def test_overflow_is_flagged_not_silent():
    scene = thesis_scene()
    pos = initial.random_insertion(scene, 1)
    spec = neighbours.allocate(scene, pos)
    small = spec._replace(capacity=3)
    _, error = neighbours.build(scene, jnp.asarray(pos, jnp.float32), jnp.ones(1000, bool), small)
    assert int(error) & ERROR_NEIGHBOUR_OVERFLOW
    tiny_cells = spec._replace(cell_capacity=1)
    _, error = neighbours.build(scene, jnp.asarray(pos, jnp.float32), jnp.ones(1000, bool), tiny_cells)
    assert int(error) & ERROR_CELL_OVERFLOW
    bigger = neighbours.grow(small, ERROR_NEIGHBOUR_OVERFLOW, 1000)
    assert bigger.capacity > small.capacity


def test_needs_rebuild_threshold():
    scene = thesis_scene()
    pos = jnp.asarray(initial.lattice(scene), jnp.float32)
    active = jnp.ones(1000, bool)
    delta = float(scene.max_move)
    allowed = 0.5 * (scene.neighbour_skin - 2 * np.sqrt(3) * delta)
    moved = pos.at[5, 0].add(0.9 * allowed)
    assert not bool(neighbours.needs_rebuild(scene, moved, pos, active, delta))
    moved = pos.at[5, 0].add(1.1 * allowed)
    assert bool(neighbours.needs_rebuild(scene, moved, pos, active, delta))
    # a displacement across the periodic face is measured by minimum image
    wrapped = pos.at[5, 0].set(pos[5, 0] + 3.0)
    assert not bool(neighbours.needs_rebuild(scene, wrapped, pos, active, delta))
