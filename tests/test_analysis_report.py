"""analyze_run end to end, the analyze command, batches with padding, and input errors."""

import argparse
import csv
import json

import numpy as np
import pytest

from hsjax.analysis import (
    add_analyze_command,
    analyze_run,
    bulk_packing_fraction,
    coordination_numbers,
    nearest_neighbours,
    packing_fraction_profile,
    radial_distribution,
    steinhardt_order,
    voronoi_cells,
)

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def simple_cubic_slab(layers=9, side=5, jitter=0.0, seed=0):
    grid = np.stack(
        np.meshgrid(
            np.arange(side) + 0.5, np.arange(side) + 0.5, np.arange(layers) + 0.5, indexing="ij"
        ),
        -1,
    ).reshape(-1, 3)
    if jitter:
        grid = grid + np.random.default_rng(seed).uniform(-jitter, jitter, grid.shape) * [1, 1, 0]
    return grid


def write_run(directory, positions, diameters, box, periodic, active=None):
    directory.mkdir(parents=True, exist_ok=True)
    arrays = dict(
        positions=positions,
        diameters=diameters,
        box=np.asarray(box, float),
        periodic=np.asarray(periodic, bool),
    )
    if active is not None:
        arrays["active"] = active
    np.savez(directory / "final.npz", **arrays)
    (directory / "summary.json").write_text(json.dumps({"sampler": "test"}))
    return directory


@pytest.fixture
def lattice_run(tmp_path):
    """Two members: a simple cubic stack of 9 layers, and the same with its top layer off.

    The top layer of the second member is switched off through ``active`` (padding slots).
    """
    grid = simple_cubic_slab()
    positions = np.stack([grid, grid])
    active = np.ones((2, len(grid)), dtype=bool)
    active[1, grid[:, 2] > 8] = False
    positions[1, ~active[1]] = np.nan  # padding slots may hold anything
    return write_run(
        tmp_path / "run",
        positions,
        np.ones(len(grid)),
        (5.0, 5.0, 30.0),
        (True, True, False),
        active,
    )


def read_csv(path):
    with open(path) as handle:
        rows = list(csv.reader(handle))
    return rows[0], np.array(rows[1:], dtype=float)


def test_analyze_run_end_to_end(lattice_run, tmp_path):
    out = tmp_path / "out"
    result = analyze_run(lattice_run, out, rdf_r_max=2.5, order_neighbours=6)
    saved = json.loads((out / "analysis.json").read_text())
    assert saved["num_members"] == 2 and saved == json.loads(json.dumps(result))
    assert saved["run_summary"] == {"sampler": "test"}
    members = saved["members"]
    assert [m["num_spheres"] for m in members] == [225, 200]
    # Bed tops 9 and 8; bulk regions [3, 7] and [3, 6] hold whole lattice periods: pi / 6.
    assert [m["bed_top_over_d"] for m in members] == pytest.approx([9.0, 8.0])
    for member in members:
        assert member["bulk_packing_fraction"] == pytest.approx(np.pi / 6, rel=1e-12)
        assert member["coordination"]["1.05"]["mean"] == pytest.approx(6.0)
        assert member["nearest_neighbours"]["median_over_contact"] == pytest.approx(1.0)
        # Six nearest neighbours of simple cubic: q4 = sqrt(7/12), q6 = sqrt(1/8) exactly.
        assert member["order"]["q4_local_mean"] == pytest.approx(np.sqrt(7 / 12), abs=1e-9)
        assert member["order"]["q6_local_mean"] == pytest.approx(np.sqrt(1 / 8), abs=1e-9)
        assert member["voronoi"]["volume_sum"] == pytest.approx(
            member["voronoi"]["container_volume"], rel=1e-10
        )
    ensemble = saved["ensemble"]
    assert ensemble["bulk_packing_fraction"]["mean"] == pytest.approx(np.pi / 6, rel=1e-12)
    assert ensemble["bulk_packing_fraction"]["n"] == 2
    for name in ("phi_profile", "g_r", "g_code", "coordination", "nn_cdf", "voronoi_local_phi"):
        assert (out / "ensemble" / f"{name}.csv").is_file()
        for b in range(2):
            assert (out / "members" / f"member_{b:03d}" / f"{name}.csv").is_file()
    for name in ("phi_profile", "g_r", "coordination", "nn_cdf", "voronoi_local_phi"):
        assert (out / f"{name}.png").read_bytes()[:8] == PNG_SIGNATURE
    assert (out / "members" / "member_001" / "report.png").read_bytes()[:8] == PNG_SIGNATURE
    # The member profile CSV integrates to that member's sphere volume.
    header, table = read_csv(out / "members" / "member_001" / "phi_profile.csv")
    assert header == ["z_over_d", "phi"]
    dz = np.diff(table[:, 0]).mean()
    assert np.sum(table[:, 1]) * dz * 25.0 == pytest.approx(200 * np.pi / 6, rel=1e-9)
    header, table = read_csv(out / "members" / "member_000" / "coordination.csv")
    assert header[0] == "contacts" and table[6, header.index("count_1.05")] > 0
    header, table = read_csv(out / "members" / "member_000" / "nn_cdf.csv")
    assert len(table) == 225 and table[-1, header.index("probability")] == 1.0


