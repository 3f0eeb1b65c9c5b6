"""Size scans in the grouped layout: one unpadded ensemble per system, the systems' jobs run side
by side in host threads, outputs merged (hsjax.studies, layout="grouped").

Three small athermal systems under gravity in one box, two replicas each, a short pour in chunks
of 50 sweeps; each distinct system compiles its own program once for the module. The 60-sphere
system holds more than half of the moves, so with two workers it is split into two one-replica
jobs (studies.plan_jobs); with one worker it is not.
"""

import json
import os

import gsd.hoomd
import numpy as np
import pytest

from hsjax import initial, jobs, protocols, rng, run, studies, trajectory
from hsjax.checkpoint import CheckpointError
from hsjax.cli import main
from hsjax.io import OutputError
from hsjax.scene import Scene

BOX = (1.5, 1.5, 3.0)
SYSTEMS = [(20, 0.5), (60, 0.25), (30, 0.4)]
REPLICAS, SEED = 2, 3
POUR = dict(kind="pour", window=50, tolerance=1e-3, max_sweeps=200, chunk=50)


def _scan(**kw):
    kw = dict(dict(replicas=REPLICAS, seed=SEED, protocols=[POUR], layout="grouped"), **kw)
    return studies.size_scan(SYSTEMS, BOX, **kw)


@pytest.fixture(scope="module")
def grouped(tmp_path_factory):
    out = tmp_path_factory.mktemp("grouped") / "scan"
    return _scan(out_dir=str(out), checkpoint_every=100, workers=2), out


def test_grouped_member_is_its_system_run_alone(grouped):
    """Member b of system s: the scene (n_s, d_s) alone, started from insertion key b, with the
    scan's order key and member key b, reproduces the scan bit for bit (positions and passes)."""
    result, _ = grouped
    order_key, member_keys, init_keys = rng.ensemble_keys(SEED, len(SYSTEMS) * REPLICAS)
    for s, (n, d) in enumerate(SYSTEMS):
        scene = Scene.create(n, BOX, d, max_move=d / 6)
        for r, b in enumerate(result.system_members(s)):
            start = initial.random_insertion(scene, init_keys[b])
            alone = run.make_ensemble(scene, start[None], order_key=order_key, member_keys=member_keys[b:b + 1])
            poured = protocols.pour(alone, window=50, tolerance=1e-3, max_sweeps=200, chunk=50)
            assert np.array_equal(np.asarray(poured.run.ensemble.state.positions)[0], result.final_positions(s)[r])
            assert int(poured.passes[0]) == result.table[s]["passes"][r]
    assert result.ensemble is None
    assert [(j.system, j.members.tolist()) for j in result.jobs] == [(0, [0, 1]), (1, [2]), (1, [3]), (2, [4, 5])]
    assert [j.ensemble.scene.num_spheres for j in result.jobs] == [20, 60, 60, 30]
    assert all(j.ensemble.scene.monodisperse for j in result.jobs)  # no per-sphere diameter table


def test_threads_do_not_change_the_result(grouped):
    result, _ = grouped
    serial = _scan(workers=1)
    for s in range(len(SYSTEMS)):
        assert np.array_equal(serial.final_positions(s), result.final_positions(s))
    assert json.dumps(serial.table) == json.dumps(result.table)  # (NaN-safe: these beds have no bulk)
    assert result.summary["study"]["workers"] == 2 and serial.summary["study"]["workers"] == 1
    assert len(serial.jobs) == len(SYSTEMS) and len(result.jobs) == len(SYSTEMS) + 1  # the split changed nothing


# The scan of the ``grouped`` fixture with two CPU devices and no workers (a subprocess: the
# device count is fixed before JAX starts).
TWO_DEVICES = """
import json, os, sys
import numpy as np
import hsjax
hsjax.use_cores(2)
sys.path.insert(0, os.path.dirname(sys.argv[1]))
from test_grouped_scan import SYSTEMS, _scan
out = sys.argv[2]
result = _scan(out_dir=out)
np.savez(out + ".npz", **{f"system_{s}": result.final_positions(s) for s in range(len(SYSTEMS))})
with open(out + ".json", "w") as f:
    json.dump(dict(table=json.dumps(result.table), study=result.summary["study"],
                   jobs=[[j.system, j.members.tolist()] for j in result.jobs]), f)
"""


