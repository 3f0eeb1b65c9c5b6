"""A run folder is a unit (hsjax.outputs.RunFolder): another run's folder is refused or, with
``--overwrite``, cleared first; outputs land only when the run has finished, so a failed run leaves
the folder as it was; JSON is strict with the reason beside every undefined value; every output
file has one permission mode.

The runs are tiny (tens of spheres, tens of sweeps): the tests are about files, not physics.
"""

import json
import os

import numpy as np
import pytest
from cli_helpers import read_strict_json, run_cli

from hsjax import jobs, outputs
from hsjax.config import load_scene_file

SMALL = ["--n", "20", "--diameter", "0.5", "--box", "2", "2", "4", "--max-sweeps", "30", "--window", "10",
         "--no-progress"]

SAMPLED = """
n = 20
box = [2.0, 2.0, 4.0]
diameter = 0.5
seed = 3
[[protocol]]
kind = "pour"
window = 10
max_sweeps = 30
[[protocol]]
kind = "sample"
sweeps = 20
every = 10
"""


def _snapshot(folder):
    """Every path under ``folder`` with its bytes (None for folders); {} if it does not exist."""
    state = {}
    for root, dirs, files in os.walk(folder):
        for name in dirs:
            state[os.path.relpath(os.path.join(root, name), folder)] = None
        for name in files:
            path = os.path.join(root, name)
            with open(path, "rb") as handle:
                state[os.path.relpath(path, folder)] = handle.read()
    return state


def test_another_runs_folder_is_refused_then_overwritten(tmp_path):
    out = tmp_path / "run"
    scene = tmp_path / "sampled.toml"
    scene.write_text(SAMPLED)
    assert run_cli(["run", str(scene), "--out", str(out), "--replicas", "2", "--no-progress"])[0] == 0
    assert (out / "samples.npz").is_file() and (out / "trajectory" / "member_001.gsd").is_file()
    (out / "notes.txt").write_text("the user's own file")
    before = _snapshot(out)

    # a second run into the same folder: refused, with the ways out, and nothing touched
    for argv in (["pour", *SMALL, "--out", str(out)],
                 ["run", str(scene), "--out", str(out), "--no-progress"]):
        code, _, err = run_cli(argv)
        assert code == 2, err
        assert err.startswith("hsjax: error: --out:") and "already holds a run" in err
        assert "--overwrite" in err and "new folder" in err and len(err.strip().splitlines()) == 1
        assert _snapshot(out) == before

    # --overwrite: the old run's files go (samples, the second member's trajectory), the user's stay
    code, _, err = run_cli(["pour", *SMALL, "--out", str(out), "--overwrite"])
    assert code == 0, err
    assert not (out / "samples.npz").exists()
    assert not (out / "trajectory" / "member_001.gsd").exists()
    assert (out / "notes.txt").read_text() == "the user's own file"
    final = outputs.read_final(out / "final.npz")
    assert final["format_version"] == outputs.FORMAT_VERSION and final["positions"].shape == (1, 20, 3)
    assert json.loads((out / "run.json").read_text())["protocol"][0]["kind"] == "pour"
    assert not [n for n in os.listdir(out) if n.startswith(outputs.STAGING_PREFIX)]


def test_a_users_files_do_not_block_a_run(tmp_path):
    out = tmp_path / "study"
    out.mkdir()
    (out / "scene.toml").write_text(SAMPLED)
    code, _, err = run_cli(["run", str(out / "scene.toml"), "--out", str(out), "--no-progress"])
    assert code == 0, err
    assert (out / "final.npz").is_file() and (out / "scene.toml").read_text() == SAMPLED


FAILS_AT_INSERTION = """
n = 40
box = [2.0, 2.0, 4.0]
diameter = 0.5
[init]
method = "random"
max_attempts = 1
[[protocol]]
kind = "pour"
max_sweeps = 30
"""


@pytest.mark.parametrize("exists", [False, True])
def test_a_run_failing_at_insertion_leaves_the_folder_as_it_was(tmp_path, exists):
    scene = tmp_path / "dense.toml"
    scene.write_text(FAILS_AT_INSERTION)
    out = tmp_path / "out"
    if exists:
        out.mkdir()
        (out / "keep.txt").write_text("x")
    before = _snapshot(out)
    code, _, err = run_cli(["run", str(scene), "--out", str(out), "--no-progress"])
    assert code == 2 and err.startswith("hsjax: error:") and "Traceback" not in err
    assert out.exists() == exists  # a folder the run created is removed again
    assert _snapshot(out) == before  # no run.json describing outputs that do not exist


def test_a_run_failing_mid_way_leaves_the_folder_as_it_was(tmp_path):
    scene = tmp_path / "sampled.toml"
    scene.write_text(SAMPLED)
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    before = _snapshot(out)

    def fail(job):
        if job.done >= 10:
            raise RuntimeError("a failure inside the run")

    with pytest.raises(RuntimeError):
        jobs.execute(load_scene_file(str(scene)), str(out), progress=False, chunk_hook=fail)
    assert _snapshot(out) == before


