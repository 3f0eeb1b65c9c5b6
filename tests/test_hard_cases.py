r"""Hard cases stay numerically stable (issue 5).

Every case runs the real driver (:func:`hsjax.run.run_sweeps`) and then checks, from the stored
float32/float64 positions recomputed in float64 (:func:`check_run`):

* no overlap beyond the stated contact tolerance ``tau`` (below), smallest gap reported;
* every active centre inside its allowed region: floor ``z >= r`` exactly, side walls and ceiling
  up to the rounding of their float32 bound, periodic coordinates in ``[0, L]``;
* no NaN or inf in positions or per-sweep diagnostics, no error bit set;
* the last ``potential_energy`` equal to ``g sum_i (m_i/m_ref) z_i / d_ref`` recomputed in float64,
  to the float32 summation bound ``(N + 4) u`` (all terms are >= 0 above a floor);
* acceptance counts ``0 <= accepted <= attempted``, ``attempted`` = active spheres every sweep,
  total trial moves = active spheres x sweeps; padding (inactive) slots never move.

What "touching" means in float32
--------------------------------
The kernel rejects a trial of sphere i when, for a listed neighbour j,
``fl(r^2) < fl(sigma^2)``, where ``r^2 = sum_a m_a^2`` and ``m_a`` is the float32 minimum-image
difference of the stored float32 coordinates. Two spheres *touch in float32* when that test is at
its boundary (``fl(r^2) = fl(sigma^2)``); a configuration is *float32-admissible* when every
pair has ``fl(r^2) >= fl(sigma^2)``. Checked in float64 (differences of float32 numbers are exact in
float64), an admissible configuration satisfies, for every pair,

    r / sigma - 1  >=  -tau,    tau = 20 u + ulp32(L*) / sigma_min,

with ``u = 2^-24`` (float32 unit roundoff), ``L*`` the longest *periodic* side (no term without
periodic axes) and ``sigma_min`` the smallest contact distance. A float64 "overlap" smaller than
``tau`` is float32 touching; one larger than ``tau`` is a bug. For float64 scenes ``u = 2^-53`` and
ulp64. Walls: ``z >= r`` holds exactly (``r = d/2`` is exact); a side wall or ceiling bound
``fl(L - r)`` may exceed ``L - r`` by ``ulp(L)/2``, so upper bounds are checked to ``ulp(L)``.

Proof. Let ``D_a = x_ja - t_a`` (exact), ``M`` the exact minimum image of ``D`` with the stored
period ``L`` (a float32 number), and ``m`` the kernel's float32 image. Per component:

1. non-periodic axis, or periodic with no image shift (``k_a = 0``): ``m_a = fl(D_a) =
   D_a (1 + e)``, ``|e| <= u``, so ``|m_a - M_a| <= u |M_a|``;
2. periodic with ``k_a = +-1``: ``|D_a| <= L`` (both coordinates lie in ``[0, L]``), so
   ``|fl(D_a) - D_a| <= ulp(L)/2``; ``fl(D_a)`` lies in ``[L/2, 2L]`` in magnitude, so
   ``fl(D_a) - k_a L`` is exact (Sterbenz) and ``|m_a - M_a| <= ulp(L)/2``;
3. image choice: ``k_a = round(fl(fl(D_a) fl(1/L)))`` and ``fl(D_a) fl(1/L) = (D_a/L)(1 + e)`` with
   ``|e| <= 3u``, so the kernel may take the non-minimal image only if ``|D_a/L| - 1/2 | <= 3u``;
   both images are then within ``6 u L`` of each other. This needs ``|M_a| ~ L/2 <= sigma``, i.e.
   ``L <= 2 sigma`` (the one-diameter column), where ``6 u L <= 12 u sigma``.

Hence ``||m - M|| <= u ||M|| + (sqrt(3)/2) ulp(L*) + 12 u sigma``. The sum of squares gives
``fl(r^2) <= (1 + u)^3 ||m||^2`` and ``fl(sigma^2) >= (1 - u)^3 sigma^2`` (monodisperse: ``sigma =
d`` exact; polydisperse ``fl(d_i + d_j)/2`` adds one rounding, included). Acceptance,
``fl(r^2) >= fl(sigma^2)``, therefore implies ``||m|| >= sigma (1 - 3u) + O(u^2)`` and

    ||M|| >= sigma (1 - 3u) - u ||M|| - (sqrt(3)/2) ulp(L*) - 12 u sigma
    =>  ||M|| / sigma - 1 >= -(16 u + (sqrt(3)/2) ulp(L*)/sigma) + O(u^2)  >=  -tau.

The trial position that is tested is exactly the position that is stored, and the neighbours'
stored positions are the ones tested, so nothing else enters. The bound is sharp in its ulp(L)
term: :func:`test_float32_contact_bound_is_valid_and_sharp` finds accepted pairs across the seam of
a 1000 d box with float64 gaps of about ``-ulp(1000)/2 = -3e-5``, 25 times ``20 u``; still far below
anything physical. (This relies on stored coordinates lying in ``[0, L]``: an earlier
``space.wrap_kernel`` stored ``-ulp(L)`` for the float just below ``L``, caught by
test_periodic_wrap_keeps_coordinates_in_range and fixed.)

Tiers: the default tier keeps every case small (compile time dominates: about 6 s per distinct
(scene statics, capacity, batch) on this CPU); ``@pytest.mark.slow`` holds the 1e6-sweep run and
the float64 reference comparisons. ``experiments/hard_cases.py`` runs the large variants through
the same builders (:func:`build_case`) and writes a table.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference_sweep import reference_sweep

from hsjax import initial, run, space
from hsjax import metropolis as mp
from hsjax import rng as rng_lib
from hsjax.scene import Scene

U32 = 2.0**-24
U64 = 2.0**-53
CHUNK = 100  # one chunk length for every default-tier case (a chunk length is part of the compile key)


# ============================================================================ tolerances
def unit_roundoff(scene) -> float:
    return U32 if scene.dtype == "float32" else U64


def ulp(scene, value) -> float:
    """Spacing of the scene's float type at ``|value|``."""
    dtype = np.float32 if scene.dtype == "float32" else np.float64
    return float(np.spacing(dtype(abs(float(value)))))


def contact_tolerance(scene, diameters=None) -> float:
    """``tau`` of the module docstring: the float64 overlap a float32-admissible pair may show."""
    d = np.asarray(scene.diameters if diameters is None else diameters, np.float64)
    d = d[d > 0]
    sigma_min = float(d.min())
    box = np.asarray(scene.box, np.float64)
    periodic = [box[a] for a in range(3) if scene.periodic[a]]
    tau = 20.0 * unit_roundoff(scene)
    if periodic:
        tau += ulp(scene, max(periodic)) / sigma_min
    return tau


def wall_tolerance(scene) -> float:
    """How far an upper bound ``fl(L - r)`` may exceed ``L - r`` (one ulp of the largest bound)."""
    box = np.asarray(scene.box, np.float64)
    tops = [box[a] for a in range(2) if not scene.periodic[a]]
    if scene.has_ceiling:
        tops.append(float(scene.ceiling_height))
    return ulp(scene, max(tops)) if tops else 0.0


def energy_tolerance(scene, n_active: int) -> float:
    """Relative error bound of the kernel's ``g sum_i w_i z_i`` (terms >= 0): ``(N + 4) u``."""
    return (n_active + 4) * unit_roundoff(scene)


