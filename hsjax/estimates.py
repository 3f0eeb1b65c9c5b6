"""Estimates with their statistical errors and the cost of a run.

Every reported number of a run summary is an :class:`Estimate`: a value, its standard error (or
None with a ``note`` saying why none is possible), the number of values behind it and the method:

* ``"replicas"``: one value per independent member; the standard error is ``s / sqrt(n)`` with
  ``s`` the sample standard deviation (ddof 1); the 95 % half-width uses Student's t with
  ``n - 1`` degrees of freedom (with 4 replicas it is 3.18 standard errors, not 1.96).
* ``"autocorrelation"``: a sampled series per member, (R, n) values one sample apart. The
  variance of the grand mean is ``C(0) 2 tau_int / (R n)``: ``C(0)`` the within-member variance,
  ``tau_int = 1/2 + sum_k rho(k)`` the integrated autocorrelation time in samples, its sum cut at
  Sokal's self-consistent window (the smallest M with ``M >= c tau_int(M)``, c = 5). The
  autocorrelation function is averaged over the members (each about its own mean).
  ``effective_samples = R n / (2 tau_int)``.
* ``"blocking"``: Flyvbjerg-Petersen blocking of each member's series (a check of the above; see
  :func:`blocking_stderr`).

The cost model is the run's own: seconds per member-sweep measured from its chunks with the
first chunk of every protocol left out (that chunk includes the compilation). A batched sweep
costs the same for a frozen member as for a running one, so a pour's cost is its ensemble's
sweeps times its members. The model is linear in the members (on a CPU the kernel's work is);
on an accelerator more members may cost less than it says.

:func:`hsjax.planning.plan` builds on these: a short pilot of a scene file, then the cheapest
settings that meet a target error or fit a budget.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Optional, Sequence

import numpy as np

__all__ = ["Estimate", "from_replicas", "from_series", "integrated_autocorrelation_time",
           "blocking_stderr", "contact_density", "contact_value_g", "sample_series",
           "pour_convergence", "cost_model", "halving_projection", "run_estimates", "ACCURACY_TABLE"]

SOKAL_WINDOW = 5.0  # c of the self-consistent window M >= c tau_int
MIN_SAMPLES_PER_TAU = 100  # a series shorter than 100 tau_int gives an unreliable tau_int


# ----------------------------------------------------------------------------- estimates
@dataclasses.dataclass(frozen=True)
class Estimate:
    """One reported quantity with its statistical error.

    Attributes:
        value: the estimate (None if no member defined it).
        stderr: its standard error, or None (then ``note`` says why and how to get one).
        n: the values behind it (replicas, or replicas x samples for a series).
        method: ``"replicas"``, ``"autocorrelation"``, ``"blocking"`` or ``"none"``.
        note: why ``stderr`` is undefined, or a caveat (an unreliable tau_int).
        effective_samples: independent samples a series is worth, ``R n / (2 tau_int)``.
        tau_int: integrated autocorrelation time [samples].
        ci95: half-width of the 95 % interval (Student t for replicas).
        replica_stderr: for a series of R >= 2 members, the standard error from the spread of
            the member means (an independent check of ``stderr``).
        unit: what the value is measured in.
    """

    value: Optional[float]
    stderr: Optional[float]
    n: int
    method: str
    note: Optional[str] = None
    effective_samples: Optional[float] = None
    tau_int: Optional[float] = None
    ci95: Optional[float] = None
    replica_stderr: Optional[float] = None
    unit: str = ""

    def to_dict(self) -> dict:
        """JSON-ready: undefined numbers are None, with ``stderr_note`` saying why."""
        out = {k: _finite(v) if isinstance(v, float) else v for k, v in dataclasses.asdict(self).items()}
        if out["stderr"] is None:
            out["stderr_note"] = self.note or "undefined"
        return out


def _finite(value):
    return None if value is None or not math.isfinite(value) else float(value)


NO_ERROR_BAR = ("one replica and no sampled series: no error bar is possible; run --replicas 4 "
                "(or more) for a standard error over replicas, or add a sample protocol")


def _t975(dof: int) -> float:
    from scipy import stats

    return float(stats.t.ppf(0.975, dof))


def from_replicas(values, unit: str = "", one_note: str = NO_ERROR_BAR) -> Estimate:
    """:class:`Estimate` of the mean of one value per independent member.

    Args:
        values: (R,) numbers; None or NaN (undefined for that member) are left out.
        one_note: the note when a single value leaves no spread.
    """
    v = np.asarray([np.nan if x is None else x for x in np.atleast_1d(values)], np.float64)
    v = v[np.isfinite(v)]
    n = int(v.size)
    if n == 0:
        return Estimate(None, None, 0, "none", note="no member has a defined value", unit=unit)
    mean = float(np.mean(v))
    if n == 1:
        return Estimate(mean, None, 1, "none", note=one_note, unit=unit)
    se = float(np.std(v, ddof=1) / math.sqrt(n))
    return Estimate(mean, se, n, "replicas", ci95=_t975(n - 1) * se, unit=unit)


def integrated_autocorrelation_time(series, c: float = SOKAL_WINDOW):
    """Integrated autocorrelation time of (R, n) series (or one (n,) series) with Sokal's window.

    The autocorrelation function is computed per member (about its own mean, by FFT), averaged
    over the members, and normalised by its value at lag 0; ``tau(M) = 1/2 + sum_{k=1..M}
    rho(k)``, and M is the smallest lag with ``M >= c tau(M)``.

    Returns:
        ``(tau_int [samples], window M, reliable)``; ``reliable`` is False when no window up to
        n / 2 was self-consistent or the series is shorter than 100 tau_int (then tau_int is a
        lower bound). A constant series has tau_int = 0.5 (nothing to correlate).
    """
    x = np.atleast_2d(np.asarray(series, np.float64))
    r, n = x.shape
    if n < 2:
        return 0.5, 0, False
    x = x - x.mean(axis=1, keepdims=True)
    size = 1 << (2 * n - 1).bit_length()
    spectrum = np.fft.rfft(x, size, axis=1)
    acf = np.fft.irfft(spectrum * np.conj(spectrum), size, axis=1)[:, :n].mean(axis=0) / n
    if acf[0] <= 0:
        return 0.5, 0, True
    rho = acf / acf[0]
    taus = 0.5 + np.cumsum(rho[1:])  # tau(M) for M = 1 .. n-1
    lags = np.arange(1, n)
    ok = np.nonzero(lags >= c * taus)[0]
    if ok.size == 0 or lags[ok[0]] > n // 2:
        m = max(1, n // 2)
        tau = float(max(taus[m - 1], 0.5))
        return tau, m, False
    m = int(lags[ok[0]])
    tau = float(max(taus[m - 1], 0.5))
    return tau, m, bool(r * n >= MIN_SAMPLES_PER_TAU * tau)


def from_series(series, unit: str = "") -> Estimate:
    """:class:`Estimate` of the mean of sampled series (R members, n samples each), with the
    standard error from the integrated autocorrelation time (see the module docstring)."""
    x = np.atleast_2d(np.asarray(series, np.float64))
    keep = np.all(np.isfinite(x), axis=1)
    x = x[keep]
    r, n = x.shape
    if r == 0 or n == 0:
        return Estimate(None, None, 0, "none", note="no sampled value", unit=unit)
    mean = float(x.mean())
    if n < 4:
        rep = from_replicas(x.mean(axis=1), unit)
        return dataclasses.replace(rep, note=(rep.note or "") + f" (only {n} samples per member: "
                                   "too few for an autocorrelation time; sample longer)")
    tau, _, reliable = integrated_autocorrelation_time(x)
    within = float(np.mean(np.var(x, axis=1)))
    n_eff = r * n / (2.0 * tau)
    se = math.sqrt(within / n_eff) if within > 0 else 0.0
    replica_se = float(np.std(x.mean(axis=1), ddof=1) / math.sqrt(r)) if r > 1 else None
    note = None
    if not reliable:
        note = (f"tau_int = {tau:.3g} samples is a lower bound (the series is shorter than "
                f"{MIN_SAMPLES_PER_TAU} tau_int): sample longer for a reliable error")
    elif replica_se is not None and r >= 4 and se > 0 and replica_se > 2.5 * se:
        note = ("the member means scatter more than their sampling error allows (by "
                f"{replica_se / se:.1f}x): the members may not be equilibrated")
    return Estimate(mean, se, r * n, "autocorrelation", note=note, effective_samples=n_eff, tau_int=tau,
                    ci95=1.96 * se, replica_stderr=replica_se, unit=unit)


def blocking_stderr(series) -> tuple:
    """Flyvbjerg-Petersen blocking: ``(standard error of the grand mean, samples per block)``.

    Each member's (n,) series is halved into block means repeatedly; at each level the naive
    standard error ``sqrt(var / (m - 1))`` of m blocks is computed. The chosen level is the first
    whose next level does not exceed it by more than that estimate's own error
    (``se / sqrt(2 (m - 1))``): the plateau. Members are combined as independent:
    ``se = sqrt(sum se_b^2) / R``.
    """
    x = np.atleast_2d(np.asarray(series, np.float64))
    errors, blocks = [], []
    for row in x:
        levels = []
        block, size = row.copy(), 1
        while block.size >= 4:
            m = block.size
            levels.append((math.sqrt(np.var(block, ddof=0) / (m - 1)), m, size))
            block = 0.5 * (block[: m // 2 * 2 : 2] + block[1 : m // 2 * 2 : 2])
            size *= 2
        if not levels:
            return math.nan, 0
        chosen = levels[-1]
        for (se, m, size), nxt in zip(levels, levels[1:]):
            if nxt[0] <= se * (1.0 + 1.0 / math.sqrt(2.0 * (m - 1))):
                chosen = (se, m, size)
                break
        errors.append(chosen[0])
        blocks.append(chosen[2])
    return float(math.sqrt(np.sum(np.square(errors))) / x.shape[0]), int(max(blocks))


# ----------------------------------------------------------------------------- observables
def _intercept(x, y, degree):
    return float(np.polynomial.polynomial.polyfit(x, y, degree)[0])


def contact_density(counts, edges, snapshots, area, fit_max=0.05, degree=2):
    """rho(h -> 0+) from a histogram of heights h above contact (counts over ``snapshots``).

    Bins of width w give ``rho_i = counts_i / (snapshots area w)``; a polynomial of ``degree`` in
    the bin centre over ``[0, fit_max]`` is extrapolated to h = 0. The fit is linear in the
    counts, so the mean of per-snapshot estimates equals the estimate of the summed histogram.
    Units: those of ``edges`` and ``area`` (number per length^3).
    """
    counts = np.asarray(counts, dtype=np.float64)
    width = np.diff(edges)
    centre = 0.5 * (edges[1:] + edges[:-1])
    rho = counts / (snapshots * area * width)
    use = edges[1:] <= fit_max + 1e-12
    return _intercept(centre[use], rho[use], degree)


def contact_value_g(pair_counts, edges, snapshots, n, volume, fit_max=1.08, degree=2):
    """g(d+) (d = 1) from a histogram of unordered pair distances, exact shell volumes.

    ``g_i = 2 counts_i / (snapshots n rho V_shell,i)`` with ``rho = n / volume``; a polynomial in
    ``r - 1`` over ``[1, fit_max]`` is extrapolated to r = 1. Returns ``(g(1+), g per bin)``;
    linear in the counts, like :func:`contact_density`.
    """
    counts = np.asarray(pair_counts, dtype=np.float64)
    shell = 4.0 * math.pi / 3.0 * (edges[1:] ** 3 - edges[:-1] ** 3)
    rho = n / volume
    g = 2.0 * counts / (snapshots * n * rho * shell)
    centre = 0.5 * (edges[1:] + edges[:-1])
    use = edges[1:] <= fit_max + 1e-12
    return _intercept(centre[use] - 1.0, g[use], degree), g


CONTACT_BIN = 0.005  # [d] bins of the contact extrapolations
CONTACT_FIT = 0.05  # [d] fit range above contact with the floor
PAIR_FIT_MAX = 1.08  # [d] fit range of g(r) above r = d (the bulk-pressure test's, against Hansen-Goos)


def sample_series(scene, samples, diameters, active, weights=None) -> dict:
    """Per-sample series of a sample protocol, computed on the host from the recorded positions.

    Args:
        scene: the run's scene.
        samples: (B, S, N, 3) positions [length].
        diameters: (B, N) [length]; active: (B, N) bool; weights: (B, N) masses / m_ref.

    Returns:
        ``{name: (values (B, S), unit, extra dict)}``: ``mean_height`` (mean centre z),
        ``potential_energy`` (with gravity), and either ``contact_density`` (a floor, gravity
        and T* > 0: the density of centres at contact with the floor, which the hard-wall sum
        rule equates to beta P, with the sum-rule value ``n_A / T*`` as ``reference``) or
        ``compressibility_factor`` (fully periodic, no gravity, one diameter:
        Z = 1 + 4 eta g(d+)).
    """
    pos = np.asarray(samples, np.float64)
    if pos.ndim != 4 or pos.shape[1] == 0:
        return {}
    batch, count = pos.shape[:2]
    diam = np.broadcast_to(np.asarray(diameters, np.float64), (batch, pos.shape[2]))
    act = np.broadcast_to(np.asarray(active, bool), (batch, pos.shape[2]))
    w = np.ones_like(diam) if weights is None else np.broadcast_to(np.asarray(weights, np.float64), diam.shape)
    d_ref = float(scene.reference_diameter)
    z = pos[..., 2]
    mask = act[:, None, :]
    out = {}
    num = np.maximum(act.sum(axis=1), 1)[:, None]
    out["mean_height"] = (np.where(mask, z, 0.0).sum(axis=2) / num, "length", {})
    if scene.has_gravity:
        energy = float(scene.gravity_strength) * np.where(mask, w[:, None, :] * z, 0.0).sum(axis=2)
        out["potential_energy"] = (energy, "m_ref g d_ref", {})
    box = np.asarray(scene.box, np.float64)
    temperature = float(scene.temperature)
    if scene.has_floor and scene.has_gravity and temperature > 0:
        area = float(box[0] * box[1]) / d_ref**2
        edges = np.arange(0.0, CONTACT_FIT + 0.5 * CONTACT_BIN, CONTACT_BIN)
        h = (z - 0.5 * diam[:, None, :]) / d_ref  # height above contact [d]
        values = np.empty((batch, count))
        for b in range(batch):
            for s in range(count):
                hist = np.histogram(h[b, s][act[b]], edges)[0]
                values[b, s] = contact_density(hist, edges, 1, area, fit_max=CONTACT_FIT)
        n_area = float(np.mean(act.sum(axis=1))) / area
        out["contact_density"] = (values, "d^-3 (= beta P d^3, the hard-wall sum rule)",
                                  dict(reference=n_area / temperature,
                                       reference_note="the sum rule for a bed under gravity: beta P "
                                       "= n_A / T* (the weight per area over kT)"))
    if all(scene.periodic) and not scene.has_gravity and np.allclose(diam[act], d_ref):
        from scipy.spatial import cKDTree

        side = box / d_ref
        edges = 1.0 + CONTACT_BIN * np.arange(int(round((PAIR_FIT_MAX - 1.0) / CONTACT_BIN)) + 1)
        n = int(act[0].sum())
        volume = float(np.prod(side))
        eta = math.pi / 6.0 * n / volume
        values = np.empty((batch, count))
        for b in range(batch):
            for s in range(count):
                p = np.mod(pos[b, s][act[b]] / d_ref, side)
                p[p >= side] = 0.0
                pairs = cKDTree(p, boxsize=side).query_pairs(edges[-1], output_type="ndarray")
                dr = p[pairs[:, 0]] - p[pairs[:, 1]]
                dr -= side * np.round(dr / side)
                hist = np.histogram(np.sqrt(np.sum(dr * dr, axis=1)), edges)[0]
                g, _ = contact_value_g(hist, edges, 1, n, volume, fit_max=PAIR_FIT_MAX)
                values[b, s] = 1.0 + 4.0 * eta * g
        out["compressibility_factor"] = (values, "Z = beta P / rho = 1 + 4 eta g(d+)",
                                         dict(packing_fraction=eta))
    return out


# ----------------------------------------------------------------------------- pour convergence
# Measured by experiments/accuracy_vs_time.py --reduced (N = 120, 4 replicas, window 300): the
# bulk packing fraction's deviation from a tightly converged reference, and the passes a pour
# needed, for each plateau tolerance and for a pass cap below convergence.
ACCURACY_TABLE = dict(
    tolerance=((5e-3, -0.0085, 4500), (1e-3, -0.0024, 10200), (3e-4, -0.0015, 15425)),
    pass_cap=(1500, -0.0299),
    source="experiments/accuracy_vs_time.py --reduced (N = 120 pour, docs/accuracy.md table)",
)


def tolerance_passes_exponent() -> float:
    """a of passes ~ tolerance^-a, a least-squares fit in log-log to :data:`ACCURACY_TABLE`."""
    rows = np.asarray(ACCURACY_TABLE["tolerance"], np.float64)
    return float(-np.polyfit(np.log(rows[:, 0]), np.log(rows[:, 2]), 1)[0])


def tolerance_bias(tolerance: float) -> float:
    """The measured convergence bias of the bulk packing fraction at a plateau tolerance
    (interpolated in log tolerance in :data:`ACCURACY_TABLE`; clamped at its ends)."""
    rows = sorted(ACCURACY_TABLE["tolerance"])
    x = np.log([r[0] for r in rows])
    return float(np.interp(math.log(max(tolerance, 1e-12)), x, [r[1] for r in rows]))


DRIFT_POWER = 2.0  # a pour's drift falls about as passes^-DRIFT_POWER (see pour_convergence)


def pour_convergence(result: dict, mean_height, packing_fraction, gravity: float = 1.0) -> dict:
    """Per member: what stopped the pour, the last window's drift against the tolerance, and for
    a member the pass cap stopped, the expected under-read of its packing fraction.

    Rule for the under-read: a pour's drift falls about as a power of the passes, D(t) ~ t^-p
    with p = 2 (measured here: a 150-sphere pour's drift fell from 0.085 at 1500 passes to 7e-4
    at 17 500), so the mean height still to fall after t passes is the tail
    ``D (t / W) / (p - 1)`` [d_ref at unit gravity]; the bed's mass being fixed, the packing
    fraction then reads low by ``phi dh / (h - d/2)``. At a 1500-pass cap that gives 0.03, what
    the accuracy table measured at N = 120.

    Args:
        result: the pour's protocol result (passes, converged, last_window_drift, ...).
        mean_height: (B,) mean centre height [length]; packing_fraction: (B,) or None.
    """
    drift = result.get("last_window_drift") or []
    tol = result.get("tolerance")
    criterion = result.get("criterion", "plateau")
    d_ref = float(result.get("reference_diameter", 1.0))
    stopped, under, warnings = [], [], []
    for b, (passes, conv) in enumerate(zip(result["passes"], result["converged"])):
        stopped.append("criterion" if conv else ("fixed passes" if criterion == "passes" else "pass cap"))
        dr = drift[b] if b < len(drift) else None
        if conv or dr is None:
            under.append(None)
            continue
        window = result["window"][b] if isinstance(result.get("window"), list) else result.get("window", 1)
        remaining = max(dr, 0.0) * (passes / max(window, 1)) / (DRIFT_POWER - 1.0) * d_ref / max(gravity, 1e-300)
        phi = None if packing_fraction is None else packing_fraction[b]
        h = mean_height[b] - 0.5 * d_ref
        under.append(None if phi is None or h <= 0 else float(phi * remaining / h))
    capped = [b for b, s in enumerate(stopped) if s != "criterion"]
    if capped and criterion != "passes":
        sizes = [u for u in (under[b] for b in capped) if u is not None]
        size = f"about {max(sizes):.3g} by the drift rule" if sizes else "by an amount the drift cannot tell"
        warnings.append(
            f"pour: member(s) {capped} were stopped by the pass cap ({result.get('max_sweeps')}), not by the "
            f"criterion: their packing fraction reads low, {size} (the accuracy table measured "
            f"{ACCURACY_TABLE['pass_cap'][1]:+.2f} at a {ACCURACY_TABLE['pass_cap'][0]}-pass cap, N = 120); "
            "raise --max-sweeps (max_sweeps)")
    elif capped and tol is not None:
        loose = [b for b in capped if drift[b] is not None and drift[b] > tol]
        if loose:
            warnings.append(f"pour: member(s) {loose} still drifted more than the tolerance {tol:g} per window "
                            "after the fixed passes: the bed had not settled")
    return dict(stopped_by=stopped, expected_under_read=under, warnings=warnings,
                under_read_rule="the drift D falls as passes^-2, so the mean height still to fall after t passes "
                "is D t / W (W the window); phi reads low by phi dh / (h - d/2)")


# ----------------------------------------------------------------------------- cost
def cost_model(protocol_timings: Sequence[dict], batch: int) -> dict:
    """Seconds per member-sweep from per-protocol chunk timings, the first chunk left out.

    Args:
        protocol_timings: per protocol ``dict(kind, seconds, sweeps, first_seconds,
            first_sweeps, chunks)`` (all of the protocol's chunks, and its first one).
        batch: members B.
    """
    steady_s = sum(t["seconds"] - t["first_seconds"] for t in protocol_timings)
    steady_sweeps = sum(t["sweeps"] - t["first_sweeps"] for t in protocol_timings)
    first_s = sum(t["first_seconds"] for t in protocol_timings)
    out = dict(wall_time_s=float(sum(t["seconds"] for t in protocol_timings)), first_chunks_s=float(first_s),
               steady_sweeps=int(steady_sweeps), batch=int(batch))
    if steady_sweeps > 0 and steady_s > 0:
        out["seconds_per_member_sweep"] = steady_s / (steady_sweeps * batch)
    else:
        all_sweeps = sum(t["sweeps"] for t in protocol_timings)
        out["seconds_per_member_sweep"] = (out["wall_time_s"] / (all_sweeps * batch)) if all_sweeps else None
        out["seconds_per_member_sweep_note"] = ("every protocol ran one chunk, which includes the compilation: "
                                                "an upper bound")
    out["protocols"] = [dict(t) for t in protocol_timings]
    return out


def halving_projection(estimate: dict, cost: dict, sample_fraction: Optional[float] = None) -> Optional[dict]:
    """The wall time to halve an estimate's error, the cheaper of 4x replicas and 4x sampling.

    The error falls as 1/sqrt(replicas) and, for a series, as 1/sqrt(samples): halving it takes
    4x either. With the run's wall time T (after compilation) and the part f of it spent sampling:
    4x replicas take 4 T, 4x sampling ``T (1 - f) + 4 f T``.
    """
    if estimate.get("stderr") is None:
        return None
    total = cost["wall_time_s"] - cost.get("first_chunks_s", 0.0)
    per = cost.get("seconds_per_member_sweep")
    if per is not None:
        total = per * cost["batch"] * sum(t["sweeps"] for t in cost["protocols"])
    options = {"4x replicas": 4.0 * total}
    if sample_fraction is not None and estimate.get("method") == "autocorrelation":
        options["4x sampling"] = total * (1 - sample_fraction) + 4.0 * sample_fraction * total
    best = min(options, key=options.get)
    why = ("only more replicas reduce an error over replicas" if len(options) == 1 else
           "the sweeps before sampling are paid once" if best == "4x sampling" else
           "sampling is a small part of the run")
    return dict(option=best, predicted_wall_s=options[best], options=options, why=why,
                stderr_after=estimate["stderr"] / 2.0)


# ----------------------------------------------------------------------------- summary block
def _plane_growth(positions, diameters, box, periodic, active, d_ref, step=1.0 / 3.0):
    """(B,) the thesis's plane-growth fraction: the mean of the cumulative fraction at planes
    every ``step`` d up to the bed top (as :mod:`hsjax.analysis.report`)."""
    from .analysis.packing import bed_top_height, cumulative_packing_fraction

    tops = np.atleast_1d(bed_top_height(positions, diameters, box, periodic, active))
    out = []
    for b in range(positions.shape[0]):
        heights = d_ref * step * np.arange(1, int(np.floor(tops[b] / d_ref / step + 1e-9)) + 1)
        if not len(heights):
            out.append(None)
            continue
        phi = cumulative_packing_fraction(positions[b], diameters[b], box, heights, periodic, active[b])
        out.append(float(np.mean(phi)))
    return out


def _coordination(positions, diameters, box, periodic, active, tolerance=1.05):
    """(B,) mean contacts within ``tolerance`` (d_i + d_j)/2 in the bulk region (None if thin)."""
    from .analysis.coordination import coordination_numbers

    out = []
    for b in range(positions.shape[0]):
        try:
            res = coordination_numbers(positions[b], diameters[b], box, periodic, active[b], tolerances=(tolerance,))
            value = float(np.atleast_1d(res.mean)[0])
            out.append(value if math.isfinite(value) else None)
        except ValueError:
            out.append(None)
    return out


def run_estimates(scene, final, diameters, active, results, cost, *, series=None, bulk=None,
                  sampled_sweeps: int = 0) -> dict:
    """The ``estimates`` block of a run summary.

    Args:
        scene: the scene; final: (B, N, 3) positions; diameters: (B, N); active: (B, N).
        results: the protocol results; cost: :func:`cost_model`'s dict.
        series: :func:`sample_series`'s dict of the last sample protocol (or None).
        bulk: the summary's per-member ``bulk_packing_fraction`` (or None).
        sampled_sweeps: the sweeps of the series (the last sample protocol, its equilibration
            left out).

    Returns:
        ``dict(quantities={name: Estimate dict + halving projection}, note)``.
    """
    pos = np.asarray(final, np.float64)
    diam = np.asarray(diameters, np.float64)
    act = np.asarray(active, bool)
    box = np.asarray(scene.box, np.float64)
    d_ref = float(scene.reference_diameter)
    quantities = {}
    if scene.has_floor and any(r["kind"] in ("pour", "shake", "anneal") for r in results):
        if bulk is not None:
            quantities["bulk_packing_fraction"] = from_replicas(bulk)
        quantities["plane_growth_packing_fraction"] = from_replicas(
            _plane_growth(pos, diam, box, scene.periodic, act, d_ref))
        quantities["coordination_1.05d"] = from_replicas(
            _coordination(pos, diam, box, scene.periodic, act), unit="contacts per sphere (bulk region)")
    if not series:
        quantities["mean_height"] = from_replicas(
            [float(np.mean(p[a, 2])) for p, a in zip(pos, act)], unit="length")
    sampled = sampled_sweeps if series else 0
    total = sum(t["sweeps"] for t in cost.get("protocols", [])) or 1
    fraction = sampled / total if series else None
    for name, (values, unit, extra) in (series or {}).items():
        est = from_series(values, unit=unit)
        quantities[f"sampled_{name}"] = dict(est.to_dict(), **extra)
    out = {}
    for name, est in quantities.items():
        entry = est.to_dict() if isinstance(est, Estimate) else est
        projection = halving_projection(entry, cost, fraction)
        if projection is not None:
            entry["to_halve_the_error"] = projection
        out[name] = entry
    return dict(quantities=out,
                note="stderr: the standard error of value (replicas: over members, Student t for ci95; "
                     "autocorrelation: from the integrated autocorrelation time of the sampled series); "
                     "to_halve_the_error: the cheaper of 4x replicas and 4x sampling, wall time after "
                     "compilation from this run's own seconds per member-sweep")