@pytest.mark.slow  # two devices in a subprocess (34 s); the default suite keeps tests/test_cores.py on two devices
def test_two_devices_run_the_systems_in_turn_bit_identically(grouped, tmp_path):
    """With several devices and no ``workers``, the systems run one after the other, each one's
    replicas split over the devices (no threads, no replica blocks): the threaded scan's bits."""
    import subprocess
    import sys

    result, out = grouped
    script = tmp_path / "two_devices.py"
    script.write_text(TWO_DEVICES)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
    for name in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES"):
        env.pop(name, None)
    done = subprocess.run([sys.executable, str(script), os.path.abspath(__file__), str(tmp_path / "scan")],
                          env=env, cwd=root, capture_output=True, text=True, timeout=400)
    assert done.returncode == 0, done.stderr[-4000:]
    got = json.loads((tmp_path / "scan.json").read_text())
    assert got["study"]["workers"] == 1 and got["study"]["devices"] == 2
    assert got["jobs"] == [[s, [2 * s, 2 * s + 1]] for s in range(len(SYSTEMS))]  # one job per system
    with np.load(tmp_path / "scan.npz") as positions:
        for s in range(len(SYSTEMS)):
            assert np.array_equal(positions[f"system_{s}"], result.final_positions(s))
    assert got["table"] == json.dumps(result.table)
    with np.load(tmp_path / "scan" / "final.npz") as a, np.load(out / "final.npz") as b:
        assert np.array_equal(a["positions"], b["positions"]) and np.array_equal(a["active"], b["active"])


def test_grouped_workers_use_devices_only_where_the_replicas_fill_them():
    threads = os.cpu_count() or 1
    assert studies.grouped_workers(None, 3, 2) == (1, None)  # the systems in turn, split over both
    assert studies.grouped_workers(None, 2, 2) == (1, None)
    assert studies.grouped_workers(None, 1, 2) == (threads, 1)  # one replica: threads keep both cores busy
    assert studies.grouped_workers(None, 3, 1) == (threads, 1)  # one device: threads, as before
    assert studies.grouped_workers(2, 3, 2) == (2, 1)  # workers given: threads, each job on one device


def test_plan_jobs_balances_the_thesis_scan():
    plan = studies.plan_jobs(studies.THESIS_SIZES, 3, 2)
    assert plan == [(0, [0, 1, 2]), (1, [0, 1, 2]), (2, [0, 1, 2]), (3, [0, 1, 2]), (4, [0, 1]), (4, [2])]
    cost = [studies.THESIS_SIZES[s][0] * len(r) for s, r in plan]
    assert max(cost) <= sum(cost) / 2  # no job larger than one worker's share
    assert studies.plan_jobs(studies.THESIS_SIZES, 3, 1) == [(s, [0, 1, 2]) for s in range(5)]
    assert studies.plan_jobs(studies.THESIS_SIZES, 1, 2) == [(s, [0]) for s in range(5)]


def test_grouped_and_padded_members_start_alike():
    """Both layouts give member b the same insertion key: the same start (the padded member's
    active slots hold the grouped member's spheres)."""
    padded, members, _ = studies.padded_ensemble(SYSTEMS, BOX, replicas=REPLICAS, seed=SEED)
    groups = studies.grouped_ensembles(SYSTEMS, BOX, replicas=REPLICAS, seed=SEED)
    pos = np.asarray(padded.state.positions)
    for s, (ens, glob) in enumerate(groups):
        assert members[glob].tolist() == [s] * REPLICAS
        assert np.array_equal(pos[glob][:, :SYSTEMS[s][0]], np.asarray(ens.state.positions))
        assert np.array_equal(rng.key_to_data(padded.member_keys)[glob], rng.key_to_data(ens.member_keys))


