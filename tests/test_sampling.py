"""Samples recorded inside the scan, and random numbers drawn ahead for blocks of sweeps.

* ``protocols.sample`` records the positions from inside its jitted chunks, whose length is no
  longer ``every``: the samples, their sweeps and the final state (positions and sweep counter)
  equal those of the simple loop it replaced (one chunk of ``every`` sweeps per record, recorded
  on the host), for every = 1, 3, 7, chunks that do and do not divide the sweeps, and
  equilibrations that do and do not fill whole blocks of ``every``; with an equilibration of
  whole blocks they also equal a loop of one-sweep chunks.
* A chunk that draws its random numbers ahead (``draw_block``) makes bit for bit the chunk that
  draws them in each sweep, with the all-pairs kernel, a Verlet list that is rebuilt, float64,
  polydisperse spheres, a monitor that freezes members and frozen surplus sweeps.
* A sample interrupted after any chunk and resumed from its position gives the same samples, and
  so does a run (``hsjax run``) interrupted inside its sample and resumed from its checkpoint.
"""

from __future__ import annotations

import json
import types

import jax
import numpy as np
import pytest

from hsjax import config, initial, jobs, protocols, run
from hsjax.scene import Scene


def _scene(**kw):
    return Scene.create(8, (1.5, 1.5, 4.0), 0.4, temperature=kw.pop("temperature", 0.5), **kw)


@pytest.fixture(scope="module")
def ens():
    scene = _scene()
    starts = np.stack([initial.random_insertion(scene, s) for s in (1, 2)])
    return run.make_ensemble(scene, starts, seed=9)


def _old_sample(ens, sweeps, equilibrate, every):
    """The sampling loop as it was: chunks of ``every`` sweeps, a record after each (host side)."""
    samples, at = [], []
    if equilibrate:
        ens = run.run_sweeps(ens, equilibrate, chunk=min(every, equilibrate)).ensemble

    def record(e, done, infos, m):
        samples.append(np.asarray(e.state.positions))
        at.append(equilibrate + done)

    res = run.run_sweeps(ens, sweeps, chunk=every, callback=record)
    return res.ensemble, np.stack(samples, axis=1), np.asarray(at), res.infos


def _one_sweep_sample(ens, sweeps, equilibrate, every):
    """Samples of a loop of one-sweep chunks: the positions after sweeps every, 2 every, ... and at
    the end."""
    wanted = set(range(every, sweeps + 1, every)) | {sweeps}
    samples = []
    if equilibrate:
        ens = run.run_sweeps(ens, equilibrate, chunk=1).ensemble

    def record(e, done, infos, m):
        if done in wanted:
            samples.append(np.asarray(e.state.positions))

    run.run_sweeps(ens, sweeps, chunk=1, callback=record)
    return np.stack(samples, axis=1)


# (every, sweeps, equilibrate, chunk): chunks dividing the sweeps or not, the automatic chunk, and
# equilibrations of whole blocks of `every` or not
CASES = [(1, 10, 0, 4), (3, 20, 5, None), (3, 18, 6, 9), (7, 30, 10, 14), (7, 28, 3, 28)]


