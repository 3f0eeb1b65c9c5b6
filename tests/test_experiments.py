"""The thesis-reproduction studies (experiments/thesis_*.py, make_report.py) in miniature.

Each study runs in a temporary directory at a size far below its reduced form (small beds, few
passes) and its outputs are checked for presence and physical sanity:

* packing fractions of the settled random beds in [0.50, 0.66]: a random monodisperse packing lies
  between random loose packing (~0.55, minus a few hundredths for an unconverged T* = 0 pour and
  for the small box; 2,000 passes of the thesis scene gave 0.53 here) and random close packing
  (0.64, plus a margin for the bed-region estimate on a thin bed); an unsettled bed (the
  random-insertion start is at ~0.17) fails the lower bound, a crystal (0.74) the upper;
* coordination at 1.05 d in [4.5, 7.5]: a bed resting under gravity needs >= 3 contacts per
  sphere and is near isostatic (6) once settled; the thesis reports 5.97 (pour) to 6.55 (shaken)
  and a short pour here gives ~5; the band is +-1.5 around 6 to cover the unconverged bed and the
  ~10-40 central spheres of a small bed (sampling spread of a mean of ~1.1 / sqrt(20) ~ 0.25);
* zero overlaps, recomputed in float64 on the final beds.

Default tests (no Monte Carlo, no jit compilation; 6 s at a load average of ~4, 88 s at ~20, on 2
shared cores): the pour's analysis and
output writer on the stored settled thesis bed (``experiments/results/thesis_settled_bed.npy``,
1000 spheres after 20,000 athermal passes, from ``bench_sampler.py``), the report built from it,
and argument validation. The studies run through the library's job runner, so each writes a
run folder under ``<out>/runs``; the slow tests check that those exist and that ``hsjax
analyze`` reads the pour's. Marked ``slow`` (run with ``-m slow``; each compiles its own sampler
programs; the anneal test took 277 s wall at a load average of ~17): the tiny pour + shake, the annealing study
and the system-size study.

The C yardstick of ``bench_vs_c.py`` (``experiments/yardstick/pour.c``) is built with the system C
compiler; these tests fail, not skip, without one (CI has gcc). Its rule is pinned to hsjax's by
replaying the reference sweep's random numbers (``tests/reference_sweep.py``) through it (bit for bit).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"
sys.path.insert(0, str(EXPERIMENTS))  # the experiment scripts are modules of that folder

import bench_vs_c  # noqa: E402
import make_report  # noqa: E402
import thesis_anneal  # noqa: E402
import thesis_common as tc  # noqa: E402
import thesis_contacts  # noqa: E402
import thesis_long  # noqa: E402
import thesis_pour  # noqa: E402
import thesis_shake  # noqa: E402
import thesis_sizes  # noqa: E402

# A small bed: 250 spheres of d = 0.3 on a 1.8 x 1.8 floor (L = 6 d), about 6.5 d deep.
TINY = ["--n", "250", "--floor", "1.8", "--replicas", "2", "--seed", "3"]
PHI_RANGE = (0.50, 0.66)
Z_RANGE = (4.5, 7.5)


def _sane_bed(summary, replicas, phi_range=PHI_RANGE, z_range=Z_RANGE):
    for rep in replicas:
        assert rep["checks"]["overlapping_pairs"] == 0
        assert rep["checks"]["min_gap"] >= 0.0
        assert rep["checks"]["centres_outside_walls"] == 0
        assert phi_range[0] <= rep["bulk_packing_fraction"] <= phi_range[1]
        assert z_range[0] <= rep["coordination"]["1.05"]["mean"] <= z_range[1]
        # coordination grows with the tolerance (more partners within a wider shell)
        z = [rep["coordination"][t]["mean"] for t in ("1.01", "1.05", "1.1")]
        assert z[0] <= z[1] <= z[2]
        # the distribution is a distribution: percentages of the central spheres
        assert abs(sum(rep["coordination"]["1.05"]["percent"]) - 100.0) < 1e-6
        # exact caps: plane growth never exceeds the densest packing anywhere in the bed
        assert all(0.0 < p < 0.7405 for p in rep["plane_growth"]["packing_fraction"])
        # a random packing: no crystal-like global bond order (fcc Q6 = 0.575)
        assert rep["order"]["Q6_global"] < 0.3
    assert summary["bulk_packing_fraction"]["n"] == len(replicas)


SETTLED_BED = EXPERIMENTS / "results" / "thesis_settled_bed.npy"


@pytest.fixture(scope="module")
def stored_bed(tmp_path_factory):
    """thesis_pour's writer on the stored settled bed (twice, as two 'replicas', one mirrored in
    x so that the two differ but stay a valid periodic bed)."""
    out = tmp_path_factory.mktemp("stored")
    bed = np.load(SETTLED_BED)
    mirrored = bed.copy()
    mirrored[:, 0] = 3.0 - mirrored[:, 0]
    args = thesis_pour.parser().parse_args([])
    scene = thesis_pour.make_scene(args)
    thesis_pour.write_results(out, scene, np.stack([bed, mirrored]), [20000, 20000], [False, False],
                              {}, tc.Timer(), {"source": str(SETTLED_BED)}, form="stored", seed=0,
                              trial_moves=0)
    return out


def test_pour_analysis_of_settled_bed(stored_bed):
    _check_pour_outputs(stored_bed, 1000)


def test_report_from_stored_bed(stored_bed, tmp_path):
    report = tmp_path / "REPORT.md"
    assert make_report.main(["--results", str(stored_bed), "--report", str(report)]) == 0
    text = report.read_text()
    for section in ("## Pour", "## Literature values", "## Why the numbers differ"):
        assert section in text
    assert "0.6366" in text and "5.97" in text  # literature and thesis values are in the tables
    figures = sorted((tmp_path / "report_figures").glob("*.png"))
    assert len(figures) >= 5 and all(f.stat().st_size > 1000 for f in figures)


@pytest.fixture(scope="module")
def poured(tmp_path_factory):
    out = tmp_path_factory.mktemp("thesis")
    payload = thesis_pour.main(TINY + ["--max-sweeps", "2000", "--window", "500", "--out", str(out)])
    return out, payload


@pytest.mark.slow
def test_pour_outputs_and_physics(poured):
    out, _ = poured
    _check_pour_outputs(out, 250)


def _check_pour_outputs(out, n):
    data = json.loads((out / "thesis_pour.json").read_text())
    assert data["study"] == "thesis_pour" and len(data["replicas"]) == 2
    for name in ("pour_positions.npz", "pour_coordination.csv", "pour_g_code.csv"):
        assert (out / name).is_file()
    assert data["wall_time_s"]["total"] > 0 and data["machine"]["cpus"] >= 1
    _sane_bed(data["summary"], data["replicas"])
    for rep in data["replicas"]:
        # the NN CDF is a CDF: non-decreasing, ending at most at 1
        p = np.asarray(rep["nn_cdf"]["probability"])
        assert np.all(np.diff(p) >= 0) and p[-1] <= 1.0 + 1e-12
        # nearest neighbours are at or beyond contact, and the median close to it in a packing
        assert 1.0 <= rep["nearest_neighbours"]["median_over_d"] < 1.05
        # Voronoi neighbours (geometric) far outnumber contacts (~14 vs ~6)
        assert 12.0 < rep["voronoi"]["mean_num_faces"] < 16.5
    with np.load(out / "pour_positions.npz") as beds:
        assert beds["positions"].shape == (2, n, 3)


@pytest.mark.slow
def test_pour_run_folder_is_analysable(poured):
    # the pour is a library run: its run folder is what hsjax analyze reads (exit status 0)
    from hsjax import cli

    out, payload = poured
    folder = out / "runs" / "thesis_pour"
    assert payload["run_folder"] == str(folder)
    assert (folder / "final.npz").is_file() and (folder / "summary.json").is_file()
    assert cli.main(["analyze", str(folder)]) == 0
    analysis = json.loads((folder / "analysis" / "analysis.json").read_text())
    assert len(analysis["members"]) == 2


@pytest.mark.slow
def test_shake_from_pour(poured):
    out, _pour = poured
    # a lifted bed needs hundreds of passes to resettle (downhill moves in a jammed bed are rarely
    # accepted); with 100 passes per cycle the bed dilates cycle after cycle (measured)
    payload = thesis_shake.main(TINY + ["--passes-10", "400", "--passes-12", "300", "--out", str(out)])
    assert (out / "thesis_shake.json").is_file() and (out / "shake_phi_per_cycle.csv").is_file()
    assert payload["poured_from"].endswith("pour_positions.npz")
    for name in ("10_cycles", "12_cycles"):  # each variant is a library run with its run folder
        assert (out / "runs" / f"thesis_shake_{name}" / "final.npz").is_file()
    for name, cycles in (("10_cycles", 10), ("12_cycles", 12)):
        v = payload["variants"][name]
        assert np.asarray(v["bulk_packing_fraction_per_cycle"]).shape == (cycles + 1, 2)
        # Shaking with a few hundred passes per cycle *dilates* the bed (a rigid lift keeps the
        # contacts; the bed resettles from the floor up, one rarely accepted move at a time).
        # Measured: N = 1000, 10 x 200 passes: phi 0.536 -> 0.498, Z(1.05) 5.2 -> 3.5; 12 x 100:
        # 0.475, Z 3.0; this tiny bed, 10 x 400: phi 0.50-0.52, Z 3.9-4.1. So the shaken bands
        # are wider below: phi >= 0.45, and Z(1.05) >= 3, the minimum for spheres resting on
        # others (each needs three supports) that the dilated beds still satisfy.
        _sane_bed(v["summary"], v["replicas"], phi_range=(0.45, 0.66), z_range=(3.0, 7.5))


def test_bad_arguments_name_the_parameter(tmp_path):
    with pytest.raises(SystemExit, match="replicas"):
        thesis_pour.main(["--replicas", "0", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="systems"):
        thesis_sizes.main(["--systems", "64-0.75", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="scale"):
        thesis_anneal.main(["--scale", "-1", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="results"):
        make_report.main(["--results", str(tmp_path / "none"), "--report", str(tmp_path / "R.md")])


@pytest.mark.slow
def test_anneal_study(tmp_path):
    payload = thesis_anneal.main(["--scale", "0.003", "--replicas", "2", "--out", str(tmp_path)])
    assert (tmp_path / "thesis_anneal.json").is_file()
    assert all((tmp_path / "runs" / f"thesis_anneal_{label}" / "final.npz").is_file()
               for label, _, _ in thesis_anneal.BOXES)
    for box in payload["boxes"]:
        stages = box["stages"]
        assert [s["passes"] for s in stages] == sorted(s["passes"] for s in stages)
        # at T* = 1.58 the beds are a hot barometric atmosphere (thesis: 0.249), far looser than
        # after cooling; the quenched (not annealed) group is a settled bed throughout
        first, last = stages[0], stages[-1]
        assert first["annealed"]["mean"] < last["annealed"]["mean"] - 0.1
        assert last["not_annealed"]["mean"] > 0.45
        for group in ("annealed", "not_annealed"):
            for rep in box["final"][group]["replicas"]:
                assert rep["checks"]["overlapping_pairs"] == 0
                assert 0.0 <= rep["order"]["q6_local"] <= 1.0
        # every density reading carries its region's q6 and the verdict against the threshold
        crystal = box["crystallinity"]
        assert crystal["q6_reference"] < crystal["threshold"] < crystal["q6_hcp"] < crystal["q6_fcc"]
        final = box["variants"][f"annealed_{box['passes']}"]
        assert {"whole_bed", "core_1d", "plane_growth", "voronoi_region"} <= set(final)
        for name, row in final.items():
            if row["phi"]["mean"] is not None:
                assert 0.0 < row["phi"]["mean"] < 0.7405, name
                assert row["crystalline"] == (row["q6_local"]["mean"] >= crystal["threshold"])
        # the core leaves out the loose floor layer and surface: denser than the whole bed
        assert final["core_1d"]["phi"]["mean"] > final["whole_bed"]["phi"]["mean"]


@pytest.mark.slow
def test_size_study(tmp_path):
    payload = thesis_sizes.main(["--systems", "64:0.75,125:0.55", "--max-sweeps", "1500", "--replicas", "2",
                                 "--out", str(tmp_path)])
    assert (tmp_path / "thesis_sizes.json").is_file() and (tmp_path / "sizes.csv").is_file()
    assert (tmp_path / "runs" / "thesis_sizes" / "final.npz").is_file()
    assert [r["n"] for r in payload["systems"]] == [64, 125]
    for row in payload["systems"]:
        assert row["overlapping_pairs"]["max"] == 0
        assert PHI_RANGE[0] - 0.05 <= row["bed_packing_fraction"]["mean"] <= PHI_RANGE[1]
        assert len(row["replicas"]) == 2


# ----------------------------------------------------------------------------- contact closure
def test_fixed_last_order_is_the_thesis_order():
    import jax

    from hsjax import rng as rng_lib
    from hsjax.scene import thesis_scene

    scene = thesis_scene(n=50, box=(1.5, 1.5, 5.0))
    key = rng_lib.ensemble_keys(4, 1)[0]
    heads = []
    for sweep in range(6):
        order = np.asarray(thesis_contacts.fixed_last_order(scene, key, jax.numpy.int32(sweep)))
        assert sorted(order.tolist()) == list(range(50)) and order[-1] == 49
        heads.append(order[:-1])
    # the other labels are freshly shuffled every pass
    assert len({tuple(h) for h in heads}) == 6
    assert len({int(h[0]) for h in heads}) > 1
    assert thesis_contacts.record_points(500, 415_000, 16, 500)[-1] == 415_000
    assert thesis_contacts.record_points(100, 800, 4, 100) == [100, 200, 400, 800]


@pytest.mark.slow  # an option of the thesis-length study (21 s); test_fixed_last_order_is_the_thesis_order stays
def test_fixed_last_order_reaches_the_pour_kernel(tmp_path, monkeypatch, x64):
    """The experiment's order replaces the library's in every kernel of a pour: a pour run by the
    job runner under it equals, bit for bit, the float64 reference sweep fed the same order."""
    import jax
    from reference_sweep import reference_sweep

    from hsjax import draws, jobs, outputs
    from hsjax import rng as rng_lib
    from hsjax.config import InitSpec, ProtocolSpec, RunSpec
    from hsjax.scene import thesis_scene

    scene = thesis_scene(n=30, box=(1.2, 1.2, 5.0), dtype="float64")
    pour = ProtocolSpec("pour", {"criterion": "passes", "max_sweeps": 4, "chunk": 4})

    def poured(name):
        spec = RunSpec(scene=scene, init=InitSpec("random", {}), protocols=[pour], seed=2, replicas=1)
        jobs.execute(spec, str(tmp_path / name), progress=False)
        return np.asarray(outputs.read_final(tmp_path / name / "final.npz")["positions"][0], np.float64)

    jax.clear_caches()  # compiled chunks hold the order they were traced with
    try:
        random_order = poured("random")
        monkeypatch.setattr(draws, "visiting_order", thesis_contacts.fixed_last_order)
        jax.clear_caches()
        fixed_last = poured("fixed_last")
        order_key, member_keys, init_keys = rng_lib.ensemble_keys(2, 1)
        ref = jobs.initial_positions(scene, InitSpec("random", {}), init_keys[0])
        for sweep in range(4):
            order, disp, log_u = draws.sweep_randomness(scene, order_key, member_keys[0], jax.numpy.int32(sweep),
                                                        scene.max_move)
            assert int(order[-1]) == 29
            ref, _ = reference_sweep(scene, np.asarray(order), np.asarray(disp), np.asarray(log_u), ref)
    finally:
        monkeypatch.undo()
        jax.clear_caches()
    assert np.array_equal(fixed_last, ref)
    assert not np.array_equal(fixed_last, random_order)


@pytest.mark.slow
def test_contact_closure_study(tmp_path):
    out = tmp_path / "contacts"
    payload = thesis_contacts.main(["--n", "60", "--floor", "1.2", "--replicas", "2", "--max-passes", "800",
                                    "--first", "100", "--checkpoints", "4", "--chunk", "100", "--out", str(out)])
    data = json.loads((out / "thesis_contacts.json").read_text())
    assert [r["passes"] for r in data["records"]] == [100, 200, 400, 800] == payload["record_points"]
    assert (out / "runs" / "thesis_contacts" / "final.npz").is_file()
    assert data["overlaps_float64"] == [0, 0]
    for rec in data["records"]:
        for rep in rec["replicas"]:
            assert rep["min_gap"] >= 0.0 and rep["median_gap"] > 0.0
            z = [rep["z"][t] for t in ("1.01", "1.05", "1.1")]
            assert z[0] <= z[1] <= z[2]
    # the bed settles: its mean height falls from the first record to the last
    first, last = data["records"][0]["replicas"], data["records"][-1]["replicas"]
    assert np.mean([r["mean_height_over_d"] for r in last]) < np.mean([r["mean_height_over_d"] for r in first])
    assert data["slope"]["all"]["points"] == 4


def test_contact_closure_study_resumes(tmp_path, monkeypatch):
    """A study killed after its checkpoint at 200 passes and run again with --resume ends with the
    uninterrupted study's records (every record point, the same gaps) and final beds, bit for bit:
    the record at the checkpoint itself (lost when the process died before its hook ran) is
    taken from the checkpoint, the one made after it again."""
    from hsjax import outputs

    def command(max_passes=400):
        return ["--n", "40", "--floor", "1.2", "--replicas", "1", "--max-passes", str(max_passes), "--first", "100",
                "--checkpoints", "3", "--chunk", "100", "--checkpoint-every", "200"]

    args = command()
    whole = thesis_contacts.main(args + ["--out", str(tmp_path / "whole")])
    assert whole["record_points"] == [100, 200, 400]

    execute = thesis_contacts.jobs.execute

    class Killed(Exception):
        pass

    def killed_at_checkpoint(*a, chunk_hook, **kw):
        def hook(job):
            if job.done >= 200:  # the checkpoint at 200 is saved; die before recording it
                raise Killed
            chunk_hook(job)
        return execute(*a, chunk_hook=hook, **kw)

    cut = tmp_path / "cut"
    monkeypatch.setattr(thesis_contacts.jobs, "execute", killed_at_checkpoint)
    with pytest.raises(Killed):
        thesis_contacts.main(args + ["--out", str(cut)])
    monkeypatch.undo()
    assert [r["passes"] for r in json.loads((cut / "thesis_contacts.json").read_text())["records"]] == [100]
    with pytest.raises(SystemExit, match="max_passes"):  # other settings: refused, naming them
        thesis_contacts.main(command(800) + ["--out", str(cut), "--resume"])
    resumed = thesis_contacts.main(args + ["--out", str(cut), "--resume"])
    strip = lambda recs: [{k: v for k, v in r.items() if k != "wall_s"} for r in recs]  # noqa: E731
    assert strip(resumed["records"]) == strip(whole["records"])
    assert resumed["overlaps_float64"] == whole["overlaps_float64"] == [0]
    final = [outputs.read_final(d / "runs" / "thesis_contacts" / "final.npz")["positions"] for d in (tmp_path / "whole", cut)]
    assert np.array_equal(final[0], final[1])


@pytest.mark.slow
def test_thesis_length_chain_in_miniature(tmp_path):
    """The thesis-length runs in miniature, each by its script, then thesis_long.py and
    make_report --long: every table and figure is made from them and lands in the report."""
    long_dir = tmp_path / "long"
    small = ["--n", "60", "--floor", "1.2", "--replicas", "2", "--max-passes", "400", "--first", "100",
             "--checkpoints", "3", "--chunk", "100", "--extra-points", "300"]
    thesis_sizes.main(["--systems", "64:0.75", "--replicas", "2", "--max-sweeps", "300", "--criterion", "passes",
                       "--window", "100", "--out", str(long_dir / "sizes_passes")])
    for folder, extra in (("contacts_f32", []), ("contacts_f64", ["--float64"]),
                          ("contacts_fixed_last", ["--order", "fixed-last"])):
        thesis_contacts.main(small + extra + ["--out", str(long_dir / folder)])
    thesis_sizes.main(["--systems", "64:0.75", "--replicas", "2", "--max-sweeps", "300", "--window", "100",
                       "--out", str(long_dir / "sizes_plateau")])
    thesis_anneal.main(["--scale", "0.002", "--replicas", "2", "--no-control", "--out", str(long_dir / "anneal")])
    result = thesis_long.main(["--long", str(long_dir), "--short", str(tmp_path / "none"), "--size-passes", "300"])
    # the N = 1000 slot of the size table comes from the contact-closure beds at --size-passes
    assert [r["n"] for r in result["sizes"]["passes"]["rows"]] == [64, 60]
    assert result["sizes"]["passes"]["rows"][1]["source"] == "contacts_f32/beds_300.npz"
    runs = result["contacts"]["runs"]
    assert set(runs) == {"contacts_f32", "contacts_f64", "contacts_fixed_last"}
    assert all(r["overlaps_float64"] == [0, 0] and r["min_gap"] >= 0 for r in runs.values())
    assert runs["contacts_f64"]["settings"]["dtype"] == "float64"
    # the orders differ, so the trajectories do; the comparison is made at every common point
    assert [r["passes"] for r in result["contacts"]["comparisons"]["contacts_fixed_last"]] == [100, 200, 300, 400]
    assert sorted(result["figures"]) == ["contacts_gap.png", "contacts_z.png", "sizes_long.png"]
    box = result["anneal"]["boxes"][0]
    assert box["nearest_to_thesis"] in box["annealed"] and max(box["overlaps"]) == 0
    report = tmp_path / "R.md"
    make_report.main(["--results", str(long_dir / "sizes_passes"), "--long", str(long_dir), "--report", str(report),
                      "--figures", str(tmp_path / "figs")])
    text = report.read_text()
    assert "## At the thesis's run lengths" in text and "(long/contacts_gap.png)" in text
    assert "which measure gives 0.618" in text


# ----------------------------------------------------------------------------- the C yardstick
def _c_pour():
    try:
        return bench_vs_c.build_c_pour()[0]
    except bench_vs_c.NoCompiler as exc:  # fail loudly: the yardstick is part of the repository
        pytest.fail(str(exc))


def test_c_pour_settles_without_overlaps(tmp_path):
    # The bench's reduced form, C only: 250 spheres on a 1.8 x 1.8 floor, 200 athermal passes.
    payload = bench_vs_c.main(["--quick", "--codes", "c", "--passes", "200", "--n", "250", "--floor", "1.8",
                               "--out", str(tmp_path)])
    assert payload != 2, "no C compiler: bench_vs_c.py could not build the yardstick"
    rows = [r for r in payload["rows"] if r["code"].startswith("C pour")]
    assert len(rows) == 2  # run before and after the (here absent) hsjax runs
    for row in rows:
        assert row["overlaps"] == 0 and row["outside"] == 0 and row["min_gap"] >= 0.0
        # athermal: no sphere ever moves up, and the falling gas (mean height 2.5) has settled a
        # good part of the way in 200 passes (measured: 1.39)
        assert row["max_rise"] <= 0.0
        assert row["mean_height_final"] < row["mean_height_start"] - 0.5
        assert row["trial_moves_per_s"] > 0 and row["accepted"] > 0
    # same seed, same result
    assert rows[0]["accepted"] == rows[1]["accepted"]
    assert rows[0]["bulk_packing_fraction"] == rows[1]["bulk_packing_fraction"]
    assert (tmp_path / "bench_vs_c_quick.csv").is_file() and (tmp_path / "bench_vs_c_quick.json").is_file()


def test_c_pour_reports_a_missing_compiler(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("CC", "no-such-compiler-anywhere")
    assert bench_vs_c.main(["--codes", "c", "--passes", "1", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no C compiler" in err[0]


# Replays: a settled thesis bed (nearly every downhill trial is blocked by a neighbour, and many
# pairs are within 1e-6 d of contact) athermal and at T* = 1 (uphill moves accepted too), and a
# dilute box with a side wall in x and a ceiling whose cells start with room for one sphere (so
# the cell list grows while spheres move).
REPLAYS = {
    "settled_athermal": dict(bed=True, temperature=0.0),
    "settled_thermal": dict(bed=True, temperature=1.0),
    "walls_ceiling_growing_cells": dict(bed=False, temperature=0.3, cell_capacity=1),
}


@pytest.mark.parametrize("name", sorted(REPLAYS))
def test_c_pour_is_the_reference_sweep_bit_for_bit(name, tmp_path, x64):
    from reference_sweep import reference_sweep

    from hsjax import initial
    from hsjax.scene import Scene

    case = REPLAYS[name]
    if case["bed"]:
        scene = Scene.create(1000, (3.0, 3.0, 5.0), 0.3, max_move=0.05, temperature=case["temperature"],
                             dtype="float64")
        start = np.load(SETTLED_BED)
    else:
        scene = Scene.create(20, (2.5, 2.5, 3.0), 0.5, max_move=0.25, temperature=case["temperature"],
                             periodic=(False, True, False), ceiling=3.0, dtype="float64")
        start = initial.random_insertion(scene, 1)
    n, passes, delta = scene.num_spheres, 3, float(scene.max_move)
    rng = np.random.default_rng(7)
    orders = np.stack([rng.permutation(n) for _ in range(passes)])
    displacements = delta * rng.uniform(-1.0, 1.0, (passes, n, 3))
    log_u = np.log(rng.uniform(size=(passes, n)))
    expected, accepted = start.copy(), []
    for p in range(passes):
        expected, count = reference_sweep(scene, orders[p], displacements[p], log_u[p], expected)
        accepted.append(count)
    replay = tmp_path / "replay.bin"
    bench_vs_c.write_replay(replay, orders, displacements, log_u)
    final, info, _ = bench_vs_c.run_c_pour(_c_pour(), bench_vs_c.c_geometry(scene), start, passes, 0, str(tmp_path),
                                           replay=replay, cell_capacity=case.get("cell_capacity"))
    assert info["accepted_per_pass"] == accepted
    assert np.array_equal(final, expected)  # float64, bit for bit
    assert sum(accepted) > 0  # real moves were compared
    if name == "settled_athermal":
        # the overlap test did the work: of ~1500 downhill trials almost none passed
        downhill = int(np.sum(displacements[..., 2] <= 0))
        assert sum(accepted) < 0.05 * downhill


@pytest.mark.slow
def test_bench_vs_c_reduced_form(tmp_path):
    # The whole bench in miniature: C, the CLI and the warmed-up library, B = 1 and 2, two chunks.
    payload = bench_vs_c.main(["--quick", "--passes", "1000", "--n", "250", "--floor", "1.8", "--replicas", "1,2",
                               "--out", str(tmp_path)])
    rows = {(r["code"].split(" (")[0], r["replicas"]): r for r in payload["rows"]}
    for key in (("hsjax CLI", 1), ("hsjax CLI", 2), ("hsjax library", 1), ("hsjax library", 2)):
        row = rows[key]
        assert row["overlaps"] == 0 and row["outside"] == 0
        assert row["trial_moves_per_s"] > 0 and row["ratio_to_c"] > 0
    for batch in (1, 2):
        library, cli = rows[("hsjax library", batch)], rows[("hsjax CLI", batch)]
        assert library["warm_up_traces"] >= 1 and cli["chunk_seconds"][0]["traces"] == 1  # the CLI compiles first
        for row in (library, cli):
            # every chunk is accounted for, and the rate leaves out exactly the later ones that compiled
            assert sum(c["sweeps"] for c in row["chunk_seconds"]) == 1000
            assert row["retraced_chunks"] == sum(1 for c in row["chunk_seconds"][1:] if c["traces"])
        # the CLI's chunk log is the job's own booking, which summary.json's cost sums
        assert sum(c["seconds"] for c in cli["chunk_seconds"]) == pytest.approx(cli["summary_cost"]["wall_time_s"])
    # same seed, same result: the CLI and the library pour the same beds
    assert rows[("hsjax CLI", 2)]["bulk_packing_fraction"] == rows[("hsjax library", 2)]["bulk_packing_fraction"]
