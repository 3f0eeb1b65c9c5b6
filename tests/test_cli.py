import json
import subprocess
import sys

import numpy as np
import pytest

from hsjax.cli import main

SCENE_TOML = """
n = 120
box = [3.0, 3.0, 4.0]
diameter = 0.3
temperature = 0.0
seed = 7

[init]
method = "random"

[[protocol]]
kind = "pour"
window = 50
tolerance = 0.01
max_sweeps = 400

[[protocol]]
kind = "sample"
sweeps = 20
every = 10
"""


def test_run_scene_file_writes_the_contract(tmp_path, capsys):
    scene_file = tmp_path / "scene.toml"
    scene_file.write_text(SCENE_TOML)
    out = tmp_path / "out"
    assert main(["run", str(scene_file), "--out", str(out), "--replicas", "2", "--json", "--no-progress"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["replicas"] == 2 and summary["overlaps"] == [0, 0]
    for name in ("summary.json", "trace.csv", "final.npz", "samples.npz"):
        assert (out / name).exists(), name
    with np.load(out / "final.npz") as final:
        assert final["positions"].shape == (2, 120, 3)
        # the run-folder contract: every member's own diameters, and the format's version
        assert final["diameters"].shape == (2, 120) and final["box"].shape == (3,)
        assert int(final["format_version"]) == 1 and final["active"].all()
    with np.load(out / "samples.npz") as samples:
        assert samples["positions"].shape == (2, 2, 120, 3)
    header = (out / "trace.csv").read_text().splitlines()[0]
    assert header == "protocol,kind,member,sweep,potential_energy,acceptance,z_min,z_max"
    # 120 spheres make a bed about two layers deep: too thin for a bulk region (3 d + 2 d margins)
    assert summary["bulk_packing_fraction"] is None and "bulk_packing_fraction_note" in summary
    assert all(0.15 < h < 1.0 for h in summary["mean_height"])


def test_pour_command_small(tmp_path, capsys):
    assert main(["pour", "--n", "150", "--max-sweeps", "300", "--window", "100", "--no-progress",
                 "--out", str(tmp_path / "p")]) == 0
    text = capsys.readouterr().out
    assert "bulk packing frac." in text or "mean height" in text
    assert "trial moves / s" in text
    # the kernel choice is part of the recorded scene
    with open(tmp_path / "p" / "summary.json") as f:
        assert json.load(f)["scene"]["neighbour_list"] == "auto"


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["pour", "--n", "0"], "--n: must be >= 1"),
        (["pour", "--n", "ten"], "--n: expected an integer"),
        (["pour", "--box", "3", "3", "-5"], "--box: must be a finite number >= 0"),
        (["pour", "--max-move", "nan"], "--max-move"),
        (["pour", "--diameter", "5"], "box: Lx = 3 is narrower"),
        (["pour", "--n", "100000"], "n: 100000 spheres have volume"),
        (["pour", "--max-move", "0.5"], "max_move: must be in"),
        (["pour", "--criterion", "magic"], "invalid choice"),
        (["pour", "--strategy", "checkerboard", "--neighbour-list", "all_pairs"],
         "neighbour_list: 'all_pairs' exists for strategy 'sequential' only"),
        (["run", "/nonexistent.toml", "--out", "/tmp/x"], "scene file: no such file"),
    ],
)
def test_bad_input_gives_one_clear_line(argv, needle, capsys):
    with pytest.raises(SystemExit) if argv[1:2] in (["--n"], ["--box"], ["--max-move"], ["--criterion"]) and needle.startswith(("--", "invalid")) else _nullcontext():
        code = main(argv)
        assert code == 2
    err = capsys.readouterr().err
    assert needle in err
    assert "Traceback" not in err


class _nullcontext:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def test_bad_toml_and_unwritable_out(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("n = 10\nbox = [3.0, 3.0, 5.0]\ndiameter = 0.3\nwarp = 9\n")
    assert main(["run", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "unknown key(s) ['warp']" in capsys.readouterr().err
    good = tmp_path / "good.toml"
    good.write_text("n = 10\nbox = [3.0, 3.0, 5.0]\ndiameter = 0.3\n")
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert main(["run", str(good), "--out", str(blocker / "sub")]) == 2
    assert "--out: cannot write" in capsys.readouterr().err


def test_console_script_entry_point(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "hsjax.cli", "pour", "--n", "0"], capture_output=True, text=True)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