@pytest.mark.parametrize("every, sweeps, equilibrate, chunk", CASES)
def test_in_scan_samples_equal_the_old_loop(ens, every, sweeps, equilibrate, chunk):
    old_ens, old_samples, old_at, old_infos = _old_sample(ens, sweeps, equilibrate, every)
    res, samples, at = protocols.sample(ens, sweeps, equilibrate=equilibrate, every=every, chunk=chunk)
    assert samples.shape == (2, -(-sweeps // every), 8, 3)
    assert np.array_equal(samples, old_samples)
    assert at.tolist() == old_at.tolist()
    assert at[-1] == equilibrate + sweeps and np.all(np.diff(at) > 0)
    final, old_final = res.ensemble.state, old_ens.state
    assert np.array_equal(np.asarray(final.positions), np.asarray(old_final.positions))
    assert np.array_equal(np.asarray(final.sweep), np.asarray(old_final.sweep))  # what follows is the same
    for key, values in old_infos.items():
        assert np.array_equal(res.infos[key][equilibrate:], values), key
    if equilibrate % every == 0:  # no frozen padding of the equilibration: the one-sweep loop agrees
        assert np.array_equal(samples, _one_sweep_sample(ens, sweeps, equilibrate, every))


def _same(a, b):
    return all(np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
               for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


# (draw_block, record_every): one block for the chunk, blocks dividing it, records of several
# blocks, blocks of several records
DRAWS = [(12, None), (4, None), (2, 3), (6, 3)]


# float64 polydisperse (18 s) goes behind the marker; the two others keep draw-ahead bit-identity in the default suite
@pytest.mark.parametrize("kind", ["all pairs", "verlet + monitor",
                                  pytest.param("float64 polydisperse", marks=pytest.mark.slow)])
def test_draw_ahead_is_bit_identical(x64, kind):
    """Chunks with random numbers drawn ahead, with and without records, equal the chunk drawing in
    each sweep (the simple path), and the records are the positions after every E-th sweep. Every
    way of nesting blocks and records runs on the first scene; the others, which take other
    kernel paths (a Verlet list that is kept up, a monitor that freezes members, float64 draws,
    per-sphere diameters), run one of them."""
    monitor = mstate = None
    if kind == "all pairs":
        scene, all_pairs, draws = _scene(), None, DRAWS
    elif kind == "verlet + monitor":  # an athermal pour: the list is rebuilt, members converge
        scene, all_pairs, draws = Scene.create(8, (1.5, 1.5, 4.0), 0.4), False, [(6, 3)]
        monitor, mstate = protocols.pour_monitor(scene, window=3, tolerance=1e-3, max_sweeps=6, batch=2)
    else:
        scene = Scene.create(8, (1.5, 1.5, 4.0), diameters=[0.3, 0.4] * 4, temperature=0.3, dtype="float64")
        all_pairs, draws = False, [(6, 3)]
    starts = np.stack([initial.random_insertion(scene, s) for s in (3, 4)])
    e = run.make_ensemble(scene, starts, seed=5, all_pairs=all_pairs)
    frozen = np.zeros((12, 2), bool)
    frozen[10:] = True  # surplus sweeps at the end of a chunk
    frozen[2:5, 1] = True  # a member frozen for a while
    table = run.member_table(e, 12, frozen=frozen)
    reference = run.run_chunk(e, table, monitor, mstate, draw_block=1)
    if kind == "verlet + monitor":
        upkept = np.asarray(reference[2].rebuilt).any() or np.asarray(reference[2].reregistered).any()
        assert upkept and np.asarray(reference[1].converged).any()
    every_sweep = None
    if kind == "all pairs":
        every_sweep = np.asarray(run.run_chunk(e, table, draw_block=1, record_every=1)[3])
        assert _same(reference[0].positions, every_sweep[-1])
    for draw_block, record_every in draws:
        out = run.run_chunk(e, table, monitor, mstate, draw_block=draw_block, record_every=record_every)
        assert _same(reference, out[:3]), (draw_block, record_every)
        if record_every is not None and every_sweep is not None:
            assert np.array_equal(np.asarray(out[3]), every_sweep[record_every - 1::record_every])


def test_resumed_sample_gives_the_same_samples(ens):
    _, whole, whole_at = protocols.sample(ens, 20, equilibrate=7, every=3, chunk=6)
    for stop_after in (1, 2, 4, 6):  # inside the equilibration, at its end, inside the sampling, at the end
        positions = []

        def stop(e, infos, position, positions=positions, stop_after=stop_after):
            positions.append((e, position))
            if len(positions) == stop_after:
                raise KeyboardInterrupt

        with pytest.raises(KeyboardInterrupt):
            protocols.sample(ens, 20, equilibrate=7, every=3, chunk=6, on_chunk=stop)
        e, position = positions[-1]
        _, resumed, at = protocols.sample(e, 20, equilibrate=7, every=3, chunk=6, resume=position)
        assert np.array_equal(resumed, whole) and at.tolist() == whole_at.tolist(), stop_after


def test_resume_from_a_position_of_one_record_per_entry(ens):
    """A position written when each chunk made one record ((B, N, 3) entries) still resumes."""
    _, whole, _ = protocols.sample(ens, 12, every=3, chunk=6)
    seen = []
    with pytest.raises(KeyboardInterrupt):
        protocols.sample(ens, 12, every=3, chunk=6,
                         on_chunk=lambda e, i, p: seen.append((e, p)) or (_ for _ in ()).throw(KeyboardInterrupt))
    e, position = seen[0]
    position = dict(position, samples=[s for chunk in position["samples"] for s in np.swapaxes(chunk, 0, 1)])
    assert position["samples"][0].ndim == 3
    _, resumed, _ = protocols.sample(e, 12, every=3, chunk=6, resume=position)
    assert np.array_equal(resumed, whole)


def test_default_chunks_are_sized_for_throughput(ens):
    eq_chunk, chunk = protocols.sample_chunks(ens, 10**6, 5, 10**5)
    assert chunk % 5 == 0
    assert ens.size * 8 * chunk >= protocols.SAMPLE_CHUNK_TRIALS  # a long chunk, not `every`
    assert protocols.sample_chunks(ens, 2 * 10**6, 5)[1] == chunk  # one compilation for long runs
    assert protocols.sample_chunks(ens, 12, 5) == (1, 15)  # no longer than the run needs
    assert eq_chunk * ens.size * 8 >= protocols.SAMPLE_CHUNK_TRIALS
    # the chunk reads only the sizes: a stand-in ensemble of 1000 spheres (no lists to build)
    big = types.SimpleNamespace(size=1, scene=Scene.create(1000, (3.0, 3.0, 5.0), 0.3))
    _, big_chunk = protocols.sample_chunks(big, 10**6, 1)
    assert big_chunk * 1000 * 3 * 4 <= protocols.SAMPLE_CHUNK_BYTES


def test_sample_chunk_validation(ens):
    with pytest.raises(ValueError, match="^chunk: expected a multiple of every = 3"):
        protocols.sample(ens, 10, every=3, chunk=4)
    with pytest.raises(config.ConfigError, match=r"protocol\[0\]\.chunk: must be a multiple of protocol\[0\]\.every"):
        config.parse_config(dict(n=8, box=[1.5, 1.5, 4.0], diameter=0.4,
                                 protocol=[{"kind": "sample", "sweeps": 10, "every": 3, "chunk": 4}]))
    with pytest.raises(ValueError, match="^record_every: expected an integer >= 1"):
        run.run_sweeps(ens, 10, chunk=4, record_every=0)
    with pytest.raises(ValueError, match="^chunk: must be a multiple of record_every = 3"):
        run.run_sweeps(ens, 10, chunk=4, record_every=3)


SAMPLE_RUN = """
n = 8
box = [1.5, 1.5, 4.0]
diameter = 0.4
thermal = true
temperature = 0.5
replicas = 2
seed = 4

[[protocol]]
kind = "sample"
sweeps = 40
equilibrate = 5
every = 4
chunk = 8
"""


def test_run_interrupted_inside_its_sample_resumes_bit_identically(tmp_path):
    path = tmp_path / "sample.toml"
    path.write_text(SAMPLE_RUN)
    spec = config.load_scene_file(str(path))
    jobs.execute(spec, str(tmp_path / "whole"), progress=False)
    chunks = []

    def hook(job):
        chunks.append(job.done)
        if len(chunks) == 3:  # one equilibration chunk and two of sampling
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        jobs.execute(spec, str(tmp_path / "cut"), progress=False, checkpoint_every=1, chunk_hook=hook)
    assert json.loads((tmp_path / "cut" / "progress.json").read_text())["checkpoint"]["sweeps"] == chunks[-1]
    jobs.resume(str(tmp_path / "cut"), progress=False)
    for name in ("samples.npz", "final.npz"):
        with np.load(tmp_path / "whole" / name) as a, np.load(tmp_path / "cut" / name) as b:
            assert sorted(a.files) == sorted(b.files)
            for key in a.files:
                assert np.array_equal(a[key], b[key]), (name, key)
    assert (tmp_path / "whole" / "trace.csv").read_text() == (tmp_path / "cut" / "trace.csv").read_text()
    with np.load(tmp_path / "whole" / "samples.npz") as samples:
        assert samples["positions"].shape == (2, 10, 8, 3) and samples["sweeps"].tolist()[:2] == [9, 13]
