import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hsjax import space


@pytest.mark.parametrize("periodic", [(True, True, False), (True, True, True), (False, True, False)])
def test_kernel_forms_match_jax_md_forms(periodic, rng):
    box = np.array([3.0, 2.5, 7.0])
    a = rng.uniform(-1.0, 8.0, (200, 3)).astype(np.float32)
    b = rng.uniform(-1.0, 8.0, (200, 3)).astype(np.float32)
    displacement_fn, shift_fn = space.slab(box, periodic)
    side, inverse = space.periodic_sides(box, periodic)
    want = jax.vmap(displacement_fn)(jnp.asarray(a), jnp.asarray(b))
    got = space.minimum_image_kernel(jnp.asarray(a - b), side, inverse)
    assert np.allclose(np.asarray(got), np.asarray(want), atol=2e-6)
    moved = jax.vmap(shift_fn)(jnp.asarray(a), jnp.asarray(b))
    wrapped = space.wrap_kernel(jnp.asarray(a + b), side, inverse)
    # both ends of a periodic interval are the same point: compare on the circle
    diff = space.minimum_image_kernel(moved - wrapped, side, inverse)
    assert np.allclose(np.asarray(diff), 0.0, atol=2e-6)


def test_z_is_never_wrapped_in_a_slab():
    displacement_fn, shift_fn = space.slab([3.0, 3.0, 5.0])
    d = displacement_fn(jnp.array([0.1, 0.1, 4.9]), jnp.array([2.9, 0.1, 0.1]))
    assert np.allclose(np.asarray(d), [0.2, 0.0, 4.8], atol=1e-6)
    r = shift_fn(jnp.array([2.95, 0.0, 4.9]), jnp.array([0.1, -0.1, 1.0]))
    assert np.allclose(np.asarray(r), [0.05, 2.9, 5.9], atol=1e-6)


def test_minimum_image_numpy_agrees_with_kernel(rng):
    box = np.array([3.0, 3.0, 5.0])
    periodic = (True, False, True)
    d = rng.uniform(-6, 6, (100, 3))
    side, inverse = space.periodic_sides(box, periodic, jnp.float32)
    got = np.asarray(space.minimum_image_kernel(jnp.asarray(d, jnp.float32), side, inverse))
    assert np.allclose(space.minimum_image_numpy(d, box, periodic), got, atol=1e-5)
    assert np.all(np.abs(got[:, 0]) <= 1.5 + 1e-6) and np.all(np.abs(got[:, 2]) <= 2.5 + 1e-6)
