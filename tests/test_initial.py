
import numpy as np
import pytest

from hsjax import initial
from hsjax.scene import Scene, thesis_scene


def test_random_insertion_thesis_scene_valid_and_deterministic():
    scene = thesis_scene()
    a = initial.random_insertion(scene, 3)
    b = initial.random_insertion(scene, 3)
    c = initial.random_insertion(scene, 4)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    report = initial.check_configuration(scene, a)
    assert report["overlaps"] == 0 and report["outside"] == 0
    assert a[:, 2].min() >= 0.15 and a[:, 2].max() <= 5.0 - 0.15


def test_random_insertion_polydisperse_and_walls():
    diam = np.r_[np.full(20, 0.6), np.full(200, 0.2)]
    scene = Scene.create(220, (3.0, 3.0, 4.0), diameters=diam, periodic=(False, True, False), max_move=0.05)
    pos = initial.random_insertion(scene, 0)
    report = initial.check_configuration(scene, pos)
    assert report["overlaps"] == 0 and report["outside"] == 0


def test_insertion_that_cannot_succeed_reports_count():
    # 100 spheres of d = 1 in a 4 x 4 x 4 box: packing fraction 0.82 > any packing
    scene = Scene.create(60, (4.0, 4.0, 4.0), 1.0, max_move=0.1)
    with pytest.raises(initial.InsertionError, match=r"placed (\d+) of 60 spheres"):
        initial.random_insertion(scene, 0, max_attempts=20000)


def test_lattice_and_its_errors():
    scene = thesis_scene()
    pos = initial.lattice(scene)
    assert pos.shape == (1000, 3)
    assert initial.check_configuration(scene, pos)["overlaps"] == 0
    tall = Scene.create(1000, (3.0, 3.0, 2.6), 0.3)
    with pytest.raises(initial.InsertionError, match="only .* fit below the insertion height"):
        initial.lattice(tall)


def test_layered_start():
    diam = np.r_[np.full(2 * 4 * 4, 0.6), np.full(300, 0.2)]
    scene = Scene.create(len(diam), (3.0, 3.0, 5.0), diameters=diam, max_move=0.05)
    pos = initial.layered(scene, 1, (2, 4, 4))
    assert initial.check_configuration(scene, pos)["overlaps"] == 0
    big, small = pos[:32], pos[32:]
    assert np.allclose(np.sort(np.unique(np.round(big[:, 2], 6))), [0.3, 0.9])
    assert small[:, 2].min() >= 2 * 0.6 + 0.1 - 1e-6
    # 5 x fl32(0.6) > 3.0: the lattice would overlap its periodic image; refused, not rounded
    with pytest.raises(initial.InsertionError, match="need a floor of"):
        initial.layered(Scene.create(350, (3.0, 3.0, 5.0), diameters=np.r_[np.full(50, 0.6), np.full(300, 0.2)],
                                     max_move=0.05), 1, (2, 5, 5))


def test_positions_from_file(tmp_path):
    scene = thesis_scene(n=50)
    pos = initial.random_insertion(scene, 2)
    np.savez(tmp_path / "start.npz", positions=pos, diameters=np.full(50, 0.3))
    np.savetxt(tmp_path / "start.txt", pos)
    for name in ("start.npz", "start.txt"):
        loaded, _ = initial.load_positions(tmp_path / name)
        assert np.allclose(initial.from_array(scene, loaded), pos)
    bad = pos.copy()
    bad[1] = bad[0] + 0.01
    with pytest.raises(initial.InsertionError, match="overlapping"):
        initial.from_array(scene, bad)
    with pytest.raises(initial.InsertionError, match="expected shape"):
        initial.from_array(scene, pos[:10])
    with pytest.raises(initial.InsertionError, match="no such file"):
        initial.load_positions(tmp_path / "missing.npz")
