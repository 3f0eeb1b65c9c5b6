"""Every study end to end, as a user chains it: a command with ``--out``, then ``hsjax analyze`` on
its folder, then the files another tool reads (GSD).

Tiny beds (tens of spheres, tens of sweeps): every one is thinner than the bulk region's margins,
which is the hard case for the analysis (bulk values undefined with a reason, a fitted region
stated, everything else given).
"""


import gsd.hoomd
import numpy as np
import pytest
from cli_helpers import read_strict_json, run_cli

from hsjax import outputs

BOX = ["--box", "2", "2", "4"]
POUR = ["--max-sweeps", "400", "--window", "50"]
QUIET = ["--no-progress"]

SCENE_FILE = """
n = 24
box = [2.0, 2.0, 4.0]
diameter = 0.5
seed = 5
[[protocol]]
kind = "pour"
window = 50
max_sweeps = 400
[[protocol]]
kind = "shake"
cycles = 1
passes = 10
[[protocol]]
kind = "sample"
sweeps = 20
every = 10
"""


def _analyse(folder, members, diameters):
    """``hsjax analyze FOLDER``; check every member with its own diameter, the bulk values null
    with a reason (thin beds), the region stated and the plots written. Returns analysis.json.
    The run itself must have left no overlap and no centre outside its walls (recounted from the
    final positions in float64 by the summary)."""
    summary = read_strict_json(folder / "summary.json")
    assert summary["overlaps"] == [0] * members and summary["outside"] == [0] * members
    code, _, err = run_cli(["analyze", str(folder)])
    assert code == 0, err
    result = read_strict_json(folder / "analysis" / "analysis.json")
    assert len(result["members"]) == members
    for member, d in zip(result["members"], diameters):
        assert member["reference_diameter"] == pytest.approx(d)
        assert member["bulk_packing_fraction"] is None and member["bulk_packing_fraction_note"]
        assert member["region"]["kind"] in ("fitted", "whole_bed") and member["region"]["description"]
        assert 0.05 < member["bed_packing_fraction"] < 0.65
        assert member["coordination"] and member["order"]
    for plot in ("phi_profile.png", "g_r.png", "coordination.png"):
        assert (folder / "analysis" / plot).stat().st_size > 1000
    return result


def _gsd_frames(path):
    with gsd.hoomd.open(str(path), "r") as trajectory:
        return [(frame.particles.N, np.array(frame.particles.diameter)) for frame in trajectory]


def test_pour_then_analyze_then_gsd(tmp_path):
    out = tmp_path / "pour"
    code, _, err = run_cli(["pour", "--n", "30", "--diameter", "0.5", *BOX, *POUR, "--replicas", "2", *QUIET,
                         "--out", str(out)])
    assert code == 0, err
    _analyse(out, 2, [0.5, 0.5])
    assert [(n, float(d.max())) for n, d in _gsd_frames(out / "final.gsd")] == [(30, 0.5), (30, 0.5)]
    # the next step: shake the poured bed, starting from the run folder's final.npz (member 0)
    shaken = tmp_path / "shaken"
    code, _, err = run_cli(["shake", "--from", str(out / "final.npz"), "--n", "30", "--diameter", "0.5", *BOX,
                         "--cycles", "1", "--passes", "5", *QUIET, "--out", str(shaken)])
    assert code == 0, err
    start = outputs.read_final(out / "final.npz")["positions"][0]
    assert read_strict_json(shaken / "summary.json")["overlaps"] == [0]
    assert np.abs(outputs.read_final(shaken / "final.npz")["positions"][0] - start).max() < 1.0


def test_run_with_a_protocol_list_then_analyze(tmp_path):
    scene = tmp_path / "scene.toml"
    scene.write_text(SCENE_FILE)
    out = tmp_path / "run"
    code, _, err = run_cli(["run", str(scene), "--out", str(out), *QUIET])
    assert code == 0, err
    summary = read_strict_json(out / "summary.json")
    assert [p["kind"] for p in summary["protocols"]] == ["pour", "shake", "sample"]
    _analyse(out, 1, [0.5])
    with np.load(out / "samples.npz") as samples:
        assert samples["positions"].shape == (1, 2, 24, 3)
    assert (out / "cycles.csv").is_file() and len(_gsd_frames(out / "trajectory" / "member_000.gsd")) >= 4


def test_anneal_two_schedules_then_analyze_per_schedule(tmp_path):
    out = tmp_path / "anneal"
    code, text, err = run_cli(["anneal", "--n", "20", "--diameter", "0.5", *BOX, "--replicas", "2",
                            "--schedules", "constant:value=0.2,sweeps=150", "linear:start=0.4,end=0,sweeps=150",
                            "--quench", "50", "--chunk", "100", *QUIET, "--out", str(out)])
    assert code == 0, err
    assert text.count("schedule            ") == 2
    result = _analyse(out, 4, [0.5] * 4)
    groups = result["groups"]
    assert groups["kind"] == "schedule" and [row["members"] for row in groups["rows"]] == [[0, 1], [2, 3]]
    final = outputs.read_final(out / "final.npz")
    assert final["groups"].tolist() == [0, 0, 1, 1] and len(set(final["labels"])) == 2
    blocks = read_strict_json(out / "summary.json")["estimates"]["by_group"]
    assert [b["members"] for b in blocks] == [[0, 1], [2, 3]]
    assert all(b["quantities"]["mean_height"]["n"] == 2 for b in blocks)