def test_grouped_outputs_merge_the_systems(grouped):
    result, out = grouped
    summary = json.loads((out / "summary.json").read_text())
    assert summary["study"]["layout"] == "grouped" and summary["replicas"] == len(SYSTEMS) * REPLICAS
    assert summary["overlaps"] == [0] * 6 and summary["outside"] == [0] * 6
    pour = summary["protocols"][0]
    assert pour["passes"] == [p for row in result.table for p in row["passes"]]
    assert [row["n"] for row in summary["size_scan"]] == [20, 60, 30]
    assert summary["trial_moves"] == sum(SYSTEMS[j["system"]][0] * len(j["members"]) * j["sweeps"]
                                         for j in summary["jobs"])
    final = np.load(out / "final.npz")
    assert final["positions"].shape == (6, 60, 3) and final["active"].sum(1).tolist() == [20, 20, 60, 60, 30, 30]
    for s, (n, d) in enumerate(SYSTEMS):
        rows = result.system_members(s)
        assert np.array_equal(final["positions"][rows][:, :n], result.final_positions(s).astype(np.float32))
        assert np.allclose(final["diameters"][rows][:, :n], d)
    assert [j.folder for j in result.jobs] == ["system_00_n20", "system_01_n60_r0-0", "system_01_n60_r1-1",
                                               "system_02_n30"]
    for job in result.jobs:
        sub = out / job.folder
        n = SYSTEMS[job.system][0]
        assert np.array_equal(np.load(sub / "final.npz")["positions"], final["positions"][job.members][:, :n])
        assert (sub / "checkpoints").is_dir() and (sub / "trace.csv").is_file()
    with gsd.hoomd.open(str(out / "final.gsd"), "r") as traj:  # the gsd package's own reader
        assert [frame.particles.N for frame in traj] == [20, 20, 60, 60, 30, 30]
    frames = trajectory.read_gsd(out / "final.gsd")
    for b, frame in enumerate(frames):
        n = final["active"][b].sum()
        assert np.allclose(frame["positions"], final["positions"][b, :n], atol=1e-5)
        assert np.allclose(frame["diameters"], final["diameters"][b, :n])
    rows = [line.split(",") for line in (out / "trace.csv").read_text().splitlines()[1:]]
    assert sorted({int(r[2]) for r in rows}) == list(range(6))
    table = (out / "size_scan.csv").read_text().splitlines()
    assert table[0].startswith("n,diameter,members") and len(table) == 4


@pytest.mark.parametrize("workers", [1, 2])
def test_interrupted_grouped_scan_resumes_bit_identically(tmp_path, grouped, workers):
    """Ctrl-C inside one system (after its second chunk) stops the scan with a checkpoint in
    every system that had started (workers = 2 stops the other through the shared event); systems
    that never started run from their stored start. The resumed scan equals the uninterrupted one."""
    reference, _ = grouped
    out = tmp_path / "scan"
    chunks = {}

    def interrupt(job):
        chunks[job.out_dir] = chunks.get(job.out_dir, 0) + 1
        if job.ens.scene.num_spheres == 60 and chunks[job.out_dir] == 2 and "stopped" not in chunks:
            chunks["stopped"] = job.out_dir
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _scan(out_dir=str(out), checkpoint_every=50, workers=workers, chunk_hook=interrupt)
    assert os.path.isdir(os.path.join(chunks["stopped"], "checkpoints")) and not (out / "summary.json").exists()
    started = [folder for folder in chunks if folder != "stopped"]
    assert all(os.path.isdir(os.path.join(folder, "checkpoints")) for folder in started)
    if workers == 1:  # the largest system runs first; the others never started
        assert not (out / studies.system_folder(0, 20) / "checkpoints").exists()
    else:  # the other worker ran jobs too (finished, or stopped through the shared event)
        assert len(started) >= 2
    with pytest.raises(OutputError, match="already holds a run .*hsjax run --resume"):
        _scan(out_dir=str(out), checkpoint_every=50)
    assert main(["run", "--resume", str(out), "--no-progress", "--json"]) == 0
    final = np.load(out / "final.npz")
    for s, (n, _) in enumerate(SYSTEMS):
        rows = reference.system_members(s)
        assert np.array_equal(final["positions"][rows][:, :n], reference.final_positions(s).astype(np.float32))
    resumed = json.loads((out / "summary.json").read_text())
    assert json.dumps(resumed["size_scan"]) == json.dumps(reference.summary["size_scan"])


