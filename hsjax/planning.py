"""Plan a run before running it: a short timed pilot of a scene file, then the cheapest settings
(replicas, sweeps, tolerance) that meet a target error or fit a budget, with predicted wall time
and error (``hsjax plan SCENE.toml --target-error E --budget S``).

The pilot runs through the job runner (:mod:`hsjax.jobs`); the predictions use the statistics
and the cost model of :mod:`hsjax.estimates` (the pilot's cost per member-sweep, its spread over
replicas and its autocorrelation time) and the measured scaling of the pour with its tolerance
(:data:`hsjax.estimates.ACCURACY_TABLE`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Optional

import numpy as np

from . import jobs
from .config import POUR_DEFAULTS, ProtocolSpec, check_protocols
from .estimates import (
    ACCURACY_TABLE,
    MIN_SAMPLES_PER_TAU,
    SOKAL_WINDOW,
    tolerance_bias,
    tolerance_passes_exponent,
)

__all__ = ["PlanError", "plan", "plan_spec", "format_plan"]


class PlanError(ValueError):
    """A plan cannot be made for this input (reported before anything compiles)."""


def _check_positive(name, value):
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise PlanError(f"{name}: expected a finite number > 0, got {value!r}")
    return float(value)


def _measured_protocol(spec):
    kinds = [p.kind for p in spec.protocols]
    if not kinds:
        raise PlanError("plan: the scene file has no protocol to plan")
    if "sample" in kinds:
        return "sample", max(i for i, k in enumerate(kinds) if k == "sample")
    if kinds[-1] == "pour":
        return "pour", len(kinds) - 1
    raise PlanError(f"plan: plans scene files that sample (a sample protocol) or end with a pour; this one "
                    f"runs {kinds}")


def _pilot_spec(spec, mode, index, pilot_sweeps, pilot_replicas):
    protocols = list(spec.protocols[: index + 1])
    if mode == "sample":
        opts = dict(protocols[index].options)
        every = int(opts.get("every", 100))
        sweeps = max(int(pilot_sweeps), 20 * every)
        sweeps = -(-sweeps // every) * every
        opts["sweeps"] = sweeps
        protocols[index] = ProtocolSpec("sample", opts)
    return dataclasses.replace(spec, protocols=protocols, replicas=int(pilot_replicas))


def _primary(summary, mode, quantity):
    quantities = summary["estimates"]["quantities"]
    if quantity is not None:
        if quantity not in quantities:
            raise PlanError(f"quantity: the pilot reports {sorted(quantities)}, not {quantity!r}")
        return quantity
    if mode == "pour":
        for name in ("bulk_packing_fraction", "plane_growth_packing_fraction", "mean_height"):
            if quantities.get(name, {}).get("stderr") is not None:
                return name
        raise PlanError("plan: the pilot pour defined no packing fraction with an error (bed too thin?)")
    for name in ("sampled_compressibility_factor", "sampled_contact_density", "sampled_mean_height"):
        if name in quantities:
            return name
    raise PlanError("plan: the pilot sample gave no series")


def plan(spec, target_error: Optional[float] = None, budget: Optional[float] = None, *,
         pilot_sweeps: int = 400, pilot_replicas: int = 4, quantity: Optional[str] = None,
         replicas=(1, 2, 4, 8, 16, 32, 64), progress: bool = False) -> dict:
    """Run a short timed pilot of a scene file and predict the cheapest settings.

    Pilot: the scene's own settings and protocols up to the measured one (the last sample
    protocol, or a final pour) on ``pilot_replicas`` members; a sample protocol is shortened to
    ``pilot_sweeps`` sweeps (at least 20 samples). A pour runs until its criterion fires, as the
    scene says: a packing's spread cannot be measured before it has settled.

    Model. Cost: the pilot's seconds per member-sweep c (first chunks, which compile, left out).
    Sample: error ``sqrt((C0 2 tau / n + B) / R)`` with the pilot's within-member variance C0,
    tau_int (in samples), n = S / every, and B the between-member variance of the member means
    beyond what sampling explains (a non-ergodic bed's members differ; more sampling cannot
    remove that part); wall ``c R (P + E + S)`` plus the host's series time per
    sample, with P the sweeps before sampling and E the equilibration (both paid per member).
    S is at least 100 tau_int samples (a reliable tau_int). Pour: error ``s / sqrt(R)`` with the
    pilot's spread s over members; wall ``c R P_max(R)``, P_max(R) the expected largest pass count
    of R members (a normal fit to the pilot's log passes, Blom's quantile), in whole chunks;
    tolerance rows scale the passes as tolerance^-a and carry the convergence bias, both measured
    by experiments/accuracy_vs_time.py (:data:`ACCURACY_TABLE`).

    Args:
        spec: a :class:`~hsjax.config.RunSpec` (a parsed scene file).
        target_error: the standard error wanted (units of the quantity).
        budget: wall seconds available (after compilation).
        quantity: which estimate to plan for (default the protocol's main one).

    Returns:
        ``dict(quantity, mode, pilot, rows, recommended, notes)``; ``rows`` is a list of dicts
        (replicas, sweeps, tolerance, predicted_error, predicted_error_range, predicted_wall_s,
        meets_target, fits_budget, recommended).
    """

    target_error = _check_positive("--target-error", target_error)
    budget = _check_positive("--budget", budget)
    if target_error is None and budget is None:
        raise PlanError("plan: give --target-error E, --budget SECONDS, or both")
    for name, value, low in (("--pilot-sweeps", pilot_sweeps, 10), ("--pilot-replicas", pilot_replicas, 2)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise PlanError(f"{name}: expected an integer >= {low}, got {value!r}")
    mode, index = _measured_protocol(spec)
    check_protocols(spec.scene, spec.protocols)
    pilot_spec = _pilot_spec(spec, mode, index, pilot_sweeps, pilot_replicas)
    t0 = time.perf_counter()
    summary = jobs.execute(pilot_spec, None, progress=progress)
    pilot_wall = time.perf_counter() - t0
    name = _primary(summary, mode, quantity)
    est = summary["estimates"]["quantities"][name]
    cost = summary["cost"]
    c = cost["seconds_per_member_sweep"]
    pilot = dict(replicas=int(pilot_replicas), wall_s=pilot_wall, run_wall_s=summary["wall_time_s"],
                 first_chunks_s=cost["first_chunks_s"], seconds_per_member_sweep=c, estimate=est,
                 sweeps=summary["sweeps"])
    rows, notes = [], []
    if mode == "sample":
        timings = cost["protocols"]
        before = sum(t["sweeps"] for t in timings[:index])
        opts = dict(spec.protocols[index].options)
        every = int(opts.get("every", 100))
        equilibrate = int(opts.get("equilibrate", 0))
        samples = max(1, summary["protocols"][index]["samples"])
        series_s = cost.get("series_seconds", 0.0)
        host_per_sample = series_s / (samples * pilot_replicas)
        tau = est.get("tau_int") or 0.5
        n_pilot = est["n"] / pilot_replicas
        variance = (est["stderr"] or 0.0) ** 2 * est["effective_samples"] if est.get("effective_samples") else 0.0
        pilot.update(tau_int=tau, samples_per_member=n_pilot, variance=variance, every=every,
                     sweeps_before_sampling=before, equilibrate=equilibrate,
                     host_seconds_per_sample=host_per_sample)
        min_samples = max(20, int(math.ceil(MIN_SAMPLES_PER_TAU * tau)))
        # relative error of the predicted error: the pilot's tau_int (Sokal's variance
        # 2 (2M + 1) / N tau^2, M = 5 tau) and C0 from its effective samples
        n_tot = est["n"]
        rel = 0.5 * math.sqrt(2 * (2 * SOKAL_WINDOW * tau + 1) / max(n_tot, 1) + 2.0 / max(est["effective_samples"] or 1, 1))

        # Members are independent packings, and each may sample its own part of configuration
        # space (an athermal or glassy bed never leaves it): the between-member variance of the
        # member means beyond what sampling explains, B = max(0, var(means) - C0 2 tau / n_pilot),
        # does not fall with longer sampling, only with more members. Error^2 = (C0 2 tau / n + B) / R.
        # It is counted only where the means' spread exceeds sampling by more than chance allows
        # (var(means) / (C0 2 tau / n) above the chi^2 95 % point over its R - 1 degrees of
        # freedom): an ergodic system's members differ by sampling alone, and charging it a
        # between-member part that longer sampling would not show would overprice every option.
        from scipy import stats

        replica_se = est.get("replica_stderr")
        between, ratio = 0.0, None
        within_mean = variance * 2 * tau / n_pilot if n_pilot else 0.0
        if replica_se is not None and pilot_replicas >= 2 and within_mean > 0:
            spread = replica_se**2 * pilot_replicas
            ratio = spread / within_mean
            if ratio > stats.chi2.ppf(0.95, pilot_replicas - 1) / (pilot_replicas - 1):
                between = spread - within_mean
        pilot.update(between_member_variance=between, means_spread_over_sampling=ratio)
        if between > 0:  # its own uncertainty: a variance from R - 1 degrees of freedom
            dof_b = pilot_replicas - 1
            lo_b, hi_b = (math.sqrt(dof_b / stats.chi2.ppf(q, dof_b)) for q in (0.975, 0.025))

        def predict(r, s_sweeps):
            n = s_sweeps // every
            err = math.sqrt((variance * 2 * tau / n + between) / r) if n else math.inf
            wall = c * r * (before + equilibrate + s_sweeps) + host_per_sample * r * n
            return err, wall

        for r in sorted(set(replicas) | {int(pilot_replicas)}):
            choices = []
            if target_error is not None:
                room = r * target_error**2 - between  # what sampling may still add at r members
                if room > 0:
                    n = math.ceil(variance * 2 * tau / room) if variance > 0 else min_samples
                    choices.append(max(n, min_samples) * every)
                else:  # no sampling length reaches the target with r members: the longest useful
                    choices.append(min_samples * every)
            if budget is not None:
                per = c * r * every + host_per_sample * r
                n = int((budget - c * r * (before + equilibrate)) // per) if per > 0 else 0
                if n >= min_samples:
                    choices.append(n * every)
            for s_sweeps in sorted(set(choices)):
                err, wall = predict(r, s_sweeps)
                low, high = err * (1 - 2 * rel), err * (1 + 2 * rel)
                if between > 0 and between / r > 0.5 * err**2:  # the members' spread dominates
                    low, high = err * lo_b, err * hi_b
                rows.append(dict(replicas=r, sweeps=int(s_sweeps), samples=int(s_sweeps // every),
                                 equilibrate=equilibrate, predicted_error=err,
                                 predicted_error_range=[low, high], predicted_wall_s=wall))
        notes.append(f"sampling: tau_int = {tau:.3g} samples (every {every} sweeps); at least {min_samples} "
                     "samples per member for a reliable tau_int")
        if between > 0:
            notes.append(f"the members' means differ by more than their sampling explains (between-member "
                         f"variance {between:.3g}): only more members reduce that part of the error")
    else:
        opts = dict(POUR_DEFAULTS, **spec.protocols[index].options)
        passes = np.asarray(summary["protocols"][index]["passes"], np.float64)
        converged = np.asarray(summary["protocols"][index]["converged"], bool)
        window = int(opts["window"])
        chunk = int(opts.get("chunk") or window)
        cap = int(opts["max_sweeps"])
        spread = est["stderr"] * math.sqrt(est["n"])
        logp = np.log(np.maximum(passes, 1.0))
        mu, sd = float(logp.mean()), float(logp.std(ddof=1)) if passes.size > 1 else 0.0
        tol0 = float(opts["tolerance"])
        exponent = tolerance_passes_exponent()
        dof = max(est["n"] - 1, 1)
        from scipy import stats

        lo_q, hi_q = (math.sqrt(stats.chi2.ppf(q, dof) / dof) for q in (0.025, 0.975))
        pilot.update(passes=passes.tolist(), converged=converged.tolist(), spread=spread, tolerance=tol0,
                     passes_exponent=exponent)
        if not converged.all():
            notes.append(f"pilot members {np.nonzero(~converged)[0].tolist()} hit the pass cap {cap}: the passes "
                         "and the spread are lower bounds")

        def expected_sweeps(r, scale):
            p = (r - 0.375) / (r + 0.25)
            top = math.exp(mu + sd * float(stats.norm.ppf(p))) * scale
            return min(cap, int(math.ceil(top / chunk) * chunk))

        tolerances = [tol0] + [t for t in (3e-4, 3e-3) if abs(math.log(t / tol0)) > 0.1]
        needed = None if target_error is None else max(2, math.ceil((spread / target_error) ** 2))
        for tol in tolerances:
            scale = (tol / tol0) ** (-exponent)
            for r in sorted(set(x for x in replicas if x >= 2) | ({needed} if needed else set())):
                sweeps = expected_sweeps(r, scale)
                err = spread / math.sqrt(r)
                bias = tolerance_bias(tol) - tolerance_bias(tol0) if name.endswith("packing_fraction") else None
                rows.append(dict(replicas=r, sweeps=sweeps, tolerance=tol, predicted_error=err,
                                 predicted_error_range=[err / hi_q, err / lo_q],
                                 predicted_wall_s=c * r * sweeps,
                                 convergence_bias_vs_scene_tolerance=bias))
        notes.append(f"pour: spread over members {spread:.3g} from {est['n']} pilot members (95 % range of the "
                     f"predicted error x{1 / hi_q:.2f} .. x{1 / lo_q:.2f}); passes ~ tolerance^-{exponent:.2f} and the "
                     f"convergence bias from {ACCURACY_TABLE['source']}")
    for row in rows:
        row["meets_target"] = None if target_error is None else bool(row["predicted_error"] <= target_error)
        row["fits_budget"] = None if budget is None else bool(row["predicted_wall_s"] <= budget)
        row["recommended"] = False
    # recommended settings have R >= 2: a second member checks the error (replica spread)
    scene_tol_rows = [r for r in rows if r.get("tolerance") in (None, rows[0].get("tolerance"))
                      and r["replicas"] >= 2]
    candidates = [r for r in scene_tol_rows if r["meets_target"] is not False and r["fits_budget"] is not False]
    if candidates:
        best = (min(candidates, key=lambda r: r["predicted_wall_s"]) if target_error is not None
                else min(candidates, key=lambda r: (r["predicted_error"], r["predicted_wall_s"])))
    elif budget is not None and any(r["fits_budget"] for r in scene_tol_rows):
        best = min((r for r in scene_tol_rows if r["fits_budget"]), key=lambda r: r["predicted_error"])
        notes.append(f"no setting meets the target error {target_error:g} within the budget {budget:g} s: "
                     "recommended is the smallest error that fits the budget")
    else:
        best = min(scene_tol_rows, key=lambda r: r["predicted_wall_s"]) if scene_tol_rows else None
        if best is not None and target_error is not None and not best["meets_target"]:
            best = min((r for r in scene_tol_rows if r["meets_target"]), key=lambda r: r["predicted_wall_s"],
                       default=best)
        notes.append("no setting fits the budget: recommended is the cheapest that meets the target")
    if best is not None:
        best["recommended"] = True
    rows.sort(key=lambda r: (r.get("tolerance") or 0.0, r["replicas"], r["sweeps"]))
    return dict(quantity=name, unit=est.get("unit", ""), mode=mode, target_error=target_error, budget=budget,
                pilot=pilot, rows=rows, recommended=best, notes=notes)


def plan_spec(spec, row: dict, mode: str):
    """The scene file's :class:`~hsjax.config.RunSpec` with a plan row's settings applied."""
    protocols = list(spec.protocols)
    kinds = [p.kind for p in protocols]
    if mode == "sample":
        index = max(i for i, k in enumerate(kinds) if k == "sample")
        protocols[index] = ProtocolSpec("sample", dict(protocols[index].options, sweeps=int(row["sweeps"])))
    elif row.get("tolerance") is not None:
        protocols[-1] = ProtocolSpec("pour", dict(protocols[-1].options, tolerance=float(row["tolerance"])))
    return dataclasses.replace(spec, protocols=protocols, replicas=int(row["replicas"]))


def format_plan(result: dict) -> str:
    """The plan as aligned text lines."""
    p = result["pilot"]
    est = p["estimate"]
    lines = [f"quantity            {result['quantity']} ({result['unit']})" if result["unit"] else
             f"quantity            {result['quantity']}",
             f"pilot               {p['replicas']} members, {p['sweeps']} sweeps, {p['wall_s']:.1f} s "
             f"(compile and first chunks {p['first_chunks_s']:.1f} s); {p['seconds_per_member_sweep'] * 1e3:.3g} ms "
             "per member-sweep",
             f"pilot estimate      {est['value']:.5g} +- {est['stderr']:.2g} ({est['method']})"
             if est.get("stderr") is not None else f"pilot estimate      {est.get('value')} (no error bar)"]
    if result["target_error"] is not None:
        lines.append(f"target error        {result['target_error']:g}")
    if result["budget"] is not None:
        lines.append(f"budget              {result['budget']:g} s")
    pour = result["mode"] == "pour"
    head = f"  {'R':>4s} {'sweeps':>8s} " + (f"{'tolerance':>9s} " if pour else f"{'samples':>8s} ") + \
        f"{'error':>10s} {'95% range':>21s} {'wall [s]':>9s}  " + ("bias vs tol  " if pour else "")
    lines += ["options (predicted; wall after compilation)", head]
    for r in result["rows"]:
        flags = []
        if r["meets_target"]:
            flags.append("meets target")
        if r["fits_budget"] is False:
            flags.append("over budget")
        mark = "->" if r["recommended"] else "  "
        middle = f"{r['tolerance']:>9.2g} " if pour else f"{r['samples']:>8d} "
        bias = ""
        if pour:
            b = r.get("convergence_bias_vs_scene_tolerance")
            bias = f"{b:+11.4f}  " if b is not None else f"{'':11s}  "
        lo, hi = r["predicted_error_range"]
        lines.append(f"{mark}{r['replicas']:>4d} {r['sweeps']:>8d} {middle}{r['predicted_error']:>10.3g} "
                     f"[{lo:>9.3g},{hi:>9.3g}] {r['predicted_wall_s']:>9.1f}  {bias}{', '.join(flags)}")
    best = result["recommended"]
    if best is not None:
        what = f"--replicas {best['replicas']}" + (f", tolerance {best['tolerance']:g}" if pour else
                                                   f", sample sweeps = {best['sweeps']}")
        lines.append(f"recommended         {what}: error {best['predicted_error']:.3g}, wall "
                     f"{best['predicted_wall_s']:.1f} s (+ compilation)")
    for note in result["notes"]:
        lines.append(f"note                {note}")
    return "\n".join(lines)
