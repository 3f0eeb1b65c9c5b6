"""Estimates, convergence reports and plans (:mod:`hsjax.estimates`).

The estimators are checked on synthetic data with known answers; the summaries on small runs;
and ``plan`` against reality: its recommended settings are run, and the achieved standard error
must lie within a factor 2 of the predicted one. Each factor-2 check states why a correct
implementation passes it with high probability (computed, not assumed, in the test).
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from scipy import stats

from hsjax import estimates, jobs, planning
from hsjax.cli import main
from hsjax.config import InitSpec, ProtocolSpec, RunSpec
from hsjax.scene import Scene, thesis_scene


def _ar1(phi, shape, seed):
    """AR(1) series x_t = phi x_{t-1} + e_t (unit innovations), started in equilibrium.

    tau_int = (1 + phi) / (2 (1 - phi)) in the convention var(mean) = 2 tau var / n, and the
    stationary variance is 1 / (1 - phi^2).
    """
    rng = np.random.default_rng(seed)
    r, n = shape
    x = np.empty(shape)
    x[:, 0] = rng.normal(size=r) / math.sqrt(1 - phi**2)
    noise = rng.normal(size=shape)
    for t in range(1, n):
        x[:, t] = phi * x[:, t - 1] + noise[:, t]
    return x


@pytest.mark.parametrize("phi", [0.0, 0.5, 0.8, 0.95])
def test_tau_int_of_ar1(phi):
    # 8 x 20 000 samples: Sokal's variance of tau_int, 2 (2M + 1) / N tau^2 with M ~ 5 tau,
    # gives a relative error of at most 0.07 for tau = 19.5 (phi = 0.95): 15 % is > 2 sigma
    # wide there and far wider for the shorter times.
    x = _ar1(phi, (8, 20_000), seed=int(phi * 100))
    true_tau = (1 + phi) / (2 * (1 - phi))
    tau, window, reliable = estimates.integrated_autocorrelation_time(x)
    assert reliable and window >= 5 * tau - 1
    assert abs(tau / true_tau - 1) < 0.15, (tau, true_tau)
    est = estimates.from_series(x)
    true_se = math.sqrt(2 * true_tau / (1 - phi**2) / x.size)
    assert est.method == "autocorrelation" and abs(est.stderr / true_se - 1) < 0.15
    assert est.effective_samples == pytest.approx(x.size / (2 * tau))
    # blocking agrees with the known standard error as well (its plateau is noisier: 25 %)
    se_blocking, _ = estimates.blocking_stderr(x)
    assert abs(se_blocking / true_se - 1) < 0.25, (se_blocking, true_se)


def test_short_series_flags_tau_as_a_lower_bound():
    x = _ar1(0.99, (2, 300), seed=1)  # tau = 99.5 samples, 600 samples in all
    est = estimates.from_series(x)
    assert est.note is not None and "lower bound" in est.note


def test_iid_replicas_give_std_over_sqrt_n_and_student_t():
    values = np.random.default_rng(0).normal(0.56, 0.01, size=6)
    est = estimates.from_replicas(values)
    assert est.method == "replicas" and est.n == 6
    assert est.stderr == pytest.approx(np.std(values, ddof=1) / math.sqrt(6))
    assert est.ci95 == pytest.approx(stats.t.ppf(0.975, 5) * est.stderr)
    # undefined member values are left out; one value has no error bar, and the note says how
    one = estimates.from_replicas([0.5, None, float("nan")])
    assert one.value == 0.5 and one.stderr is None and "--replicas" in one.note
    entry = one.to_dict()
    assert entry["stderr"] is None and "no error bar" in entry["stderr_note"]
    json.dumps(entry, allow_nan=False)


def test_contact_density_estimator_is_linear_in_the_counts():
    # the mean of per-snapshot estimates equals the estimate of the summed histogram, which is
    # what lets a series of per-sample contact densities carry the run's error bar
    rng = np.random.default_rng(2)
    edges = np.arange(0.0, 0.0525, 0.005)
    counts = rng.poisson(5.0, size=(7, len(edges) - 1))
    per = [estimates.contact_density(c, edges, 1, 16.0) for c in counts]
    assert np.mean(per) == pytest.approx(estimates.contact_density(counts.sum(0), edges, 7, 16.0))


# ----------------------------------------------------------------------------- summaries
def _pour_spec(n=40, replicas=1, max_sweeps=600, window=200, seed=0, tolerance=1e-3):
    scene = thesis_scene(n=n, box=(0.9, 0.9, 3.0))
    pour = dict(max_sweeps=max_sweeps, window=window, tolerance=tolerance)
    return RunSpec(scene=scene, init=InitSpec("random", {}), protocols=[ProtocolSpec("pour", pour)],
                   seed=seed, replicas=replicas)


def test_one_replica_capped_pour_says_no_error_bar_and_warns(capsys):
    # 60 spheres: a bed over 6 d deep, so that its bulk region (3 d + 2 d margins and 1 d of bulk,
    # the rule of hsjax analyze) is defined and the expected under-read of its bulk phi too
    summary = jobs.execute(_pour_spec(n=60), None, progress=False)
    pour = summary["protocols"][0]
    assert pour["converged"] == [False] and pour["stopped_by"] == ["pass cap"]
    drift = pour["last_window_drift"][0]
    assert drift is not None and drift > pour["tolerance"]  # 600 passes: far from settled
    assert pour["expected_under_read"][0] > 0
    assert any("pass cap" in w and "reads low" in w for w in summary["warnings"])
    phi = summary["estimates"]["quantities"]["mean_height"]
    assert phi["stderr"] is None and "--replicas" in phi["stderr_note"]
    json.dumps(jobs.io_lib.json_ready(summary), allow_nan=False)
    from hsjax.cli import _print_summary

    _print_summary(summary)
    text = capsys.readouterr().out
    assert "no error bar is possible" in text and "STOPPED BY THE PASS CAP" in text and "warning" in text


def test_converged_pour_reports_drift_within_tolerance_and_error_bars():
    summary = jobs.execute(_pour_spec(replicas=3, max_sweeps=20_000, tolerance=2e-3), None, progress=False)
    pour = summary["protocols"][0]
    assert all(pour["converged"]) and not summary["warnings"]
    # the host's float64 drift is what the in-scan float32 criterion compared with the tolerance
    assert all(d <= pour["tolerance"] * 1.01 for d in pour["last_window_drift"])
    est = summary["estimates"]["quantities"]["mean_height"]
    assert est["method"] == "replicas" and est["stderr"] > 0 and est["n"] == 3
    assert est["to_halve_the_error"]["option"] == "4x replicas"
    assert summary["cost"]["seconds_per_member_sweep"] > 0


# ----------------------------------------------------------------------------- plan vs reality
def _bulk_spec(n=64, sweeps=300, seed=3):
    """Hard spheres at eta = 0.35 in a periodic box, no gravity: Z from g(d+)."""
    side = (n * math.pi / 6 / 0.35) ** (1 / 3)
    scene = Scene.create(n, (side,) * 3, 1.0, periodic=(True, True, True), gravity=False, temperature=1.0,
                         max_move=0.2)
    sample = dict(sweeps=sweeps, equilibrate=150, every=5)
    return RunSpec(scene=scene, init=InitSpec("lattice", {"spacing": 0.999 * side / 4}),
                   protocols=[ProtocolSpec("sample", sample)], seed=seed, replicas=4)


def test_plan_predicts_the_error_of_a_bulk_pressure_run():
    """Statistical argument for the factor 2. The predicted error is sqrt(C0 2 tau / (R n)) from
    the pilot; the achieved error is the same estimator on the run. Each carries a relative error
    of about sqrt(1 / (2 n_eff) + (2 M + 1) / (2 N) ) (the variance C0 from n_eff effective samples,
    tau_int from N samples with Sokal's window M = 5 tau; halved for a square root). The test
    computes both and asserts that ln 2 is more than 3 combined standard deviations, so a correct
    implementation fails it with probability < 0.3 %."""
    spec = _bulk_spec()
    result = planning.plan(spec, target_error=0.08, pilot_replicas=4, pilot_sweeps=300)
    assert result["quantity"] == "sampled_compressibility_factor"
    best = result["recommended"]
    assert best is not None and best["meets_target"] and best["replicas"] >= 2
    run_spec = dataclasses.replace(planning.plan_spec(spec, best, result["mode"]), seed=spec.seed + 1000)
    summary = jobs.execute(run_spec, None, progress=False)
    achieved = summary["estimates"]["quantities"]["sampled_compressibility_factor"]
    pilot = result["pilot"]["estimate"]

    def relative_sd(est):
        tau = est["tau_int"]
        return math.sqrt(1 / (2 * est["effective_samples"]) + (2 * 5 * tau + 1) / (2 * est["n"]))

    spread = math.hypot(relative_sd(pilot), relative_sd(achieved))
    assert math.log(2) > 3 * spread, spread
    ratio = achieved["stderr"] / best["predicted_error"]
    assert 0.5 <= ratio <= 2.0, (ratio, achieved, best)
    # and Z agrees with the Hansen-Goos equation of state within the run's own error (4 se)
    import physics_refs as refs

    assert abs(achieved["value"] - refs.z_hansen_goos(0.35)) < 4 * achieved["stderr"] + 0.05


def test_plan_predicts_the_error_of_a_pour():
    """Statistical argument for the factor 2. The pilot's spread s_p over R_p members and the run's
    s_f over R_f members estimate one sigma, so achieved / predicted = s_f / s_p is distributed as
    sqrt(F(R_f - 1, R_p - 1)); the test computes P(0.25 <= F <= 4) for its R_p and R_f and asserts
    it above 0.95 before checking the factor."""
    spec = _pour_spec(n=40, max_sweeps=20_000, window=200, tolerance=2e-3, seed=5)
    pilot_r = 12
    result = planning.plan(spec, target_error=0.004, pilot_replicas=pilot_r)
    best = result["recommended"]
    assert best is not None and best["meets_target"]
    r_f = best["replicas"]
    coverage = stats.f.cdf(4.0, r_f - 1, pilot_r - 1) - stats.f.cdf(0.25, r_f - 1, pilot_r - 1)
    assert coverage > 0.95, (coverage, r_f)
    run_spec = dataclasses.replace(planning.plan_spec(spec, best, result["mode"]), seed=spec.seed + 1000)
    summary = jobs.execute(run_spec, None, progress=False)
    achieved = summary["estimates"]["quantities"][result["quantity"]]
    ratio = achieved["stderr"] / best["predicted_error"]
    assert 0.5 <= ratio <= 2.0, (ratio, achieved["stderr"], best)


def test_plan_refuses_bad_input_before_compiling(tmp_path, capsys):
    scene = tmp_path / "scene.toml"
    scene.write_text('n = 10\nbox = [3.0, 3.0, 5.0]\ndiameter = 0.3\nthermal = true\n[[protocol]]\nkind = "anneal"\n'
                     'schedule = "thesis"\n')
    for argv, words in ((["plan", str(scene)], "--target-error"),
                        (["plan", str(scene), "--target-error", "-1"], "--target-error"),
                        (["plan", str(scene), "--budget", "0"], "--budget"),
                        (["plan", str(scene), "--target-error", "0.01"], "sample"),
                        (["plan", str(tmp_path / "missing.toml"), "--target-error", "0.01"], "missing")):
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse's own refusals
            code = exc.code
        err = capsys.readouterr().err
        assert code == 2 and err.count("\n") == 1 and err.startswith("hsjax: error:") and words in err, (argv, err)


@pytest.mark.slow  # a statistical check of the plan (25 s); test_plan_predicts_the_error_of_a_pour stays
def test_plan_charges_the_spread_of_members_that_never_mix():
    """An athermal bed never leaves its packing: its members' mean heights differ by far more than
    their own sampling explains, and no sampling length shrinks that spread. The plan must price
    it (error^2 = (C0 2 tau / n + B) / R, with B from the pilot's members), so its predicted error
    is at least the spread of the pilot's member means over sqrt(R), and it recommends more
    members rather than more sampling."""
    scene = thesis_scene(n=60, box=(0.9, 0.9, 3.0))
    protocols = [ProtocolSpec("pour", dict(max_sweeps=3000, window=200, tolerance=2e-3)),
                 ProtocolSpec("sample", dict(sweeps=400, every=20))]
    spec = RunSpec(scene=scene, init=InitSpec("random", {}), protocols=protocols, seed=2, replicas=1)
    result = planning.plan(spec, target_error=0.002, pilot_replicas=4, pilot_sweeps=400)
    pilot = result["pilot"]
    assert result["quantity"] == "sampled_mean_height"
    assert pilot["means_spread_over_sampling"] > 10 and pilot["between_member_variance"] > 0
    assert any("only more members" in note for note in result["notes"])
    spread = pilot["estimate"]["replica_stderr"] * math.sqrt(4)  # sd of the pilot's member means
    for row in result["rows"]:
        assert row["predicted_error"] >= 0.99 * spread / math.sqrt(row["replicas"])
    assert result["recommended"]["replicas"] >= 8
