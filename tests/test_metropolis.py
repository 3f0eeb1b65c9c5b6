import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference_sweep import reference_sweep

from hsjax import initial, run, sequential
from hsjax import metropolis as mp
from hsjax import rng as rng_lib
from hsjax.scene import Scene, thesis_scene
from hsjax.state import default_params

# Tests share a few scene configurations (same statics, shapes, ensemble sizes and chunk length)
# so that the compiled chunk is reused: compilation, not sampling, dominates their time.
HOT = dict(n=120, temperature=0.2)
CHUNK = 10


def _batched_params(scene, batch=1, **changes):
    params = default_params(scene)._replace(**{k: jnp.asarray(v) for k, v in changes.items()})
    return jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (batch,) + jnp.shape(v)), params)


SCENES_F64 = {
    "slab_thermal": dict(n=60, box=(3.0, 3.0, 3.0), diameter=0.5, temperature=0.5, max_move=0.2),
    "slab_athermal": dict(n=60, box=(3.0, 3.0, 3.0), diameter=0.5, temperature=0.0, max_move=0.2),
    "walls_ceiling_poly": dict(n=50, box=(3.0, 3.2, 3.0), diameters=np.r_[np.full(10, 0.7), np.full(40, 0.4)],
                               periodic=(False, True, False), ceiling=2.8, temperature=1.5, max_move=0.15),
    "bulk": dict(n=64, box=(3.2, 3.2, 3.2), diameter=0.6, periodic=(True, True, True), gravity=False,
                 max_move=0.2),
}


@pytest.mark.parametrize("all_pairs", [False, True], ids=["verlet", "all_pairs"])
@pytest.mark.parametrize("name", sorted(SCENES_F64))
def test_kernel_matches_reference_trajectory(name, all_pairs, x64):
    spec = dict(SCENES_F64[name])
    n, box = spec.pop("n"), spec.pop("box")
    scene = Scene.create(n, box, dtype="float64", **spec)
    pos = initial.random_insertion(scene, 3)
    ens = run.make_ensemble(scene, pos[None], seed=5, all_pairs=all_pairs)
    assert (ens.spec.capacity == 0) == all_pairs
    state = ens.state
    params = _batched_params(scene)
    ref = pos.copy()
    total_accepted = 0
    for sweep in range(4):
        order, disp, log_u = mp.sweep_randomness(scene, ens.order_key, ens.member_keys[0], jnp.int32(sweep),
                                                 params.max_move[0])
        ref, accepted_ref = reference_sweep(scene, np.asarray(order), np.asarray(disp), np.asarray(log_u), ref)
        state, info = mp.ensemble_sweep(scene, ens.spec, ens.order_key, ens.member_keys, state, params,
                                        ens.diameters, ens.weights)
        assert int(info.accepted[0]) == accepted_ref
        assert np.array_equal(np.asarray(state.positions[0]), ref)
        total_accepted += accepted_ref
    assert total_accepted > 10  # the comparison exercised real moves
    assert initial.check_configuration(scene, ref)["overlaps"] == 0


def test_touching_allowed_closer_rejected():
    scene = Scene.create(2, (10.0, 10.0, 10.0), 1.0, gravity=False, max_move=0.5)
    pos = np.array([[5.0, 5.0, 0.5], [6.5, 5.0, 0.5]])
    ens = run.make_ensemble(scene, pos[None])
    params = _batched_params(scene)
    order = jnp.array([1, 0], jnp.int32)
    log_u = jnp.zeros((1, 2), jnp.float32)

    def move(dx):
        disp = jnp.zeros((1, 2, 3), jnp.float32).at[0, 0, 0].set(dx)  # first visited: sphere 1
        new, acc = sequential.ensemble_core(scene, order, disp, log_u, ens.state.positions, ens.state.active,
                                       ens.state.neighbours, ens.diameters, ens.weights, params)
        return np.asarray(new[0, 1]), int(acc[0])

    # Sphere 0 (visited second) makes a zero move, which is always accepted: counts include it.
    # float32 refuses gaps below the contact margin (rules.CONTACT_MARGIN: 2^-19 d in distance),
    # so that an accepted pair never overlaps when its coordinates are checked exactly.
    new, acc = move(-0.5 + 1e-5)  # a gap of 1e-5 d: accepted
    assert acc == 2 and new[0] == np.float32(6.5) + np.float32(-0.5 + 1e-5)
    new, acc = move(-0.5)  # exactly at contact in float32: inside the margin, refused
    assert acc == 1 and new[0] == 6.5
    new, acc = move(-0.5 + 1e-6)  # a gap of 1e-6 d: within the margin, refused
    assert acc == 1 and new[0] == 6.5
    new, acc = move(-0.5 - 1e-5)
    assert acc == 1 and new[0] == 6.5


