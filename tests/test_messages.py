"""Every error a user can cause is one true line naming the parameter or file (issue 14).

Each test feeds the input that used to give a misleading message (or a huge allocation) and checks
the exit status, that the message names the parameter or file and the real cause, and that no
traceback is printed. All of them fail before anything is compiled, so each takes about a second.
"""

from __future__ import annotations

import math
import os
import shutil
import time

import numpy as np
import pytest

from hsjax import checkpoint, initial, neighbours
from hsjax import scene as scene_lib
from hsjax.analysis import bulk_packing_fraction
from hsjax.analysis.report import analyze_run
from hsjax.cli import main
from hsjax.scene import Scene, SceneError


def _cli(argv, capsys):
    """(exit status, stderr) of ``hsjax ARGV`` run in-process; stderr must be one error line."""
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("hsjax: error: "), err
    return code, lines[0]


def _scene_file(tmp_path, text):
    path = tmp_path / "scene.toml"
    path.write_text(text)
    return path


# ----------------------------------------------------------------------------- 1a, 1f: insertion
def test_insertion_limited_by_the_ceiling_says_so(tmp_path, capsys):
    """The ceiling (1.0), not box[2] (5.0), bounds the insertion: enlarging box[2] cannot help."""
    path = _scene_file(tmp_path, "n = 300\nbox = [3.0, 3.0, 5.0]\ndiameter = 0.3\nceiling = 1.0\n"
                                 "[init]\nmax_attempts = 5000\n")
    code, err = _cli(["run", path, "--out", tmp_path / "out", "--no-progress"], capsys)
    assert code == 2
    assert "ceiling at 1 (below box[2] = 5)" in err and "raise ceiling" in err
    assert "a larger box[2] does not help" in err and "Enlarge box[2]" not in err
    with pytest.raises(initial.InsertionError, match=r"only 243 fit below the insertion height 1, set by "
                                                     r"the ceiling at 1 \(below box\[2\] = 5\)"):
        initial.lattice(Scene.create(250, (3.0, 3.0, 5.0), 0.3, ceiling=1.0))


def test_too_many_spheres_says_how_many_fit(capsys):
    """300 spheres of d = 0.3 on a 3 x 3 floor of height 1: the message gives the number random
    sequential addition can place (0.3841 of the volume) next to the number requested."""
    code, err = _cli(["pour", "--n", 300, "--box", 3, 3, 1, "--no-progress"], capsys)
    fit = math.floor(initial.RSA_JAMMING_FRACTION * 9.0 / (math.pi / 6.0 * 0.3**3))
    assert code == 2 and fit == 244
    assert "of 300 spheres" in err and f"about {fit} spheres of d = 0.3 fit" in err
    assert "region 3 x 3 x 1" in err and "box[2] = 1" in err
    assert f"Use at most about {fit} spheres" in err


# ----------------------------------------------------------------------------- 1b: margins
def test_thin_bed_message_names_keywords_and_flags():
    """A bed one layer deep is too thin for the default margins: the message names the keywords
    (Python) and the flags (hsjax analyze), not a z_range flag that the command line lacks."""
    grid = np.stack(np.meshgrid(np.arange(4) + 0.5, np.arange(4) + 0.5, [0.5], indexing="ij"), -1)
    positions = grid.reshape(-1, 3)
    with pytest.raises(ValueError) as info:
        bulk_packing_fraction(positions, np.ones(len(positions)), (4.0, 4.0, 10.0))
    message = str(info.value)
    assert "\n" not in message
    assert "floor_margin = 3 d" in message and "top_margin = 2 d" in message
    assert "--floor-margin" in message and "--top-margin" in message
    assert "floor_margin=" in message and "z_range=(z_lo, z_hi)" in message
    assert "pass smaller margins or z_range" not in message


# ----------------------------------------------------------------------------- 1c: not a zip
def test_npz_that_is_not_a_zip_as_a_start_file(tmp_path, capsys):
    fake = tmp_path / "x.npz"
    fake.write_text("x y z\n1 2 3\n")
    code, err = _cli(["shake", "--from", fake, "--n", 20, "--box", 2, 2, 4, "--no-progress"], capsys)
    assert code == 2
    assert str(fake) in err and "not a valid .npz archive (not a zip file)" in err
    assert "pickled" not in err


def test_npz_that_is_not_a_zip_in_a_run_folder(tmp_path, capsys):
    (tmp_path / "final.npz").write_text("not a zip")
    code, err = _cli(["analyze", tmp_path], capsys)
    assert code == 2
    assert str(tmp_path / "final.npz") in err and "not a valid .npz archive" in err
    assert "pickled" not in err


# ----------------------------------------------------------------------------- 1d: bin widths
@pytest.mark.parametrize("flag, option", [("--rdf-bin-width", "rdf_bin_width"),
                                          ("--profile-bin-width", "profile_bin_width")])
def test_bin_width_flags_are_named(tmp_path, capsys, flag, option):
    code, err = _cli(["analyze", tmp_path, f"{flag}=-0.5"], capsys)
    assert code == 2 and f"{option} ({flag})" in err and "got -0.5" in err


