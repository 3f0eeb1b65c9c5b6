"""Only the effects a scene calls for are compiled in, and traced values never recompile."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hsjax import initial, run
from hsjax import metropolis as mp
from hsjax.scene import Scene, thesis_scene
from hsjax.state import default_params


def _sweep_jaxpr(scene, batch=2, all_pairs=None):
    pos = np.stack([initial.lattice(scene)] * batch)
    ens = run.make_ensemble(scene, pos, all_pairs=all_pairs)
    params = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (batch,)), default_params(scene))
    fn = lambda st, p: mp.sequential_sweep(scene, ens.order_key, ens.member_keys, st, p,  # noqa: E731
                                           ens.diameters, ens.weights)
    return str(jax.make_jaxpr(fn)(ens.state, params))


def _count(text, name):
    return text.count(f" {name}[") + text.count(f" {name} ")


def test_athermal_scene_draws_no_acceptance_random_numbers():
    cold = _sweep_jaxpr(thesis_scene(n=64, box=(3.0, 3.0, 5.0)))
    hot = _sweep_jaxpr(thesis_scene(n=64, box=(3.0, 3.0, 5.0), temperature=0.5))
    # random bits (hsjax.rng.bits reads each draw's key once, random_unwrap): the visiting order
    # (sort rounds) and trial moves; the hot scene adds one draw per member for the acceptance test
    # and a log.
    assert _count(cold, "random_unwrap") >= 2
    assert _count(hot, "random_unwrap") == _count(cold, "random_unwrap") + 1
    assert _count(cold, "log") == 0 and _count(hot, "log") >= 1


def test_scene_without_gravity_compiles_no_gravity():
    with_g = _sweep_jaxpr(thesis_scene(n=64, temperature=0.5))
    without = _sweep_jaxpr(Scene.create(64, (3.0, 3.0, 5.0), 0.3, gravity=False, temperature=0.5))
    # the gravity term multiplies by the per-sphere weights and gravity strength and reduces the
    # energy change; without gravity there is no weight table, no energy and no acceptance draw.
    assert _count(without, "random_unwrap") == _count(with_g, "random_unwrap") - 1
    assert _count(without, "mul") < _count(with_g, "mul")
    assert "log" not in without.split()


@pytest.mark.parametrize("all_pairs", [False, True], ids=["verlet", "all_pairs"])
def test_monodisperse_scene_has_no_per_sphere_contact_table(all_pairs):
    mono = _sweep_jaxpr(thesis_scene(n=64), all_pairs=all_pairs)
    poly = _sweep_jaxpr(Scene.create(64, (3.0, 3.0, 5.0), diameters=np.r_[np.full(32, 0.3), np.full(32, 0.25)]),
                        all_pairs=all_pairs)
    if not all_pairs:
        # the polydisperse list kernel gathers the neighbours' diameters inside the loop
        assert _count(poly, "gather") > _count(mono, "gather")
    else:
        # the list-free kernel builds a per-slot diameter table only when diameters differ: the
        # monodisperse one compares with one squared contact distance
        assert _count(poly, "concatenate") == _count(mono, "concatenate") + 1  # the diameter table
        assert _count(poly, "mul") > _count(mono, "mul")  # contact = (d_i + d_j) / 2, squared


def test_changing_traced_values_does_not_recompile():
    scene = thesis_scene(n=64)
    pos = initial.lattice(scene)[None]
    ens = run.make_ensemble(scene, pos)
    run.run_sweeps(ens, 5, chunk=5)
    before = run.TRACE_COUNTER["chunk"]
    for t_star, delta, g in [(0.0, 0.05, 1.0), (0.0, 0.03, 2.0), (0.0, 0.01, 0.5)]:
        # called within this iteration: the loop variables are the ones meant
        table_fn = lambda start, length: run.params_table(scene, 1, length, temperature=t_star,  # noqa: E731, B023
                                                          max_move=delta, gravity_strength=g)  # noqa: B023
        run.run_sweeps(ens, 5, chunk=5, table_fn=table_fn)
    # a new scene with other leaf values (same statics and shapes) reuses the compiled chunk too
    other = scene.replace(max_move=0.04, neighbour_skin=scene.neighbour_skin)
    run.run_sweeps(run.make_ensemble(other, pos, seed=3), 5, chunk=5)
    assert run.TRACE_COUNTER["chunk"] == before


def test_thermal_values_do_not_recompile():
    scene = thesis_scene(n=64, temperature=1.0)
    ens = run.make_ensemble(scene, initial.lattice(scene)[None])
    run.run_sweeps(ens, 5, chunk=5)
    before = run.TRACE_COUNTER["chunk"]
    for t_star in (0.5, 1e-6, 0.0, 1e3):
        run.run_sweeps(ens, 5, chunk=5,
                       table_fn=lambda s, l: run.params_table(scene, 1, l, temperature=t_star))  # noqa: E741, B023
    assert run.TRACE_COUNTER["chunk"] == before