# the padded layout (28 s) goes behind the marker: tests/test_studies.py keeps padded scans in the default suite
@pytest.mark.parametrize("layout, replicas", [pytest.param("padded", 2, marks=pytest.mark.slow), ("grouped", 1)])
def test_scan_then_analyze_per_system_with_own_diameters(tmp_path, layout, replicas):
    """Both layouts; the grouped one with a single replica per system, where no statistic over
    replicas is defined: every command still ends cleanly and says why."""
    out = tmp_path / layout
    code, text, err = run_cli(["scan", "--systems", "12:0.5,20:0.4", *BOX, "--replicas", str(replicas), *POUR,
                            "--layout", layout, *QUIET, "--out", str(out)])
    assert code == 0, err
    assert "N = 12" in text and "N = 20" in text
    members = [list(range(replicas)), list(range(replicas, 2 * replicas))]
    result = _analyse(out, 2 * replicas, [0.5] * replicas + [0.4] * replicas)
    rows = result["groups"]["rows"]
    assert result["groups"]["kind"] == "system"
    assert [(row["num_spheres"], row["members"]) for row in rows] == [(12, members[0]), (20, members[1])]
    assert [row["diameter"] for row in rows] == pytest.approx([0.5, 0.4])  # float32 runs
    # the members' own sphere counts and diameters reach the GSD file too
    frames = _gsd_frames(out / "final.gsd")
    assert [(n, round(float(d.max()), 6)) for n, d in frames] == [(12, 0.5)] * replicas + [(20, 0.4)] * replicas
    table = (out / "size_scan.csv").read_text().splitlines()
    assert len(table) == 3 and table[1].startswith("12,0.5,")
    # the summary's error bars are per system, never a mean over different systems
    blocks = read_strict_json(out / "summary.json")["estimates"]["by_group"]
    assert [(b["label"], b["members"]) for b in blocks] == [("N = 12, d = 0.5", members[0]),
                                                           ("N = 20, d = 0.4", members[1])]
    for block in blocks:
        height = block["quantities"]["mean_height"]
        assert height["n"] == replicas and height["value"] is not None
        if replicas > 1:
            assert height["stderr"] is not None and height["method"] == "replicas"
        else:  # one replica: no error bar, and the note says how to get one
            assert height["stderr"] is None and "--replicas" in height["stderr_note"]
    assert f"N = 12, d = 0.5 (members {'0-1' if replicas > 1 else '0'})" in text


SCAN_FILE = """
box = [2.0, 2.0, 4.0]
seed = 4
replicas = 2

[scan]
systems = [[12, 0.5], [20, 0.4]]
layout = "padded"

[[protocol]]
kind = "pour"
window = 50
max_sweeps = 200
"""


def test_a_size_scan_is_a_file(tmp_path):
    """``hsjax run scan.toml`` runs the scan the file describes: the same members, bit for bit, as
    ``hsjax scan`` with the same settings; a key the scan would ignore is refused."""
    scene = tmp_path / "scan.toml"
    scene.write_text(SCAN_FILE)
    code, _, err = run_cli(["run", str(scene), "--out", str(tmp_path / "file"), *QUIET])
    assert code == 0, err
    code, _, err = run_cli(["scan", "--systems", "12:0.5,20:0.4", *BOX, "--seed", "4", "--replicas", "2",
                         "--window", "50", "--max-sweeps", "200", "--layout", "padded", *QUIET,
                         "--out", str(tmp_path / "command")])
    assert code == 0, err
    from_file, from_command = (outputs.read_final(tmp_path / name / "final.npz") for name in ("file", "command"))
    assert np.array_equal(from_file["positions"], from_command["positions"])
    assert from_file["labels"] == from_command["labels"] == ["N = 12, d = 0.5"] * 2 + ["N = 20, d = 0.4"] * 2
    assert read_strict_json(tmp_path / "file" / "summary.json")["size_scan"] == \
        read_strict_json(tmp_path / "command" / "summary.json")["size_scan"]
    for bad, message in ((SCAN_FILE.replace("seed = 4", "n = 30"), "n: not used by a size scan"),
                         (SCAN_FILE.replace('layout = "padded"', 'layout = "padded"\nworkers = 2'),
                          "scan.workers: sets the threads of the grouped layout"),
                         (SCAN_FILE.replace("[12, 0.5]", "[12, -0.5]"), "scan.systems[0][1] (diameter)"),
                         (SCAN_FILE.replace("[12, 0.5]", "[5000, 0.5]"), "scan.systems[0] (n = 5000")):
        scene.write_text(bad)
        code, _, err = run_cli(["run", str(scene), "--out", str(tmp_path / "bad"), *QUIET])
        assert code == 2 and message in err, err
        assert not (tmp_path / "bad").exists()
