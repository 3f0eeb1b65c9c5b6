"""Checkpoints: round trip, Ctrl-C and kill -9 then resume bit-identically, corrupt or foreign
checkpoints refused, and the run's GSD / XYZ outputs read back with their own readers.

The scene is the one of test_protocols (N = 120, thermal, two members, chunks of 50 sweeps), so
the kernels compiled there are reused when both files run together.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from typing import NamedTuple

import jax
import numpy as np
import pytest

from hsjax import checkpoint, jobs
from hsjax.cli import main
from hsjax.config import load_scene_file
from hsjax.io import OutputError

SCENE = """
n = 120
box = [1.2, 1.2, 4.5]
diameter = 0.3
thermal = true
seed = 3
replicas = 2

[[protocol]]
kind = "pour"
window = 50
tolerance = 0.005
max_sweeps = 300
chunk = 50

[[protocol]]
kind = "shake"
cycles = 2
passes = 50
chunk = 50

[[protocol]]
kind = "anneal"
schedule = {kind = "stages", temperatures = [0.5, 0.0], lengths = [100, 50]}
chunk = 50

[[protocol]]
kind = "sample"
sweeps = 100
every = 50
"""

# One long anneal: the run a subprocess makes and is killed in (it never gets near its end).
KILL_SCENE = """
n = 120
box = [1.2, 1.2, 4.5]
diameter = 0.3
thermal = true
seed = 5
replicas = 2