def test_floor_contact_exact():
    scene = Scene.create(1, (3.0, 3.0, 3.0), 1.0, max_move=0.25)
    ens = run.make_ensemble(scene, np.array([[1.5, 1.5, 0.75]])[None])
    params = _batched_params(scene)
    order = jnp.array([0], jnp.int32)
    log_u = jnp.zeros((1, 1), jnp.float32)
    for dz, expected in ((-0.25, 1), (-0.2500001, 0)):
        disp = jnp.zeros((1, 1, 3), jnp.float32).at[0, 0, 2].set(dz)
        new, acc = sequential.ensemble_core(scene, order, disp, log_u, ens.state.positions, ens.state.active,
                                       ens.state.neighbours, ens.diameters, ens.weights, params)
        assert int(acc[0]) == expected
        assert float(new[0, 0, 2]) >= 0.5


@pytest.mark.parametrize("temperature, thermal", [(0.0, False), (1e-12, True), (0.0, True)])
def test_cold_never_accepts_uphill(temperature, thermal):
    scene = thesis_scene(n=120, temperature=temperature, thermal=thermal)
    pos = initial.random_insertion(scene, 1)
    ens = run.make_ensemble(scene, pos[None], seed=2)
    res = run.run_sweeps(ens, 40, chunk=CHUNK)
    energy = res.infos["potential_energy"][:, 0]
    assert np.all(np.diff(energy) <= 0)
    assert res.infos["accepted"].sum() > 0


def test_hot_accepts_almost_everything_in_a_dilute_gas():
    scene = Scene.create(10, (10.0, 10.0, 10.0), 0.3, temperature=1e6, max_move=0.1)
    pos = initial.random_insertion(scene, 1)
    res = run.run_sweeps(run.make_ensemble(scene, pos[None]), 50, chunk=50)
    rate = res.infos["accepted"].sum() / res.trial_moves
    assert rate > 0.97


def test_batch_equals_vmapped_single_and_member_alone():
    scene = thesis_scene(**HOT)
    starts = np.stack([initial.random_insertion(scene, s) for s in range(4)])
    ens = run.make_ensemble(scene, starts, seed=9)
    batch = run.run_sweeps(ens, 30, chunk=CHUNK).ensemble.state.positions
    for b in (0, 3):
        alone = run.make_ensemble(scene, starts[b:b + 1], order_key=ens.order_key,
                                  member_keys=ens.member_keys[b:b + 1])
        single = run.run_sweeps(alone, 30, chunk=CHUNK).ensemble.state.positions
        assert np.array_equal(np.asarray(single[0]), np.asarray(batch[b]))
    # vmap of the one-member kernel over members == the batch-minor ensemble kernel, one sweep
    params = _batched_params(scene, 4)
    st = ens.state

    def one(key, s, p, d, w):
        batched = jax.tree_util.tree_map(lambda v: v[None], (s, p, d, w))
        new, info = mp.sequential_sweep(scene, ens.order_key, key[None], *batched)
        return new.positions[0]

    vm = jax.vmap(one)(ens.member_keys, st, params, ens.diameters, ens.weights)
    together, _ = mp.sequential_sweep(scene, ens.order_key, ens.member_keys, st, params, ens.diameters,
                                      ens.weights)
    assert np.array_equal(np.asarray(vm), np.asarray(together.positions))