# ============================================================================ float64 recomputation
def pair_gaps(scene, positions, diameters):
    """Upper-triangle ``r / sigma - 1`` of one packing in float64 (minimum image on periodic axes)."""
    pos = np.asarray(positions, np.float64)
    d = np.asarray(diameters, np.float64)
    n = len(pos)
    if n < 2:
        return np.zeros(0)
    box = np.asarray(scene.box, np.float64)
    iu = np.triu_indices(n, 1)
    out = np.empty(len(iu[0]))
    block = max(1, 2_000_000 // max(n, 1))
    for start in range(0, len(iu[0]), block):
        i, j = iu[0][start:start + block], iu[1][start:start + block]
        dr = pos[j] - pos[i]
        for a in range(3):
            if scene.periodic[a]:
                dr[:, a] -= box[a] * np.round(dr[:, a] / box[a])
        r = np.sqrt(np.sum(dr * dr, axis=1))
        out[start:start + block] = r / (0.5 * (d[i] + d[j])) - 1.0
    return out


def outside_count(scene, positions, diameters) -> tuple:
    """(spheres outside their wall/floor/ceiling bounds, periodic coordinates outside [0, L])."""
    pos = np.asarray(positions, np.float64)
    r = 0.5 * np.asarray(diameters, np.float64)
    box = np.asarray(scene.box, np.float64)
    tol = wall_tolerance(scene)
    bad = np.zeros(len(pos), bool)
    wrapped = 0
    for a in range(3):
        if scene.periodic[a]:
            wrapped += int(np.sum((pos[:, a] < 0.0) | (pos[:, a] > box[a])))
        elif a < 2:
            bad |= (pos[:, a] < r) | (pos[:, a] > box[a] - r + tol)
    if scene.has_floor:
        bad |= pos[:, 2] < r
    if scene.has_ceiling:
        bad |= pos[:, 2] > float(scene.ceiling_height) - r + tol
    return int(bad.sum()), wrapped


def member_gravity(ens) -> np.ndarray:
    g = np.full(ens.size, float(ens.scene.gravity_strength))
    if ens.defaults and "gravity_strength" in ens.defaults:
        g = np.asarray(ens.defaults["gravity_strength"], np.float64).copy()
    return g


def expected_energy(scene, positions, active, masses, gravity) -> float:
    """``g sum_i (m_i / m_ref) z_i / d_ref`` in float64 from stored values."""
    if not scene.has_gravity:
        return 0.0
    w = np.asarray(masses, np.float64) / float(scene.reference_diameter)
    z = np.asarray(positions, np.float64)[:, 2]
    return float(gravity) * float(np.sum(np.where(active, w * z, 0.0)))


@dataclasses.dataclass
class MemberReport:
    label: str
    n_active: int
    overlaps: int
    min_gap: float
    tolerance: float
    outside: int
    out_of_period: int
    nonfinite: int
    energy_rel_error: float
    energy_bound: float
    accepted: int
    attempted: int


def check_state(scene, positions, active, diameters, masses, gravity, last_energy=None, *,
                labels=None, start=None) -> list:
    """Float64 checks of a batch of stored packings; raises AssertionError naming every problem.

    Args: positions (B, N, 3), active (B, N), diameters and masses (B, N), gravity (B,),
    last_energy (B,) the kernel's last ``potential_energy`` (None: skip), start (B, N, 3) to check
    that inactive slots did not move.
    """
    positions = np.asarray(positions)
    batch = positions.shape[0]
    labels = labels or [f"member {b}" for b in range(batch)]
    reports, problems = [], []
    for b in range(batch):
        act = np.asarray(active[b], bool)
        pos = np.asarray(positions[b], np.float64)
        d = np.asarray(diameters[b], np.float64)
        tau = contact_tolerance(scene, d[act])
        nonfinite = int(np.sum(~np.isfinite(pos[act])))
        gaps = pair_gaps(scene, pos[act], d[act]) if nonfinite == 0 else np.array([-np.inf])
        overlaps = int(np.sum(gaps < -tau))
        outside, wrapped = outside_count(scene, pos[act], d[act])
        rel = 0.0
        bound = energy_tolerance(scene, int(act.sum()))
        if last_energy is not None:
            want = expected_energy(scene, pos, act, masses[b], gravity[b])
            got = float(last_energy[b])
            if not scene.has_gravity or want == 0.0:
                rel = abs(got - want)  # must be exactly 0
                bound = 0.0
            else:
                rel = abs(got - want) / abs(want)
        rep = MemberReport(labels[b], int(act.sum()), overlaps, float(gaps.min()) if gaps.size else math.inf,
                           tau, outside, wrapped, nonfinite, rel, bound, 0, 0)
        reports.append(rep)
        where = f"{labels[b]}:"
        if nonfinite:
            problems.append(f"{where} {nonfinite} non-finite coordinates")
        if overlaps:
            problems.append(f"{where} {overlaps} overlaps beyond tau = {tau:.3g} (worst gap {gaps.min():.3g})")
        if outside:
            problems.append(f"{where} {outside} spheres outside the allowed region")
        if wrapped:
            problems.append(f"{where} {wrapped} periodic coordinates outside [0, L]")
        if rel > bound:
            problems.append(f"{where} energy error {rel:.3g} > bound {bound:.3g}")
        if start is not None and np.any(~act):
            moved = np.asarray(start[b])[~act] != np.asarray(positions[b])[~act]
            if np.any(moved):
                problems.append(f"{where} {int(moved.any(axis=1).sum())} inactive slots moved")
    assert not problems, "; ".join(problems)
    return reports


def check_run(res, *, sweeps: int, start=None, labels=None, masses=None) -> list:
    """All invariants of a :class:`~hsjax.run.RunResult` (see the module docstring)."""
    ens = res.ensemble
    scene = ens.scene
    state = ens.state
    active = np.asarray(state.active)
    batch, n = active.shape
    infos = dict(res.infos)
    problems = []
    for key, value in infos.items():
        if key == "potential_energy" and not scene.has_gravity and value.shape == (sweeps,):
            # known defect (test_infos_are_sweeps_by_members_without_gravity): (S,) instead of (S, B)
            infos[key] = np.broadcast_to(value[:, None], (sweeps, batch))
        elif value.shape != (sweeps, batch):
            problems.append(f"info {key} has shape {value.shape}, expected {(sweeps, batch)}")
    err = np.asarray(state.error)
    if np.any(err != 0):
        problems.append(f"error bits set: {err.tolist()}")
    if res.sweeps != sweeps:
        problems.append(f"expected {sweeps} sweeps, the result says {res.sweeps}")
    acc, att = infos["accepted"].astype(np.int64), infos["attempted"].astype(np.int64)
    n_active = active.sum(axis=1)
    if np.any(acc < 0) or np.any(acc > att):
        problems.append("accepted outside [0, attempted]")
    if np.any(att != n_active[None, :]):
        problems.append("attempted != active spheres in some sweep")
    if res.trial_moves != int(n_active.sum()) * sweeps:
        problems.append(f"trial_moves {res.trial_moves} != {int(n_active.sum()) * sweeps}")
    for key in ("potential_energy", "z_min", "z_max"):
        if not np.all(np.isfinite(infos[key])):
            problems.append(f"non-finite {key} info")
    pos = np.asarray(state.positions)
    if scene.has_floor:
        r_min = 0.5 * np.min(np.where(active, np.asarray(ens.diameters, np.float64), np.inf), axis=1)
        if np.any(infos["z_min"].astype(np.float64) < r_min[None, :]):
            problems.append("z_min info below the floor contact height in some sweep")
    z_act = np.where(active, pos[..., 2], np.nan)
    if sweeps and (not np.array_equal(infos["z_min"][-1], np.nanmin(z_act, axis=1))
                   or not np.array_equal(infos["z_max"][-1], np.nanmax(z_act, axis=1))):
        problems.append("last z_min/z_max info differ from the stored positions")
    assert not problems, "; ".join(problems)
    m = np.broadcast_to(np.asarray(scene.masses, np.float64) if masses is None else masses, (batch, n))
    last = infos["potential_energy"][-1] if sweeps else None
    reports = check_state(scene, pos, active, np.asarray(ens.diameters), m, member_gravity(ens), last,
                          labels=labels, start=start)
    for b, rep in enumerate(reports):
        rep.accepted, rep.attempted = int(acc[:, b].sum()), int(att[:, b].sum())
    return reports


def check_start(scene, starts, active=None, diameters=None):
    """A start is valid as the kernel sees it: float-rounded, overlap-free within tau, inside."""
    starts = np.asarray(starts)
    batch, n = starts.shape[:2]
    dtype = np.float32 if scene.dtype == "float32" else np.float64
    stored = starts.astype(dtype).astype(np.float64)
    act = np.ones((batch, n), bool) if active is None else np.broadcast_to(active, (batch, n))
    d = np.broadcast_to(np.asarray(scene.diameters if diameters is None else diameters, np.float64), (batch, n))
    d = d.astype(dtype).astype(np.float64)
    wrapped = space.wrap_numpy(stored, np.asarray(scene.box, np.float64), scene.periodic)
    check_state(scene, wrapped, act, d, np.ones((batch, n)), np.ones(batch), None)


# ============================================================================ cases
@dataclasses.dataclass
class Case:
    """One hard case: a scene, starts (B, N, 3), member labels, ensemble options, sweeps."""

    name: str
    scene: Scene
    starts: np.ndarray
    labels: list
    sweeps: int
    chunk: int = CHUNK
    ensemble: dict = dataclasses.field(default_factory=dict)
    masses: Optional[np.ndarray] = None
    extra: Optional[Callable] = None  # extra physics checks: extra(case, res)


def thesis_temperature(beta=1e30, diameter_in=0.3, density=1.2334, g=9.8) -> float:
    """``T* = 1 / (beta m g d)`` for the thesis's beta [1/J], d in inches, density in g/cm^3."""
    d = diameter_in * 0.0254
    mass = density * 1000.0 * math.pi / 6.0 * d**3
    return 1.0 / (beta * mass * g * d)


COLD = {"T*=0 (thermal scene)": 0.0, "T*=1e-12": 1e-12,
        f"T*={thesis_temperature():.2g} (thesis beta=1e30, d=0.3 in)": thesis_temperature(),
        "T*=1e-40 (float32 subnormal)": 1e-40}


def case_extremes(size="small"):
    """T* = 0, 1e-12, thesis beta = 1e30, 1e-40, 1e6; gravity 1e6 and 0; one thermal scene, the
    values per member. The four cold members share start and member key: no uphill move can pass
    ``dU < -T* log u`` at these T*, so all four must follow the T* = 0 trajectory bit for bit."""
    n, sweeps = (8, 200) if size == "small" else (64, 20000)
    side = 4.0 if size == "small" else 12.0
    scene = Scene.create(n, (side, side, 6.0), 1.0, temperature=1.0, max_move=0.25)
    members = list(COLD.items()) + [("T*=1e6", 1e6), ("gravity 1e6, T*=1", 1.0), ("gravity 0, T*=1", 1.0),
                                    ("T*=1", 1.0)]
    gravity = [1.0] * 4 + [1.0, 1e6, 0.0, 1.0]
    starts = [initial.random_insertion(scene, 10)] * 4 + [initial.random_insertion(scene, 11 + b) for b in range(4)]
    okey, mkeys, _ = rng_lib.ensemble_keys(7, len(members))
    mkeys = mkeys[jnp.asarray([0, 0, 0, 0, 4, 5, 6, 7])]
    defaults = dict(temperature=np.array([t for _, t in members]), gravity_strength=np.array(gravity))

    def extra(case, res):
        pos = np.asarray(res.ensemble.state.positions)
        energy = res.infos["potential_energy"]
        for b in range(4):
            assert np.all(np.diff(energy[:, b]) <= 0), case.labels[b]
            assert np.array_equal(pos[b], pos[0]), f"{case.labels[b]} left the T*=0 trajectory"
        assert res.infos["accepted"][:, 0].sum() > 0
        hot_rate = res.infos["accepted"][:, 4].sum() / res.infos["attempted"][:, 4].sum()
        assert hot_rate > 0.9, hot_rate
        assert np.all(energy[:, 6] == 0.0)  # gravity 0
        assert energy[-1, 5] < energy[0, 5]  # gravity 1e6 settles

    return Case("extremes", scene, np.stack(starts), [m for m, _ in members], sweeps,
                ensemble=dict(order_key=okey, member_keys=mkeys, defaults=defaults), extra=extra)


def square_layer(k, z=0.5):
    i, j = np.meshgrid(np.arange(k), np.arange(k), indexing="ij")
    return np.stack([i.ravel() + 0.5, j.ravel() + 0.5, np.full(k * k, z)], axis=1)


def case_athermal(size="small"):
    """Static athermal scene (the thesis's beta = 1e30 rule, dU <= 0 only), d = 1 exact in float32:
    a single layer exactly touching on the floor (nothing may move: acceptance exactly 0), a sphere
    exactly on the periodic face x = Lx touching a sphere at x = 1 through the face, one on the face
    y = Ly and one at the corner, all at the floor contact height, a stack of two exactly touching
    spheres, and a random start."""
    k = 4 if size == "small" else 8
    n = k * k
    scene = Scene.create(n, (float(k), float(k), 5.0), 1.0, temperature=0.0, max_move=0.25)
    layer = square_layer(k)
    face = np.array([[k, 0.5, 0.5], [1.0, 0.5, 0.5], [2.5, k, 0.5], [k, k, 2.5]])
    stack = np.array([[2.0, 2.0, 0.5], [2.0, 2.0, 1.5]])
    with_face = initial.random_insertion(scene, 1, fixed=face)
    with_face[: len(face)] = face  # insertion wraps x = Lx to 0; keep the face value itself
    starts = [layer, with_face, initial.random_insertion(scene, 2, fixed=stack),
              initial.random_insertion(scene, 3)]
    labels = ["single layer, exactly touching", "on periodic faces x = Lx, y = Ly", "stack, exactly touching",
              "random start"]

    def extra(case, res):
        energy = res.infos["potential_energy"]
        assert np.all(np.diff(energy, axis=0) <= 0), "athermal energy went up"
        assert res.infos["accepted"][:, 0].sum() == 0, "a move of the touching floor layer was accepted"
        assert np.array_equal(np.asarray(res.ensemble.state.positions[0]), layer.astype(np.float32))
        assert res.infos["accepted"][:, 1:].sum() > 0

    return Case("athermal", scene, np.stack(starts), labels, 200 if size == "small" else 5000, extra=extra)


def fcc(cells, a):
    basis = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]])
    g = np.stack(np.meshgrid(*(np.arange(cells),) * 3, indexing="ij"), -1).reshape(-1, 3)
    return ((g[:, None, :] + basis[None]) .reshape(-1, 3) + 0.25) * a