def test_analyze_command_registers_and_prints_summary(lattice_run, tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="hsjax")
    subparsers = parser.add_subparsers(dest="command")
    add_analyze_command(subparsers)
    out = tmp_path / "cli"
    args = parser.parse_args(
        [
            "analyze",
            str(lattice_run),
            "--out",
            str(out),
            "--no-voronoi",
            "--tolerances",
            "1.01,1.1",
            "--member-plots",
            "none",
            "--rdf-r-max",
            "2.5",
        ]
    )
    assert args.func(args) == 0
    printed = capsys.readouterr().out
    assert "analysed 2 packing(s)" in printed and "coordination (r <= 1.1 d)" in printed
    saved = json.loads((out / "analysis.json").read_text())
    assert saved["options"]["tolerances"] == [1.01, 1.1]
    assert "voronoi" not in saved["members"][0]
    assert not (out / "members" / "member_000" / "report.png").exists()
    with pytest.raises(SystemExit):
        parser.parse_args(["analyze", str(lattice_run), "--tolerances", "a,b"])


def test_analyze_run_errors_name_the_problem(tmp_path):
    with pytest.raises(ValueError, match="run_dir"):
        analyze_run(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="run_dir.*final.npz"):
        analyze_run(tmp_path / "empty")
    bad = tmp_path / "bad"
    bad.mkdir()
    np.savez(
        bad / "final.npz",
        positions=np.zeros((1, 4, 3)),
        box=np.ones(3) * 5,
        periodic=np.ones(3, bool),
    )
    with pytest.raises(ValueError, match="missing array 'diameters'"):
        analyze_run(bad)
    grid = simple_cubic_slab()
    nan_positions = grid[None].copy()
    nan_positions[0, 7, 2] = np.nan
    run = write_run(
        tmp_path / "nan", nan_positions, np.ones(len(grid)), (5, 5, 30), (True, True, False)
    )
    with pytest.raises(ValueError, match="positions: NaN"):
        analyze_run(run)
    run = write_run(
        tmp_path / "shape", grid[None], np.ones(len(grid) + 1), (5, 5, 30), (True, True, False)
    )
    with pytest.raises(ValueError, match="diameters"):
        analyze_run(run)
    run = write_run(
        tmp_path / "ok", grid[None], np.ones(len(grid)), (5, 5, 30), (True, True, False)
    )
    with pytest.raises(ValueError, match="options: unknown option"):
        analyze_run(run, no_such_option=1)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(positions=np.zeros((4, 2))), "positions"),
        (dict(diameters=np.ones(3)), "diameters"),
        (dict(diameters=-np.ones(4)), "diameters"),
        (dict(box=(1.0, 2.0)), "box"),
        (dict(box=(1.0, -2.0, 3.0)), "box"),
        (dict(periodic=(True, True)), "periodic"),
        (dict(periodic=("x", "y", "z")), "periodic"),
        (dict(active=np.ones(3, bool)), "active"),
        (dict(positions=np.array([[0.5, 0.5, 0.5]] * 3 + [[np.inf, 0, 0]])), "positions: NaN"),
        (dict(reference_diameter=0.0), "reference_diameter"),
    ],
)
def test_bad_inputs_raise_value_errors_naming_the_parameter(kwargs, message):
    arguments = dict(
        positions=np.array([[0.5, 0.5, 0.5], [1.5, 0.5, 0.5], [0.5, 1.5, 0.5], [1.5, 1.5, 0.5]]),
        diameters=np.ones(4),
        box=(2.0, 2.0, 10.0),
        periodic=(True, True, False),
    )
    arguments.update(kwargs)
    with pytest.raises(ValueError, match=message):
        bulk_packing_fraction(**arguments, z_range=(0.0, 1.0))


