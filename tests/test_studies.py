"""Size scans (members of different N and d padded to one shape) and schedule sweeps.

The unpadded reference system is the scene of test_protocols (N = 120, d = 0.3, thermal, two
members, chunks of 50), so its compiled kernel is shared.
"""

import json

import numpy as np
import pytest

from hsjax import initial, protocols, run, schedules, studies
from hsjax.cli import main
from hsjax.scene import Scene

BOX = (1.2, 1.2, 4.5)
SYSTEMS = [(120, 0.3), (150, 0.25)]  # the first is padded to 150 slots
T_STAR = 2.0
EQUILIBRATE, SWEEPS, EVERY = 300, 1500, 50


@pytest.fixture(scope="module")
def scan():
    return studies.size_scan(SYSTEMS, BOX, replicas=1, seed=9, temperature=T_STAR, thermal=True, layout="padded",
                             protocols=[dict(kind="sample", sweeps=SWEEPS, equilibrate=EQUILIBRATE, every=EVERY)])


def _heights(samples, active):
    """(B, S) mean height and mean squared height of the active spheres of every sample."""
    z = samples[..., 2]
    mask = active[:, None, :]
    mean = np.where(mask, z, 0).sum(-1) / mask.sum(-1)
    square = np.where(mask, z * z, 0).sum(-1) / mask.sum(-1)
    return mean, square


def _block_stats(values, blocks=10):
    """Mean and standard error over replicas x blocks of the time series (B, S)."""
    b, s = values.shape
    usable = s - s % blocks
    means = values[:, :usable].reshape(b, blocks, -1).mean(-1).ravel()
    return means.mean(), means.std(ddof=1) / np.sqrt(means.size)


def test_scan_layout_and_inactive_slots(scan):
    ens = scan.ensemble
    assert ens.size == 2 and ens.scene.num_spheres == 150 and not ens.scene.monodisperse
    assert scan.members.tolist() == [0, 1]
    active = np.asarray(ens.state.active)
    assert active.sum(1).tolist() == [120, 150]
    diam = np.asarray(ens.diameters)
    assert np.allclose(diam[0], 0.3) and np.allclose(diam[1], 0.25)
    assert np.allclose(ens.defaults["max_move"], [0.05, 0.25 / 6])
    # masses d_ref / d: every member's energy is sum z / d, its own units
    weights = np.asarray(ens.weights)
    assert np.allclose(weights[0], 1 / 0.3) and np.allclose(weights[1], 1 / 0.25)
    parked = studies.park_positions(BOX, 30)
    final = np.asarray(ens.state.positions)
    assert np.array_equal(final[0, 120:], parked.astype(np.float32))  # inactive slots never moved
    assert len(np.unique(parked, axis=0)) == 30
    assert scan.summary["overlaps"] == [0, 0] and scan.summary["outside"] == [0, 0]
    assert [row["n"] for row in scan.table] == [120, 150]
    assert all(row["bulk_packing_fraction"]["count"] <= 1 for row in scan.table)


def test_padded_member_samples_the_unpadded_distribution(scan):
    samples, _ = scan.samples
    active = np.asarray(scan.ensemble.state.active)
    padded_mean, padded_square = _heights(samples[:1], active[:1])
    # the same system, unpadded, two replicas, same temperature and delta
    scene = Scene.create(120, BOX, 0.3, thermal=True, temperature=T_STAR)
    starts = np.stack([initial.random_insertion(scene, s) for s in (21, 22)])
    ens = run.make_ensemble(scene, starts, seed=17)
    _, alone, _ = protocols.sample(ens, SWEEPS, equilibrate=EQUILIBRATE, every=EVERY)
    alone_mean, alone_square = _heights(alone, np.ones((2, 120), bool))
    for a, b in ((padded_mean, alone_mean), (padded_square, alone_square)):
        ma, ea = _block_stats(a)
        mb, eb = _block_stats(b)
        assert abs(ma - mb) < 4 * np.hypot(ea, eb), (ma, ea, mb, eb)
    # the comparison has power: the standard error is well below the thermal spread of heights
    mean, error = _block_stats(alone_mean)
    assert error < 0.02 * mean


