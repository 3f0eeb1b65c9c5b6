"""Tests of the past-the-thesis studies: experiments/anneal_search.py and experiments/segregation.py.

The default (fast) tests check the pieces that decide the results without running Monte Carlo:
the schedule families (against hsjax.schedules' own thesis schedule), the crystallinity
reference and threshold, the Pareto front, and the intruder observables and overlap check on
constructed configurations. The two ``slow`` tests run the scripts' reduced forms end to end
(a few minutes on 2 cores) and check that the outputs exist and are physically sane.
"""

import importlib.util
import json
import math
import os

import numpy as np
import pytest

from hsjax import schedules
from hsjax.analysis import steinhardt_order

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _load(name):
    spec = importlib.util.spec_from_file_location(f"experiments_{name}", os.path.join(ROOT, "experiments", f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


anneal_search = _load("anneal_search")
segregation_study = _load("segregation")


# --------------------------------------------------------------------------- anneal: schedules
@pytest.mark.parametrize("budget", [37, 300, 1000])
def test_every_schedule_fills_the_budget_from_its_start_to_the_thesis_end(budget):
    rows = anneal_search.build_schedules(budget, [15.81, 1.58, 0.158])
    assert len(rows) == 1 + 3 * 3
    for family, start, sched in rows:
        table = sched.table()
        assert table.shape == (budget,), sched.label
        if family == "pour":
            assert np.all(table == 0.0)
            continue
        assert table[0] == pytest.approx(start, rel=1e-6), sched.label
        assert table[-1] == pytest.approx(anneal_search.T_END, rel=1e-5), sched.label
        # cooling only: no schedule heats up again
        assert np.all(np.diff(table) <= 1e-12 * start), sched.label


def test_staged_from_the_thesis_start_is_the_thesis_schedule_scaled():
    # hsjax.schedules.thesis(scale=0.001) is the library's 680-sweep version of the thesis's
    # 680,000 passes; the search's staged family at T*0 = 15.81 must be exactly that
    ours = anneal_search.staged(15.81, 680).table()
    np.testing.assert_array_equal(ours, schedules.thesis(scale=0.001).table())
    # a colder start drops the hotter stages and keeps the others' relative lengths
    cold = anneal_search.staged(0.158, 560).table()
    assert cold[0] == 0.158 and set(np.unique(cold)) == {0.158, 0.0158, 0.00316, 0.00211}
    assert np.sum(cold == 0.158) == 160 and np.sum(cold == 0.00211) == 120


def test_split_is_exact_and_proportional():
    lengths = anneal_search._split(1001, [60, 60, 160, 160, 120, 120])
    assert sum(lengths) == 1001 and min(lengths) >= 1
    np.testing.assert_allclose(np.array(lengths) / 1001, np.array([60, 60, 160, 160, 120, 120]) / 680, atol=1 / 1001)


def test_bad_search_parameters_are_rejected_with_their_names():
    with pytest.raises(ValueError, match="starts"):
        anneal_search.build_schedules(100, [0.001])
    with pytest.raises(SystemExit):
        anneal_search.parse_args(["--replicas", "1"])
    with pytest.raises(SystemExit):
        anneal_search.parse_args(["--budgets", "5"])


# --------------------------------------------------------------------------- anneal: q6 criterion
def test_crystal_references_match_the_published_lattice_values():
    # perfect fcc and hcp with 12 neighbours, to 1e-5
    q = anneal_search.crystal_q6()
    assert q["fcc"] == pytest.approx(0.574524, abs=1e-5)
    assert q["hcp"] == pytest.approx(0.484761, abs=1e-5)


def test_threshold_separates_a_poured_bed_from_a_thermally_perturbed_crystal():
    # the thesis's settled 1000-sphere pour (saved by an earlier experiment) is the random reference
    bed = np.load(os.path.join(ROOT, "experiments", "results", "thesis_settled_bed.npy"))
    pos = bed[:, :3]  # (1000, 3) [in]
    st = steinhardt_order(pos, np.full(len(pos), 0.3), (3.0, 3.0, 5.0), (True, True, False), degrees=(6,))
    q6_bed = float(np.ravel(st.local_mean)[0])
    q = anneal_search.crystal_q6()
    threshold = anneal_search.q6_threshold(q6_bed, q["hcp"])
    assert q6_bed < threshold < q["hcp"] < q["fcc"]
    # an fcc crystal with Gaussian displacements of 0.04 nn-distances (a hot but intact crystal)
    # must still be flagged: the criterion detects crystals, not only perfect lattices
    rng = np.random.default_rng(7)
    lattice, box = anneal_search.fcc_lattice()
    hot = steinhardt_order(lattice + rng.normal(0, 0.04, lattice.shape), np.ones(len(lattice)), box,
                           (True, True, True), degrees=(6,))
    assert float(np.ravel(hot.local_mean)[0]) > threshold


def test_pareto_front_keeps_only_undominated_admissible_points():
    pts = [dict(sweeps=100, phi=0.50, admissible=True),
           dict(sweeps=100, phi=0.48, admissible=True),   # dominated at the same budget
           dict(sweeps=300, phi=0.49, admissible=True),   # dominated by the cheaper 0.50
           dict(sweeps=300, phi=0.60, admissible=False),  # crystalline: excluded
           dict(sweeps=300, phi=0.55, admissible=True),
           dict(sweeps=1000, phi=0.57, admissible=True)]
    assert anneal_search.pareto_front(pts) == [0, 4, 5]


# --------------------------------------------------------------------------- segregation pieces
def _bed_with_intruder(z_intruder, num_small=40):
    scene = segregation_study.build_scene(num_small, 1.5, 3.0, dtype="float32")
    rng = np.random.default_rng(0)
    small = np.column_stack([rng.uniform(0, 1.5, num_small), rng.uniform(0, 1.5, num_small),
                             rng.uniform(0.15, 1.2, num_small)])
    return scene, np.vstack([[0.75, 0.75, z_intruder], small])


def test_intruder_observables_on_constructed_beds():
    scene, floor = _bed_with_intruder(0.45)
    diam = np.asarray(scene.diameters, np.float64)
    box = np.asarray(scene.box, np.float64)
    obs = segregation_study.intruder_observables(floor[None, None], diam, box, scene.periodic)
    assert obs["rise"][0, 0] == pytest.approx(0.0, abs=1e-6)  # on the floor (float32 diameters: 1e-8)
    assert obs["index"][0, 0] == pytest.approx(-2.0)  # h_L = 0: S = 2 (0 - h_s) / h_s
    # intruder lifted to the top of the small spheres: a large rise and S > 0 (large on top)
    scene, top = _bed_with_intruder(1.35 + 0.45)
    obs = segregation_study.intruder_observables(top[None, None], diam, box, scene.periodic)
    assert obs["index"][0, 0] > 0
    assert obs["rise"][0, 0] > 0.5


def test_overlap_report_finds_a_planted_overlap_with_the_intruder():
    scene, pos = _bed_with_intruder(0.45, num_small=3)
    pos[1:] = [[0.15, 0.15, 1.35], [0.5, 0.15, 1.35], [1.05, 0.15, 1.35]]  # clear of each other
    clean = segregation_study.overlap_report(scene, pos[None, None])
    assert clean["overlaps"] == 0 and clean["intruder_min_gap"] > 0
    pos[1] = [0.75, 0.75, 0.45 + 0.5]  # centre 0.5 above the intruder's: contact distance is 0.6
    bad = segregation_study.overlap_report(scene, pos[None, None])
    assert bad["overlaps"] == 1 and bad["intruder_min_gap"] == pytest.approx(0.5 / 0.6 - 1)


def test_bad_segregation_parameters_are_rejected_with_their_names():
    with pytest.raises(ValueError, match="ratio"):
        segregation_study.build_scene(10, 1.5, 0.5)
    with pytest.raises(ValueError, match="floor"):
        segregation_study.build_scene(10, 0.5, 3.0)
    with pytest.raises(SystemExit):
        segregation_study.parse_args(["--amplitudes", "0"])


# --------------------------------------------------------------------------- end to end (slow)
@pytest.mark.slow
def test_reduced_anneal_search_end_to_end(tmp_path):
    result = anneal_search.main(["--reduced", "--out", str(tmp_path)])
    for name in ("anneal_pareto.png", "anneal_search.json", "anneal_search.md"):
        assert (tmp_path / name).stat().st_size > 0
    saved = json.loads((tmp_path / "anneal_search.json").read_text())
    assert saved["best"] == json.loads(json.dumps(result["best"]))
    best = result["best"][str(max(result["budgets"]))]
    # a random packing under gravity: above random-loose-ish 0.5, below the 0.66 no random
    # packing reaches; and it must pass its own crystallinity threshold
    assert 0.5 < best["phi_bulk"]["mean"] < 0.66
    assert best["q6"]["mean"] < result["q6"]["threshold"]
    assert all(r["overlaps"] == 0 for r in result["rows"])
    assert any(r["pareto"] for r in result["rows"])
    assert "results/past_thesis/anneal_pareto.png" in (tmp_path / "anneal_search.md").read_text() or \
        "anneal_pareto.png" in (tmp_path / "anneal_search.md").read_text()


@pytest.mark.slow
def test_reduced_segregation_end_to_end(tmp_path, x64):
    result = segregation_study.main(["--reduced", "--out", str(tmp_path), "--controls"])
    for name in ("segregation.png", "segregation.json", "segregation.md"):
        assert (tmp_path / name).stat().st_size > 0
    assert result["scene"]["dtype"] == "float64"
    assert result["overlaps"]["overlaps"] == 0 and result["overlaps"]["outside"] == 0
    assert result["overlaps"]["intruder_min_gap"] >= 0.0  # the intruder never overlaps
    for entry in result["amplitudes"]:
        index = np.array([s["mean"] for s in entry["index"]])
        rise = np.array([s["mean"] for s in entry["rise"]])
        assert np.all(np.isfinite(index)) and np.all(np.abs(index) <= 2.0)
        assert rise[0] == pytest.approx(0.0, abs=1e-9)  # starts on the floor
        assert np.all(np.isfinite(rise)) and math.isfinite(entry["rise_per_cycle"]["mean"])