def test_grouped_scan_validation(tmp_path):
    with pytest.raises(ValueError, match="layout"):
        _scan(layout="tiled")
    with pytest.raises(ValueError, match="workers"):
        _scan(workers=0)
    with pytest.raises(ValueError, match="max_move_fraction.*0.5"):
        _scan(max_move_fraction=0.7)
    with pytest.raises(ValueError, match="systems\\[1\\]"):
        studies.size_scan([(20, 0.5), (0, 0.3)], BOX, layout="grouped")
    with pytest.raises(CheckpointError, match="grouped size scan"):
        studies.resume_size_scan(tmp_path)
    grouped_dir = tmp_path / "g"
    grouped_dir.mkdir()
    (grouped_dir / "run.json").write_text(json.dumps(dict(study=dict(kind="size_scan", layout="grouped"))))
    with pytest.raises(CheckpointError, match="resume it with hsjax.studies.resume_size_scan"):
        jobs.resume(grouped_dir)  # the runner resumes single jobs; the study resumes its jobs
    assert main(["run", "--resume", str(grouped_dir), "--replicas", "2", "--no-progress"]) == 2


def test_scan_command_grouped(tmp_path, capsys):
    out = tmp_path / "cli"
    argv = ["scan", "--systems", "20:0.5,60:0.25", "--box", *map(str, BOX), "--replicas", "1", "--seed", "4",
            "--layout", "grouped", "--workers", "2", "--window", "50", "--max-sweeps", "100",
            "--out", str(out), "--json", "--no-progress"]
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["study"]["layout"] == "grouped" and [r["n"] for r in summary["size_scan"]] == [20, 60]
    assert (out / studies.system_folder(1, 60) / "final.gsd").is_file()
    with pytest.raises(SystemExit):
        main(["scan", "--layout", "tiled"])
    with pytest.raises(SystemExit):
        main(["scan", "--workers", "0"])


KILL_ARGS = ["scan", "--systems", "40:0.3,150:0.2", "--box", *map(str, BOX), "--replicas", "2", "--seed", "6",
             "--layout", "grouped", "--workers", "2", "--criterion", "thesis", "--eps", "0",
             "--max-sweeps", "8000", "--no-progress"]  # eps 0: never converges, so 8000 sweeps per job
KILL_EVERY = 1000


@pytest.mark.slow  # (46 s) the default suite keeps the in-process interruption of a grouped scan
# (test_interrupted_grouped_scan_resumes_bit_identically) and kill -9 of one run (tests/test_checkpoint.py)
def test_killed_grouped_scan_loses_at_most_one_interval_per_job(tmp_path):
    """``hsjax scan --layout grouped`` killed with SIGKILL while its jobs run in two threads: every
    job's last checkpoint is at most one interval behind the last chunk it finished, and
    ``hsjax run --resume`` ends where an uninterrupted scan ends, bit for bit."""
    import signal
    import subprocess
    import sys
    import time

    from hsjax import checkpoint

    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "hsjax.cli", *KILL_ARGS, "--out", str(out),
                             "--checkpoint-every", str(KILL_EVERY)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline, stopped = time.time() + 300, False
        while time.time() < deadline and proc.poll() is None and not stopped:
            for info_path in out.glob("system_*/progress.json"):
                try:
                    info = json.loads(info_path.read_text())
                except (OSError, ValueError):
                    continue
                if info.get("checkpoint") and info["checkpoint"]["step"] >= 2:
                    os.kill(proc.pid, signal.SIGSTOP)  # freeze it wherever it is, then kill -9
                    stopped = True
                    break
            time.sleep(0.05)
        if not stopped:
            pytest.fail("the scan ended or stalled before it could be killed: " + proc.stderr.read().decode()[-2000:])
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL and not (out / "summary.json").exists()
    saved = 0
    for info_path in out.glob("system_*/progress.json"):
        info = json.loads(info_path.read_text())  # the last chunk that job completed
        _, meta = checkpoint.Checkpointer(info_path.parent / "checkpoints").restore()
        assert info["sweeps"] - meta["done"] <= KILL_EVERY
        saved += meta["done"] > 0
    assert saved >= 1
    assert main(["run", "--resume", str(out), "--no-progress", "--json"]) == 0
    reference = tmp_path / "reference"
    assert main([*KILL_ARGS, "--out", str(reference), "--json"]) == 0
    a, b = np.load(out / "final.npz"), np.load(reference / "final.npz")
    assert np.array_equal(a["positions"], b["positions"]) and np.array_equal(a["active"], b["active"])
    tables = [json.dumps(json.loads((folder / "summary.json").read_text())["size_scan"]) for folder in (out, reference)]
    assert tables[0] == tables[1]  # (as text: NaN-safe)
