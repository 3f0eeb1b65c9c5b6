"""hsjax analyze fits every bed: thin beds, size scans of either layout, schedule sweeps.

The packings are simple cubic lattices written by hand, so every packing fraction is known:
any slab a whole number of lattice periods thick, and the whole bed, hold exactly pi / 6.
"""

import json

import numpy as np
import pytest

from hsjax.analysis import analyze_run, load_run
from hsjax.cli import main

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
SIMPLE_CUBIC = np.pi / 6


def simple_cubic(side: int, layers: int, d: float) -> np.ndarray:
    """(side * side * layers, 3) centres of a touching simple cubic stack on the floor."""
    index = np.stack(
        np.meshgrid(np.arange(side), np.arange(side), np.arange(layers), indexing="ij"), -1
    )
    return (index.reshape(-1, 3) + 0.5) * d


def padded(packings: list, slots: int):
    """Positions (B, slots, 3), active (B, slots) of packings with fewer spheres than slots."""
    positions = np.full((len(packings), slots, 3), np.nan)
    active = np.zeros((len(packings), slots), dtype=bool)
    for b, points in enumerate(packings):
        positions[b, : len(points)] = points
        active[b, : len(points)] = True
    return positions, active


def write_folder(directory, summary=None, **arrays):
    directory.mkdir(parents=True, exist_ok=True)
    np.savez(directory / "final.npz", **arrays)
    if summary is not None:
        (directory / "summary.json").write_text(json.dumps(summary))
    return directory


def strict_json(path):
    """Parse ``path`` refusing NaN / Infinity tokens (which json.loads accepts by default)."""

    def refuse(token):
        raise ValueError(f"{path}: non-standard JSON token {token}")

    return json.loads(path.read_text(), parse_constant=refuse)


def undefined_without_reason(entry, where="member"):
    """Paths of null numbers in ``entry`` that have no ``<key>_note`` or ``note`` beside them."""
    missing = []
    if isinstance(entry, dict):
        for key, value in entry.items():
            if value is None and f"{key}_note" not in entry and "note" not in entry:
                missing.append(f"{where}.{key}")
            missing += undefined_without_reason(value, f"{where}.{key}")
    return missing


@pytest.fixture
def thin_bed(tmp_path):
    """The thesis's 64 spheres of d = 0.75 on a 3 x 3 floor: four layers (a 4 d bed), and a
    second member of only two of those layers (a 2 d bed, padded to 64 slots)."""
    d = 0.75
    four = simple_cubic(4, 4, d)
    positions, active = padded([four, four[four[:, 2] < 2 * d]], 64)
    return write_folder(
        tmp_path / "thin",
        positions=positions,
        diameters=np.full(64, d),
        box=np.array([3.0, 3.0, 5.0]),
        periodic=np.array([True, True, False]),
        active=active,
    )


def test_a_thin_bed_is_analysed_over_a_fitted_region(thin_bed, capsys):
    assert main(["analyze", str(thin_bed)]) == 0
    printed = capsys.readouterr().out
    assert "bulk packing fraction: n/a (" in printed and "whole-bed packing fraction" in printed
    out = thin_bed / "analysis"
    result = strict_json(out / "analysis.json")
    four, two = result["members"]
    for member, layers in ((four, 4), (two, 2)):
        assert member["bulk_packing_fraction"] is None
        assert member["bulk_packing_fraction_note"].startswith(f"bed {layers} d thick, thinner")
        assert member["nearest_neighbours"]["corrected_bulk_packing_fraction"] is None
        assert member["bed_packing_fraction"] == pytest.approx(SIMPLE_CUBIC, rel=1e-12)
        assert member["bed_top_over_d"] == pytest.approx(layers)
        assert member["plane_growth"]["packing_fraction"][2] == pytest.approx(SIMPLE_CUBIC)
        assert undefined_without_reason(member) == []
    # Margins 3 d and 2 d scaled by (4 - 1) / 5: the region [1.8 d, 2.8 d], one lattice period.
    region = four["region"]
    assert region["kind"] == "fitted" and region["is_default_bulk_region"] is False
    assert [region["z_lo_over_d"], region["z_hi_over_d"]] == pytest.approx([1.8, 2.8])
    assert [region["z_lo"], region["z_hi"]] == pytest.approx([1.35, 2.1])
    assert region["thickness_over_d"] == pytest.approx(1.0)
    assert region["num_sphere_centres"] == 16 and "fitted" in region["description"]
    assert four["region_packing_fraction"] == pytest.approx(SIMPLE_CUBIC, rel=1e-12)
    # Structure over the region: the third layer, inside the lattice.
    assert four["coordination"]["1.01"]["mean"] == pytest.approx(6.0)
    assert four["coordination"]["1.01"]["num_spheres"] == 16
    assert four["rdf"]["num_origins"] == 16
    assert np.isfinite(four["order"]["q6_local_mean"])
    assert four["voronoi"]["num_cells_used"] == 16
    assert four["voronoi"]["mean_local_packing_fraction"] == pytest.approx(SIMPLE_CUBIC)
    # The 2 d bed: [0.6 d, 1.6 d] holds only its top layer, whose cells reach the top.
    assert [two["region"]["z_lo_over_d"], two["region"]["z_hi_over_d"]] == pytest.approx([0.6, 1.6])
    assert two["voronoi"]["mean_local_packing_fraction"] is None
    assert "bed top" in two["voronoi"]["note"]
    ensemble = result["ensemble"]
    assert ensemble["bulk_packing_fraction"]["n"] == 0
    assert "members [0]" in ensemble["bulk_packing_fraction_note"]
    assert ensemble["bed_packing_fraction"]["mean"] == pytest.approx(SIMPLE_CUBIC)
    assert result["groups"] is None and result["groups_note"]
    for name in ("phi_profile", "g_r", "coordination", "nn_cdf", "voronoi_local_phi"):
        assert (out / f"{name}.png").read_bytes()[:8] == PNG_SIGNATURE
    for b in range(2):
        assert (out / "members" / f"member_{b:03d}" / "report.png").is_file()