def test_option_errors_name_the_option():
    grid = simple_cubic_slab()
    with pytest.raises(ValueError, match="floor_margin/top_margin"):
        bulk_packing_fraction(grid, np.ones(len(grid)), (5, 5, 30), floor_margin=5, top_margin=5)
    with pytest.raises(ValueError, match="tolerances"):
        coordination_numbers(grid, np.ones(len(grid)), (5, 5, 30), tolerances=(-1,))
    with pytest.raises(ValueError, match="bin_width"):
        radial_distribution(grid, np.ones(len(grid)), (5, 5, 30), bin_width=0)
    with pytest.raises(ValueError, match="backend"):
        voronoi_cells(grid, np.ones(len(grid)), (5, 5, 30), backend="freud")


def test_batch_with_padding_equals_member_by_member():
    # Two different jittered stacks; the second is padded with 20 inactive NaN slots.
    first = simple_cubic_slab(jitter=0.05, seed=1)
    second = simple_cubic_slab(layers=8, jitter=0.05, seed=2)
    slots = len(first)
    positions = np.full((2, slots, 3), np.nan)
    positions[0], positions[1, : len(second)] = first, second
    active = np.zeros((2, slots), dtype=bool)
    active[0], active[1, : len(second)] = True, True
    box = (5.0, 5.0, 30.0)
    analyses = [
        (bulk_packing_fraction, lambda r: r.packing_fraction),
        (coordination_numbers, lambda r: r.mean),
        (radial_distribution, lambda r: r.g),
        (nearest_neighbours, lambda r: r.median_ratio),
        (steinhardt_order, lambda r: r.local_mean),
        (voronoi_cells, lambda r: r.mean_local_packing_fraction),
    ]
    for function, field in analyses:
        # The unit d must not change between the batch and its members.
        unit = {} if function is nearest_neighbours else {"reference_diameter": 1.0}
        batch = field(function(positions, np.ones(slots), box, active=active, **unit))
        alone = [
            field(function(first, np.ones(slots), box, **unit)),
            field(function(second, np.ones(len(second)), box, **unit)),
        ]
        np.testing.assert_allclose(batch[0], alone[0], rtol=1e-12, err_msg=function.__name__)
        np.testing.assert_allclose(batch[1], alone[1], rtol=1e-12, err_msg=function.__name__)
    # The profile of the batch shares one set of edges and integrates per member.
    profile = packing_fraction_profile(positions, np.ones(slots), box, active=active)
    totals = np.sum(profile.packing_fraction * np.diff(profile.edges), axis=1) * 25.0
    np.testing.assert_allclose(totals, np.array([slots, len(second)]) * np.pi / 6, rtol=1e-12)