def test_an_interrupted_run_keeps_only_what_resumes_it(tmp_path):
    scene = tmp_path / "sampled.toml"
    scene.write_text(SAMPLED)
    out = tmp_path / "out"

    def interrupt(job):
        if job.done >= 20:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        jobs.execute(load_scene_file(str(scene)), str(out), progress=False, checkpoint_every=10,
                     chunk_hook=interrupt)
    # the recipe, the checkpoints and the progress record; no staged or partial outputs
    assert sorted(os.listdir(out)) == ["checkpoints", "progress.json", "run.json"]
    code, _, err = run_cli(["pour", *SMALL, "--out", str(out)])
    assert code == 2 and "hsjax run --resume" in err
    assert run_cli(["run", "--resume", str(out), "--no-progress"])[0] == 0
    assert (out / "final.npz").is_file() and (out / "samples.npz").is_file()
    assert not [n for n in os.listdir(out) if n.startswith(outputs.STAGING_PREFIX)]


def test_thin_bed_shake_prints_undefined_values_and_writes_strict_json(tmp_path):
    """A 20-sphere bed is thinner than the bulk region's margins: the summary says '-' and why,
    and summary.json holds null with the reason beside it (no NaN token)."""
    grid = (np.arange(4) + 0.5) * 0.5
    layer = np.array([[x, y, 0.25] for x in grid for y in grid])  # 16 spheres on the floor
    bed = np.concatenate([layer, layer[[0, 5, 10, 15]] + [0.0, 0.0, 0.5]])  # and 4 on top of them
    np.savez(tmp_path / "bed.npz", positions=bed)
    out = tmp_path / "shake"
    code, text, err = run_cli(["shake", "--n", "20", "--diameter", "0.5", "--box", "2", "2", "4", "--cycles", "1",
                            "--passes", "10", "--from", str(tmp_path / "bed.npz"), "--no-progress",
                            "--out", str(out)])
    assert code == 0, err
    assert "bulk phi -" in text and "bulk region         undefined" in text
    summary = read_strict_json(out / "summary.json")
    assert summary["bulk_packing_fraction"] is None and "thin" in summary["bulk_packing_fraction_note"]
    record = summary["protocols"][0]["records"][0]
    assert record["bulk_packing_fraction"] == [None] and "too thin" in record["bulk_packing_fraction_note"]
    assert summary["format_version"] == outputs.FORMAT_VERSION


def test_every_output_file_has_one_mode(tmp_path):
    out = tmp_path / "run"
    scene = tmp_path / "sampled.toml"
    scene.write_text(SAMPLED)
    assert run_cli(["run", str(scene), "--out", str(out), "--no-progress", "--checkpoint-every", "10"])[0] == 0
    modes = {}
    for root, _, files in os.walk(out):
        if "checkpoints" in os.path.relpath(root, out).split(os.sep):
            continue  # orbax's own files
        for name in files:
            modes[os.path.relpath(os.path.join(root, name), out)] = os.stat(os.path.join(root, name)).st_mode & 0o777
    assert {"final.npz", "final.gsd", "final.xyz", "summary.json", "run.json", "trace.csv",
            "progress.json"} <= set(modes)
    assert set(modes.values()) == {outputs.file_mode()}, modes


def test_grouped_scan_overwrite_removes_the_old_systems(tmp_path):
    out = tmp_path / "scan"
    common = ["scan", "--box", "2", "2", "4", "--replicas", "1", "--max-sweeps", "20", "--window", "10",
              "--layout", "grouped", "--workers", "1", "--no-progress", "--out", str(out)]
    assert run_cli([*common, "--systems", "10:0.5,12:0.45"])[0] == 0
    assert (out / "system_01_n12").is_dir()
    code, _, err = run_cli([*common, "--systems", "10:0.5"])
    assert code == 2 and "already holds a run" in err
    code, _, err = run_cli([*common, "--systems", "10:0.5", "--overwrite"])
    assert code == 0, err
    assert not (out / "system_01_n12").exists() and (out / "system_00_n10" / "final.npz").is_file()
    final = outputs.read_final(out / "final.npz")
    assert final["diameters"].shape == (1, 10) and np.allclose(final["diameters"], 0.5)
    assert final["labels"] == ["N = 10, d = 0.5"] and final["groups"].tolist() == [0]
    # a 10-sphere bed has no bulk region: the per-system statistics are null, with the reason
    table = read_strict_json(out / "summary.json")["size_scan"][0]["bulk_packing_fraction"]
    assert table["mean"] is None and table["std"] is None and table["note"] == "no member has a defined value"


def test_a_hard_killed_runs_staging_is_cleared(tmp_path):
    """SIGKILL leaves the staging folder behind (no handler runs): the next claim of the folder
    removes it when its process is gone, so it neither blocks the folder nor lands in it."""
    import subprocess
    import sys

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True)
    out = tmp_path / "out"
    stale = out / f"{outputs.STAGING_PREFIX}{int(dead.stdout)}"
    stale.mkdir(parents=True)
    (stale / "final.npz").write_bytes(b"half-written")
    code, _, err = run_cli(["pour", *SMALL, "--out", str(out)])
    assert code == 0, err
    assert not stale.exists() and (out / "final.npz").is_file()
    assert not [n for n in os.listdir(out) if n.startswith(outputs.STAGING_PREFIX)]