def case_jammed(size="small", dtype="float32"):
    """Gravity off (static), fully periodic bulk fcc at packing fraction 0.6, delta = d/6: acceptance
    near zero but nonzero."""
    cells = 3 if size == "small" else 6
    phi = 0.6
    a = (4 * math.pi / 6 / phi) ** (1 / 3)  # cubic cell side for d = 1
    n = 4 * cells**3
    L = cells * a
    scene = Scene.create(n, (L, L, L), 1.0, periodic=(True, True, True), gravity=False, max_move=1 / 6,
                         dtype=dtype)
    start = fcc(cells, a)

    def extra(case, res):
        rate = res.infos["accepted"].sum() / res.infos["attempted"].sum()
        assert 0.005 < rate < 0.3, rate

    return Case("jammed fcc phi=0.6, gravity off", scene, start[None], ["fcc phi = 0.6"],
                100 if size == "small" else 2000, extra=extra)


def case_n1(size="small"):
    """N = 1 at T* = 0.5: the exact barometric law, <z> = r + T* d_ref / (g m)."""
    scene = Scene.create(1, (2.0, 2.0, 4.0), 1.0, temperature=0.5, max_move=0.25)
    sweeps = 20000 if size == "small" else 200000

    def extra(case, res):
        z = res.infos["z_min"][:, 0].astype(np.float64)
        mean, se = batch_mean(z[1000:])
        assert abs(mean - 1.0) < 5 * se + 1e-3, (mean, se)

    return Case("N=1 barometric", scene, np.array([[[1.0, 1.0, 0.5]]]), ["N = 1"], sweeps, chunk=1000,
                extra=extra)


def batch_mean(x, blocks=20):
    x = np.asarray(x, np.float64)
    m = len(x) // blocks
    means = x[: m * blocks].reshape(blocks, m).mean(axis=1)
    return float(means.mean()), float(means.std(ddof=1) / math.sqrt(blocks))


def case_wall_column(size="small"):
    """x and y side walls exactly one diameter apart (L = d): x = r = L - r is the only allowed value,
    every trial moves x, so nothing can ever be accepted, at any T*."""
    n = 3 if size == "small" else 50
    scene = Scene.create(n, (1.0, 1.0, n + 0.5), 1.0, periodic=(False, False, False), temperature=1.0,
                         max_move=0.25)
    start = np.stack([np.full(n, 0.5), np.full(n, 0.5), 0.5 + np.arange(n)], axis=1)

    def extra(case, res):
        assert res.infos["accepted"].sum() == 0
        assert np.array_equal(np.asarray(res.ensemble.state.positions[0]), start.astype(np.float32))

    return Case("walled column L = d", scene, start[None], ["walls, L = d"], 100, extra=extra)


def case_tall_column(size="small"):
    """Float32 column 500 d tall, periodic in x and y with L = d: N spheres stacked exactly touching
    on the axis, athermal; they slide past their neighbours' images and the stack compacts. Heights
    up to 500 (ulp 3e-5) and pair images at |dx| ~ L/2 (the image-choice term)."""
    n = 480 if size == "small" else 1000
    height = 500.0 if size == "small" else 1000.0
    scene = Scene.create(n, (1.0, 1.0, height), 1.0, temperature=0.0, max_move=0.25)
    start = np.stack([np.full(n, 0.5), np.full(n, 0.5), 0.5 + np.arange(n)], axis=1)

    def extra(case, res):
        energy = res.infos["potential_energy"][:, 0]
        assert np.all(np.diff(energy) <= 0)
        assert energy[-1] < energy[0]

    return Case("float32 column 500 d tall, periodic L = d", scene, start[None], ["column"],
                200 if size == "small" else 5000, extra=extra)


