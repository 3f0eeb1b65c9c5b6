"""Independent references and statistics for ``tests/test_physics.py``.

Nothing here imports hsjax: the exact results and closed forms are coded from
their published sources (named at each function) so that they can be checked without trusting the
library. Conventions: d = 1, h = z - d/2 (height of a centre above its lowest position),
eta = (pi/6) rho d^3, n_A = N d^2 / A.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import optimize, stats

# ------------------------------------------------------------------ bulk equations of state
HG_B = (9.0, -19.0, 47.0 / 3.0, -2.635232, -1.265575, 0.041212, 0.248245, -0.096495)


def z_hansen_goos(eta):
    """Hansen-Goos (2016) fit to Kolafa et al. (2004): Z = beta P / rho (J. Chem. Phys. 144, 164506)."""
    eta = np.asarray(eta, dtype=np.float64)
    poly = sum(b * eta**i for i, b in enumerate(HG_B))
    return 8.0 * np.log1p(-eta) / eta + poly / (1.0 - eta) ** 3


def z_carnahan_starling(eta):
    eta = np.asarray(eta, dtype=np.float64)
    return (1.0 + eta + eta**2 - eta**3) / (1.0 - eta) ** 3


def mu_ex_carnahan_starling(eta):
    """beta mu_ex of the CS fluid."""
    eta = np.asarray(eta, dtype=np.float64)
    return (8.0 * eta - 9.0 * eta**2 + 3.0 * eta**3) / (1.0 - eta) ** 3


def box_side_for(n, eta, d=1.0):
    """Cube side holding n spheres of diameter d at packing fraction eta."""
    return (n * math.pi / 6.0 * d**3 / eta) ** (1.0 / 3.0)


# ------------------------------------------------------------------ LDA sedimentation profile
class LDAProfile:
    """Closed-form CS local-density profile of a hard-sphere column (Biben, Hansen & Barrat 1993).

    Bottom packing fraction from (6 eta_b / pi) Z_CS(eta_b) = n_A / T*; then
    h(eta) = T* [ln(eta_b / eta) + mu_ex(eta_b) - mu_ex(eta)] (monotonic), tabulated on eta.
    """

    def __init__(self, n_area, temperature, points=40001):
        self.n_area = float(n_area)
        self.temperature = float(temperature)
        target = self.n_area / self.temperature
        self.eta_b = optimize.brentq(lambda e: 6.0 * e / math.pi * z_carnahan_starling(e) - target,
                                     1e-12, 0.6, xtol=1e-14)
        eta = np.geomspace(self.eta_b, 1e-14 * self.eta_b, points)
        h = self.temperature * (np.log(self.eta_b / eta) + mu_ex_carnahan_starling(self.eta_b)
                                - mu_ex_carnahan_starling(eta))
        self._h, self._eta = h, eta  # h increasing
        rho = 6.0 * eta / math.pi
        # number per area below h (trapezoid on the tabulated grid)
        self._below = np.concatenate([[0.0], np.cumsum(0.5 * (rho[1:] + rho[:-1]) * np.diff(h))])

    def eta(self, h):
        return np.interp(h, self._h, self._eta, right=0.0)

    def rho(self, h):
        return 6.0 / math.pi * self.eta(h)

    def number_below(self, h):
        """Spheres per unit floor area with height < h."""
        return np.interp(h, self._h, self._below)

    def height_of_number_below(self, n):
        """Inverse of :meth:`number_below`."""
        return np.interp(n, self._below, self._h)

    @property
    def total(self):
        return float(self._below[-1])


def lda_density_at_pressure(beta_p):
    """Bulk CS density rho d^3 whose pressure is beta P d^3 (the local-density closure)."""
    beta_p = np.atleast_1d(np.asarray(beta_p, dtype=np.float64))
    out = np.zeros_like(beta_p)
    for i, p in enumerate(beta_p):
        if p > 0:
            eta = optimize.brentq(lambda e, p=p: 6.0 * e / math.pi * z_carnahan_starling(e) - p,
                                  1e-300, 0.6, xtol=1e-15)
            out[i] = 6.0 * eta / math.pi
    return out


def layered_start(n, side, profile: LDAProfile, *, scale=1.0, seed=0):
    """Start positions (n, 3) whose layer heights follow the LDA column (close to equilibrium).

    Layers of m x m spheres on a square grid of spacing side/m >= 1.05, alternate layers shifted by
    half a spacing (so consecutive layers need only a vertical gap of sqrt(1 - a^2/2), two layers
    apart at least 1). Layer k sits where the LDA number below equals the middle of its share of the
    column, times ``scale`` (the LDA column is taller than the true one: it ignores the dense wall
    layer; ``scale`` about 0.92 starts near the measured mean height). This only shortens
    equilibration; no test result relies on it.
    """
    m = math.floor(side / 1.05)
    a = side / m
    per_layer = m * m
    min_gap = max(0.5, math.sqrt(max(0.0, 1.0 - 0.5 * a * a))) + 0.01
    layers = math.ceil(n / per_layer)
    counts = np.full(layers, per_layer)
    counts[-1] = n - per_layer * (layers - 1)
    cumulative = np.cumsum(counts) - 0.5 * counts
    area = side * side
    heights = scale * profile.height_of_number_below(cumulative / area * profile.total / (n / area))
    z = np.empty(layers)
    for k in range(layers):
        z[k] = heights[k] if k == 0 else max(heights[k], z[k - 1] + min_gap)
    rng = np.random.default_rng(seed)
    cells = np.stack(np.meshgrid(np.arange(m), np.arange(m), indexing="ij"), -1).reshape(-1, 2)
    grid = (cells + 0.5) * a
    out = []
    for k in range(layers):
        shift = 0.5 * a * (k % 2)
        xy = (grid + shift) % side
        pick = rng.permutation(per_layer)[: counts[k]]
        out.append(np.column_stack([xy[pick], np.full(counts[k], 0.5 + z[k])]))
    return np.concatenate(out)


# ------------------------------------------------------------------ estimators
def polynomial_intercept(x, y, degree=2, weights=None):
    """Least-squares polynomial in x; returns its value at x = 0."""
    return float(np.polynomial.polynomial.polyfit(x, y, degree, w=weights)[0])


def contact_density(counts, edges, snapshots, area, fit_max=0.05, degree=2):
    """rho(h -> 0+) from a height histogram (counts summed over ``snapshots`` configurations).

    Bins of width w give rho_i = counts_i / (snapshots * area * w); a quadratic in the bin centre
    over [0, fit_max] is extrapolated to h = 0 (the wall contact value).
    """
    counts = np.asarray(counts, dtype=np.float64)
    width = np.diff(edges)
    centre = 0.5 * (edges[1:] + edges[:-1])
    rho = counts / (snapshots * area * width)
    use = edges[1:] <= fit_max + 1e-12
    return polynomial_intercept(centre[use], rho[use], degree)


def contact_value_g(pair_counts, edges, snapshots, n, volume, fit_max=1.08, degree=2):
    """g(d+) from a pair-distance histogram: shells normalised with the exact shell volume.

    ``pair_counts`` counts unordered pairs i < j; g_i = 2 counts_i / (snapshots n rho V_shell,i)
    with rho = n / volume. A quadratic in (r - d) over [d, fit_max] is extrapolated to r = d = 1.
    """
    counts = np.asarray(pair_counts, dtype=np.float64)
    shell = 4.0 * math.pi / 3.0 * (edges[1:] ** 3 - edges[:-1] ** 3)
    rho = n / volume
    g = 2.0 * counts / (snapshots * n * rho * shell)
    centre = 0.5 * (edges[1:] + edges[:-1])
    use = edges[1:] <= fit_max + 1e-12
    return polynomial_intercept(centre[use] - 1.0, g[use], degree), g


def jackknife(estimator, blocks):
    """Delete-one jackknife over independent blocks (members).

    ``estimator(sum_of_blocks, number_of_blocks) -> float`` is applied to the sum over all blocks
    and to each delete-one sum. Returns ``(estimate, standard_error)``.
    """
    blocks = np.asarray(blocks, dtype=np.float64)
    k = blocks.shape[0]
    total = blocks.sum(axis=0)
    full = estimator(total, k)
    leave = np.array([estimator(total - blocks[i], k - 1) for i in range(k)])
    se = math.sqrt((k - 1) / k * np.sum((leave - leave.mean()) ** 2))
    return full, se


def hotelling_two_sample(x, y):
    """Two-sample Hotelling T^2 test of equal means of p-vectors (rows = independent samples).

    Returns ``(T2, F, p_value)`` with F ~ F(p, n1 + n2 - p - 1) under equal means and a common
    covariance (pooled).
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    n1, p = x.shape
    n2 = y.shape[0]
    diff = x.mean(0) - y.mean(0)
    scatter = (n1 - 1) * np.cov(x, rowvar=False) + (n2 - 1) * np.cov(y, rowvar=False)
    pooled = scatter / (n1 + n2 - 2)
    t2 = float(n1 * n2 / (n1 + n2) * diff @ np.linalg.solve(np.atleast_2d(pooled), diff))
    dof2 = n1 + n2 - p - 1
    f = t2 * dof2 / (p * (n1 + n2 - 2))
    return t2, f, float(stats.f.sf(f, p, dof2))


def two_sided_power(effect, standard_error, alpha):
    """Power of a two-sided z test at level alpha against a true difference ``effect``."""
    z = stats.norm.isf(alpha / 2.0)
    r = abs(effect) / standard_error
    return float(stats.norm.sf(z - r) + stats.norm.cdf(-z - r))
