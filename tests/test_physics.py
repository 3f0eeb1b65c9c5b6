"""Statistical-physics validation of the Metropolis sampler against exact and independent results.

References (coded independently in ``tests/physics_refs.py``, which names their sources):

* N = 1 barometric law (exact): p(h) = exp(-h/lambda)/lambda, lambda_i = T* d_ref (d_ref/d_i)^3.
* Hard-wall sum rule (the contact theorem): rho(contact) d^3 = n_A / T*, exact for any N.
* Bulk equation of state (Hansen-Goos 2016): Z = 1 + 4 eta g(d+) against Hansen-Goos (3.98388, 6.94503).
* sequential and checkerboard strategies sample the same equilibrium (a two-sample test).
* LDA sedimentation profile far above the floor (local density approximation).

Statistics. Every estimate's standard error comes from the spread over *independent ensemble
members* (member means, or a delete-one-member jackknife for non-linear estimators such as a fitted
intercept). A member's whole time series counts as one sample, so the autocorrelation within a chain
never has to be modelled (this is batch means with one batch per member). Members of a sequential
ensemble share the visiting order of each sweep; given that sequence they are independent chains
that each leave the Boltzmann distribution invariant, so after equilibration the member means are
independent, identically distributed estimates. Each test asserts (i) that its standard error is
small enough for the stated tolerance to be at least 3.5 standard errors (false-alarm probability
below 5e-4 per check for a correct sampler) and (ii) the physics itself. Seeds are fixed.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys

import numpy as np
import pytest
from scipy import stats
from scipy.spatial import cKDTree

from hsjax import initial, run
from hsjax.scene import Scene

try:
    import physics_refs as refs
except ImportError:  # pytest --import-mode=importlib does not put tests/ on sys.path
    sys.path.insert(0, os.path.dirname(__file__))
    import physics_refs as refs

SIGMAS = 3.5  # a tolerance must be at least this many standard errors


def advance(ens, sweeps, every, on_chunk=None, block=2000):
    """Run ``sweeps`` sweeps in chunks of ``every``, ``on_chunk(positions, infos)`` after each.

    ``positions`` is (B, N, 3) float64 at the chunk's end, ``infos`` the chunk's per-sweep dict of
    (every, B) arrays. Runs in blocks so that the driver's accumulated per-sweep trace stays small.
    """
    assert sweeps % every == 0 and block % every == 0
    done = 0
    while done < sweeps:
        length = min(block, sweeps - done)
        callback = None
        if on_chunk is not None:
            def callback(e, _done, infos, _m):
                on_chunk(np.asarray(e.state.positions, dtype=np.float64), infos)
        result = run.run_sweeps(ens, length, chunk=every, callback=callback)
        ens = result.ensemble
        done += length
    return ens


def per_member_table(scene, temperature, max_move):
    """``table_fn`` giving each member its own T* and max_move (arrays of shape (B,))."""
    temperature = np.asarray(temperature, dtype=np.float64)
    max_move = np.asarray(max_move, dtype=np.float64)
    batch = temperature.size

    def table(_start, length):
        return run.params_table(scene, batch, length,
                                temperature=np.broadcast_to(temperature, (length, batch)),
                                max_move=np.broadcast_to(max_move, (length, batch)))

    return table


def member_mean_and_error(per_member):
    per_member = np.asarray(per_member, dtype=np.float64)
    return float(per_member.mean()), float(per_member.std(ddof=1) / math.sqrt(per_member.size))


# ======================================================================= 1. N = 1 barometric law
def test_barometric_law_single_sphere():
    """One sphere on the floor: h = z - d/2 is exponential with mean T* d and variance (T* d)^2.

    Two temperatures in one ensemble (per-member T* and max_move), so one compilation. The box is
    6 d wide only because max_move = d/2 needs 2 (d + 2 sqrt(3) max_move) < L for the Verlet skin;
    with N = 1 the lateral size is physically irrelevant.

    Tolerances. Over 8000 sweeps the per-member mean of h has a standard deviation of ~0.12 lambda
    at T* = 1, max_move = d/2 (integrated autocorrelation time ~80 sweeps) and ~0.06 lambda at
    T* = 0.3, max_move = 0.3 d; over 2048 and 1024 members the standard errors are ~0.26 % and
    ~0.2 %, so the 1 % tolerance on <h>/lambda is >= 3.5 standard errors (asserted). The variance
    estimate is noisier (for an exponential, Var(h^2)/<h^2>^2 = 5, i.e. ~3x the relative error of
    the mean; measured 0.9 % at T* = 1): 3.5 %. The KS test uses snapshots 250 sweeps apart (> 6
    exponential autocorrelation times, effectively independent), level 1e-3 (65k and 33k points).
    """
    groups = [(1.0, 0.5, 2048), (0.3, 0.3, 1024)]  # (T*, max_move [d], members)
    temperature = np.concatenate([np.full(m, t) for t, _, m in groups])
    max_move = np.concatenate([np.full(m, s) for _, s, m in groups])
    batch = temperature.size
    side = 6.0
    scene = Scene.create(1, (side, side, 4.0), 1.0, temperature=1.0, max_move=0.5)
    rng = np.random.default_rng(11)
    start = np.zeros((batch, 1, 3))
    start[:, 0, :2] = rng.uniform(0.0, side, (batch, 2))
    start[:, 0, 2] = 0.5 + rng.uniform(0.0, 3.0, batch)
    ens = run.make_ensemble(scene, start, seed=12)
    table = per_member_table(scene, temperature, max_move)

    ens = run.run_sweeps(ens, 1000, chunk=250, table_fn=table).ensemble  # > 12 relaxation times
    sums = np.zeros((3, batch))  # count, sum h, sum h^2 per member
    snapshots = []
    lowest = np.inf
    for _ in range(8):
        result = run.run_sweeps(ens, 1000, chunk=250, table_fn=table,
                                callback=lambda e, d, i, m: snapshots.append(
                                    np.asarray(e.state.positions, np.float64)[:, 0, 2] - 0.5))
        ens = result.ensemble
        h = result.infos["z_min"].astype(np.float64) - 0.5  # (S, B); z_min = z for N = 1
        sums += [np.full(batch, h.shape[0]), h.sum(0), (h * h).sum(0)]
        lowest = min(lowest, float(h.min()))
    snapshots = np.stack(snapshots)  # (32, B)

    assert lowest >= 0.0, f"a centre went below d/2: h_min = {lowest}"
    start_index = 0
    for t_star, _, members in groups:
        sel = slice(start_index, start_index + members)
        start_index += members
        lam = t_star * 1.0
        mean, se_mean = member_mean_and_error(sums[1, sel] / sums[0, sel])

        def variance(total, _k):
            n, s1, s2 = total
            return s2 / n - (s1 / n) ** 2

        var, se_var = refs.jackknife(variance, sums[:, sel].T)
        ks = stats.kstest(snapshots[:, sel].ravel(), "expon", args=(0.0, lam))
        report = (f"T*={t_star}: <h>/lambda = {mean / lam:.4f} +- {se_mean / lam:.4f}, "
                  f"Var/lambda^2 = {var / lam**2:.4f} +- {se_var / lam**2:.4f}, "
                  f"KS p = {ks.pvalue:.3g}")
        print(report)
        assert SIGMAS * se_mean / lam <= 0.01, report
        assert SIGMAS * se_var / lam**2 <= 0.035, report
        assert abs(mean / lam - 1.0) < 0.01, report
        assert abs(var / lam**2 - 1.0) < 0.035, report
        assert ks.pvalue > 1e-3, report


def test_barometric_law_polydisperse_masses():
    """Two species, d = 1 and 0.8 (masses (d_i/d_ref)^3 by default): decay lengths T* and T*/0.512.

    N = 2 in a 40 d x 40 d floor so the pair almost never meets (the excluded fraction of
    configurations is ~ pi (0.9 d)^2 / A x P(|dz| < 0.9 d) ~ 1e-3, a bias well below 0.1 % of the
    mean heights). This runs the polydisperse kernel (per-sphere contact distances and per-sphere
    floor bounds r_i = d_i/2) and the default mass rule. Mass ~ d^2 instead of d^3 would shift the
    small sphere's mean height by 22 %, a floor bound of d_max/2 for both by 10 % of its lambda.

    Tolerances: member means over 6000 sweeps (snapshots every 50 sweeps); 1024 members give
    standard errors ~0.3 % (large) and ~0.55 % (small sphere, lambda/max_move ~2.4, autocorrelation
    ~60 sweeps); the 2 % tolerance is >= 3.5 of them (asserted). KS on snapshots 250 sweeps apart.
    """
    t_star, diameters = 0.5, np.array([1.0, 0.8])
    scene = Scene.create(2, (40.0, 40.0, 4.0), diameters=diameters.tolist(), temperature=t_star,
                         max_move=0.4, neighbour_skin=15.0)
    np.testing.assert_allclose(np.asarray(scene.masses), [1.0, 0.512], rtol=1e-6)
    assert not scene.monodisperse
    lam = t_star * (1.0 / diameters) ** 3  # decay lengths [d_ref]
    batch = 1024
    rng = np.random.default_rng(21)
    start = np.zeros((batch, 2, 3))
    start[:, 0, :2] = rng.uniform(0.0, 20.0, (batch, 2))
    start[:, 1, :2] = start[:, 0, :2] + [20.0, 0.0]
    start[:, :, 2] = 0.5 * diameters + rng.uniform(0.0, 2.0, (batch, 2))
    ens = run.make_ensemble(scene, start, seed=22)
    ens = advance(ens, 1000, 50)
    heights = []
    advance(ens, 6000, 50, lambda pos, _i: heights.append(pos[:, :, 2] - 0.5 * diameters))
    heights = np.stack(heights, axis=1)  # (B, S, 2)
    assert heights.min() >= 0.0, f"a centre went below its radius: {heights.min(axis=(0, 1))}"
    means = []
    for species in range(2):
        h = heights[:, :, species]
        mean, se = member_mean_and_error(h.mean(axis=1))
        ks = stats.kstest(h[:, ::5].ravel(), "expon", args=(0.0, lam[species]))
        report = (f"d = {diameters[species]}: <h> = {mean:.4f} +- {se:.4f}, "
                  f"lambda = {lam[species]:.4f} (ratio {mean / lam[species]:.4f}), "
                  f"KS p = {ks.pvalue:.3g}")
        print(report)
        assert SIGMAS * se / lam[species] <= 0.02, report
        assert abs(mean / lam[species] - 1.0) < 0.02, report
        assert ks.pvalue > 1e-3, report
        means.append(mean)
    # The ratio of decay lengths is (d_big/d_small)^3 = 1.953 (d^2 would give 1.5625).
    assert abs(means[1] / means[0] / (1.0 / 0.512) - 1.0) < 0.03


# ======================================================================= 2. hard-wall sum rule
BIN = 0.005  # [d] height bins for the contact extrapolation (quadratic fit over [0, 0.05 d])


def slab_run(n, side, t_star, members, equilibrate, production, every, *, max_move=0.15,
             skin=None, seed=0, top=15.0, diameters=None):
    """Slab at T*: per-member, per-species histograms of h_i = z_i - d_i/2 (bins of BIN up to
    ``top``) and the per-sweep energy per sphere.

    The start follows the LDA column (``refs.layered_start``); the box height H only bounds the
    start and sets the build grid: it is chosen below 3 (d + skin) so that the neighbour list is
    built by the O(N^2) kernel, the fastest here. ``diameters`` (N,) makes a polydisperse scene
    with the default masses (d_i / d_max)^3, assigned at random to the start sites.
    """
    n_area = n / side**2
    profile = refs.LDAProfile(n_area, t_star)
    skin = 0.5 * side - 1.0 - 0.05 if skin is None else skin
    height = min(2.99 * (1.0 + skin), 20.0)
    rng = np.random.default_rng(seed)
    if diameters is None:
        diam = np.ones(n)
        size = {"diameter": 1.0}
    else:
        diam = rng.permutation(np.asarray(diameters, dtype=np.float64))
        size = {"diameters": diam.tolist()}
    species, code = np.unique(diam, return_inverse=True)
    scene = Scene.create(n, (side, side, height), temperature=t_star, max_move=max_move,
                         neighbour_skin=skin, **size)
    start = refs.layered_start(n, side, profile, scale=0.92, seed=seed)
    start[:, 2] += 0.5 * diam - 0.5  # same gaps below each sphere
    ens = run.make_ensemble(scene, np.stack([start] * members), seed=seed + 1)
    ens = advance(ens, equilibrate, every)  # same chunk length as production: one compilation
    edges = np.arange(0.0, top + 0.5 * BIN, BIN)
    nbins = edges.size - 1
    hist = np.zeros((members, species.size, nbins))
    trace = []
    lowest = [np.inf]
    offsets = ((np.arange(members)[:, None] * species.size + code[None, :]) * nbins)

    def on_chunk(pos, infos):
        h = pos[:, :, 2] - 0.5 * diam
        lowest[0] = min(lowest[0], float(h.min()))
        idx = np.minimum((h / BIN).astype(np.int64), nbins - 1)
        hist.ravel()[:] += np.bincount((idx + offsets).ravel(), minlength=hist.size)
        trace.append(infos["potential_energy"] / n)

    advance(ens, production, every, on_chunk)
    masses = np.asarray(scene.masses, dtype=np.float64)
    weight = sum(masses[code == s][0] * np.sum(code == s) for s in range(species.size))
    return {"hist": hist, "edges": edges, "snapshots": production // every, "area": side**2,
            "trace": np.concatenate(trace), "lowest": lowest[0], "n_area": n_area,
            "profile": profile, "temperature": t_star, "species": species,
            "exact": weight / side**2 / t_star}


def check_sum_rule(data, tolerance):
    """sum_i rho_i(contact) d^3 = sum_i (m_i/m_ref) N_i / (A T*): the floor carries the whole weight."""
    exact = data["exact"]

    def estimator(total, k):
        snapshots = data["snapshots"] * k
        return sum(refs.contact_density(total[s], data["edges"], snapshots, data["area"])
                   for s in range(total.shape[0]))

    contact, se = refs.jackknife(estimator, data["hist"])
    # Equilibration check: the energy of the first and second half of production agree.
    trace = data["trace"]
    half = trace.shape[0] // 2
    drift = trace[half:].mean(0) - trace[:half].mean(0)
    drift_mean, drift_se = member_mean_and_error(drift)
    report = (f"species d = {data['species'].tolist()}: sum of contact densities = "
              f"{contact:.4f} +- {se:.4f} vs exact {exact:.4f} "
              f"({contact / exact - 1:+.2%} +- {se / exact:.2%}); "
              f"U/N = {trace.mean():.4f}, drift between halves {drift_mean:+.4f} +- {drift_se:.4f}")
    print(report)
    assert data["lowest"] >= 0.0, f"a centre went below its radius: h_min = {data['lowest']}"
    assert abs(drift_mean) < 4.0 * drift_se + 0.005, "not equilibrated: " + report
    assert SIGMAS * se / exact <= tolerance, report
    assert abs(contact / exact - 1.0) < tolerance, report
    return contact, se


def test_hard_wall_sum_rule_reduced():
    """Reduced sum rule: N = 100, L = 5 d (n_A = 4), T* = 1: rho(contact) d^3 = 4 exactly.

    8 members x 2400 sweeps after 800 of equilibration (from a start near the equilibrium column),
    heights histogrammed every 4 sweeps. The jackknife standard error over members is ~3 %
    (2.6-3.5 % in trial runs; the contact density is dominated by slow collective fluctuations,
    and a jackknife over 8 members is itself uncertain by ~25 %), so the tolerance is 15 %
    (>= 3.5 standard errors, asserted). That still fails for the classic wall errors: a floor at
    z >= d (or z >= 0) instead of d/2 empties or displaces the contact bin, and a wrong weight or
    temperature scaling changes n_A/T* by the factor itself.
    """
    data = slab_run(100, 5.0, 1.0, members=8, equilibrate=800, production=2400, every=4, seed=30)
    check_sum_rule(data, 0.15)


@pytest.fixture(scope="module")
def slab200():
    """The sum-rule slab: N = 200, L = 6 d, T* = 1 (n_A = 5.556), 16 x 14000 sweeps.

    16 members, not 8: the LDA test asserts that its jackknife error is small enough for its
    tolerance, and a jackknife over 8 members estimates that error with a relative scatter of
    1/sqrt(2 x 7) = 27 %: an 8-member run (after a change of the streams' last bits) drew 0.91 %
    at 5.5-6 d against the 0.71 % the 2.5 % tolerance needs at 3.5 sigma. 16 members shrink the
    error by sqrt(2) and its scatter to 18 %.
    """
    return slab_run(200, 6.0, 1.0, members=16, equilibrate=3000, production=14000, every=4, seed=40)


@pytest.mark.slow
def test_hard_wall_sum_rule_full(slab200):
    """rho(contact) d^3 = n_A/T* = 5.5556 within 5 % (exact sum rule).

    Standard error ~0.7 % (jackknife over 16 members; ~1 % over 8; an independent single-chain run
    gave 1.3 % for 2e5 sweeps of one chain), so 5 % is >= 3.5 standard errors (asserted).
    """
    check_sum_rule(slab200, 0.05)


def lda_rows(data, lows, width=0.5):
    """Measured density in bins [lo, lo + width] against two LDA predictions, with jackknife errors.

    * ``closed``: the closed-form Carnahan-Starling LDA column, ``physics_refs.LDAProfile`` (normalised to the whole n_A).
    * ``local``: mechanical equilibrium gives P_zz(h) = m g n_above(h) exactly, with n_above the
      measured number of spheres per area above h; the LDA closure P_zz = P_CS(rho(h)) then
      predicts rho(h) = rho_CS(beta P = n_above(h) / T*). This tests the local equation of state
      in the column without the closed form's assumption about how many spheres the wall layer
      holds.
    Returns rows ``(lo, rho, se, rho_closed, ratio_local, se_local)``.
    """
    profile, t_star = data["profile"], data["temperature"]
    edges, area, snaps = data["edges"], data["area"], data["snapshots"]
    hist = data["hist"][:, 0]  # monodisperse
    per = round(width / BIN)
    rows = []
    for lo in lows:
        i0 = round(lo / BIN)

        def density(total, k, i0=i0):
            return total[i0:i0 + per].sum() / (snaps * k * area * width)

        def local_ratio(total, k, i0=i0):
            above = np.cumsum(total[::-1])[::-1][i0:i0 + per + 1] / (snaps * k * area)
            rho_local = refs.lda_density_at_pressure(above / t_star)
            return density(total, k) / np.mean(0.5 * (rho_local[1:] + rho_local[:-1]))

        rho, se = refs.jackknife(density, hist)
        ratio, se_ratio = refs.jackknife(local_ratio, hist)
        grid = np.linspace(edges[i0], edges[i0 + per], 201)
        rows.append((lo, rho, se, float(np.mean(profile.rho(grid))), ratio, se_ratio))
    return rows


@pytest.mark.slow
def test_hard_wall_sum_rule_polydisperse():
    """Binary 50:50, d = 1 and 0.8 (masses 1 and 0.512), N = 120, L = 5 d, T* = 1:
    rho_1(contact) + rho_2(contact) = (60 + 60 x 0.512) / (25 T*) = 3.629 (the sum rule,
    polydisperse). Each species' contact is at its own h_i = z - d_i/2 = 0; a floor bound of
    d_max/2 for both species, or masses not ~ d^3, moves the sum by far more than the tolerance.

    16 members x 6000 sweeps after 1500. Trial runs with 8 members gave jackknife errors of 2.4 %
    and 3.9 % (the error estimate itself scatters by ~25 %), so with 16 members ~2.7 %; the
    tolerance is 10 % (>= 3.5 standard errors, asserted).
    """
    diameters = np.repeat([1.0, 0.8], 60)
    data = slab_run(120, 5.0, 1.0, members=16, equilibrate=1500, production=6000, every=4,
                    seed=80, diameters=diameters)
    np.testing.assert_allclose(data["exact"], (60 + 60 * 0.512) / 25.0, rtol=1e-6)
    check_sum_rule(data, 0.10)


@pytest.mark.slow
def test_lda_profile_far_from_floor(slab200):
    """Density profile 4 d <= h <= 7.5 d of the N = 200 slab against the local-density approx.

    The LDA misses the wall layering within ~4 d of the floor (not tested there). Bins of 0.5 d.

    * Local (hydrostatic) LDA: rho(h) = rho_CS(n_above(h) / T*) within 2.5 % (jackknife errors
      <= 0.7 %, asserted; measured deviations <= 1.3 %; CS itself is ~0.3 % off the exact EOS here).
      A wrong gravity weight, temperature or a non-equilibrium column breaks this at any height.
    * Closed-form CS column (``physics_refs.LDAProfile``, normalised to the whole n_A) on 5-7 d within 8 %:
      it is systematically low (-4 % at 5 d to -6 % at 7 d here), because the layered wall region
      holds more spheres than the LDA bottom, so the usual "5 % beyond 5 d" holds only up to
      ~6 d for this slab.
    """
    data = slab200
    profile = data["profile"]
    assert abs(profile.eta_b - 0.4058) < 5e-4 and abs(float(profile.eta(5.0)) - 0.2940) < 5e-4
    assert abs(profile.total - data["n_area"]) < 1e-4 * data["n_area"]
    for lo, rho, se, rho_closed, ratio, se_ratio in lda_rows(data, np.arange(4.0, 7.01, 0.5)):
        report = (f"h in [{lo}, {lo + 0.5}]: rho = {rho:.4f} +- {se:.4f}; closed-form LDA "
                  f"{rho_closed:.4f} ({rho / rho_closed - 1:+.2%}); local LDA ratio {ratio:.4f} +- "
                  f"{se_ratio:.4f}")
        print(report)
        assert SIGMAS * se_ratio <= 0.025, report
        assert abs(ratio - 1.0) < 0.025, report
        if 5.0 <= lo < 7.0:
            assert abs(rho / rho_closed - 1.0) < 0.08, report


# ======================================================================= 3. bulk equation of state
@pytest.mark.slow
@pytest.mark.parametrize("eta, max_move", [(0.30, 0.25), (0.40, 0.15)])
def test_bulk_equation_of_state(eta, max_move):
    """Fully periodic N = 512 at eta = 0.3, 0.4: Z = 1 + 4 eta g(d+) within 1 % of Hansen-Goos.

    g(d+) by quadratic extrapolation of g(r) over [d, 1.08 d] (bins 0.005 d, exact shell volumes),
    pair distances every 5 sweeps of 8 members x 2500 sweeps after 1000 sweeps melting the simple
    cubic start. Jackknife error of Z ~0.25 % (independent N = 512 runs: 0.15-0.25 % for 2e4 sweeps), so
    1 % is >= 3.5 standard errors (asserted); the known quadratic-fit bias is 0.1-0.2 %.
    """
    n, members, every = 512, 8, 5
    side = refs.box_side_for(n, eta)
    # A skin with d + skin > L/3 makes the list builder use its O(N^2) kernel (fastest here).
    skin = max(2.0, side / 3.0 - 1.0 + 0.05)
    scene = Scene.create(n, (side, side, side), 1.0, periodic=(True, True, True), gravity=False,
                         temperature=1.0, max_move=max_move, neighbour_skin=skin)
    start = initial.lattice(scene, spacing=0.999 * side / 8)
    ens = run.make_ensemble(scene, np.stack([start] * members), seed=50)
    ens = advance(ens, 1000, 100)
    edges = 1.0 + BIN * np.arange(21)  # [d, 1.1 d]
    counts = np.zeros((members, edges.size - 1))
    closest = [np.inf]

    def on_chunk(pos, _infos):
        for b in range(members):
            p = np.mod(pos[b], side)
            p[p >= side] = 0.0
            pairs = cKDTree(p, boxsize=side).query_pairs(edges[-1], output_type="ndarray")
            dr = p[pairs[:, 0]] - p[pairs[:, 1]]
            dr -= side * np.round(dr / side)
            r = np.sqrt(np.sum(dr * dr, axis=1))
            closest[0] = min(closest[0], float(r.min()))
            counts[b] += np.histogram(r, edges)[0]

    sweeps = 2500
    advance(ens, sweeps, every, on_chunk, block=500)
    snapshots = sweeps // every

    def z_of(total, k):
        g, _ = refs.contact_value_g(total, edges, snapshots * k, n, side**3)
        return 1.0 + 4.0 * eta * g

    z, se = refs.jackknife(z_of, counts)
    z_ref = float(refs.z_hansen_goos(eta))
    report = f"eta = {eta}: Z = {z:.4f} +- {se:.4f} vs HG {z_ref:.5f} ({z / z_ref - 1:+.3%})"
    print(report)
    assert closest[0] >= 1.0 - 1e-5, f"overlap: closest pair {closest[0]}"
    assert SIGMAS * se / z_ref <= 0.01, report
    assert abs(z / z_ref - 1.0) < 0.01, report


# ======================================================================= 4. sequential/checkerboard
H_EDGES = np.array([0.0, 0.25, 0.6, 1.0, 1.5, 2.2, 3.0, np.inf])  # [d] bins of h for the shape test
ALPHA = 0.01  # level of each two-sample test


CELL_CAPACITY = 12


def strategy_run(strategy, n, side, members, equilibrate, production, every, seed):
    """Per-member mean height (every sweep, from the energy) and binned h fractions."""
    t_star, max_move, skin = 1.0, 0.25, 0.99
    scene = Scene.create(n, (side, side, 2.99 * (1.0 + skin)), 1.0, temperature=t_star,
                         max_move=max_move, neighbour_skin=skin, strategy=strategy)
    start = refs.layered_start(n, side, refs.LDAProfile(n / side**2, t_star), scale=0.9, seed=seed)
    ens = run.make_ensemble(scene, np.stack([start] * members), seed=seed + 1)
    if strategy == "checkerboard":
        # Room for the densest cell up front: an overflow would only cost a rerun and a recompile.
        ens = dataclasses.replace(ens, cell_capacity=max(ens.cell_capacity, CELL_CAPACITY))
    ens = advance(ens, equilibrate, every)
    energy = []
    fractions = np.zeros((members, H_EDGES.size - 1))

    def on_chunk(pos, infos):
        h = pos[:, :, 2] - 0.5
        idx = np.searchsorted(H_EDGES, h, side="right") - 1
        for b in range(members):
            fractions[b] += np.bincount(idx[b], minlength=H_EDGES.size - 1)
        energy.append(infos["potential_energy"] / n - 0.5)

    advance(ens, production, every, on_chunk)
    fractions /= fractions.sum(axis=1, keepdims=True)
    energy = np.concatenate(energy)  # (production, B) mean height per sweep
    half = energy.shape[0] // 2
    return energy.mean(axis=0), energy[half:].mean(axis=0) - energy[:half].mean(axis=0), fractions


def compare_strategies(n, side, members, equilibrate, production, every, effect, min_power,
                       report_effect=None):
    """``members = (sequential, checkerboard)``: the sequential kernel is ~5x cheaper per sweep,
    so it gets more members (smaller error) for the same cost."""
    seq_h, seq_drift, seq_f = strategy_run("sequential", n, side, members[0], equilibrate,
                                           production, every, 60)
    cb_h, cb_drift, cb_f = strategy_run("checkerboard", n, side, members[1], equilibrate,
                                        production, every, 70)
    for drift in (seq_drift, cb_drift):  # equilibration check (first vs second half)
        drift_mean, drift_se = member_mean_and_error(drift)
        assert abs(drift_mean) < 4.0 * drift_se + 0.005, f"drift {drift_mean} +- {drift_se}"
    m1, s1 = member_mean_and_error(seq_h)
    m2, s2 = member_mean_and_error(cb_h)
    se = math.hypot(s1, s2)
    z = (m1 - m2) / se
    p_mean = 2.0 * stats.norm.sf(abs(z))
    # Power of this z test against a relative change `effect` of the mean height.
    power = refs.two_sided_power(effect * 0.5 * (m1 + m2), se, ALPHA)
    extra = ""
    if report_effect is not None:
        extra = (f"; power vs a {report_effect:.0%} change = "
                 f"{refs.two_sided_power(report_effect * 0.5 * (m1 + m2), se, ALPHA):.3f}")
    # Shape: Hotelling T^2 on the bin fractions (drop the last bin: the fractions sum to 1).
    _, _, p_shape = refs.hotelling_two_sample(seq_f[:, :-1], cb_f[:, :-1])
    report = (f"<h> sequential {m1:.4f} +- {s1:.4f}, checkerboard {m2:.4f} +- {s2:.4f}: "
              f"z = {z:+.2f} (p = {p_mean:.3g}); power vs a {effect:.0%} change = {power:.3f}; "
              f"Hotelling p (bins {H_EDGES.tolist()}) = {p_shape:.3g}{extra}")
    print(report)
    assert power >= min_power, report
    assert p_mean > ALPHA, report
    assert p_shape > ALPHA, report


def test_sequential_and_checkerboard_agree_reduced():
    """N = 32, L = 4 d, T* = 1 (about two layers): both strategies sample the same h distribution.

    12 sequential and 8 checkerboard members, 1600 sweeps after 400 (the start is close to
    equilibrium, see layered_start). Mean height (every sweep): two-sided z test at level 0.01;
    member-mean errors ~0.03-0.04 d at <h> ~ 2.18 d give a power >= 0.9 against a 10 % change of
    <h> (asserted). Shape: Hotelling T^2 on the 7-bin fractions of h (one sample per member;
    F(6, 13)), level 0.01. The checkerboard kernel is ~5x slower per sweep than the sequential one
    on CPU, hence the small reduced version; the slow version has power against 3 %.
    """
    compare_strategies(32, 4.0, members=(12, 8), equilibrate=400, production=1600, every=20,
                       effect=0.10, min_power=0.9)


@pytest.mark.slow
def test_sequential_and_checkerboard_agree_full():
    """N = 64, L = 4 d, T* = 1 (~4 layers): as above with 32 sequential and 16 checkerboard members
    x 8000 sweeps. Member-mean errors ~0.016 d (checkerboard) and ~0.011 d at <h> ~ 3.25 d: power
    >= 0.9 against a 3 % change of <h> (~0.1 d; asserted); the power against 2 % is printed (~0.75).
    """
    compare_strategies(64, 4.0, members=(32, 16), equilibrate=1000, production=8000, every=20,
                       effect=0.03, min_power=0.9, report_effect=0.02)
