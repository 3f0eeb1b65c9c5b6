"""Ensembles across devices and processes give exactly the one-device run.

Members never interact, so splitting the member axis must not change a single bit: every check
below is exact equality with the one-process, one-device run of the same ensemble (same scene
file, seed, keys and start configurations). Device counts other than one are made in
subprocesses (``XLA_FLAGS=--xla_force_host_platform_device_count=2`` must be set before JAX is
imported; two processes need their own runtimes), each with a timeout so a hang fails the test.
"""

import json
import os
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from hsjax import config, jobs, parallel, protocols, rng, run

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BATCH = 4
SWEEPS = 20  # one chunk of 20: one compilation per program

SCENE = """\
n = 32
box = [1.5, 1.5, 3.0]
diameter = 0.3
seed = 3
strategy = "{strategy}"
neighbour_list = "verlet"  # N = 32 would get the list-free kernel; the lists' sharding is checked
[init]
method = "random"
[[protocol]]
kind = "pour"
criterion = "passes"
max_sweeps = {sweeps}
chunk = {sweeps}
"""


def _scene_file(folder, strategy):
    path = os.path.join(str(folder), f"{strategy}.toml")
    with open(path, "w") as f:
        f.write(SCENE.format(strategy=strategy, sweeps=SWEEPS))
    return path


def global_ensemble(path, batch):
    """The ensemble ``hsjax run PATH --replicas batch`` builds (see hsjax.jobs.execute)."""
    spec = config.load_scene_file(path)
    order_key, member_keys, init_keys = rng.ensemble_keys(spec.seed, batch)
    starts = np.stack([jobs.initial_positions(spec.scene, spec.init, init_keys[b]) for b in range(batch)])
    return run.make_ensemble(spec.scene, starts, order_key=order_key, member_keys=member_keys), spec


def _env(devices):
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("XLA_FLAGS", None)
    if devices > 1:
        env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    return env


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    path = tmp_path_factory.mktemp("parallel")
    for strategy in ("sequential", "checkerboard"):
        _scene_file(path, strategy)
    return path