def size_scan(tmp_path, layout: str):
    """Two systems, two replicas each: N = 16 x 8 layers of d = 0.5 and N = 25 x 10 of d = 0.4,
    on a 2 x 2 floor (8 d and 10 d beds), written as each writer of final.npz wrote them."""
    small, large = simple_cubic(4, 8, 0.5), simple_cubic(5, 10, 0.4)
    members = [0, 0, 1, 1]
    packings = [small, small, large, large]
    slots = len(large)
    positions, active = padded(packings, slots)
    own = np.zeros((4, slots))
    own[:2, : len(small)], own[2:, : len(large)] = 0.5, 0.4
    arrays = {"box": np.array([2.0, 2.0, 8.0]), "periodic": np.array([True, True, False])}
    arrays.update(positions=positions, active=active)
    summary = {
        "study": {"kind": "size_scan", "systems": [[128, 0.5], [250, 0.4]], "members": members}
    }
    if layout == "padded":  # per-slot diameters of the largest system, members' own beside
        arrays.update(diameters=np.full(slots, 0.4), member_diameters=own)
    elif layout == "grouped":  # one diameter per system, and the system of each member
        arrays.update(diameters=np.array([0.5, 0.4]), member_diameters=own, members=members)
    else:  # format 1
        arrays.update(
            format_version=np.asarray(1),
            diameters=own,
            groups=np.array(members),
            labels=np.array(["N = 128, d = 0.5", "N = 250, d = 0.4"]),
        )
        summary = None
    return write_folder(tmp_path / layout, summary, **arrays), own, active


@pytest.mark.parametrize("layout", ["padded", "grouped", "format1"])
def test_load_run_gives_each_member_its_own_diameters(tmp_path, layout):
    folder, own, active = size_scan(tmp_path, layout)
    run = load_run(folder)
    assert run["diameters"].shape == (4, 250)
    np.testing.assert_array_equal(run["diameters"][active], own[active])
    np.testing.assert_array_equal(run["groups"], [0, 0, 1, 1])
    assert run["labels"] == ["N = 128, d = 0.5"] * 2 + ["N = 250, d = 0.4"] * 2
    assert run["group_kind"] == ("group" if layout == "format1" else "system")
    assert run["format_version"] == (1 if layout == "format1" else 0)


def test_a_size_scan_is_reported_per_system_with_the_members_own_diameters(tmp_path):
    folder, _, _ = size_scan(tmp_path, "padded")
    out = tmp_path / "out"
    analyze_run(folder, out, voronoi=False, spherical_growth=False, member_plots="none")
    result = strict_json(out / "analysis.json")
    # Each member in units of its own d: its bulk region [3 d, top - 2 d] is three or five
    # whole lattice periods, so pi / 6 exactly (the per-slot 0.4 would give 0.512 pi / 6).
    for member, d in zip(result["members"], (0.5, 0.5, 0.4, 0.4), strict=True):
        assert member["reference_diameter"] == d
        assert member["region"]["kind"] == "bulk"
        assert member["bulk_packing_fraction"] == pytest.approx(SIMPLE_CUBIC, rel=1e-12)
        assert member["bed_packing_fraction"] == pytest.approx(SIMPLE_CUBIC, rel=1e-12)
    assert result["reference_diameter"] is None and "own" in result["reference_diameter_note"]
    groups = result["groups"]
    assert groups["kind"] == "system"
    rows = {row["label"]: row for row in groups["rows"]}
    assert sorted(rows) == ["N = 128, d = 0.5", "N = 250, d = 0.4"]
    assert rows["N = 128, d = 0.5"]["members"] == [0, 1]
    assert rows["N = 250, d = 0.4"]["num_spheres"] == 250
    assert rows["N = 250, d = 0.4"]["diameter"] == 0.4
    bulk = rows["N = 128, d = 0.5"]["ensemble"]["bulk_packing_fraction"]
    assert bulk["mean"] == pytest.approx(SIMPLE_CUBIC) and bulk["n"] == 2
    lines = (out / "groups.csv").read_text().splitlines()
    assert lines[0].startswith("group,label,num_members,num_spheres,diameter")
    assert len(lines) == 3 and lines[1].startswith('0,"N = 128, d = 0.5",2,128,0.5')
    assert (out / "phi_by_group.png").read_bytes()[:8] == PNG_SIGNATURE