def test_same_seed_same_result_different_seed_different():
    scene = thesis_scene(**HOT)
    start = initial.random_insertion(scene, 0)[None]
    a = run.run_sweeps(run.make_ensemble(scene, start, seed=1), 20, chunk=CHUNK).ensemble.state.positions
    b = run.run_sweeps(run.make_ensemble(scene, start, seed=1), 20, chunk=CHUNK).ensemble.state.positions
    c = run.run_sweeps(run.make_ensemble(scene, start, seed=2), 20, chunk=CHUNK).ensemble.state.positions
    assert np.array_equal(np.asarray(a), np.asarray(b))
    assert not np.array_equal(np.asarray(a), np.asarray(c))


def test_independent_orders_option_differs_but_is_valid():
    scene = thesis_scene(**HOT)
    starts = np.stack([initial.random_insertion(scene, s) for s in range(4)])
    shared = run.make_ensemble(scene, starts, seed=4)
    indep = run.make_ensemble(scene, starts, seed=4, independent_orders=True)
    a = np.asarray(run.run_sweeps(shared, 10, chunk=CHUNK).ensemble.state.positions)
    b = np.asarray(run.run_sweeps(indep, 10, chunk=CHUNK).ensemble.state.positions)
    assert not np.array_equal(a, b)
    for member in b:
        assert initial.check_configuration(scene, member)["overlaps"] == 0


@pytest.mark.parametrize("strategy", ["sequential", "checkerboard"])
def test_no_overlaps_and_inside_after_runs(strategy):
    cases = [
        thesis_scene(n=120, strategy=strategy, temperature=0.3),
        Scene.create(200, (3.0, 3.0, 4.0), diameters=np.r_[np.full(20, 0.6), np.full(180, 0.3)],
                     periodic=(False, True, False), ceiling=3.5, temperature=0.5, strategy=strategy,
                     max_move=0.1),
    ]
    for scene in cases:
        starts = np.stack([initial.random_insertion(scene, s) for s in range(4)])
        res = run.run_sweeps(run.make_ensemble(scene, starts, seed=3), 60, chunk=CHUNK)
        assert res.infos["accepted"].sum() > 0
        assert np.all(res.infos["accepted"] <= res.infos["attempted"])
        for member in np.asarray(res.ensemble.state.positions):
            report = initial.check_configuration(scene, member, tolerance=1e-6)
            assert report["overlaps"] == 0 and report["outside"] == 0 and report["nonfinite"] == 0


def test_permutation_is_uniform():
    # all 24 orders of 4 items should appear equally often (chi-square, 23 dof)
    keys = jax.random.split(jax.random.key(0), 24000)
    perms = np.asarray(jax.vmap(lambda k: rng_lib.permutation(k, 4))(keys))
    codes = perms @ np.array([64, 16, 4, 1])
    _, counts = np.unique(codes, return_counts=True)
    assert len(counts) == 24
    chi2 = np.sum((counts - 1000.0) ** 2 / 1000.0)
    assert chi2 < 49.7  # 99.9 % quantile of chi-square with 23 dof
    big = np.asarray(rng_lib.permutation(jax.random.key(1), 1000))
    assert np.array_equal(np.sort(big), np.arange(1000))