def case_wide_box(size="small"):
    """Float32 box 1000 d wide (periodic): a necklace of 1000 exactly touching spheres around the
    whole x period, one contact across the seam x = 0 / 1000 (ulp(1000) = 6e-5), at T* = 0.05."""
    n = 1000
    scene = Scene.create(n, (1000.0, 2.0, 4.0), 1.0, temperature=0.05, max_move=0.25)
    start = np.stack([np.arange(n) + 0.5, np.full(n, 1.0), np.full(n, 0.5)], axis=1)
    return Case("float32 box 1000 d wide", scene, start[None], ["necklace"],
                100 if size == "small" else 5000)


def case_polydisperse(size="small"):
    """Size ratio 10:1 (d = 1 and 0.1, cells sized by the large spheres, dozens of small spheres per
    cell) from the two-species layered start, plus padded members in the same ensemble: one with
    only part of the spheres active, one with its own per-member diameters (ratio 5:2) and masses."""
    nbig_side = 5
    nsmall = 120 if size == "small" else 600
    nbig = nbig_side * nbig_side
    diam = np.r_[np.full(nbig, 1.0), np.full(nsmall, 0.1)]
    n = len(diam)
    box = (5.0, 5.0, 4.0 if size == "small" else 6.0)
    scene = Scene.create(n, box, diameters=diam, temperature=0.1, max_move=0.05)
    layered = initial.layered(scene, 4, (1, nbig_side, nbig_side))
    active = np.ones((3, n), bool)
    active[1, nbig + nsmall // 3:] = False
    padded = layered.copy()
    padded[~active[1]] = 0.0  # padding sits anywhere; it never moves and never collides
    own = np.r_[np.full(nbig, 0.5), np.full(nsmall, 0.2)]
    helper = Scene.create(n, box, diameters=own, temperature=0.1, max_move=0.05)
    own_start = initial.random_insertion(helper, 5)
    diameters = np.stack([diam, diam, own])
    masses = (diameters / diam.max()) ** 3
    labels = ["layered 10:1", "padded (part active)", "per-member diameters 5:2"]
    return Case("polydisperse 10:1 + padded", scene, np.stack([layered, padded, own_start]), labels,
                60 if size == "small" else 500,
                ensemble=dict(active=active, diameters=diameters, masses=masses), masses=masses)


def case_big_ensemble(size="small"):
    """1024 members of N = 3 (ensembles of 1 are every B = 1 case), T* per member from 0 to 1e6."""
    batch = 1024 if size == "small" else 4096
    scene = Scene.create(3, (3.0, 3.0, 4.0), 1.0, temperature=1.0, max_move=0.25)
    # lattice sites 1.1 apart, jittered by up to 0.045 per axis: overlap-free, different per member
    # (1024 random insertions would cost more than the run)
    jitter = np.random.default_rng(0).uniform(-0.045, 0.045, (batch, 3, 3))
    starts = initial.lattice(scene)[None] + jitter
    starts[..., 2] = np.maximum(starts[..., 2], 0.5)
    temps = np.r_[0.0, np.logspace(-30, 6, batch - 1)]
    return Case(f"ensemble of {batch} members", scene, starts, [f"T*={t:.2g}" for t in temps], 100 if size == "small" else 2000,
                ensemble=dict(defaults=dict(temperature=temps)))


def case_n2(size="small"):
    """N = 2 starting as an exactly touching stack in the thesis's 3 x 3 floor, T* = 0.3: the long
    run (1e6 sweeps in the slow tier), coordinates checked in [0, L] and the energy stationary."""
    scene = Scene.create(2, (3.0, 3.0, 5.0), 1.0, temperature=0.3, max_move=0.25)
    start = np.array([[1.5, 1.5, 0.5], [1.5, 1.5, 1.5]])
    return Case("N=2 long run", scene, start[None], ["N = 2"], 20000 if size == "small" else 1_000_000,
                chunk=1000)


def case_thesis_pour(size="small"):
    """The thesis's scene (d = 0.3 in, not exact in float32; 3 x 3 periodic floor, athermal) poured
    from random insertion: thousands of contacts made by accepted moves."""
    from hsjax.scene import thesis_scene

    n, sweeps = (200, 300) if size == "small" else (1000, 5000)
    scene = thesis_scene(n=n)
    start = initial.random_insertion(scene, 0)

    def extra(case, res):
        assert np.all(np.diff(res.infos["potential_energy"][:, 0]) <= 0)

    return Case("thesis pour, d = 0.3 (inexact in float32)", scene, start[None], ["pour"], sweeps, extra=extra)


CASES = {
    "thesis_pour": case_thesis_pour,
    "extremes": case_extremes,
    "athermal": case_athermal,
    "jammed": case_jammed,
    "n1": case_n1,
    "n2": case_n2,
    "wall_column": case_wall_column,
    "tall_column": case_tall_column,
    "wide_box": case_wide_box,
    "polydisperse": case_polydisperse,
    "big_ensemble": case_big_ensemble,
}


def build_case(name, size="small"):
    return CASES[name](size)


def run_case(case: Case, *, segment: Optional[int] = None, on_segment=None):
    """Check the start, run the case (in segments of ``segment`` sweeps for long runs: infos of 1e6
    sweeps are not kept), check every invariant after each segment. Returns (last result, reports)."""
    opts = dict(case.ensemble)
    check_start(case.scene, case.starts, opts.get("active"), opts.get("diameters"))
    ens = run.make_ensemble(case.scene, case.starts, **opts)
    start_positions = np.asarray(ens.state.positions)
    segment = segment or case.sweeps
    done, reports = 0, None
    while done < case.sweeps:
        length = min(segment, case.sweeps - done)
        res = run.run_sweeps(ens, length, chunk=case.chunk)
        reports = check_run(res, sweeps=length, start=start_positions, labels=case.labels, masses=case.masses)
        if on_segment is not None:
            on_segment(res, reports)
        ens = res.ensemble
        done += length
    if case.extra is not None and segment >= case.sweeps:
        case.extra(case, res)
    return res, reports


_RESULTS = {}


def cached(name):
    """Run a default-tier case once per session (several tests look at the same run)."""
    if name not in _RESULTS:
        case = build_case(name)
        _RESULTS[name] = (case,) + run_case(case)
    return _RESULTS[name]


# ============================================================================ the cases
@pytest.mark.parametrize("name", ["extremes", "athermal", "jammed", "n1", "wall_column", "tall_column",
                                  "wide_box", "polydisperse", "big_ensemble"])
def test_hard_case(name):
    case, res, reports = cached(name)
    assert all(r.overlaps == 0 and r.outside == 0 and r.nonfinite == 0 for r in reports)


def test_float32_contacts_within_tau_in_wide_box_and_tall_column():
    """The runs that press float32 hardest: min gap >= -tau, and they do reach contact."""
    for name in ("wide_box", "tall_column"):
        case, res, reports = cached(name)
        rep = reports[0]
        assert rep.min_gap >= -rep.tolerance, (name, rep)
        assert rep.min_gap < 1e-3, (name, rep.min_gap)  # the run really presses spheres together
    # the seam term: in the 1000 d box tau is dominated by ulp(1000)
    wide = cached("wide_box")[2][0]
    assert wide.tolerance > 40 * 20 * U32


def _kernel_accepts(others, trial, side, inverse_side, contact2):
    """The kernel's overlap test, written with the same library functions and float32 operations."""
    dr = others - trial
    dr = space.minimum_image_kernel(dr, side, inverse_side)
    r2 = jnp.sum(dr * dr, axis=-1)
    return ~(r2 < contact2)


_KERNEL_ACCEPTS = jax.jit(_kernel_accepts)

ADVERSARIAL = {  # label: (periodic side L, d_i, d_j)
    "seam of a 1000 d box": (1000.0, 1.0, 1.0),
    "column L = d, dx ~ L/2": (1.0, 1.0, 1.0),
    "500 d up (non-periodic z)": (3.0, 1.0, 1.0),
    "10:1 across the seam of a 1000 d box": (1000.0, 1.0, 0.1),
}


def adversarial_contacts(label, pairs=200_000, seed=0):
    """Float32 pairs within 2e-4 (periodic L > 10) or 2e-6 of contact, judged by the kernel's
    float32 test. Returns (accepted, rejected, worst accepted float64 gap, tau)."""
    L, d_i, d_j = ADVERSARIAL[label]
    rng = np.random.default_rng(seed)
    m = pairs
    poly = d_i != d_j
    scene = Scene.create(2, (L, L, 600.0), diameters=[d_i, d_j] if poly else None, diameter=None if poly else d_i,
                         max_move=0.04)
    box = np.asarray(scene.box, np.float64)
    di, dj = (float(np.float32(v)) for v in (d_i, d_j))
    sigma = 0.5 * (di + dj)
    u = rng.normal(size=(m, 3))
    if label.startswith("column"):  # |dx| ~ L/2: the kernel's image choice is at its edge
        u[:, 0] = np.clip(np.sign(u[:, 0]) * rng.uniform(0.49, 0.51, m) * L / sigma, -0.99, 0.99)
        rest = np.sqrt(1 - u[:, 0] ** 2)
        u[:, 1:] *= (rest / np.linalg.norm(u[:, 1:], axis=1))[:, None]
    else:
        u /= np.linalg.norm(u, axis=1, keepdims=True)
    trial = np.empty((m, 3))
    trial[:, 0] = rng.uniform(0.0, 0.6, m) if L > 10 else rng.uniform(0, L, m)
    trial[:, 1] = rng.uniform(0, L, m)
    trial[:, 2] = rng.uniform(500.0, 501.0, m) if label.startswith("500") else rng.uniform(1.0, 2.0, m)
    spread = 2e-4 if L > 10 else 2e-6
    other = trial + sigma * (1 + rng.uniform(-spread, spread, m))[:, None] * u
    other = space.wrap_numpy(other, box, scene.periodic)
    trial32 = trial.astype(np.float32)
    other32 = space.wrap_numpy(other.astype(np.float32), box.astype(np.float32), scene.periodic)
    side, inverse_side = space.periodic_sides(scene.box, scene.periodic, jnp.float32)
    contact = jnp.float32(0.5) * (jnp.float32(di) + jnp.float32(dj))
    accepted = np.asarray(_KERNEL_ACCEPTS(jnp.asarray(other32), jnp.asarray(trial32), side, inverse_side,
                                          contact * contact))
    dr = space.minimum_image_numpy(other32.astype(np.float64) - trial32.astype(np.float64), box, scene.periodic)
    gap = np.sqrt(np.sum(dr * dr, axis=1)) / sigma - 1.0
    return int(accepted.sum()), int((~accepted).sum()), float(gap[accepted].min()), contact_tolerance(scene)


def test_float32_contact_bound_is_valid_and_sharp():
    """Adversarial pairs at contact: across the seam of a 1000 d box, in a column with L = d (image
    choice at |dx| = L/2), 500 d up a non-periodic axis, and a 10:1 contact. Every pair the float32
    test accepts has r/sigma - 1 >= -tau in float64; across the seam the worst accepted gap is about
    -ulp(L)/2, so the ulp(L) term of tau is needed."""
    worst = {}
    for label in ADVERSARIAL:
        accepted, rejected, worst[label], tau = adversarial_contacts(label)
        assert accepted > 1000 and rejected > 1000, label
        assert worst[label] >= -tau, (label, worst[label], tau)
    # sharpness: at the seam rounding really makes float64 overlaps ~ulp(1000)/2, >> 20 u
    assert worst["seam of a 1000 d box"] < -0.25 * float(np.spacing(np.float32(1000.0)))
    assert worst["500 d up (non-periodic z)"] > -20 * U32


def test_neighbour_overflow_reallocates_with_identical_physics():
    """Capacity below the start's largest neighbour count on purpose: the first chunk overflows, is
    rerun with a larger list, and every member's trajectory equals the ample run's bit for bit."""
    case, ample, _ = cached("extremes")
    opts = dict(case.ensemble)
    # The Verlet list on purpose (N = 8 would get the list-free kernel): its overflow-and-rerun is
    # what is tested, against the ample run, which ran the list-free kernel (the two kernels are
    # bit-identical, tests/test_metropolis.py).
    tight = run.make_ensemble(case.scene, case.starts, all_pairs=False, **opts)
    counts = []
    skin = case.scene.neighbour_skin
    for p in case.starts:
        dr = space.minimum_image_numpy(p[:, None] - p[None], np.asarray(case.scene.box, np.float64),
                                       case.scene.periodic)
        r = np.sqrt((dr**2).sum(-1))
        counts.append(int(((r < 1.0 + skin).sum(1) - 1).max()))
    # 4 < the start's largest count, and one growth step (ceil(1.5 * 4) + 1 = 7 = N - 1) reaches
    # the allocated capacity
    assert max(counts) > 4 and tight.spec.capacity == 7
    small = tight.spec._replace(capacity=4)
    state, _ = mp.ensemble_init(case.scene, case.starts, opts.get("active"), spec=small,
                                diameters=tight.diameters)
    tight.state, tight.spec = state, small
    res = run.run_sweeps(tight, case.sweeps, chunk=case.chunk)
    assert res.reruns >= 1 and res.ensemble.spec.capacity > small.capacity
    assert np.array_equal(np.asarray(res.ensemble.state.positions), np.asarray(ample.ensemble.state.positions))
    for key in ("accepted", "attempted", "potential_energy", "z_min", "z_max"):
        assert np.array_equal(res.infos[key], ample.infos[key]), key
    check_run(res, sweeps=case.sweeps, labels=case.labels)


def test_jammed_acceptance_matches_float64_reference():
    """'Near zero but correct': the first sweeps' accepted counts equal the O(N^2) float64
    reference sweep fed the same random numbers (the float32 kernel and the float64 reference
    agree on every decision here: no trial lands within rounding of a contact)."""
    case, res, _ = cached("jammed")
    scene = case.scene
    ens = res.ensemble  # same keys as the run
    ref = case.starts[0].astype(np.float32).astype(np.float64)
    for sweep in range(3):
        order, disp, log_u = mp.sweep_randomness(scene, ens.order_key, ens.member_keys[0], jnp.int32(sweep),
                                                 scene.max_move)
        ref, accepted = reference_sweep(scene, np.asarray(order), np.asarray(disp), np.asarray(log_u), ref)
        assert accepted == int(res.infos["accepted"][sweep, 0]), sweep
    assert 0 < res.infos["accepted"][:3].sum() < 0.3 * 3 * scene.num_spheres


def test_n2_run_stays_in_range_without_drift():
    """Default-tier version of the long run: 20000 sweeps of N = 2 (checked after every 5000)."""
    _long_run("small", segment=5000)


@pytest.mark.slow
def test_long_run_1e6_sweeps():
    """1e6 sweeps of N = 2, invariants every 1e5 sweeps, energy stationary (no drift)."""
    _long_run("large", segment=100_000)


def _long_run(size, segment):
    case = build_case("n2", size)
    means = []

    def on_segment(res, reports):
        means.append(batch_mean(res.infos["potential_energy"][:, 0]))

    run_case(case, segment=segment, on_segment=on_segment)
    half = len(means) // 2
    first = np.array([m for m, _ in means[:half]])
    second = np.array([m for m, _ in means[half:]])
    se = math.sqrt(first.var(ddof=1) / len(first) + second.var(ddof=1) / len(second))
    assert abs(first.mean() - second.mean()) < 5 * se + 1e-6, (first, second)
    # two spheres at T* = 0.3: the energy stays near 2 r + (r + d)... bounded by the barometric scale
    assert 1.0 < np.mean([m for m, _ in means]) < 4.0


@pytest.mark.slow
def test_jammed_float64_reference_trajectory(x64):
    """Float64 jammed bulk: positions equal the reference's exactly for 3 sweeps."""
    case = case_jammed("small", dtype="float64")
    scene = case.scene
    ens = run.make_ensemble(scene, case.starts, seed=3)
    state, ref = ens.state, np.asarray(case.starts[0], np.float64)
    params = jax.tree_util.tree_map(lambda v: jnp.asarray(v)[None], mp.default_params(scene))
    for sweep in range(3):
        order, disp, log_u = mp.sweep_randomness(scene, ens.order_key, ens.member_keys[0], jnp.int32(sweep),
                                                 params.max_move[0])
        ref, accepted = reference_sweep(scene, np.asarray(order), np.asarray(disp), np.asarray(log_u), ref)
        state, info = mp.ensemble_sweep(scene, ens.spec, ens.order_key, ens.member_keys, state, params,
                                        ens.diameters, ens.weights)
        assert int(info.accepted[0]) == accepted
        assert np.array_equal(np.asarray(state.positions[0]), ref)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["extremes", "athermal", "jammed", "n1", "wall_column", "tall_column", "wide_box",
                                  "polydisperse", "big_ensemble", "thesis_pour"])