def test_batch_members_equal_themselves_run_alone(scan):
    """A padded member, and a member of a K-schedule batch, run alone with the same keys (and
    sweep counter) reproduce their run in the batch bit for bit."""
    ens = scan.ensemble
    pair = [schedules.linear(2.0, 0.0, 100), schedules.cosine(1.0, 0.0, 100)]
    batch = protocols.anneal(ens, pair, chunk=EVERY)
    for member in (0, 1):
        alone = protocols.anneal(run.select_members(ens, [member]), pair[member], chunk=EVERY)
        assert np.array_equal(np.asarray(alone.run.ensemble.state.positions)[0],
                              np.asarray(batch.run.ensemble.state.positions)[member])
        assert np.array_equal(alone.run.infos["accepted"][:, 0], batch.run.infos["accepted"][:, member])
        assert np.array_equal(alone.temperatures[:, 0], batch.temperatures[:, member])
    assert not np.array_equal(batch.temperatures[:, 0], batch.temperatures[:, 1])


def test_padded_ensemble_validation():
    with pytest.raises(ValueError, match="systems\\[1\\]"):
        studies.padded_ensemble([(10, 0.3), (0, 0.3)], BOX)
    with pytest.raises(ValueError, match="systems\\[0\\]"):
        studies.padded_ensemble([(10, -0.3)], BOX)
    with pytest.raises(ValueError, match="kind"):
        studies.size_scan([(10, 0.3)], BOX, protocols=[dict(kind="melt")])


def test_group_statistics():
    stats = studies.group_statistics([0.5, 0.7, None, 0.6, float("nan")], [0, 0, 1, 1, 1], 2)
    assert stats[0]["mean"] == pytest.approx(0.6) and stats[0]["std"] == pytest.approx(np.std([0.5, 0.7], ddof=1))
    # one defined value: no spread, and the reason beside the undefined std (strict JSON)
    assert stats[1]["count"] == 1 and stats[1]["std"] is None and stats[1]["sem"] is None
    assert "one member" in stats[1]["note"] and stats[1]["mean"] == pytest.approx(0.6)


def test_anneal_command_sweeps_schedules_in_one_ensemble(tmp_path, capsys):
    out = tmp_path / "sweep"
    argv = ["anneal", "--n", "120", "--diameter", "0.3", "--box", "1.2", "1.2", "4.5", "--seed", "2",
            "--schedules", "constant:value=0.5,sweeps=100", "linear:start=0.5,end=0,sweeps=100",
            "--quench", "50", "--chunk", "50", "--out", str(out), "--json", "--no-progress"]
    # schedules of unequal lengths are refused, not padded with invented temperatures
    unequal = [a.replace("sweeps=100", "sweeps=150", 1) if a.startswith("constant") else a for a in argv]
    assert main([*unequal[:-3], str(tmp_path / "unequal"), "--no-progress"]) == 2
    assert "equal lengths" in capsys.readouterr().err and not (tmp_path / "unequal").exists()
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    table = summary["schedule_sweep"]
    assert [row["schedule"]["kind"] for row in table] == ["join", "join"]  # + quench
    anneal = summary["protocols"][0]
    assert anneal["sweeps"] == 150 and anneal["schedule_of_member"] == [0, 1]
    assert anneal["final_temperature"] == [0.0, 0.0]
    phi = summary["bulk_packing_fraction"]
    for k, row in enumerate(table):
        assert row["bulk_packing_fraction"]["values"] == [phi[k]]
    rows = [line.split(",") for line in (out / "trace.csv").read_text().splitlines()[1:]]
    assert {int(r[3]) for r in rows} == {100, 150}
    with pytest.raises(SystemExit):
        main(["anneal", "--scale", "0"])
    assert main(["scan", "--systems", "64-0.75"]) == 2