def test_own_threefry_bits_are_jax_bits():
    """rng.bits (the 20-round Threefry written as plain uint32 vector code) gives bit for bit what
    jax.random.bits gives with JAX's default partitionable layout, eager and jitted, for odd,
    multi-axis and empty shapes; and it does not change when a program turns that layout off."""
    for seed in (0, 7, 2**31 + 5):
        key = rng_lib.stream(jax.random.key(seed), 123, rng_lib.STREAM_TRIAL)
        for shape in [(1,), (7,), (1000,), (1000, 2), (333, 3), (3, 5, 7), (0,)]:
            with jax.threefry_partitionable(True):
                expected = np.asarray(jax.random.bits(key, shape, jnp.uint32))
            own = np.asarray(rng_lib.bits(key, shape))
            assert own.dtype == np.uint32 and own.shape == shape
            assert np.array_equal(own, expected), (seed, shape)
        jitted = np.asarray(jax.jit(lambda k: rng_lib.bits(k, (1000, 2)))(key))
        assert np.array_equal(jitted, np.asarray(rng_lib.bits(key, (1000, 2))))
        with jax.threefry_partitionable(False):
            legacy_layout = np.asarray(jax.random.bits(key, (999,), jnp.uint32))
            unchanged = np.asarray(rng_lib.bits(key, (999,)))
        assert np.array_equal(unchanged, np.asarray(rng_lib.bits(key, (999,))))
        assert not np.array_equal(legacy_layout, unchanged)  # the flag does change JAX's own bits
    # the own cipher is what runs (not a fallback to JAX's primitive)
    assert "threefry2x32" not in str(jax.make_jaxpr(lambda k: rng_lib.bits(k, (8,)))(jax.random.key(0)))
    # a key of another implementation falls back to jax.random.bits
    rbg = jax.random.key(3, impl="rbg")
    assert np.array_equal(np.asarray(rng_lib.bits(rbg, (10,))), np.asarray(jax.random.bits(rbg, (10,), jnp.uint32)))


@pytest.mark.parametrize("poly", [False, True], ids=["mono", "padded_poly"])
def test_all_pairs_kernel_equals_verlet_kernel_bit_for_bit(poly):
    """The list-free kernel and the Verlet-list kernel make the same decisions on the same random
    numbers: an ensemble (with inactive padding slots when poly) gives identical trajectories."""
    n, batch = 90, 3
    if poly:
        diam = np.r_[0.6, np.full(n - 1, 0.35)]
        scene = Scene.create(n, (3.0, 3.0, 6.0), diameters=diam, max_move=0.05, temperature=0.3)
        small = Scene.create(n, (3.0, 3.0, 6.0), 0.35, max_move=0.1)
        pos = np.stack([initial.random_insertion(small, s) for s in range(batch)])
        active = np.ones((batch, n), bool)
        active[1, 60:] = False  # a padded member: inactive slots never move and never collide
        member_diam = np.broadcast_to(diam, (batch, n)).copy()
        member_diam[2] = 0.35  # a member with its own (smaller) diameters
        kwargs = dict(active=active, diameters=member_diam)
    else:
        scene = Scene.create(n, (3.0, 3.0, 6.0), 0.4, max_move=0.1)
        pos = np.stack([initial.random_insertion(scene, s) for s in range(batch)])
        kwargs = {}
    runs = {}
    for all_pairs in (False, True):
        ens = run.make_ensemble(scene, pos, seed=11, all_pairs=all_pairs, **kwargs)
        out = run.run_sweeps(ens, 40, chunk=20)
        runs[all_pairs] = out
    verlet, dense = runs[False], runs[True]
    # the list path really updated its lists on the way (whole rebuilds or re-registered rows)
    assert np.asarray(verlet.infos["rebuilt"]).any() or np.asarray(verlet.infos["reregistered"]).any()
    assert not np.asarray(dense.infos["rebuilt"]).any()
    np.testing.assert_array_equal(np.asarray(dense.ensemble.state.positions),
                                  np.asarray(verlet.ensemble.state.positions))
    np.testing.assert_array_equal(np.asarray(dense.infos["accepted"]), np.asarray(verlet.infos["accepted"]))
    if poly:  # the padding slots stayed where they were
        np.testing.assert_array_equal(np.asarray(dense.ensemble.state.positions)[1, 60:],
                                      np.asarray(pos[1, 60:], np.float32))
