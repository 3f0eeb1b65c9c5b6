"""Every core by default: the ``hsjax`` command makes one CPU device per usable core, the job
runner splits the members over the devices, and nothing changes by a single bit.

The pytest process itself runs on one device (conftest). The several-device runs are
subprocesses started together (they share the machine's cores with the reference runs here):

* the command line with its default device count (no ``--cores``, no ``HSJAX_CORES``), pouring
  three members, an odd count, so with two devices every chunk is padded with a duplicate;
* a Python program that imports hsjax (which must leave JAX's settings alone), calls
  ``hsjax.use_cores(2)`` and runs an anneal and a sample on three members;
* ``hsjax run --resume`` of that pour, interrupted here on one device, continued on every core.
"""

import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

import hsjax
from hsjax import config, jobs, parallel, run
from hsjax.cli import DEFAULT_TRACE_EVERY, main

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TIMEOUT_S = 400

POUR = """\
n = 32
box = [1.5, 1.5, 3.0]
diameter = 0.3
seed = 3
replicas = 3
neighbour_list = "verlet"
[init]
method = "random"
[[protocol]]
kind = "pour"
window = 20
tolerance = 0.5
max_sweeps = 120
chunk = 20
"""

ANNEAL = """\
n = 32
box = [1.5, 1.5, 3.0]
diameter = 0.3
thermal = true
seed = 4
replicas = 3
[init]
method = "random"
[[protocol]]
kind = "anneal"
schedule = {kind = "stages", temperatures = [0.5, 0.0], lengths = [40, 20]}
chunk = 20
[[protocol]]
kind = "sample"
equilibrate = 20
sweeps = 40
every = 20
"""

# Two CPU devices from Python: what the import left, what use_cores does, and the anneal.
PROGRAM = textwrap.dedent("""
    import json, os, sys
    import jax
    import hsjax
    from hsjax import cli, config, jobs, parallel, studies  # noqa: F401 (importing must change nothing)
    scene, out = sys.argv[1], sys.argv[2]
    checks = dict(after_import=jax.config.jax_num_cpu_devices)
    checks["use_cores"] = hsjax.use_cores(2)
    checks["again"] = hsjax.use_cores(2)  # the count it has: harmless
    checks["devices"] = jax.device_count()
    try:
        hsjax.use_cores(3)
        checks["other_count"] = ""
    except RuntimeError as exc:
        checks["other_count"] = str(exc)
    summary = jobs.execute(config.load_scene_file(scene), out, progress=False)
    checks["summary_devices"] = summary["machine"]["devices"]
    with open(out + ".json", "w") as f:
        json.dump(checks, f)
""")


def _env(**extra):
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    for name in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES", "HSJAX_CORES"):
        env.pop(name, None)
    env.update(extra)
    return env