[[protocol]]
kind = "anneal"
schedule = "constant:value=0.4,sweeps=100000"
chunk = 50
"""


def _write(folder, name, text):
    path = folder / name
    path.write_text(text)
    return path


def _same_run(a, b):
    with np.load(a / "final.npz") as x, np.load(b / "final.npz") as y:
        assert np.array_equal(x["positions"], y["positions"])
    assert (a / "trace.csv").read_text() == (b / "trace.csv").read_text()
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    assert sa["protocols"] == sb["protocols"] and sa["sweeps"] == sb["sweeps"]
    assert sa["trial_moves"] == sb["trial_moves"]


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return tmp_path_factory.mktemp("ckpt")


@pytest.fixture(scope="module")
def reference(folder):
    spec = load_scene_file(_write(folder, "scene.toml", SCENE))
    out = folder / "reference"
    summary = jobs.execute(spec, str(out), progress=False)
    return spec, out, summary


class _Pair(NamedTuple):
    a: object
    b: object


def test_checkpointer_round_trip(tmp_path):
    keys = jax.random.split(jax.random.key(3), 4)
    tree = dict(state=_Pair(a=np.arange(6, dtype=np.int32).reshape(2, 3), b=np.zeros((0, 3))),
                keys=keys, scalar=7, text="hi", nothing=None, nested=[np.float32(1.5), (np.ones(2), 2.0)])
    ckpt = checkpoint.Checkpointer(tmp_path / "c")
    assert ckpt.steps() == []
    for _ in range(3):
        step = ckpt.save(tree, dict(note="x"))
    assert step == 2 and ckpt.steps() == [1, 2]  # max_to_keep = 2
    back, meta = ckpt.restore(namedtuples={"_Pair": _Pair})
    assert meta["note"] == "x"
    assert isinstance(back["state"], _Pair) and np.array_equal(back["state"].a, tree["state"].a)
    assert back["state"].b.shape == (0, 3)
    assert np.array_equal(jax.random.key_data(back["keys"]), jax.random.key_data(keys))
    assert np.array_equal(jax.random.uniform(back["keys"][1]), jax.random.uniform(keys[1]))
    assert back["scalar"] == 7 and back["text"] == "hi" and back["nothing"] is None
    assert float(back["nested"][0]) == 1.5 and back["nested"][1][1] == 2.0
    with pytest.raises(checkpoint.CheckpointError, match="no checkpoint 5"):
        ckpt.restore(5)
    ckpt.close()
    with pytest.raises(checkpoint.CheckpointError, match="no complete checkpoint"):
        checkpoint.Checkpointer(tmp_path / "empty").restore()


def test_outputs_read_back_with_gsd_and_ase(reference):
    import ase.io
    import gsd.hoomd

    _, out, summary = reference
    assert summary["overlaps"] == [0, 0] and [p["kind"] for p in summary["protocols"]] == [
        "pour", "shake", "anneal", "sample"]
    with np.load(out / "final.npz") as final:
        positions, diameters, box = final["positions"], final["diameters"], final["box"]
    with gsd.hoomd.open(str(out / "final.gsd"), "r") as traj:
        assert len(traj) == 2
        for b, frame in enumerate(traj):
            assert frame.particles.N == 120
            lengths = np.asarray(frame.configuration.box[:3])
            assert np.allclose(lengths[:2], box[:2]) and lengths[2] >= box[2]
            back = frame.particles.position + frame.log["hsjax/origin"]
            assert np.allclose(back, positions[b], atol=2e-6, rtol=0)
            assert np.all(np.abs(frame.particles.position) <= lengths / 2 + 1e-6)  # HOOMD box
            assert np.allclose(frame.particles.diameter, diameters)
    frames = ase.io.read(str(out / "final.xyz"), index=":")
    assert len(frames) == 2
    for b, atoms in enumerate(frames):
        assert np.array_equal(atoms.positions.astype(np.float32), positions[b])
        assert np.allclose(atoms.arrays["diameter"], diameters)
        assert atoms.pbc.tolist() == [True, True, False] and np.allclose(atoms.cell.lengths()[:2], box[:2])
    # a trajectory per member: pour end, 2 shake cycles, shake end, anneal end, 2 samples, sample end
    with gsd.hoomd.open(str(out / "trajectory" / "member_001.gsd"), "r") as traj:
        assert len(traj) == 8
        last = traj[-1].particles.position + traj[-1].log["hsjax/origin"]
        assert np.allclose(last, positions[1], atol=2e-6, rtol=0)
    assert len(ase.io.read(str(out / "trajectory" / "member_000.xyz"), index=":")) == 8
    rows = (out / "cycles.csv").read_text().splitlines()
    assert rows[0] == "protocol,cycle,member,passes,lifted_energy,energy,bulk_packing_fraction"
    assert len(rows) == 1 + 2 * 2


@pytest.mark.parametrize("stop_at", [3, 8])  # inside the pour; inside the second shake cycle
def test_interrupt_then_resume_is_bit_identical(reference, folder, stop_at):
    spec, ref_out, _ = reference
    out = folder / f"interrupted_{stop_at}"
    chunks = []

    def hook(job):
        chunks.append(job.done)
        if len(chunks) == stop_at:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        jobs.execute(spec, str(out), progress=False, checkpoint_every=100, chunk_hook=hook)
    progress = json.loads((out / "progress.json").read_text())
    assert progress["checkpoint"]["sweeps"] == progress["sweeps"] == chunks[-1]  # Ctrl-C keeps the last chunk
    assert not (out / "final.npz").exists()
    assert main(["run", "--resume", str(out), "--no-progress", "--json"]) == 0
    _same_run(out, ref_out)


KILL_EVERY = 100


@pytest.fixture(scope="module", autouse=True)
def killed(folder):
    """A subprocess ``hsjax run --checkpoint-every 100`` that is stopped (SIGSTOP) once it has written
    three checkpoints, and killed with SIGKILL by the test.

    It starts with the module, so its start-up (imports, compilation) overlaps the other tests; the
    SIGSTOP keeps it from using the CPU (or finishing) until the test kills it.
    """
    scene = _write(folder, "kill.toml", KILL_SCENE)
    out = folder / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "hsjax.cli", "run", str(scene), "--out", str(out),
                             "--checkpoint-every", str(KILL_EVERY), "--no-progress"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    state = {"stopped": threading.Event(), "error": None}

    def watch():
        deadline = time.time() + 300
        while time.time() < deadline and proc.poll() is None:
            try:
                info = json.loads((out / "progress.json").read_text())
            except (OSError, ValueError):
                info = None
            if info and info["checkpoint"] and info["checkpoint"]["step"] >= 2:
                os.kill(proc.pid, signal.SIGSTOP)
                state["stopped"].set()
                return
            time.sleep(0.05)
        state["error"] = "the run ended or stalled before it could be killed"
        state["stopped"].set()

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    yield dict(proc=proc, scene=scene, out=out, state=state)
    if proc.poll() is None:
        proc.kill()
        proc.wait(timeout=30)


def test_killed_run_loses_at_most_one_interval_and_resumes(killed, folder):
    proc, out = killed["proc"], killed["out"]
    assert killed["state"]["stopped"].wait(timeout=300)
    if killed["state"]["error"]:
        pytest.fail(killed["state"]["error"] + ": " + proc.stderr.read().decode()[-2000:])
    os.kill(proc.pid, signal.SIGKILL)  # kill -9 wherever it was stopped: no handler runs
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    progress = json.loads((out / "progress.json").read_text())  # the last chunk it completed
    _, meta = checkpoint.Checkpointer(out / "checkpoints").restore()
    assert progress["sweeps"] - meta["done"] <= KILL_EVERY  # lost at most one checkpoint interval
    assert meta["done"] >= 200
    # continue for 150 sweeps and compare with an uninterrupted run at the same sweep
    target = meta["done"] + 150

    def stop_at(store):
        def hook(job):
            if job.done == target:
                store["positions"] = np.asarray(job.ens.state.positions)
                store["trace"] = job.recorder.state()["rows"]
                raise KeyboardInterrupt
        return hook

    resumed, uninterrupted = {}, {}
    with pytest.raises(KeyboardInterrupt):
        jobs.resume(out, load_scene_file(killed["scene"]), progress=False, checkpoint_every=0,
                    chunk_hook=stop_at(resumed))
    with pytest.raises(KeyboardInterrupt):
        jobs.execute(load_scene_file(killed["scene"]), None, progress=False, chunk_hook=stop_at(uninterrupted))
    assert np.array_equal(resumed["positions"], uninterrupted["positions"])
    assert np.array_equal(resumed["trace"], uninterrupted["trace"])


@pytest.fixture(scope="module")
def checkpointed(reference, folder):
    """A run folder stopped after four chunks (checkpoints at 100 and 200 sweeps)."""
    spec, _, _ = reference
    out = folder / "partial"

    def hook(job):
        if job.done >= 200:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        jobs.execute(spec, str(out), progress=False, checkpoint_every=100, chunk_hook=hook)
    return out


def test_corrupt_checkpoint_is_a_clear_error(checkpointed, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(checkpointed, broken)
    latest = max(int(p) for p in os.listdir(broken / "checkpoints") if p.isdigit())
    data = [os.path.join(root, f) for root, _, files in os.walk(broken / "checkpoints" / str(latest) / "arrays")
            for f in files if f not in ("_METADATA", "_sharding", "commit_success.txt", "manifest.ocdbt")]
    biggest = max(data, key=os.path.getsize)
    raw = bytearray(open(biggest, "rb").read())
    for i in range(len(raw) // 2, len(raw) // 2 + 64):
        raw[i] ^= 0xFF
    open(biggest, "wb").write(bytes(raw))
    with pytest.raises(checkpoint.CheckpointError, match=f"checkpoint {latest} is (unreadable or )?corrupt"):
        jobs.resume(broken, progress=False)
    assert not (broken / "final.npz").exists()  # never a silent restart
    shutil.rmtree(broken / "checkpoints" / str(latest) / "meta")
    with pytest.raises(checkpoint.CheckpointError, match="unreadable or corrupt"):
        jobs.resume(broken, progress=False)
    # the CLI turns it into one line and exit status 2
    assert main(["run", "--resume", str(broken), "--no-progress"]) == 2


def test_checkpoint_of_another_scene_is_refused(checkpointed, folder, tmp_path, capsys):
    other = _write(tmp_path, "other.toml", SCENE.replace("seed = 3", "seed = 4").replace("n = 120", "n = 110"))
    assert main(["run", str(other), "--resume", str(checkpointed), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "another scene" in err and "n: checkpoint 120, now 110" in err and "seed" in err
    with pytest.raises(checkpoint.CheckpointError, match="replicas"):
        jobs.resume(checkpointed, replicas=3, progress=False)
    # a fresh run into a folder that holds checkpoints would mix two runs: refused
    spec = load_scene_file(folder / "scene.toml")
    with pytest.raises(OutputError, match="already holds a run .*checkpoints.*hsjax run --resume"):
        jobs.execute(spec, str(checkpointed), progress=False, checkpoint_every=100)
    empty = tmp_path / "nothing"
    empty.mkdir()
    assert main(["run", "--resume", str(empty), "--no-progress"]) == 2
    assert "no complete checkpoint" in capsys.readouterr().err