def test_hard_case_large(name):
    run_case(build_case(name, "large"))


@pytest.mark.slow
def test_checkerboard_cell_overflow_identical_physics():
    """Checkerboard cell capacity 1 on purpose: reallocation, then the same trajectory."""
    # 40 spheres in 4 x 4 x 6 (phi 0.22): random insertion in a 4 d cube (phi 0.33) is near the
    # random-sequential-addition limit and ran out of attempts.
    scene = Scene.create(40, (4.0, 4.0, 6.0), 1.0, temperature=0.5, max_move=0.25, strategy="checkerboard")
    start = initial.random_insertion(scene, 0)[None]
    ample = run.run_sweeps(run.make_ensemble(scene, start, seed=2), 50, chunk=50)
    tight = run.make_ensemble(scene, start, seed=2)
    tight.cell_capacity = 1
    res = run.run_sweeps(tight, 50, chunk=50)
    assert res.reruns >= 1 and res.ensemble.cell_capacity > 1
    assert np.array_equal(np.asarray(res.ensemble.state.positions), np.asarray(ample.ensemble.state.positions))
    check_run(res, sweeps=50)


# ============================================================================ can every check fail?
def test_checker_catches_each_kind_of_corruption():
    """Corrupt a real, valid result one way at a time: each check must fire."""
    case, res, _ = cached("athermal")
    ens = res.ensemble
    scene = ens.scene
    pos = np.asarray(ens.state.positions, np.float64)
    act = np.asarray(ens.state.active)
    d = np.asarray(ens.diameters, np.float64)
    m = np.broadcast_to(np.asarray(scene.masses, np.float64), act.shape)
    g = member_gravity(ens)
    energy = res.infos["potential_energy"][-1].astype(np.float64)
    check_state(scene, pos, act, d, m, g, energy)  # the valid state passes

    def corrupt(fn, needle, e=energy):
        bad = pos.copy()
        fn(bad)
        with pytest.raises(AssertionError, match=needle):
            check_state(scene, bad, act, d, m, g, e)

    tau = contact_tolerance(scene)
    corrupt(lambda p: p.__setitem__((0, 1), p[0, 0] + [1.0 - 3 * tau, 0, 0]), "overlaps beyond tau")
    corrupt(lambda p: p.__setitem__((3, 0, 2), 0.5 - 1e-7), "outside the allowed region")
    corrupt(lambda p: p.__setitem__((3, 0, 0), -1e-6), r"outside \[0, L\]")
    corrupt(lambda p: p.__setitem__((3, 0, 0), 4.0 + 1e-6), r"outside \[0, L\]")
    corrupt(lambda p: p.__setitem__((2, 5, 1), np.nan), "non-finite")
    e_bad = energy.copy()
    e_bad[3] *= 1 + 4 * energy_tolerance(scene, 16)
    corrupt(lambda p: None, "energy error", e_bad)


