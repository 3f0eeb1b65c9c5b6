import numpy as np
import pytest

from hsjax import initial, protocols, run
from hsjax.scene import thesis_scene


def test_forced_overflow_reallocates_and_gives_identical_physics():
    scene = thesis_scene(n=120, temperature=0.2)  # the statics of test_metropolis.HOT: cached compile
    start = initial.random_insertion(scene, 5)[None]
    ample = run.make_ensemble(scene, start, seed=2)
    reference = run.run_sweeps(ample, 40, chunk=10)
    tight = run.make_ensemble(scene, start, seed=2)
    small = tight.spec._replace(capacity=4)

    from hsjax import metropolis as mp

    state, _ = mp.ensemble_init(scene, start, spec=small)
    tight.state, tight.spec = state, small
    result = run.run_sweeps(tight, 40, chunk=10)
    assert result.reruns >= 1
    assert result.ensemble.spec.capacity > 4
    assert np.array_equal(np.asarray(result.ensemble.state.positions),
                          np.asarray(reference.ensemble.state.positions))
    for key in ("accepted", "potential_energy"):
        assert np.array_equal(result.infos[key], reference.infos[key])


def test_trace_records_and_counts():
    scene = thesis_scene(n=120)
    ens = run.make_ensemble(scene, initial.random_insertion(scene, 1)[None])
    res = run.run_sweeps(ens, 25, chunk=10)  # not a multiple of the chunk: surplus is frozen
    assert res.sweeps == 25 and res.infos["accepted"].shape == (25, 1)
    assert int(res.ensemble.state.sweep[0]) == 30  # the frozen surplus still advances the counter
    assert res.trial_moves == 25 * 120
    assert np.all(res.infos["z_min"] >= 0.15 - 1e-6) and np.all(res.infos["z_max"] >= res.infos["z_min"])


def test_pour_members_converge_on_their_own():
    scene = thesis_scene(n=150)
    starts = np.stack([initial.random_insertion(scene, s) for s in range(3)])
    ens = run.make_ensemble(scene, starts, seed=1)
    result = protocols.pour(ens, window=50, tolerance=5e-3, max_sweeps=3000)
    assert result.converged.all()
    assert len(set(result.passes.tolist())) > 1  # each member its own pass count
    energy = result.run.infos["potential_energy"]
    assert np.all(np.diff(energy, axis=0) <= 0)  # athermal: never uphill
    # a converged member is frozen: its energy no longer changes after its pass count
    for b, passes in enumerate(result.passes):
        tail = energy[passes:, b]
        assert np.all(tail == tail[0]) if len(tail) else True


def test_thesis_criterion_runs_and_fires():
    scene = thesis_scene(n=150)
    ens = run.make_ensemble(scene, initial.random_insertion(scene, 2)[None], seed=1)
    result = protocols.pour(ens, criterion="thesis", eps=1e-2, max_sweeps=5000)
    assert result.converged[0]
    assert result.passes[0] % 100 == 0 and result.passes[0] >= 100


def test_pour_rejects_scene_without_gravity():
    from hsjax.scene import Scene

    scene = Scene.create(10, (3.0, 3.0, 3.0), 0.3, gravity=False)
    ens = run.make_ensemble(scene, initial.lattice(scene)[None])
    with pytest.raises(ValueError, match="^pour: the scene needs gravity"):
        protocols.pour(ens)


def test_sample_collects_configurations():
    scene = thesis_scene(n=120, temperature=0.5)
    ens = run.make_ensemble(scene, initial.random_insertion(scene, 3)[None])
    res, samples, sweeps = protocols.sample(ens, 30, equilibrate=10, every=10)
    assert samples.shape == (1, 3, 120, 3)
    assert sweeps.tolist() == [20, 30, 40]
    assert not np.array_equal(samples[0, 0], samples[0, 2])