@pytest.mark.parametrize("option, value", [("thesis_rdf_bin_width", 0.0), ("voronoi_bin_width", 2.0)])
def test_bin_width_options_are_named(tmp_path, option, value):
    with pytest.raises(ValueError, match=f"^{option}: expected a positive number"):
        analyze_run(tmp_path, **{option: value})


# ----------------------------------------------------------------------------- 1e: checkpoints
def _two_checkpoints(folder):
    ckpt = checkpoint.Checkpointer(folder)
    for value in range(3):  # keeps steps 1 and 2
        ckpt.save({"x": np.arange(4) + value}, {"note": "test"})
    ckpt.close()
    assert ckpt.steps() == [1, 2]


def test_corrupt_latest_checkpoint_suggests_a_verified_older_one(tmp_path):
    folder = tmp_path / "checkpoints"
    _two_checkpoints(folder)
    shutil.rmtree(folder / "2" / "meta")
    with pytest.raises(checkpoint.CheckpointError) as info:
        checkpoint.Checkpointer(folder).restore()
    message = str(info.value)
    assert "checkpoint 2 is unreadable or corrupt" in message
    assert f"remove {str(folder / '2')!r} to resume from checkpoint 1 (verified)" in message


def test_no_usable_checkpoint_is_not_suggested(tmp_path, capsys):
    """Both checkpoints are corrupt: the hint must not send the user to checkpoint 1."""
    folder = tmp_path / "checkpoints"
    _two_checkpoints(folder)
    shutil.rmtree(folder / "2" / "meta")
    shutil.rmtree(folder / "1" / "arrays")
    code, err = _cli(["run", "--resume", tmp_path, "--no-progress"], capsys)
    assert code == 2 and "checkpoint 2 is unreadable or corrupt" in err
    assert "no older checkpoint is usable either (checked [1]" in err
    assert "without --resume" in err and "resume from checkpoint 1" not in err


# ----------------------------------------------------------------------------- 2: allocations
def test_tiny_diameter_is_refused_quickly_through_the_cli(capsys):
    """d = 1e-5 in a 2 x 2 x 4 box used to ask for a 17 PiB cell table. Now the scene is refused
    before anything is built: float32 coordinates near 4 are stored to 4.8e-7, so trial moves of
    d / 6 would be rounded to a few steps."""
    start = time.perf_counter()
    code, err = _cli(["pour", "--n", 20, "--diameter", 1e-5, "--box", 2, 2, 4, "--max-sweeps", 10,
                      "--no-progress"], capsys)
    assert time.perf_counter() - start < 5.0
    assert code == 2 and "max_move" in err and "float32" in err and "dtype float64" in err


def test_absurd_sphere_count_is_refused_before_allocating(capsys):
    # below the int32 cap on --n (2**31 - 1), which the parser refuses by itself
    code, err = _cli(["pour", "--n", 2 * 10**9, "--no-progress"], capsys)
    assert code == 2 and err.startswith("hsjax: error: n: needs about") and "memory" in err


def test_small_diameter_gets_a_bounded_cell_grid():
    """d = 1e-4 (still resolved in float32): insertion, neighbour list and checkerboard grids hold
    at most limit_cell_counts cells instead of (L / d)^3 = 1e12 or more."""
    limit = max(scene_lib.MIN_CELL_LIMIT, scene_lib.MAX_CELLS_PER_SPHERE * 300)
    scene = Scene.create(300, (2.0, 2.0, 4.0), 1e-4)
    start = time.perf_counter()
    positions = initial.random_insertion(scene, 0, batch=64)  # five rounds through the grid
    assert initial.check_configuration(scene, positions)["overlaps"] == 0
    spec = neighbours.allocate(scene, positions, all_pairs=False)
    assert math.prod(spec.grid) <= limit and spec.capacity >= 1
    assert all(side >= 1e-4 for side in spec.cell_side)
    checkerboard = Scene.create(300, (2.0, 2.0, 4.0), 1e-4, strategy="checkerboard")
    assert math.prod(checkerboard.cell_grid) <= limit
    assert time.perf_counter() - start < 5.0


def test_neighbour_capacity_beyond_memory_names_the_parameter(monkeypatch):
    """Lists that cannot fit are refused (naming the capacity and what to change) before the host
    count or any device array exists; the machine's memory is faked down to 1 KiB."""
    scene = Scene.create(500, (4.0, 4.0, 4.0), 0.3)
    positions = initial.lattice(scene)
    monkeypatch.setattr(scene_lib, "physical_memory_bytes", lambda: 1024)
    with pytest.raises(SceneError, match=r"^neighbour capacity: needs about .* GiB, more than this "
                                         r"machine's .* of memory; K = \d+ .*neighbour_skin"):
        neighbours.allocate(scene, positions, all_pairs=False)


def test_physical_memory_is_known_here():
    memory = scene_lib.physical_memory_bytes()
    assert memory is None or memory > 2**28
    if hasattr(os, "sysconf"):
        assert memory is not None