@pytest.mark.slow
def test_deliberate_kernel_break_is_caught(monkeypatch):
    """Break the library in this process (minimum image turned off, fresh compile): the case's
    checks must report overlaps. Statics unique to this test, so no other test sees the broken
    compile."""
    monkeypatch.setattr(space, "minimum_image_kernel", lambda dr, side, inv: dr)
    scene = Scene.create(9, (3.1, 3.1, 3.0), 1.0, temperature=1.0, max_move=0.3)
    start = initial.lattice(scene, spacing=1.02)
    res = run.run_sweeps(run.make_ensemble(scene, start[None], seed=1), 100, chunk=CHUNK)
    with pytest.raises(AssertionError, match="overlaps beyond tau"):
        check_run(res, sweeps=100)


# ============================================================================ defects found (failing until fixed)
def test_periodic_wrap_keeps_coordinates_in_range():
    """DEFECT: ``space.wrap_kernel`` maps the float just below L to -ulp(L) whenever fl32(1/L) rounds
    up far enough (149 of the integers 1..2000, among them L = 7, 500 and 1000; not the thesis's 3).
    The kernel stores what it wraps, so a sphere moved to just inside the periodic face of the
    1000 d box ends at x = -6.1e-5, against the documented [0, L]."""
    for L in (7.0, 500.0, 1000.0):
        scene = Scene.create(1, (L, L, 3.0), 1.0, temperature=1.0, max_move=0.25)
        side, inverse_side = space.periodic_sides(scene.box, scene.periodic, jnp.float32)
        just_below = np.nextafter(np.float32(L), np.float32(0.0))
        wrapped = np.asarray(jax.jit(space.wrap_kernel)(jnp.asarray([just_below, 0.5, 1.5], jnp.float32), side,
                                                        inverse_side))
        assert 0.0 <= wrapped[0] <= L, f"L = {L:g}: wrap_kernel({just_below!r}) = {wrapped[0]!r}"


def test_infos_are_sweeps_by_members_without_gravity():
    """DEFECT: with gravity off ``metropolis.potential_energy`` returns ``jnp.zeros(())``, so the
    ``potential_energy`` info is (S,) instead of the documented (S, B). Downstream code indexing
    ``[sweep, member]`` breaks: ``hsjax run`` of a gravity-off scene file with a sample protocol
    stops with "hsjax: error: all input arrays must have the same shape"."""
    case, res, _ = cached("jammed")
    assert res.infos["potential_energy"].shape == res.infos["accepted"].shape == (case.sweeps, 1)


def test_from_array_accepts_float32_touching_and_floor_contact():
    """DEFECT: with the thesis's d = 0.3 (not exact in float32) a sphere at the floor contact height
    z = 0.15 and two spheres exactly 0.3 apart are refused by ``initial.from_array`` ("outside",
    "overlapping"): it checks float64 positions against float32-rounded diameters with zero
    tolerance. The same holds for the float64 overlap count in every job summary."""
    scene = Scene.create(3, (3.0, 3.0, 5.0), 0.3)
    pos = np.array([[0.15, 1.5, 0.15], [0.45, 1.5, 0.15], [3.0, 0.6, 0.15]])
    initial.from_array(scene, pos)


def test_per_member_diameters_on_a_monodisperse_scene():
    """DEFECT: in a monodisperse scene the sequential kernel tests every member against member 0's
    first diameter (``contact2 = diameters[0, 0] ** 2`` in ``sequential.ensemble_core``; the wall
    bounds likewise); per-member diameters passed to ``make_ensemble`` are silently ignored for
    members 1.. (the checkerboard kernel honours them). Members 1-7 here ask for the scene's own
    diameter 1.0, member 0 for 0.5: members 1-7 end overlapping. Either honour them or refuse them
    with a clear error. (Same scene, batch and chunk as the extremes case: no new compile.)"""
    case = build_case("extremes")
    diameters = np.ones((8, 8))
    diameters[0] = 0.5
    try:
        ens = run.make_ensemble(case.scene, case.starts, diameters=diameters, seed=1)
    except ValueError as exc:  # refusing is an acceptable fix
        assert "diameters" in str(exc)
        return
    res = run.run_sweeps(ens, case.sweeps, chunk=case.chunk)
    check_run(res, sweeps=case.sweeps)


@pytest.mark.parametrize("label, kwargs, field", [
    ("per-member diameter above the scene's largest", dict(diameters=np.full(4, 2.0)), "diameters"),
    ("negative per-member diameter", dict(diameters=np.full(4, -1.0)), "diameters"),
    ("NaN per-member diameter", dict(diameters=np.full(4, np.nan)), "diameters"),
    ("negative per-member mass", dict(masses=np.full(4, -1.0)), "masses"),
    ("NaN coordinate", dict(positions="nan"), "positions"),
    ("positions of the wrong shape", dict(positions=np.zeros((1, 5, 3))), "positions"),
    ("active mask of the wrong shape", dict(active=np.ones(5, bool)), "active"),
])
def test_make_ensemble_rejects_bad_input(label, kwargs, field):
    """DEFECT: ``run.make_ensemble`` validates nothing. Diameters above the scene's d_max (cells and
    skin are sized for the scene) give overlaps (seen: 74 pairs, -46 %); NaN coordinates run and
    end in "a non-finite coordinate appeared; this is a bug"; shapes fail deep inside NumPy/JAX.
    Each should be a ValueError naming the argument, before anything compiles."""
    scene = Scene.create(4, (4.0, 4.0, 4.0), diameters=[1.0, 1.0, 1.0, 0.9], max_move=0.2, temperature=1.0)
    pos = initial.lattice(scene)[None]
    kwargs = dict(kwargs)
    positions = kwargs.pop("positions", pos)
    if isinstance(positions, str):
        positions = pos.copy()
        positions[0, 1, 2] = np.nan
    with pytest.raises(ValueError, match=f"^{field}"):
        run.make_ensemble(scene, positions, **kwargs)


# ============================================================================ input validation (extras)
# New invalid inputs beyond tests/test_scene.py and tests/test_cli.py (no duplicates): each must be
# refused with a message that starts with (or names) the field, before anything compiles.
NAN, INF = float("nan"), float("inf")