def test_a_schedule_sweep_is_reported_per_schedule(tmp_path, capsys):
    d = 0.75
    four = simple_cubic(4, 4, d)
    three = four[four[:, 2] < 3 * d]
    positions, active = padded([four, three, four, three], 64)
    summary = {
        "protocols": [
            {
                "kind": "anneal",
                "schedules": [
                    {"kind": "thesis", "label": "thesis(scale=0.01)"},
                    {"kind": "linear", "label": "linear(end=0.0, start=1.0, sweeps=100)"},
                ],
                "schedule_of_member": [0, 1, 0, 1],
            }
        ]
    }
    folder = write_folder(
        tmp_path / "sweep",
        summary,
        positions=positions,
        diameters=np.full(64, d),
        box=np.array([3.0, 3.0, 5.0]),
        periodic=np.array([True, True, False]),
        active=active,
        member_diameters=np.full((4, 64), d),
    )
    args = ["analyze", str(folder), "--no-voronoi", "--no-spherical-growth"]
    assert main(args + ["--member-plots", "none"]) == 0
    assert "per schedule" in capsys.readouterr().out
    result = strict_json(folder / "analysis" / "analysis.json")
    groups = result["groups"]
    assert groups["kind"] == "schedule"
    assert [row["label"] for row in groups["rows"]] == [
        "thesis(scale=0.01)",
        "linear(end=0.0, start=1.0, sweeps=100)",
    ]
    assert [row["members"] for row in groups["rows"]] == [[0, 2], [1, 3]]
    assert [row["num_spheres"] for row in groups["rows"]] == [64, 48]
    for row in groups["rows"]:
        ensemble = row["ensemble"]
        assert ensemble["bulk_packing_fraction"]["mean"] is None
        assert "thinner than" in ensemble["bulk_packing_fraction_note"]
        assert ensemble["bed_packing_fraction"]["mean"] == pytest.approx(SIMPLE_CUBIC)
        assert ensemble["region_packing_fraction"]["n"] == 2
    assert result["members"][1]["label"] == "linear(end=0.0, start=1.0, sweeps=100)"
    assert (folder / "analysis" / "phi_by_group.png").is_file()


def test_a_periodic_box_without_floor_is_analysed_whole(tmp_path):
    grid = simple_cubic(4, 4, 1.0)
    folder = write_folder(
        tmp_path / "bulk",
        positions=grid[None],
        diameters=np.ones(64),
        box=np.array([4.0, 4.0, 4.0]),
        periodic=np.array([True, True, True]),
    )
    result = analyze_run(folder, spherical_growth=False, member_plots="none")
    (member,) = result["members"]
    assert member["region"]["kind"] == "whole_box" and member["region"]["is_default_bulk_region"]
    assert [member["region"]["z_lo"], member["region"]["z_hi"]] == [0.0, 4.0]
    for key in ("bulk_packing_fraction", "region_packing_fraction", "bed_packing_fraction"):
        assert member[key] == pytest.approx(SIMPLE_CUBIC, rel=1e-12)
    assert member["coordination"]["1.01"]["mean"] == pytest.approx(6.0)
    assert member["voronoi"]["mean_local_packing_fraction"] == pytest.approx(SIMPLE_CUBIC)
    strict_json(folder / "analysis" / "analysis.json")


def test_out_must_be_a_folder(thin_bed, tmp_path, capsys):
    target = tmp_path / "a_file"
    target.write_text("mine")
    assert main(["analyze", str(thin_bed), "--out", str(target)]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1
    assert error.startswith("hsjax: error: --out:") and "must be a folder" in error
    assert target.read_text() == "mine"
    with pytest.raises(ValueError, match="out_dir: .* must be a folder"):
        analyze_run(thin_bed, target)


def test_a_new_analysis_replaces_the_previous_one(tmp_path, thin_bed):
    out = tmp_path / "out"
    options = {"voronoi": False, "spherical_growth": False, "member_plots": "none"}
    analyze_run(thin_bed, out, **options)
    assert (out / "members" / "member_001" / "phi_profile.csv").is_file()
    (out / "notes.txt").write_text("a user's own file")
    d = 0.75
    single = write_folder(
        tmp_path / "single",
        positions=simple_cubic(4, 4, d)[None],
        diameters=np.full(64, d),
        box=np.array([3.0, 3.0, 5.0]),
        periodic=np.array([True, True, False]),
    )
    result = analyze_run(single, out, **options)
    assert result["num_members"] == 1
    assert sorted(p.name for p in (out / "members").iterdir()) == ["member_000"]
    assert (out / "notes.txt").read_text() == "a user's own file"
    assert strict_json(out / "analysis.json")["num_members"] == 1
