"""GSD and extended-XYZ files read back with their own readers (gsd, ASE) and a plain parser."""

import numpy as np
import pytest

from hsjax import trajectory


@pytest.fixture
def frames(rng):
    positions = (rng.random((3, 40, 3)) * [3.0, 3.0, 2.0]).astype(np.float32)
    positions[2, 5, 2] = 6.5  # a sphere above the box height: Lz grows to hold it
    diameters = np.where(np.arange(40) < 8, 0.5, 0.3).astype(np.float32)
    active = np.ones((3, 40), bool)
    active[1, 30:] = False  # padding slots are not written
    return positions, diameters, active


def test_gsd_reads_back_with_gsd(tmp_path, frames):
    import gsd.hoomd

    positions, diameters, active = frames
    path = tmp_path / "t.gsd"
    trajectory.write_gsd(path, positions, diameters, (3.0, 3.0, 5.0), active=active, sweeps=[0, 100, 200],
                         energies=[1.0, 2.0, 3.0], masses=np.ones(40))
    with gsd.hoomd.open(str(path), "r") as traj:
        assert len(traj) == 3
        assert [f.configuration.step for f in traj] == [0, 100, 200]
        assert [f.particles.N for f in traj] == [40, 30, 40]
        assert traj[0].particles.types == ["d0.3", "d0.5"]
        assert np.array_equal(traj[0].particles.typeid, (diameters == 0.5).astype(np.uint32))
        for f, frame in enumerate(traj):
            sel = active[f]
            box = np.asarray(frame.configuration.box)
            assert np.allclose(box[:2], 3.0) and np.all(box[3:] == 0)
            assert np.all(np.abs(frame.particles.position) <= box[:3] / 2 + 1e-6)  # inside the HOOMD box
            back = frame.particles.position + frame.log["hsjax/origin"]
            assert np.allclose(back, positions[f][sel], atol=1e-6, rtol=0)
            assert np.array_equal(frame.particles.diameter, diameters[sel])
        assert traj[0].configuration.box[2] == 5.0 and traj[2].configuration.box[2] == pytest.approx(6.75)
        assert traj[1].log["hsjax/potential_energy"][0] == 2.0
    back = trajectory.read_gsd(path)
    assert np.allclose(back[1]["positions"], positions[1][:30], atol=1e-6, rtol=0)
    trajectory.write_gsd(path, positions[0], diameters, (3.0, 3.0, 5.0), mode="a")
    assert len(trajectory.read_gsd(path)) == 4


def test_xyz_reads_back_with_ase_and_plain_parser(tmp_path, frames):
    import ase.io

    positions, diameters, active = frames
    path = tmp_path / "t.xyz"
    trajectory.write_xyz(path, positions, diameters, (3.0, 3.0, 5.0), active=active, sweeps=[0, 100, 200],
                         members=[0, 1, 2])
    atoms = ase.io.read(str(path), index=":")
    assert len(atoms) == 3 and [len(a) for a in atoms] == [40, 30, 40]
    for f, a in enumerate(atoms):
        sel = active[f]
        assert np.array_equal(a.positions.astype(np.float32), positions[f][sel])  # exact for float32
        assert np.array_equal(a.arrays["diameter"].astype(np.float32), diameters[sel])
        assert np.allclose(a.arrays["radius"], diameters[sel] / 2)
        assert a.pbc.tolist() == [True, True, False]
        assert a.info["sweep"] == 100 * f and a.info["member"] == f
    assert np.allclose(atoms[0].cell.lengths(), [3.0, 3.0, 5.0])
    assert atoms[2].cell.lengths()[2] == pytest.approx(6.75)
    plain = trajectory.read_xyz(path)
    assert np.array_equal(plain[1]["positions"].astype(np.float32), positions[1][:30])
    # float64 positions keep all their digits
    exact = np.random.default_rng(1).random((5, 3))
    trajectory.write_xyz(tmp_path / "e.xyz", exact, np.full(5, 0.1), (1.0, 1.0, 1.0))
    assert np.array_equal(ase.io.read(str(tmp_path / "e.xyz")).positions, exact)
