"""The compacted one-packing kernel (hsjax.compacted) against the one-trial-per-step kernel.

Both kernels get the same random numbers; the compacted one must give the same positions and
acceptance counts bit for bit, in float32. The float64
comparison with the O(N^2) reference sweep is ``test_metropolis.test_kernel_matches_reference_trajectory``
(B = 1 with a list runs this kernel).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hsjax import compacted, initial, run, sequential
from hsjax import metropolis as mp
from hsjax.scene import Scene, thesis_scene
from hsjax.state import default_params

SCENES = {
    "pour": lambda: thesis_scene(n=150),
    "thermal": lambda: thesis_scene(n=150, temperature=0.3, thermal=True),
    "walls_poly": lambda: Scene.create(60, (3.0, 3.2, 3.0), diameters=np.r_[np.full(12, 0.7), np.full(48, 0.4)],
                                       periodic=(False, True, False), ceiling=2.8, temperature=1.5,
                                       max_move=0.15),
    "bulk": lambda: Scene.create(64, (3.2, 3.2, 3.2), 0.6, periodic=(True, True, True), gravity=False,
                                 max_move=0.2),
}


def _sweeps(scene, sweeps, *, settle=0):
    """A start (optionally settled by ``settle`` sweeps) and the random numbers of ``sweeps``."""
    pos = initial.random_insertion(scene, 4)
    ens = run.make_ensemble(scene, pos[None], seed=9, all_pairs=False)
    if settle:
        ens = run.run_sweeps(ens, settle, chunk=settle).ensemble
    params = default_params(scene)
    draws = [mp.sweep_randomness(scene, ens.order_key, ens.member_keys[0], jnp.int32(s), params.max_move)
             for s in range(sweeps)]
    return ens, params, draws


_JITTED = {}


def _jitted(scene):
    """The compacted sweep of ``scene``, jitted once per scene."""
    key = id(scene)
    if key in _JITTED:
        return _JITTED[key][1]

    def one_step(ens_state, diameters, weights, params, order, disp, log_u, pos):
        return compacted.compacted_sweep(scene, order, disp, log_u, pos, ens_state.active[0],
                                         ens_state.neighbours[0], diameters[0], weights[0], params)
    _JITTED[key] = (scene, jax.jit(one_step))  # the scene is kept so its id is not reused
    return _JITTED[key][1]


@pytest.mark.parametrize("name", sorted(SCENES))
def test_compacted_equals_one_trial_per_step_kernel(name):
    scene = SCENES[name]()
    ens, params, draws = _sweeps(scene, 3, settle=30)
    batched = jax.tree_util.tree_map(lambda v: jnp.asarray(v)[None], params)
    reference = ens.state.positions
    result = ens.state.positions[0]
    total = 0
    for order, disp, log_u in draws:
        reference, accepted = sequential.ensemble_core(scene, order, disp[None], log_u[None], reference,
                                                  ens.state.active, ens.state.neighbours, ens.diameters,
                                                  ens.weights, batched)
        total += int(accepted[0])
        result, acc = _jitted(scene)(ens.state, ens.diameters, ens.weights, params, order, disp, log_u,
                                     result)
        assert int(acc) == int(accepted[0])
        assert np.array_equal(np.asarray(result), np.asarray(reference[0]))
    assert total > 20  # real moves were compared
    assert initial.check_configuration(scene, np.asarray(reference[0], np.float64))["overlaps"] == 0


@pytest.mark.parametrize("name", ["pour", "walls_poly"])
def test_compacted_ensemble_equals_lockstep_kernel(name):
    """Three members with their own lists and random numbers, one shared visiting order: member
    after member through the compacted kernel equals all members in lockstep, bit for bit, and
    members with different settled states have different survivors."""
    scene = SCENES[name]()
    starts = np.stack([initial.random_insertion(scene, k) for k in range(3)])
    ens = run.make_ensemble(scene, starts, seed=11, all_pairs=False)
    ens = run.run_sweeps(ens, 30, chunk=30).ensemble
    st = ens.state
    params = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(jnp.asarray(v), (3,)), default_params(scene))
    kernel = jax.jit(lambda o, d, lu, pos: compacted.compacted_ensemble(
        scene, o, d, lu, pos, st.active, st.neighbours, ens.diameters, ens.weights, params))
    reference = result = st.positions
    accepted_total = np.zeros(3, int)
    for sweep in range(3):
        order, disp, log_u = mp.ensemble_randomness(scene, ens.order_key, ens.member_keys, jnp.int32(sweep),
                                                    params.max_move)
        reference, accepted = sequential.ensemble_core(scene, order, disp, log_u, reference, st.active,
                                                       st.neighbours, ens.diameters, ens.weights, params)
        result, acc = kernel(order, disp, log_u, result)
        assert np.array_equal(np.asarray(acc), np.asarray(accepted))
        assert np.array_equal(np.asarray(result), np.asarray(reference))
        accepted_total += np.asarray(accepted)
    assert (accepted_total > 10).all() and len(set(accepted_total.tolist())) > 1


def test_survivors_that_are_neighbours_in_one_step_see_each_others_moves():
    """Two spheres 1.2 d apart, visited back to back: the second trial is tested against the
    first's position after its move, accepted or not (sequential semantics)."""
    scene = Scene.create(2, (10.0, 10.0, 10.0), 1.0, gravity=False, max_move=0.5)
    pos = np.array([[5.0, 5.0, 0.5], [6.2, 5.0, 0.5]])
    ens = run.make_ensemble(scene, pos[None], all_pairs=False)
    params = default_params(scene)
    order = jnp.array([0, 1], jnp.int32)
    log_u = jnp.zeros((2,), jnp.float32)
    cases = [
        # 0 -> 4.7 (accepted); 1 -> 5.75 is 1.05 from the new 4.7 (accepted), 0.75 from the old 5.0.
        ((-0.3, -0.45), 2, (4.7, 5.75)),
        # 0 -> 5.15 (accepted); 1 -> 6.1 is 0.95 from the new 5.15 (rejected), 1.1 from the old 5.0.
        ((0.15, -0.1), 1, (5.15, 6.2)),
        # 0 -> 5.3 is 0.9 from 6.2 (rejected); 1 -> 6.05 is 1.05 from the unmoved 5.0 (accepted).
        ((0.3, -0.15), 1, (5.0, 6.05)),
    ]
    for (dx0, dx1), accepted, expected in cases:
        disp = jnp.asarray([[dx0, 0.0, 0.0], [dx1, 0.0, 0.0]], jnp.float32)
        new, acc = _jitted(scene)(ens.state, ens.diameters, ens.weights, params, order, disp, log_u,
                                  ens.state.positions[0])
        assert int(acc) == accepted, (dx0, dx1)
        assert np.allclose(np.asarray(new[:, 0]), expected, atol=1e-6), (dx0, dx1)