SCENE_CASES = [
    (dict(n="10"), "n"), (dict(n=-3), "n"),
    (dict(box="3 3 5"), "box"), (dict(box=(3.0, 3.0, 5.0, 1.0)), "box"), (dict(box=(3.0, True, 5.0)), "box[1]"),
    (dict(box=(3.0, 3.0, -INF)), "box[2]"), (dict(box=None), "box"),
    (dict(diameter=0.0), "diameter"), (dict(diameter=INF), "diameter"), (dict(diameter=True), "diameter"),
    (dict(diameter=None), "diameter"),
    (dict(n=2, diameter=None, diameters=[0.3, NAN]), "diameters"),
    (dict(n=2, diameter=None, diameters=[0.3, INF]), "diameters"),
    (dict(n=2, diameter=None, diameters=[[0.3, 0.3]]), "diameters"),
    (dict(n=2, diameter=None, diameters="0.3,0.3"), "diameters"),
    (dict(n=2, masses=[1.0, -1.0]), "masses"), (dict(n=2, masses=[1.0, NAN]), "masses"),
    (dict(n=2, masses=[1.0]), "masses"),
    (dict(reference_diameter=0.0), "reference_diameter"), (dict(reference_diameter=NAN), "reference_diameter"),
    (dict(temperature=NAN), "temperature"), (dict(temperature="hot"), "temperature"),
    (dict(temperature=True), "temperature"),
    (dict(gravity_strength=INF), "gravity_strength"), (dict(gravity_strength=NAN), "gravity_strength"),
    (dict(gravity="yes"), "gravity"), (dict(thermal="no"), "thermal"),
    (dict(max_move=-0.01), "max_move"), (dict(max_move=NAN), "max_move"), (dict(max_move=INF), "max_move"),
    (dict(ceiling=-1.0), "ceiling"), (dict(ceiling=NAN), "ceiling"), (dict(ceiling="high"), "ceiling"),
    (dict(ceiling=0.0), "ceiling"),
    (dict(neighbour_skin=NAN), "neighbour_skin"), (dict(neighbour_skin=-1.0), "neighbour_skin"),
    (dict(dtype=None), "dtype"), (dict(strategy=None), "strategy"),
    (dict(periodic="TTF"), "periodic"), (dict(periodic=(1, 1, 0)), "periodic"),
    # contradictory geometry
    (dict(periodic=(False, True, False), box=(0.2, 3.0, 5.0)), "box"),  # walls closer than a diameter
    (dict(periodic=(True, True, True), gravity=False, box=(3.0, 3.0, 0.2)), "box"),
    (dict(n=2, diameter=None, diameters=[0.3, 0.6], ceiling=0.5), "ceiling"),  # below the largest sphere
    (dict(n=1000, ceiling=1.0), "n"),  # the ceiling, not H, bounds the volume
    (dict(n=2, diameter=None, diameters=[0.6, 0.1], max_move=0.06), "max_move"),  # > half the smallest
    (dict(strategy="checkerboard", box=(3.0, 0.5, 5.0)), "strategy"),
]


@pytest.mark.parametrize("kwargs, field", SCENE_CASES)
def test_invalid_scene_extra(kwargs, field):
    from hsjax.scene import SceneError

    args = dict(n=10, box=(3.0, 3.0, 5.0), diameter=0.3)
    args.update(kwargs)
    n, box = args.pop("n"), args.pop("box")
    with pytest.raises(SceneError) as info:
        Scene.create(n, box, **args)
    assert str(info.value).startswith(field), str(info.value)


def _toml(**extra):
    data = dict(n=20, box=[3.0, 3.0, 5.0], diameter=0.3)
    data.update(extra)
    return {k: v for k, v in data.items() if v is not None}


def _anneal(schedule, **extra):
    return _toml(temperature=1.0, protocol=[{"kind": "anneal", "schedule": schedule}], **extra)


TOML_CASES = [
    (_toml(n="ten"), "^n"), (_toml(n=1.5), "^n"), (_toml(box="3,3,5"), "^box"),
    (_toml(box=[3.0, 3.0, 0.0]), r"^box\[2\]"), (_toml(box=[3.0, "3", 5.0]), r"^box\[1\]"),
    (_toml(diameter="0.3"), "^diameter"), (_toml(diameter=NAN), "^diameter"),
    (_toml(temperature=INF), "^temperature"), (_toml(gravity="yes"), "^gravity"),
    (_toml(periodic=[True, True]), "^periodic"), (_toml(periodic=[1, 1, 0]), "^periodic"),
    (_toml(ceiling="high"), "^ceiling"), (_toml(max_move=-0.1), "^max_move"),
    (_toml(diameter=None, diameters=[0.3] * 19), "^diameters"), (_toml(masses=[-1.0] * 20), "^masses"),
    (_toml(strategy="fast"), "^strategy"), (_toml(dtype="float16"), "^dtype"),
    (_toml(replicas=1.5), "^replicas"), (_toml(seed="x"), "^seed"),
    (_toml(periodic=[True, True, True]), "^gravity"),  # periodic z has no floor to carry weight
    (_toml(protocol={"kind": "pour"}), "^protocol"), (_toml(protocol=[1]), r"^protocol\[0\]"),
    (_toml(protocol=[{"kind": "sample", "sweeps": 0}]), r"^protocol\[0\]\.sweeps"),
    (_toml(protocol=[{"kind": "sample", "equilibrate": -1}]), r"^protocol\[0\]\.equilibrate"),
    (_toml(protocol=[{"kind": "sample", "every": 1.5}]), r"^protocol\[0\]\.every"),
    (_toml(protocol=[{"kind": "pour", "max_sweeps": -10}]), r"^protocol\[0\]\.max_sweeps"),
    (_toml(protocol=[{"kind": "pour", "eps": NAN}]), r"^protocol\[0\]\.eps"),
    (_toml(protocol=[{"kind": "pour", "tolerance": INF}]), r"^protocol\[0\]\.tolerance"),
    (_toml(protocol=[{"kind": "pour", "fortran_mean": "yes"}]), r"^protocol\[0\]\.fortran_mean"),
    (_toml(protocol=[{"kind": "pour", "chunk": 0}]), r"^protocol\[0\]\.chunk"),
    (_toml(protocol=[{"kind": "shake", "amplitude": -0.1}]), r"^protocol\[0\]\.amplitude"),
    (_toml(protocol=[{"kind": "shake", "cycles": 0}]), r"^protocol\[0\]\.cycles"),
    (_toml(init={"method": "random", "max_attempts": 0}), r"^init\.max_attempts"),
    (_toml(init={"method": "layered", "layers": [0, 2, 2]}), r"^init\.layers"),
    (_toml(init={"method": "layered", "layers": [1.5, 2, 2]}), r"^init\.layers"),
    (_toml(init={"method": "file", "path": 5}), r"^init\.path"),
    (_toml(init={"method": 3}), r"^init\.method"),
    # schedules that are not positive / not valid
    (_anneal({"kind": "exponential", "start": -1.0, "end": 0.1, "sweeps": 100}), r"^protocol\[0\]\.schedules\[0\].*start"),
    (_anneal({"kind": "linear", "start": 1.0, "end": 0.1, "sweeps": 0}), r"^protocol\[0\]\.schedules\[0\].*sweeps"),
    (_anneal({"kind": "cosine", "start": 1.0, "end": 0.1, "sweeps": -5}), r"^protocol\[0\]\.schedules\[0\].*sweeps"),
    (_anneal({"kind": "constant", "value": NAN, "sweeps": 10}), r"^protocol\[0\]\.schedules\[0\].*value"),
    (_anneal({"kind": "stages", "temperatures": [1.0, -0.5], "lengths": [10, 10]}),
     r"^protocol\[0\]\.schedules\[0\].*temperatures"),
    (_anneal({"kind": "warp"}), r"^protocol\[0\]\.schedules\[0\].*kind"),
    (_anneal("exponential:start=abc,end=0.1,sweeps=10"), r"^protocol\[0\]\.schedules\[0\].*start"),
    (_toml(protocol=[{"kind": "anneal", "schedule": {"kind": "constant", "value": 1.0, "sweeps": 10}}]),
     r"^protocol\[0\].*athermal"),  # an anneal needs a thermal scene
]


@pytest.mark.parametrize("data, message", TOML_CASES)
def test_invalid_scene_file_extra(data, message):
    from hsjax.config import ConfigError, parse_config

    with pytest.raises(ConfigError, match=message):
        parse_config(data)