def _free_port():
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def launched(folder):
    """Start every subprocess at once (they and the parent's reference share the two cores).

    ``sharded``: one process with two CPU devices running SHARDED; ``workers``: the launcher as
    two processes of one distributed runtime, one CPU device each.
    """
    script = os.path.join(folder, "sharded.py")
    with open(script, "w") as f:
        f.write(SHARDED)
    out_a = os.path.join(folder, "sharded.npz")
    out_b = os.path.join(folder, "pour.npz")
    pipes = dict(cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sharded = subprocess.Popen([sys.executable, script, os.path.abspath(__file__), str(folder), out_a],
                               env=_env(2), **pipes)
    port = _free_port()
    launcher = os.path.join(ROOT, "experiments", "distributed_pour.py")
    workers = [subprocess.Popen([sys.executable, launcher, os.path.join(folder, "sequential.toml"),
                                 "--replicas", str(BATCH), "--out", out_b, "--coordinator", f"localhost:{port}",
                                 "--num-processes", "2", "--process-id", str(p), "--init-timeout", "120"],
                                env=_env(1), **pipes)
               for p in range(2)]
    yield dict(sharded=sharded, workers=workers, out_a=out_a, out_b=out_b)
    for proc in [sharded] + workers:  # a failed test must not leave them running
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _wait(procs, timeout):
    """stderr of each process; fails (and kills them) on a hang or a non-zero exit."""
    logs = []
    try:
        for proc in procs:
            logs.append(proc.communicate(timeout=timeout)[1])
    except subprocess.TimeoutExpired:
        for proc in procs:
            proc.kill()
        pytest.fail(f"a subprocess hung for {timeout} s")
    for proc, err in zip(procs, logs):
        assert proc.returncode == 0, err[-4000:]
    return logs


@pytest.fixture(scope="module")
def reference(folder, launched):
    """One process, one device: the pour (sequential) and a plain run (checkerboard)."""
    ens, spec = global_ensemble(os.path.join(folder, "sequential.toml"), BATCH)
    poured = protocols.pour(ens, **spec.protocols[0].options)
    cb, _ = global_ensemble(os.path.join(folder, "checkerboard.toml"), BATCH)
    ran = run.run_sweeps(cb, SWEEPS, chunk=SWEEPS)
    return dict(positions=np.asarray(poured.run.ensemble.state.positions),
                energy=poured.run.infos["potential_energy"], accepted=poured.run.infos["accepted"],
                passes=poured.passes, final_energy=protocols.member_energies(poured.run.ensemble),
                cb_positions=np.asarray(ran.ensemble.state.positions),
                cb_energy=ran.infos["potential_energy"], cb_accepted=ran.infos["accepted"],
                samples=protocols.sample(ens, 12, every=3, chunk=6)[1])


# Runs with two CPU devices; writes what it saw to OUT (npz) and the checks to OUT.json.
SHARDED = textwrap.dedent("""
    import json, os, sys
    import jax, numpy as np
    sys.path.insert(0, os.path.dirname(sys.argv[1]))
    from test_parallel import global_ensemble, SWEEPS, BATCH
    from hsjax import parallel, protocols, run
    folder, out = sys.argv[2], sys.argv[3]
    checks = dict(devices=jax.device_count())
    ens, spec = global_ensemble(os.path.join(folder, "sequential.toml"), BATCH)
    sharded = parallel.shard_ensemble(ens)
    poured = protocols.pour(sharded, **spec.protocols[0].options)
    final = poured.run.ensemble
    def spec_of(a):
        return [list(a.sharding.spec), len(a.sharding.device_set), [s.data.shape[0] for s in a.addressable_shards]]
    checks["positions"] = spec_of(final.state.positions)
    checks["neighbours"] = spec_of(final.state.neighbours)
    checks["monitor"] = spec_of(poured.run.monitor_state.passes)
    monitor, mstate = protocols.pour_monitor(spec.scene, criterion="passes", max_sweeps=SWEEPS, batch=BATCH)
    checks["collectives_pour"] = parallel.chunk_collectives(sharded, SWEEPS, monitor, mstate)
    samples = protocols.sample(sharded, 12, every=3, chunk=6)[1]  # records made inside the sharded scan
    try:
        parallel.shard_ensemble(run.select_members(ens, [0, 1, 2]))
        checks["odd_error"] = ""
    except ValueError as exc:
        checks["odd_error"] = str(exc)
    padded = parallel.shard_ensemble(run.select_members(ens, [0, 1, 2]), pad=True)
    checks["padded_size"] = padded.size
    pad_pour = protocols.pour(padded, **spec.protocols[0].options)
    back = parallel.unshard_ensemble(pad_pour.run.ensemble, 3)
    checks["unsharded"] = [back.size, back.sharding is None, len(back.state.positions.sharding.device_set)]
    cb, _ = global_ensemble(os.path.join(folder, "checkerboard.toml"), BATCH)
    dist = parallel.run_distributed(cb, SWEEPS, chunk=SWEEPS)
    checks["cb_positions"] = spec_of(dist.local.ensemble.state.positions)
    checks["collectives_cb"] = parallel.chunk_collectives(dist.local.ensemble, SWEEPS)
    checks["process_count"] = jax.process_count()
    # the detector does see a cross-device sum (so the empty lists above mean something)
    x = jax.device_put(np.arange(4.0), sharded.sharding)
    checks["collectives_sum"] = parallel.hlo_collectives(jax.jit(lambda v: v.sum()).lower(x).compile().as_text())
    np.savez(out, positions=np.asarray(final.state.positions), energy=poured.run.infos["potential_energy"],
             accepted=poured.run.infos["accepted"], passes=poured.passes,
             pad_positions=np.asarray(pad_pour.run.ensemble.state.positions),
             back_positions=np.asarray(back.state.positions),
             cb_positions=dist.positions, cb_energy=dist.infos["potential_energy"],
             cb_accepted=dist.infos["accepted"], samples=samples)
    with open(out + ".json", "w") as f:
        json.dump(checks, f)
""")


def test_sharded_over_two_devices_is_bit_identical_and_stays_sharded(reference, launched):
    _wait([launched["sharded"]], timeout=400)
    out = launched["out_a"]
    got = np.load(out)
    with open(out + ".json") as f:
        checks = json.load(f)
    assert checks["devices"] == 2 and checks["process_count"] == 1
    # every per-member output lives on both devices, two members each
    for name in ("positions", "neighbours", "monitor", "cb_positions"):
        assert checks[name] == [["members"], 2, [2, 2]], (name, checks[name])
    # and the compiled chunk moves nothing between devices
    assert checks["collectives_pour"] == [] and checks["collectives_cb"] == []
    assert "all-reduce" in checks["collectives_sum"]
    assert "B = 3" in checks["odd_error"] and "pad=True" in checks["odd_error"]
    assert checks["padded_size"] == 4
    for key in ("positions", "energy", "accepted", "passes", "cb_positions", "cb_energy", "cb_accepted",
                "samples"):
        assert np.array_equal(got[key], reference[key]), key
    # padding with a duplicate leaves the real members untouched
    assert np.array_equal(got["pad_positions"][:3], reference["positions"][:3])
    assert np.array_equal(got["pad_positions"][3], reference["positions"][2])
    assert checks["unsharded"] == [3, True, 1]
    assert np.array_equal(got["back_positions"], reference["positions"][:3])
    # the runs moved spheres (so equality is not trivially of start configurations)
    assert reference["accepted"].sum() > 0 and reference["cb_accepted"].sum() > 0


def test_two_processes_split_one_ensemble_exactly(reference, launched):
    logs = _wait(launched["workers"], timeout=400)
    out = launched["out_b"]
    # each process reports its own block from the runtime's process_index / process_count
    assert "process 0/2: members [0]..[1]" in logs[0] and "process 1/2: members [2]..[3]" in logs[1]
    got = np.load(out)
    assert got["process_members"].tolist() == [2, 2]
    assert np.array_equal(got["positions"], reference["positions"])
    assert np.array_equal(got["passes"], reference["passes"])
    assert np.array_equal(got["energy"], reference["final_energy"])


def test_process_members_cover_each_member_once():
    for batch in (1, 4, 5, 17):
        for count in (1, 2, 3):
            for local in (1, 2):
                blocks = [parallel.process_members(batch, process_index=p, process_count=count,
                                                   local_device_count=local) for p in range(count)]
                slots = {s for _, s in blocks}
                assert len(slots) == 1
                (slot,) = slots
                assert slot % local == 0 and slot * count >= batch > (slot - local) * count
                joined = np.concatenate([m for m, _ in blocks])
                assert joined.tolist() == list(range(batch))
                for p, (m, _) in enumerate(blocks):  # slot s of process p is member p * slots + s
                    assert np.array_equal(m, p * slot + np.arange(m.size))


def test_gather_keeps_dtypes_and_drops_padding():
    # one process: the gather is the identity on the real members, float64 kept without x64
    tree = dict(x=np.arange(6.0).reshape(3, 2) / 3.0, flag=np.asarray([True, False, True]))
    got = parallel.gather_members(tree, 2)
    assert got["x"].dtype == np.float64 and np.array_equal(got["x"], tree["x"][:2])
    assert np.array_equal(got["flag"], tree["flag"][:2])
    trace = parallel.gather_members(dict(e=np.ones((4, 3))), 3, axis=1)
    assert trace["e"].shape == (4, 3)


def test_bad_arguments_name_the_parameter():
    with pytest.raises(ValueError, match="batch"):
        parallel.process_members(0, process_index=0, process_count=1)
    with pytest.raises(ValueError, match="process_index"):
        parallel.process_members(4, process_index=2, process_count=2)
    with pytest.raises(ValueError, match="devices"):
        parallel.member_mesh([])