def test_frozen_member_moves_nothing():
    scene = thesis_scene(n=150)
    ens, params, draws = _sweeps(scene, 1)
    order, disp, log_u = draws[0]
    frozen = params._replace(frozen=jnp.asarray(True))
    new, acc = _jitted(scene)(ens.state, ens.diameters, ens.weights, frozen, order, disp, log_u,
                                 ens.state.positions[0])
    assert int(acc) == 0
    assert np.array_equal(np.asarray(new), np.asarray(ens.state.positions[0]))


def test_displacement_is_rounded_before_any_kernel_adds_it():
    """``r + delta xi`` is the sum of two stored floats however the sweep is fused (no FMA)."""
    scene = thesis_scene(n=150)
    ens, params, _ = _sweeps(scene, 0)

    @jax.jit
    def fused(pos, sweep):  # the draws and the kernel in one program, as in a run's chunk
        order, disp, log_u = mp.sweep_randomness(scene, ens.order_key, ens.member_keys[0], sweep,
                                                 params.max_move)
        return compacted.compacted_sweep(scene, order, disp, log_u, pos, ens.state.active[0],
                                         ens.state.neighbours[0], ens.diameters[0], ens.weights[0], params)

    order, disp, log_u = mp.sweep_randomness(scene, ens.order_key, ens.member_keys[0], jnp.int32(0),
                                             params.max_move)
    apart, acc_apart = _jitted(scene)(ens.state, ens.diameters, ens.weights, params, order, disp, log_u,
                                         ens.state.positions[0])
    together, acc_together = fused(ens.state.positions[0], jnp.int32(0))
    assert int(acc_apart) == int(acc_together) > 0
    assert np.array_equal(np.asarray(apart), np.asarray(together))