def _api_cases():
    from hsjax import protocols

    start = np.array([[[1.0, 1.0, 0.5]]])
    return [
        (lambda ens: run.run_sweeps(ens, -1), "^num_sweeps"), (lambda ens: run.run_sweeps(ens, 1.5), "^num_sweeps"),
        (lambda ens: run.run_sweeps(ens, 10, chunk=0), "^chunk"),
        (lambda ens: run.run_sweeps(ens, 10, start=11), "^start"),
        (lambda ens: protocols.sample(ens, -5), "^sweeps"), (lambda ens: protocols.sample(ens, 10, every=0), "^every"),
        (lambda ens: protocols.sample(ens, 10, equilibrate=-1), "^equilibrate"),
        (lambda ens: protocols.pour(ens, window=0), "^window"),
        (lambda ens: protocols.pour(ens, max_sweeps=-1), "^max_sweeps"),
        (lambda ens: protocols.pour(ens, tolerance=NAN), "^tolerance"),
        (lambda ens: protocols.pour(ens, eps=-1.0), "^eps"),
        (lambda ens: protocols.pour(ens, criterion="x"), "^criterion"),
        (lambda ens: run.make_ensemble(ens.scene, start, defaults={"temperature": -1.0}), "^defaults.temperature"),
        (lambda ens: run.make_ensemble(ens.scene, start, defaults={"temperature": NAN}), "^defaults.temperature"),
        (lambda ens: run.make_ensemble(ens.scene, start, defaults={"beta": 1.0}), "^defaults"),
        (lambda ens: run.make_ensemble(ens.scene, start, defaults={"max_move": 1.0}), "^defaults.max_move"),
    ]


def test_invalid_python_api_arguments():
    """run_sweeps, sample, pour and per-member defaults: negative or non-integer sweeps, zero
    windows, NaN tolerances, unknown criteria; nothing is traced (TRACE_COUNTER unchanged)."""
    case, res, _ = cached("n1")  # reuse a compiled ensemble
    traced = run.TRACE_COUNTER["chunk"]
    cases = _api_cases()
    for fn, pattern in cases:
        with pytest.raises(ValueError, match=pattern):
            fn(res.ensemble)
    assert run.TRACE_COUNTER["chunk"] == traced
    assert len(cases) == 16


def test_invalid_schedules():
    schedules = pytest.importorskip("hsjax.schedules")
    for fn, pattern in [(lambda: schedules.exponential(-1.0, 0.1, 100), "^start"),
                        (lambda: schedules.linear(1.0, 0.1, 0), "^sweeps"),
                        (lambda: schedules.cosine(1.0, INF, 10), "^end"),
                        (lambda: schedules.thesis(scale=-1.0), "^scale"),
                        (lambda: schedules.parse("stages:temperatures=1;-1,lengths=10;10"), r"temperatures\[1\]")]:
        with pytest.raises(ValueError, match=pattern):
            fn()


GOOD_TOML = "n = 10\nbox = [3.0, 3.0, 5.0]\ndiameter = 0.3\n"


def _cli(argv):
    """Run the command line in-process: (exit status, stderr, chunks traced meanwhile)."""
    import contextlib
    import io as io_

    from hsjax.cli import main

    err = io_.StringIO()
    traced = run.TRACE_COUNTER["chunk"]
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io_.StringIO()):
        try:
            code = main(argv)
        except SystemExit as exc:
            code = exc.code
    return code, err.getvalue(), run.TRACE_COUNTER["chunk"] - traced


def _cli_cases(tmp):
    def scene(name, text):
        path = tmp / name
        path.write_text(text)
        return str(path)

    np.savez(tmp / "nan.npz", positions=np.full((10, 3), np.nan))
    np.savez(tmp / "wrong_n.npz", positions=np.full((7, 3), 1.0))
    np.savez(tmp / "overlap.npz", positions=np.tile([1.0, 1.0, 1.0], (10, 1)))
    (tmp / "broken.npz").write_text("not a zip")
    out = str(tmp / "out")
    init = lambda path: GOOD_TOML + f'[init]\nmethod = "file"\npath = "{path}"\n'  # noqa: E731
    layered = ("n = 40\nbox = [3.0, 3.0, 5.0]\ndiameters = " + str([0.6] * 20 + [0.2] * 20)
               + '\nmax_move = 0.05\n[init]\nmethod = "layered"\nlayers = [1, 5, 5]\n')
    return [
        (["pour", "--replicas", "0"], "--replicas"), (["pour", "--temperature", "inf"], "--temperature"),
        (["pour", "--temperature=-1"], "--temperature"), (["pour", "--eps", "nan"], "--eps"),
        (["pour", "--tolerance=-1e-3"], "--tolerance"), (["pour", "--max-sweeps=-5"], "--max-sweeps"),
        (["pour", "--window", "0"], "--window"), (["pour", "--seed", "x"], "--seed"),
        (["pour", "--box", "3", "3"], "--box"), (["pour", "--box", "3", "3", "1e400"], "--box"),
        (["pour", "--dtype", "float16"], "--dtype"), (["pour", "--strategy", "fast"], "--strategy"),
        (["pour", "--diameter", "0"], "diameter"), (["pour", "--box", "0", "3", "5"], "box[0]"),
        (["pour", "--max-move", "0"], "max_move"),
        (["pour", "--strategy", "checkerboard", "--box", "0.5", "0.5", "5", "--n", "2"], "strategy"),
        (["pour", "--n", "300", "--box", "3", "3", "1"], "placed"),  # an insertion that cannot succeed
        (["run", scene("nan.toml", GOOD_TOML + "temperature = nan\n"), "--out", out], "temperature"),
        (["run", scene("neg.toml", GOOD_TOML + "[[protocol]]\nkind = 'sample'\nsweeps = -5\n"), "--out", out],
         "protocol[0].sweeps"),
        (["run", scene("zero.toml", "n = 10\nbox = [3.0, 3.0, 0.0]\ndiameter = 0.3\n"), "--out", out], "box[2]"),
        (["run", scene("syntax.toml", GOOD_TOML + "temperature = = 1\n"), "--out", out], "not valid TOML"),
        (["run", scene("full.toml", "n = 300\nbox = [3.0, 3.0, 1.0]\ndiameter = 0.3\n[init]\nmax_attempts = 5000\n"),
          "--out", out], "placed"),
        (["run", scene("good.toml", GOOD_TOML), "--out", out, "--replicas", "0"], "--replicas"),
        (["run", scene("i1.toml", init("nan.npz")), "--out", out], "init.positions"),
        (["run", scene("i2.toml", init("wrong_n.npz")), "--out", out], "init.positions"),
        (["run", scene("i3.toml", init("overlap.npz")), "--out", out], "overlapping"),
        (["run", scene("i4.toml", init("broken.npz")), "--out", out], "init.file"),
        (["run", scene("layered.toml", layered), "--out", out], "init.layers"),
    ]


def test_invalid_command_lines_extra(tmp_path):
    """Each bad command line: exit status 2, one clear line naming the field, no traceback, and
    nothing traced or compiled (TRACE_COUNTER unchanged)."""
    cases = _cli_cases(tmp_path)
    failures = []
    for argv, needle in cases:
        code, err, traced = _cli(argv)
        if code != 2 or needle not in err or "Traceback" in err or traced:
            failures.append((argv, code, err.strip().splitlines()[-1:] if err else err, traced))
    assert not failures, failures
    assert len(cases) == 28


def test_scene_file_that_is_not_a_readable_file():
    """DEFECT: ``hsjax run DIR`` (a folder given as the scene file) dies with an IsADirectoryError
    traceback (``config.load_scene_file`` opens it unguarded); a scene file that is not UTF-8 gives
    "hsjax: error: 'utf-8' codec can't decode ...", which does not say which file."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        bad = os.path.join(tmp, "bytes.toml")
        with open(bad, "wb") as handle:
            handle.write(b"n = 10\n\xff\xfe = 1\n")
        for path in (tmp, bad):
            try:
                code, err, _ = _cli(["run", path, "--out", os.path.join(tmp, "out")])
            except Exception as exc:  # noqa: BLE001 - the defect: an exception escapes main()
                pytest.fail(f"hsjax run {path!r}: {type(exc).__name__} escaped: {exc}")
            assert code == 2 and "scene file" in err and "Traceback" not in err, err


def test_insertion_that_cannot_succeed_says_how_many_fitted():
    """Random insertion (API), the layered start (small spheres above the lattice) and the lattice:
    each names the count that fitted."""
    dense = Scene.create(300, (3.0, 3.0, 1.0), 0.3)
    with pytest.raises(initial.InsertionError, match=r"placed (\d+) of 300 spheres") as info:
        initial.random_insertion(dense, 0, max_attempts=5000)
    fitted = int(info.value.args[0].split("placed ")[1].split(" ")[0])
    assert 100 < fitted < 300
    diam = np.r_[np.full(9, 1.0), np.full(400, 0.3)]
    crowded = Scene.create(len(diam), (3.0, 3.0, 2.2), diameters=diam, max_move=0.1)
    with pytest.raises(initial.InsertionError, match=r"placed (\d+) of 409 spheres"):
        initial.layered(crowded, 0, (1, 3, 3), max_attempts=20000)
    with pytest.raises(initial.InsertionError, match=r"only \d+ fit"):
        initial.lattice(Scene.create(250, (3.0, 3.0, 1.0), 0.3))