@pytest.fixture(scope="module")
def launched(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cores")
    for name, text in (("pour.toml", POUR), ("anneal.toml", ANNEAL), ("program.py", PROGRAM)):
        (folder / name).write_text(text)
    # the pour interrupted after 40 sweeps on this process's one device (its checkpoint is saved)
    def stop(job):
        if job.done >= 40:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        jobs.execute(config.load_scene_file(str(folder / "pour.toml")), str(folder / "resumed"), progress=False,
                     trace_every=DEFAULT_TRACE_EVERY, checkpoint_every=20, chunk_hook=stop)
    pipes = dict(cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    command = subprocess.Popen([sys.executable, "-m", "hsjax.cli", "run", str(folder / "pour.toml"), "--out",
                                str(folder / "cli"), "--json", "--no-progress"], env=_env(), **pipes)
    program = subprocess.Popen([sys.executable, str(folder / "program.py"), str(folder / "anneal.toml"),
                                str(folder / "program")], env=_env(), **pipes)
    resumed = subprocess.Popen([sys.executable, "-m", "hsjax.cli", "run", "--resume", str(folder / "resumed"),
                                "--json", "--no-progress"], env=_env(), **pipes)
    yield dict(folder=folder, command=command, program=program, resumed=resumed)
    for proc in (command, program, resumed):  # a failed test must not leave them running
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _wait(proc):
    try:
        out, err = proc.communicate(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail(f"a subprocess hung for {TIMEOUT_S} s")
    assert proc.returncode == 0, err[-4000:]
    return out


def _same_run(a, b, files):
    for name in files:
        if name.endswith(".npz"):
            with np.load(a / name) as x, np.load(b / name) as y:
                assert sorted(x.files) == sorted(y.files), name
                for key in x.files:
                    assert np.array_equal(x[key], y[key]), (name, key)
        else:
            assert (a / name).read_text() == (b / name).read_text(), name


def test_command_uses_every_core_and_changes_no_bit(launched):
    folder = launched["folder"]
    assert main(["run", str(folder / "pour.toml"), "--out", str(folder / "ref"), "--json", "--no-progress"]) == 0
    summary = json.loads(_wait(launched["command"]))
    # three members over the usable cores: as many devices as keep two members per device at most
    expected = len(parallel.member_devices(3, list(range(hsjax.usable_cores()))))
    assert summary["machine"]["devices"] == expected
    reference = json.loads((folder / "ref" / "summary.json").read_text())
    assert reference["machine"]["devices"] == 1
    assert summary["protocols"][0]["passes"] == reference["protocols"][0]["passes"]
    assert len(set(reference["protocols"][0]["passes"])) > 1  # members stopped apart: frozen while padded
    assert summary["overlaps"] == [0, 0, 0]
    _same_run(folder / "cli", folder / "ref", ["final.npz", "trace.csv"])


def test_run_interrupted_on_one_device_resumes_on_every_core(launched):
    folder = launched["folder"]
    if not (folder / "ref" / "final.npz").exists():  # this test run alone
        assert main(["run", str(folder / "pour.toml"), "--out", str(folder / "ref"), "--no-progress"]) == 0
    summary = json.loads(_wait(launched["resumed"]))
    assert summary["machine"]["devices"] == len(parallel.member_devices(3, list(range(hsjax.usable_cores()))))
    _same_run(folder / "resumed", folder / "ref", ["final.npz", "trace.csv"])


def test_use_cores_from_python_and_sample_anneal_are_bit_identical(launched):
    folder = launched["folder"]
    jobs.execute(config.load_scene_file(str(folder / "anneal.toml")), str(folder / "anneal_ref"), progress=False)
    _wait(launched["program"])
    checks = json.loads((folder / "program.json").read_text())
    assert checks["after_import"] == -1  # importing hsjax left JAX's own default
    assert checks["use_cores"] == checks["again"] == checks["devices"] == 2
    assert "already running with 2 device(s)" in checks["other_count"] and "use_cores" in checks["other_count"]
    assert checks["summary_devices"] == 2
    _same_run(folder / "program", folder / "anneal_ref", ["final.npz", "samples.npz", "trace.csv"])
    with np.load(folder / "anneal_ref" / "samples.npz") as data:
        assert data["positions"].shape[:2] == (3, 2)


def test_use_cores_once_jax_runs():
    jax.devices()  # the backend runs (with the conftest's count) from here on
    count = jax.device_count()
    assert hsjax.use_cores(count) == count
    with pytest.raises(RuntimeError, match=r"already running with \d+ device\(s\).*hsjax.use_cores\(\)"):
        hsjax.use_cores(count + 1)
    for bad in (0, -2, 1.5, True, "2"):
        with pytest.raises(ValueError, match=r"^n: expected an integer in \[1, 2\*\*31 - 1\]"):
            hsjax.use_cores(bad)


def test_command_refuses_a_count_it_cannot_set(tmp_path, capsys, monkeypatch):
    jax.devices()
    scene = tmp_path / "pour.toml"
    scene.write_text(POUR)
    other = str(jax.device_count() + 1)
    assert main(["run", str(scene), "--out", str(tmp_path / "a"), "--cores", other]) == 2
    assert "--cores: use_cores: JAX's CPU backend is already running" in capsys.readouterr().err
    monkeypatch.setenv("HSJAX_CORES", "two")
    assert main(["run", str(scene), "--out", str(tmp_path / "b")]) == 2
    assert "HSJAX_CORES: expected an integer in [1, 2**31 - 1]" in capsys.readouterr().err
    with pytest.raises(SystemExit) as stop:  # argparse's own range check, before anything runs
        main(["run", str(scene), "--out", str(tmp_path / "c"), "--cores", "0"])
    assert stop.value.code == 2 and "argument --cores: must be >= 1, got 0" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_member_devices_keep_the_fewest_that_give_the_same_load():
    devs = list(range(4))
    assert [len(parallel.member_devices(b, devs)) for b in (1, 2, 3, 4, 5, 7, 8, 9, 16)] == [1, 2, 3, 4, 3, 4, 4, 3, 4]
    assert [len(parallel.member_devices(b, devs[:2])) for b in (1, 2, 3, 16)] == [1, 2, 2, 2]
    with pytest.raises(ValueError, match="batch"):
        parallel.member_devices(0, devs)
    with pytest.raises(ValueError, match="devices"):
        parallel.member_devices(2, [])


def test_one_device_leaves_the_ensemble_alone(tmp_path):
    spec = config.load_scene_file(_write(tmp_path, POUR))
    ens = run.make_ensemble(spec.scene, np.stack([jobs.initial_positions(spec.scene, spec.init, k)
                                                 for k in jax.random.split(jax.random.key(0), 2)]))
    assert parallel.split_ensemble(ens, jax.local_devices()[:1]) is ens
    assert jobs.split_over_devices(ens, 1) is ens and jobs.devices_used(ens) == 1
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match=r"^devices: expected an integer >= 1"):
            jobs.execute(spec, None, devices=bad, progress=False)


def _write(folder, text):
    path = folder / "scene.toml"
    path.write_text(text)
    return str(path)
