"""Protocols: pour, shake, anneal and sample, each a resumable sequence of jitted chunks.

Every protocol compiles to per-sweep parameter tables (:class:`~hsjax.state.SweepParams`, one
column per member) fed to the run driver's scan in fixed-length chunks, so a batch of members with
different lifts, temperatures or freeze masks runs in one jitted call.

**Pour** runs the athermal (or any) dynamics until each member has settled. Convergence is tested
*inside* the jitted scan, per member, so a converged member is frozen from the next sweep on
(it stops changing) while the others go on, and each member reports its own pass count; the host
only stops the run when every member has converged (no data-dependent ``while_loop`` per member).

Criteria:

* ``"plateau"`` (default): block means of the potential energy over windows of ``window`` sweeps;
  a member has converged when its block mean fell by less than ``tolerance`` per sphere (in units
  of ``m_ref g d_ref``, i.e. a mean centre drop of ``tolerance * d_ref``) from one window to the
  next. It certifies a plateau on a fixed time scale.
* ``"thesis"``: the thesis's running-mean ratio (Park 1990, App. B.1). With e(1) the energy before the
  first pass and e(p+1) after pass p, ``ebrp`` starts as the mean of e(1..20); after every 100th
  pass ``emean`` = the mean of e(1..p+1), ``ebrat = emean / ebrp``, ``ebrp = emean``; converged
  when ``|ebrat - 1| <= eps``. True means are used; ``fortran_mean=True`` reproduces the listing's
  biased SDEV mean (sum / (n - 1)) for exact replays. The criterion dilutes as 1/k^2 and does not
  certify a plateau (docs/thesis.md, 'Convergence'); it is here for fidelity.
* ``"passes"``: exactly ``max_sweeps`` passes (a fixed pass count per shake cycle, as the thesis's
  runs that ended at ``maxpas``).

The criterion's numbers (window, tolerance, eps, pass cap, sphere count) are traced per-member
leaves of the monitor state, so pours with different settings, and the shake cycles, reuse one
compiled chunk; only the criterion family and ``fortran_mean`` are compiled in.

**Shake** (Park 1990, Sec. 3.3): each cycle lifts every active sphere of a member by the same amplitude
(a rigid translation, ``SweepParams.lift`` on the first sweep of the cycle) and resettles it with
the pour rule, with e(1) the energy after the lift. Cycles repeat up to ``cycles`` or, with
``stop_when_stalled``, until a member's bulk packing fraction has stopped rising (per member: a
stalled member is frozen while the others go on). Per cycle it records passes, the energy after
the lift and after settling, and the bulk packing fraction.

**Anneal** follows temperature schedules (:mod:`hsjax.schedules`): one per member, from a table
(S, B), so K schedules x R replicas run as one ensemble.

**Sample** equilibrates, then records configurations every ``every`` sweeps.

Resuming. Each protocol accepts ``resume=`` (a position it reported) and ``on_chunk=`` (called
after every chunk with ``(ensemble, infos_chunk, position)``). A position holds everything the
protocol needs to continue exactly where it stopped (sweeps done, the monitor state, per-cycle
records, samples); with the state's sweep counter (which drives every random number, see
:mod:`hsjax.rng`) a resumed protocol is bit-identical to an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from . import run as run_lib
from . import schedules as schedules_lib
from .settings import POUR_CRITERIA, AnnealSettings, PourSettings, SampleSettings, ShakeSettings

# Every default below is the settings classes' (hsjax.settings): one home for the library, the
# scene file and the command line.
_POUR, _SHAKE, _ANNEAL, _SAMPLE = PourSettings(), ShakeSettings(), AnnealSettings(), SampleSettings()

__all__ = [
    "PourResult",
    "ShakeResult",
    "AnnealResult",
    "pour",
    "shake",
    "anneal",
    "sample",
    "pour_monitor",
    "PourMonitorState",
    "POUR_CRITERIA",
    "member_energies",
    "member_packing_fractions",
    "merge_runs",
]


class PourMonitorState(NamedTuple):
    """Per-member convergence bookkeeping (each leaf has leading axis B).

    The last five leaves are the criterion's parameters (traced, so changing them does not
    recompile).
    """

    converged: jax.Array  # bool
    passes: jax.Array  # int32 passes run until convergence (or so far)
    block_sum: jax.Array
    block_count: jax.Array
    previous_block_mean: jax.Array  # NaN before the first full window
    cumulative_sum: jax.Array
    cumulative_count: jax.Array
    previous_ratio_mean: jax.Array  # thesis ebrp
    last_ratio: jax.Array  # thesis ebrat
    window: jax.Array  # int32 plateau window [sweeps]
    tolerance: jax.Array  # plateau tolerance per sphere [m_ref g d_ref]; -inf never converges
    eps: jax.Array  # thesis tolerance on the ratio
    max_sweeps: jax.Array  # int32 pass cap
    num_spheres: jax.Array  # active spheres per member (the plateau's "per sphere")


def _init(batch, *, dtype, window, tolerance, eps, max_sweeps, initial_energy=0.0, num_spheres=1.0,
          converged=False):
    def vec(value, kind):
        return jnp.broadcast_to(jnp.asarray(value, kind), (batch,))

    zero = jnp.zeros((batch,), dtype)
    return PourMonitorState(
        converged=vec(converged, bool),
        passes=jnp.zeros((batch,), jnp.int32),
        block_sum=zero,
        block_count=jnp.zeros((batch,), jnp.int32),
        previous_block_mean=jnp.full((batch,), jnp.nan, dtype),
        cumulative_sum=vec(initial_energy, dtype),
        cumulative_count=jnp.ones((batch,), jnp.int32),
        previous_ratio_mean=jnp.full((batch,), jnp.nan, dtype),
        last_ratio=jnp.full((batch,), jnp.nan, dtype),
        window=vec(window, jnp.int32),
        tolerance=vec(tolerance, dtype),
        eps=vec(eps, dtype),
        max_sweeps=vec(max_sweeps, jnp.int32),
        num_spheres=vec(num_spheres, dtype),
    )


def _update(m: PourMonitorState, info, index, frozen_now, *, criterion, fortran_mean):
    del index
    running = ~m.converged & ~frozen_now
    energy = info.potential_energy
    passes = m.passes + running.astype(jnp.int32)
    converged = m.converged
    if criterion == "plateau":
        block_sum = jnp.where(running, m.block_sum + energy, m.block_sum)
        block_count = m.block_count + running.astype(jnp.int32)
        full = running & (block_count == m.window)
        mean = block_sum / jnp.maximum(block_count, 1)
        drop = (m.previous_block_mean - mean) / m.num_spheres
        settled = full & (drop <= m.tolerance) & ~jnp.isnan(m.previous_block_mean)
        converged = converged | settled
        previous = jnp.where(full, mean, m.previous_block_mean)
        m = m._replace(block_sum=jnp.where(full, 0.0, block_sum).astype(m.block_sum.dtype),
                       block_count=jnp.where(full, 0, block_count), previous_block_mean=previous)
    else:
        csum = jnp.where(running, m.cumulative_sum + energy, m.cumulative_sum)
        ccount = m.cumulative_count + running.astype(jnp.int32)
        denominator = jnp.maximum(ccount - 1, 1) if fortran_mean else ccount
        mean = csum / denominator
        first = running & (passes == 19)  # start of pass 20: mean of e(1..20)
        prev = jnp.where(first, mean, m.previous_ratio_mean)
        check = running & (passes % 100 == 0) & (passes > 0)
        ratio = mean / prev
        settled = check & (jnp.abs(ratio - 1.0) <= m.eps)
        converged = converged | settled
        m = m._replace(cumulative_sum=csum, cumulative_count=ccount,
                       previous_ratio_mean=jnp.where(check, mean, prev),
                       last_ratio=jnp.where(check, ratio, m.last_ratio))
    converged = converged | (passes >= m.max_sweeps)
    m = m._replace(converged=converged, passes=passes)
    return m, converged


def _frozen(m):
    return m.converged


@functools.lru_cache(maxsize=None)
def _monitor(family: str, fortran_mean: bool, dtype: str) -> run_lib.Monitor:
    """One Monitor object per compiled variant (a static jit argument: equal settings must give
    the *same* object, or every pour would recompile its chunk)."""
    fdtype = jnp.float64 if dtype == "float64" else jnp.float32
    return run_lib.Monitor(
        init=functools.partial(_init, dtype=fdtype),
        update=functools.partial(_update, criterion=family, fortran_mean=bool(fortran_mean)),
        frozen=_frozen,
    )


def _check_int(name, value, low=1):
    arr = np.asarray(value)
    if arr.dtype == bool or not np.issubdtype(arr.dtype, np.integer) or np.any(arr < low):
        raise ValueError(f"{name}: expected an integer >= {low}, got {value!r}")
    return arr


def _check_number(name, value):
    arr = np.asarray(value, np.float64)
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ValueError(f"{name}: expected a finite number >= 0, got {value!r}")
    return arr


def pour_monitor(scene, *, criterion=_POUR.criterion, window=_POUR.window,
                 tolerance=_POUR.tolerance, eps=_POUR.eps, fortran_mean=_POUR.fortran_mean,
                 max_sweeps=_POUR.max_sweeps, initial_energy=None, batch=1,
                 num_spheres=None, converged=None):
    """Build the in-scan convergence monitor and its initial state.

    ``window``, ``tolerance``, ``eps``, ``max_sweeps`` may be scalars or (B,) arrays (traced);
    ``num_spheres`` defaults to the scene's N (pass each member's active count for padded
    ensembles); ``converged`` optionally marks members that must not run at all.

    Returns:
        ``(monitor, monitor_state)``.
    """
    if criterion not in POUR_CRITERIA:
        raise ValueError(f"criterion: must be one of {POUR_CRITERIA}, got {criterion!r}")
    _check_int("window", window)
    _check_int("max_sweeps", max_sweeps)
    _check_number("tolerance", tolerance)
    _check_number("eps", eps)
    family = "thesis" if criterion == "thesis" else "plateau"
    monitor = _monitor(family, bool(fortran_mean), scene.dtype)
    if criterion == "passes":
        tolerance = -np.inf
    state = _init(batch, dtype=scene.float_dtype,
                  initial_energy=0.0 if initial_energy is None else initial_energy,
                  window=window, tolerance=tolerance, eps=eps, max_sweeps=max_sweeps,
                  num_spheres=float(scene.num_spheres) if num_spheres is None else num_spheres,
                  converged=False if converged is None else converged)
    return monitor, state


# ----------------------------------------------------------------------------- helpers
def member_gravity(ens) -> np.ndarray:
    """(B,) gravity strength of each member (its per-member default where the ensemble has one)."""
    if ens.defaults and "gravity_strength" in ens.defaults:
        return np.asarray(ens.defaults["gravity_strength"], np.float64)
    return np.full(ens.size, float(ens.scene.gravity_strength))


def member_energies(ens) -> np.ndarray:
    """(B,) potential energy ``U / (m_ref g d_ref)`` of each member (host, float64)."""
    if not ens.scene.has_gravity:
        return np.zeros(ens.size)
    z = np.asarray(ens.state.positions, np.float64)[..., 2]
    w = np.asarray(ens.weights, np.float64)
    act = np.asarray(ens.state.active)
    return member_gravity(ens) * np.sum(np.where(act, w * z, 0.0), axis=-1)


def member_packing_fractions(ens, **options) -> np.ndarray:
    """(B,) bulk packing fraction of each member (NaN where the bed is too thin for a bulk region).

    Uses :func:`hsjax.analysis.bulk_packing_fraction` with the members' own diameters and masks.
    """
    from .analysis import bulk_packing_fraction

    scene = ens.scene
    pos = np.asarray(ens.state.positions, np.float64)
    diam = np.asarray(ens.diameters, np.float64)
    act = np.asarray(ens.state.active)
    out = np.full(ens.size, np.nan)
    for b in range(ens.size):
        try:
            res = bulk_packing_fraction(pos[b], diam[b], np.asarray(scene.box, np.float64),
                                        scene.periodic, act[b], **options)
            out[b] = float(res.packing_fraction)
        except ValueError:
            pass
    return out


def _active_counts(ens) -> np.ndarray:
    return np.asarray(ens.state.active).sum(axis=1).astype(np.float64)


def merge_runs(results: Sequence[run_lib.RunResult], ens=None) -> run_lib.RunResult:
    """One :class:`~hsjax.run.RunResult` from consecutive runs (infos concatenated)."""
    results = [r for r in results if r is not None]
    if not results:
        if ens is None:
            raise ValueError("merge_runs: nothing to merge")
        infos = {k: np.zeros((0, ens.size)) for k in run_lib.SweepInfo._fields}
        return run_lib.RunResult(ensemble=ens, infos=infos, sweeps=0, wall_time=0.0, trial_moves=0,
                                 reruns=0)
    infos = {k: np.concatenate([r.infos[k] for r in results]) for k in results[0].infos}
    last = results[-1]
    return run_lib.RunResult(ensemble=ens or last.ensemble, infos=infos,
                             sweeps=sum(r.sweeps for r in results),
                             wall_time=sum(r.wall_time for r in results),
                             trial_moves=sum(r.trial_moves for r in results),
                             reruns=sum(r.reruns for r in results), monitor_state=last.monitor_state)


def _monitor_from(resume_monitor, scene):
    if isinstance(resume_monitor, PourMonitorState):
        return resume_monitor
    return PourMonitorState(**{k: jnp.asarray(v) for k, v in dict(resume_monitor).items()})


def _numpy_tree(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def _converged_postfix(m, infos):
    del infos
    conv = np.asarray(m.converged)
    return {"settled": f"{int(conv.sum())}/{conv.size}"}


def _default_chunk(criterion, window, max_sweeps):
    if criterion == "plateau":
        return int(np.max(window))
    if criterion == "thesis":
        return 500
    return int(min(np.max(max_sweeps), max(np.max(window), 1), 500))


# ----------------------------------------------------------------------------- pour
@dataclasses.dataclass
class PourResult:
    """Outcome of :func:`pour`.

    Attributes:
        run: the :class:`~hsjax.run.RunResult` (its ensemble holds the settled packings).
        passes: (B,) passes each member ran until it converged (or the cap).
        converged: (B,) whether the criterion (not the cap) ended the member's pour.
        sweeps: sweeps the pour ran in total (including a resumed part).
        last_window_drift: (B,) the drop of the potential-energy block mean per sphere from the
            member's second-last to its last complete window of ``window`` of its own passes, in
            the tolerance's units (``m_ref g d_ref`` per sphere: a mean centre drop in ``d_ref``
            at unit gravity); NaN where the member ran fewer than two windows. It is what the
            plateau criterion compared with the tolerance (recomputed on the host in float64).
        previous_window_drift: (B,) the same one window earlier (NaN where undefined): the ratio
            of the two says how fast the drift was still falling.
        window: (B,) the window used [sweeps].
    """

    run: run_lib.RunResult
    passes: np.ndarray
    converged: np.ndarray
    sweeps: int = 0
    last_window_drift: Optional[np.ndarray] = None
    previous_window_drift: Optional[np.ndarray] = None
    window: Optional[np.ndarray] = None


class _WindowMeans:
    """Host-side record of each member's last three window means of the potential energy.

    Only for reporting: it reads the per-sweep energies the scan already returns and changes
    nothing the sampler computes. Member b runs its passes 0 .. passes_b - 1 contiguously from
    the start of the pour, so its windows are blocks of ``window_b`` of those passes, exactly the
    blocks of the in-scan plateau criterion. Its state travels in the pour's resume position, so
    a resumed pour reports the same drift as an uninterrupted one.
    """

    def __init__(self, batch, window, state=None):
        self.window = np.broadcast_to(np.asarray(window, np.int64), (batch,)).copy()
        if state is None:
            self.sum = np.zeros(batch)
            self.count = np.zeros(batch, np.int64)
            self.last = np.full((3, batch), np.nan)  # oldest first
        else:
            self.sum = np.asarray(state["sum"], np.float64).copy()
            self.count = np.asarray(state["count"], np.int64).copy()
            self.last = np.asarray(state["last"], np.float64).copy()

    def feed(self, energies, done, passes):
        """``energies`` (L, B) of the chunk that ended at sweep ``done``; ``passes`` (B,) after it."""
        energies = np.asarray(energies, np.float64)
        length = energies.shape[0]
        first = done - length
        for b in range(energies.shape[1]):
            stop = int(passes[b]) - first  # this member's running sweeps in the chunk: [0, stop)
            for value in energies[: max(0, min(stop, length)), b]:
                self.sum[b] += value
                self.count[b] += 1
                if self.count[b] == self.window[b]:
                    self.last[:, b] = (self.last[1, b], self.last[2, b], self.sum[b] / self.count[b])
                    self.sum[b], self.count[b] = 0.0, 0

    def state(self) -> dict:
        return dict(sum=self.sum.copy(), count=self.count.copy(), last=self.last.copy())

    def drifts(self, num_spheres):
        """``(last, previous)`` (B,) drops per sphere between consecutive windows (NaN: undefined)."""
        n = np.maximum(np.asarray(num_spheres, np.float64), 1.0)
        return (self.last[1] - self.last[2]) / n, (self.last[0] - self.last[1]) / n


def pour(ens: run_lib.Ensemble, *, criterion=_POUR.criterion, window=_POUR.window,
         tolerance=_POUR.tolerance, eps=_POUR.eps, fortran_mean=_POUR.fortran_mean,
         max_sweeps=_POUR.max_sweeps, chunk=None, progress=False, callback=None,
         warmup=False, resume=None, on_chunk=None) -> PourResult:
    """Settle every member until its convergence criterion fires (or ``max_sweeps``).

    Args:
        ens: the ensemble.
        criterion: ``"plateau"``, ``"thesis"`` or ``"passes"`` (see the module docstring).
        window, tolerance: plateau criterion (scalars or (B,)).
        eps, fortran_mean: thesis criterion.
        max_sweeps: per-member pass cap.
        chunk: sweeps per jitted chunk (default: the window; 500 for the thesis criterion).
        progress: progress bar (members settled, energy, acceptance).
        callback: ``callback(ens, done, infos_chunk, monitor_state)`` between chunks.
        resume: a position reported to ``on_chunk`` (continue an interrupted pour).
        on_chunk: ``on_chunk(ens, infos_chunk, position)`` after every chunk.

    Raises:
        ValueError: if the scene has no gravity or no floor (nothing to settle onto).
    """
    scene = ens.scene
    if not scene.has_gravity or not scene.has_floor:
        raise ValueError("pour: the scene needs gravity = true and a floor (periodic z = false)")
    batch = ens.size
    if resume is None:
        from .metropolis import potential_energy

        e0 = jax.vmap(lambda p, a, w: potential_energy(scene, p, a, w, scene.gravity_strength))(
            ens.state.positions, ens.state.active, ens.weights)
        monitor, mstate = pour_monitor(scene, criterion=criterion, window=window, tolerance=tolerance,
                                       eps=eps, fortran_mean=fortran_mean, max_sweeps=max_sweeps,
                                       initial_energy=e0, batch=batch, num_spheres=_active_counts(ens))
        start = 0
    else:
        monitor, _ = pour_monitor(scene, criterion=criterion, window=window, tolerance=tolerance,
                                  eps=eps, fortran_mean=fortran_mean, max_sweeps=max_sweeps, batch=batch)
        mstate = _monitor_from(resume["monitor"], scene)
        start = int(resume["sweep"])
    if chunk is None:
        chunk = _default_chunk(criterion, window, max_sweeps)
    cap = int(np.max(max_sweeps))
    means = _WindowMeans(batch, window, None if resume is None else resume.get("windows"))

    def hook(e, done, infos, m):
        means.feed(infos["potential_energy"], int(done), np.asarray(m.passes))
        if callback is not None:
            callback(e, done, infos, m)
        if on_chunk is not None:
            on_chunk(e, infos, dict(sweep=int(done), monitor=_numpy_tree(m), windows=means.state()))

    result = run_lib.run_sweeps(
        ens, cap, chunk=int(chunk), start=start, monitor=monitor, monitor_state=mstate,
        stop_fn=lambda m: bool(np.all(np.asarray(m.converged))), callback=hook,
        progress=progress, description="pour", warmup=warmup, postfix_fn=_converged_postfix)
    m = result.monitor_state
    passes = np.asarray(m.passes)
    converged = np.asarray(m.converged) & (passes < np.asarray(m.max_sweeps))
    if criterion == "passes":
        converged = np.zeros_like(converged)
    last, previous = means.drifts(_active_counts(result.ensemble))
    return PourResult(run=result, passes=passes, converged=converged, sweeps=start + result.sweeps,
                      last_window_drift=last, previous_window_drift=previous, window=means.window)


# ----------------------------------------------------------------------------- shake
@dataclasses.dataclass
class ShakeResult:
    """Outcome of :func:`shake` (C = cycles run, B = members).

    Attributes:
        run: all cycles' sweeps as one :class:`~hsjax.run.RunResult` (this call's part).
        cycles: C.
        amplitude: (B,) lift per cycle [length].
        passes: (C, B) passes of each cycle (0 where the member had stopped shaking).
        lifted_energy: (C, B) energy just after the lift, e(1) [m_ref g d_ref].
        energy: (C, B) energy after settling [m_ref g d_ref].
        packing_fraction: (C + 1, B) bulk packing fraction before shaking (row 0) and after each
            cycle (NaN where the bed is too thin for a bulk region).
        shaken: (C, B) whether the member was shaken in that cycle.
        stalled: (B,) members stopped because their packing fraction stopped rising.
        frames: (C, B, N, 3) positions after each cycle.
        sweeps: (C,) sweeps each cycle ran (the slowest member's passes, whole chunks).
    """

    run: run_lib.RunResult
    cycles: int
    amplitude: np.ndarray
    passes: np.ndarray
    lifted_energy: np.ndarray
    energy: np.ndarray
    packing_fraction: np.ndarray
    shaken: np.ndarray
    stalled: np.ndarray
    frames: np.ndarray
    sweeps: np.ndarray

    def records(self) -> list:
        """Per-cycle records as JSON-friendly dicts (one per cycle, lists over members)."""
        out = []
        for c in range(self.cycles):
            record = dict(cycle=c + 1, passes=self.passes[c].tolist(),
                          lifted_energy=[None if np.isnan(v) else float(v) for v in self.lifted_energy[c]],
                          energy=self.energy[c].tolist(),
                          bulk_packing_fraction=[None if np.isnan(v) else float(v)
                                                 for v in self.packing_fraction[c + 1]],
                          shaken=self.shaken[c].tolist())
            # undefined values (null in JSON) carry their reason
            if any(v is None for v in record["lifted_energy"]):
                record["lifted_energy_note"] = "null: the member had stopped (stalled) and was not lifted"
            if any(v is None for v in record["bulk_packing_fraction"]):
                record["bulk_packing_fraction_note"] = ("null: the bed is too thin for the bulk region "
                                                        "(3 d above the floor to 2 d below the top)")
            out.append(record)
        return out


_SHAKE_RECORDS = ("passes", "lifted_energy", "energy", "packing_fraction", "shaken", "frames", "sweeps")


def shake(ens: run_lib.Ensemble, *, amplitude=_SHAKE.amplitude, cycles: int = _SHAKE.cycles,
          passes: Optional[int] = _SHAKE.passes,
          criterion=_POUR.criterion, window=_POUR.window,
          tolerance=_POUR.tolerance, eps=_POUR.eps, fortran_mean=_POUR.fortran_mean,
          max_sweeps=_POUR.max_sweeps, stop_when_stalled: bool = _SHAKE.stop_when_stalled,
          min_rise: float = _SHAKE.min_rise, patience: int = _SHAKE.patience, chunk=None, progress=False,
          callback=None, resume=None,
          on_chunk=None, packing_options: Optional[dict] = None) -> ShakeResult:
    """Tap the packings: lift every active sphere by ``amplitude``, resettle, repeat.

    Args:
        ens: the ensemble (normally a poured bed).
        amplitude: lift per cycle [length], scalar or (B,); default each member's largest active
            diameter / 6 (the thesis: d/6 to d/3).
        cycles: maximum number of cycles.
        passes: a fixed number of passes per cycle (criterion ``"passes"``); default: settle with
            the pour rule (``criterion``, ``window``, ``tolerance``, ``eps``, ``max_sweeps``) per
            member, inside the scan.
        stop_when_stalled: also stop a member once its bulk packing fraction has risen by no more
            than ``min_rise`` for ``patience`` consecutive cycles (it is then frozen).
        chunk: sweeps per jitted chunk (as :func:`pour`).
        progress: progress bar per cycle.
        callback: ``callback(ens, done, infos_chunk, monitor_state)`` between chunks.
        resume, on_chunk: see the module docstring.
        packing_options: keyword arguments of :func:`hsjax.analysis.bulk_packing_fraction`.

    Raises:
        ValueError: for a scene with a ceiling (a lift needs a free top), without gravity or
            floor, or when ``stop_when_stalled`` is asked for a bed too thin for a bulk region.
    """
    scene = ens.scene
    if scene.has_ceiling:
        raise ValueError(f"shake: the scene has a ceiling at z = {float(scene.ceiling_height):g}; a shake "
                         "lifts every sphere rigidly and needs a free top (set ceiling = false)")
    if not scene.has_gravity or not scene.has_floor:
        raise ValueError("shake: the scene needs gravity = true and a floor (periodic z = false)")
    cycles = int(_check_int("cycles", cycles, low=1))
    patience = int(_check_int("patience", patience, low=1))
    if passes is not None:
        criterion, max_sweeps = "passes", int(_check_int("passes", passes, low=1))
    batch = ens.size
    act = np.asarray(ens.state.active)
    if amplitude is None:
        diam = np.asarray(ens.diameters, np.float64)
        amplitude = np.array([diam[b][act[b]].max() if act[b].any() else 0.0 for b in range(batch)]) / 6.0
    amplitude = np.broadcast_to(np.asarray(amplitude, np.float64), (batch,)).copy()
    if not np.all(np.isfinite(amplitude)) or np.any(amplitude <= 0):
        raise ValueError(f"amplitude: expected a finite lift > 0 [length], got {amplitude.tolist()}")
    monitor, _ = pour_monitor(scene, criterion=criterion, window=window, tolerance=tolerance, eps=eps,
                              fortran_mean=fortran_mean, max_sweeps=max_sweeps, batch=batch)
    if chunk is None:
        chunk = _default_chunk(criterion, window, max_sweeps)
    cap = int(np.max(max_sweeps))
    packing_options = dict(packing_options or {})
    gravity = member_gravity(ens)
    lift_energy = gravity * amplitude * np.sum(np.where(act, np.asarray(ens.weights, np.float64), 0.0), axis=1)

    if resume is None:
        records = {k: [] for k in _SHAKE_RECORDS}
        phi0 = member_packing_fractions(ens, **packing_options)
        stalled = np.zeros(batch, bool)
        flat_count = np.zeros(batch, np.int64)
        cycle, inner = 0, None
    else:
        records = {k: [np.asarray(v) for v in resume["records"][k]] for k in _SHAKE_RECORDS}
        phi0 = np.asarray(resume["phi0"], np.float64)
        stalled = np.asarray(resume["stalled"], bool).copy()
        flat_count = np.asarray(resume["flat_count"], np.int64).copy()
        cycle, inner = int(resume["cycle"]), resume
    if stop_when_stalled and np.any(np.isnan(phi0)):
        raise ValueError("shake: stop_when_stalled needs a bulk packing fraction, but the bed of member(s) "
                         f"{np.nonzero(np.isnan(phi0))[0].tolist()} is too thin for a bulk region "
                         "(3 d above the floor to 2 d below the top); shake a fixed number of cycles")
    runs = []

    def position(c, done, m, lifted):
        return dict(cycle=c, sweep=int(done), monitor=_numpy_tree(m), lifted_energy=lifted,
                    records={k: [np.asarray(v) for v in vs] for k, vs in records.items()},
                    phi0=phi0, stalled=stalled.copy(), flat_count=flat_count.copy())

    while cycle < cycles and not stalled.all():
        if inner is not None:
            mstate, start = _monitor_from(inner["monitor"], scene), int(inner["sweep"])
            lifted_energy = np.asarray(inner["lifted_energy"], np.float64)
            inner = None
        else:
            # e(1): the energy after the lift (the lift itself happens inside the first sweep)
            lifted_energy = member_energies(ens) + np.where(stalled, 0.0, lift_energy)
            _, mstate = pour_monitor(scene, criterion=criterion, window=window, tolerance=tolerance,
                                     eps=eps, fortran_mean=fortran_mean, max_sweeps=max_sweeps,
                                     initial_energy=lifted_energy, batch=batch,
                                     num_spheres=_active_counts(ens), converged=stalled)
            start = 0
        shaken = ~stalled
        lift_now = np.where(shaken, amplitude, 0.0)

        # bound now (defaults): the frozen mask is copied, as the loop goes on changing `stalled`;
        # `ens` is this cycle's, as run_sweeps calls table_fn before the loop moves on
        def table_fn(first, length, lift_now=lift_now, frozen=stalled.copy()):  # noqa: B008
            lift = np.zeros((length, batch))
            if first == 0:
                lift[0] = lift_now
            return run_lib.member_table(ens, length, lift=lift,  # noqa: B023
                                        frozen=np.broadcast_to(frozen, (length, batch)))

        def hook(e, done, infos, m, c=cycle, lifted=lifted_energy):
            if callback is not None:
                callback(e, done, infos, m)
            if on_chunk is not None:
                on_chunk(e, infos, position(c, done, m, lifted))

        res = run_lib.run_sweeps(
            ens, cap, chunk=int(chunk), start=start, table_fn=table_fn, monitor=monitor,
            monitor_state=mstate, stop_fn=lambda m: bool(np.all(np.asarray(m.converged))),
            callback=hook, progress=progress, description=f"shake {cycle + 1}/{cycles}",
            postfix_fn=_converged_postfix)
        ens = res.ensemble
        runs.append(res)
        m = res.monitor_state
        phi = member_packing_fractions(ens, **packing_options)
        previous = phi0 if not records["packing_fraction"] else records["packing_fraction"][-1]
        records["passes"].append(np.where(shaken, np.asarray(m.passes), 0))
        records["lifted_energy"].append(np.where(shaken, lifted_energy, np.nan))
        records["energy"].append(member_energies(ens))
        records["packing_fraction"].append(phi)
        records["shaken"].append(shaken.copy())
        records["frames"].append(np.asarray(ens.state.positions))
        records["sweeps"].append(np.asarray(start + res.sweeps))
        if stop_when_stalled:
            flat = shaken & ~(phi - previous > min_rise)
            flat_count = np.where(flat, flat_count + 1, np.where(shaken, 0, flat_count))
            stalled = stalled | (flat_count >= patience)
        cycle += 1
    rec = {k: np.stack(v) if v else None for k, v in records.items()}
    n_cycles = len(records["passes"])
    empty = np.zeros((0, batch))
    return ShakeResult(
        run=merge_runs(runs, ens),
        cycles=n_cycles,
        amplitude=amplitude,
        passes=rec["passes"] if n_cycles else empty.astype(int),
        lifted_energy=rec["lifted_energy"] if n_cycles else empty,
        energy=rec["energy"] if n_cycles else empty,
        packing_fraction=np.concatenate([phi0[None], rec["packing_fraction"]]) if n_cycles else phi0[None],
        shaken=rec["shaken"] if n_cycles else empty.astype(bool),
        stalled=stalled,
        frames=rec["frames"] if n_cycles else np.zeros((0,) + tuple(ens.state.positions.shape)),
        sweeps=rec["sweeps"] if n_cycles else np.zeros(0, int),
    )


# ----------------------------------------------------------------------------- anneal
@dataclasses.dataclass
class AnnealResult:
    """Outcome of :func:`anneal`.

    Attributes:
        run: the :class:`~hsjax.run.RunResult` (this call's part).
        schedules: the K schedules.
        members: (B,) index of the schedule each member followed.
        temperatures: (S, B) the ``T*`` table the members ran.
    """

    run: run_lib.RunResult
    schedules: list
    members: np.ndarray
    temperatures: np.ndarray


def schedule_members(batch: int, num_schedules: int, members=None) -> np.ndarray:
    """(B,) schedule index of each member: equal consecutive groups unless ``members`` is given."""
    if members is not None:
        members = np.asarray(members)
        if members.shape != (batch,) or members.min() < 0 or members.max() >= num_schedules:
            raise ValueError(f"members: expected {batch} schedule indices in [0, {num_schedules})")
        return members.astype(np.int64)
    if batch % num_schedules:
        raise ValueError(f"schedules: {num_schedules} schedules need a number of members that is a multiple "
                         f"of {num_schedules} (replicas per schedule), got {batch} members")
    return np.repeat(np.arange(num_schedules), batch // num_schedules)


def anneal(ens: run_lib.Ensemble, schedules, *, members=None, chunk: int = _ANNEAL.chunk, progress=False,
           callback=None, resume=None, on_chunk=None) -> AnnealResult:
    """Run every member along its temperature schedule.

    Args:
        ens: the ensemble; its scene must be thermal (``thermal = true``) unless every T* is 0.
        schedules: one schedule (all members) or a list of K (member b follows
            ``schedules[members[b]]``; default K equal consecutive groups). Each is a
            :class:`~hsjax.schedules.Schedule`, a dict or a string (:func:`hsjax.schedules.parse`).
            All must have the same length.
        members: optional (B,) schedule index per member.
        chunk: sweeps per jitted chunk.
        progress, callback, resume, on_chunk: as :func:`pour`.

    Raises:
        ValueError: for an athermal scene with a T* > 0, or schedules of unequal lengths.
    """
    scene = ens.scene
    if isinstance(schedules, (schedules_lib.Schedule, str, dict)):
        schedules = [schedules]
    schedules = [schedules_lib.from_dict(s) for s in schedules]
    if not schedules:
        raise ValueError("schedules: expected at least one schedule")
    members = schedule_members(ens.size, len(schedules), members)
    table = schedules_lib.member_table(schedules, members)
    if not scene.thermal and np.any(table > 0):
        raise ValueError("anneal: the scene is athermal (compiled without acceptance randomness); build it "
                         "with thermal = true to run temperatures > 0 (and anneal down to T* = 0)")
    total = table.shape[0]
    start = 0 if resume is None else int(resume["sweep"])

    def table_fn(first, length):
        rows = np.minimum(np.arange(first, first + length), total - 1)
        return run_lib.member_table(ens, length, temperature=table[rows])

    def hook(e, done, infos, m):
        if callback is not None:
            callback(e, done, infos, m)
        if on_chunk is not None:
            on_chunk(e, infos, dict(sweep=int(done)))

    done_box = [start]

    def postfix(m, infos):
        done_box[0] += infos["accepted"].shape[0]
        row = table[min(done_box[0], total) - 1]
        return {"T*": f"{row.min():.3g}" + (f"..{row.max():.3g}" if row.max() > row.min() else "")}

    result = run_lib.run_sweeps(ens, total, chunk=int(chunk), start=start, table_fn=table_fn,
                                callback=hook, progress=progress, description="anneal",
                                postfix_fn=postfix)
    return AnnealResult(run=result, schedules=schedules, members=members, temperatures=table)


# ----------------------------------------------------------------------------- sample
# A sampling chunk is sized for throughput, not by ``every``: at least this many trial moves
# (members x spheres x sweeps), which amortises the host's round trip between chunks (tables,
# checks, copies: about a millisecond) even for one sphere, and its records held within
# SAMPLE_CHUNK_BYTES.
SAMPLE_CHUNK_TRIALS = 1 << 18
SAMPLE_CHUNK_BYTES = 64 << 20


def sample_chunks(ens, sweeps: int, every: int, equilibrate: int = 0):
    """``(equilibration chunk, sampling chunk)`` [sweeps] that :func:`sample` runs by default.

    The sampling chunk is a whole number of records (a multiple of ``every``) worth at least
    :data:`SAMPLE_CHUNK_TRIALS` trial moves, its records within :data:`SAMPLE_CHUNK_BYTES`, and no
    longer than the run needs; where a block of random numbers drawn ahead
    (:func:`hsjax.run.random_block`) spans several records, the chunk holds whole blocks. The
    equilibration chunk follows the same trial target, in whole blocks. A run longer than one
    chunk gets the same chunk whatever its length (one compilation for them all), and no chunk
    length changes a sample.
    """
    batch, n = ens.size, ens.scene.num_spheres
    target = -(-SAMPLE_CHUNK_TRIALS // (batch * n))  # sweeps
    record_bytes = batch * n * 3 * np.dtype(ens.scene.dtype).itemsize
    most = max(1, SAMPLE_CHUNK_BYTES // record_bytes)  # records
    block = run_lib.random_block(ens.scene, batch, target)  # sweeps
    per_block = max(1, block // every)  # records
    wanted = -(-target // every)  # records
    wanted = -(-wanted // per_block) * per_block  # in whole blocks
    if wanted > most:  # whole blocks within the memory budget, or as many records as it holds
        wanted = most // per_block * per_block if per_block <= most else most
    records = max(1, -(-int(sweeps) // every))
    return max(1, min(-(-target // block) * block, int(equilibrate))), every * min(wanted, records)


def _counter_padding(sweeps: int, block: int) -> int:
    """Frozen sweeps that fill the last of the ``block``-sweep blocks of a ``sweeps``-sweep phase."""
    return -int(sweeps) % int(block) if sweeps else 0


def _advance_counter(ens, sweeps: int):
    """The ensemble with its sweep counter (the position of every random number) ``sweeps`` on."""
    if not sweeps:
        return ens
    state = ens.state
    return dataclasses.replace(ens, state=state._replace(sweep=state.sweep + int(sweeps)))


def sample(ens: run_lib.Ensemble, sweeps: int, *, equilibrate: int = _SAMPLE.equilibrate,
           every: int = _SAMPLE.every, chunk: Optional[int] = _SAMPLE.chunk,
           progress=False, callback=None, resume=None, on_chunk=None):
    """Equilibrate, then record configurations every ``every`` sweeps.

    ``every`` says how often a configuration is recorded, not how often the host runs: each jitted
    chunk emits the positions after every ``every``-th of its sweeps (and the last sweep's), and
    its length is chosen for throughput (:func:`sample_chunks`) unless ``chunk`` is given. The
    samples are those at sweeps ``equilibrate + every, equilibrate + 2 every, ...`` and at
    ``equilibrate + sweeps``.

    The sweep counter, which positions every random number (:mod:`hsjax.rng`), advances over a
    whole number of blocks of ``min(every, equilibrate)`` sweeps while equilibrating and of
    ``every`` sweeps while sampling, the last block of each partly frozen: a fixed convention, so
    neither the samples nor the final state depend on the chunk length.

    Args:
        ens: the ensemble.
        sweeps: sweeps sampled (after the equilibration).
        equilibrate: sweeps run first, unrecorded.
        every: sweeps between recorded configurations.
        chunk: sweeps per jitted chunk, a multiple of ``every`` (None: sized for throughput by
            :func:`sample_chunks`); the equilibration runs in chunks of ``min(chunk, equilibrate)``.
        progress, callback, resume, on_chunk: as :func:`pour` (``callback`` and ``on_chunk`` are
            called after every chunk).

    Returns:
        ``(run_result, samples (B, S, N, 3) numpy, sample_sweeps (S,))``.
    """
    for name, value in (("sweeps", sweeps), ("equilibrate", equilibrate)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
            raise ValueError(f"{name}: expected an integer >= 0, got {value!r}")
    if isinstance(every, bool) or not isinstance(every, (int, np.integer)) or every < 1:
        raise ValueError(f"every: expected an integer >= 1, got {every!r}")
    every, sweeps, equilibrate = int(every), int(sweeps), int(equilibrate)
    if chunk is not None:
        if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1 or chunk % every:
            raise ValueError(f"chunk: expected a multiple of every = {every} (whole records per chunk), "
                             f"got {chunk!r}")
        eq_chunk, sample_chunk = min(int(chunk), max(equilibrate, 1)), int(chunk)
    else:
        eq_chunk, sample_chunk = sample_chunks(ens, sweeps, every, equilibrate)
    phase, start = 0, 0
    samples, sample_sweeps = [], []  # (B, k, N, 3) arrays, one per chunk; ints
    if resume is not None:
        phase, start = int(resume["phase"]), int(resume["sweep"])
        # a position written before the chunks held several records has one (B, N, 3) per record
        samples = [x if x.ndim == 4 else x[:, None] for x in map(np.asarray, resume["samples"])]
        sample_sweeps = [int(v) for v in np.asarray(resume["sample_sweeps"]).ravel()]

    def position(ph, done):
        # the list of the chunks' samples (references, not copies: each chunk makes new arrays)
        return dict(phase=ph, sweep=int(done), samples=list(samples),
                    sample_sweeps=np.asarray(sample_sweeps, np.int64))

    runs = []
    if equilibrate and phase == 0:
        def eq_hook(e, done, infos, m):
            if on_chunk is not None:
                on_chunk(e, infos, position(0, done))

        eq = run_lib.run_sweeps(ens, equilibrate, chunk=eq_chunk, start=start, callback=eq_hook,
                                progress=progress, description="equilibrate", surplus_advances_counter=False)
        ens = _advance_counter(eq.ensemble, _counter_padding(equilibrate, min(every, equilibrate)))
        runs.append(eq)
        start = 0
    phase = 1

    def record(positions, done):
        samples.append(np.ascontiguousarray(np.swapaxes(positions, 0, 1)))
        sample_sweeps.extend(int(equilibrate + d) for d in done)

    def hook(e, done, infos_chunk, mstate):
        if callback is not None:
            callback(e, done, infos_chunk, mstate)
        if on_chunk is not None:
            on_chunk(e, infos_chunk, position(1, done))

    result = run_lib.run_sweeps(ens, sweeps, chunk=sample_chunk, start=start, callback=hook,
                                progress=progress, description="sample", record_every=every,
                                record_fn=record, surplus_advances_counter=False)
    runs.append(result)
    final = _advance_counter(result.ensemble, _counter_padding(sweeps, every))
    result = merge_runs(runs, final)
    batch, n = ens.size, ens.scene.num_spheres
    stack = np.concatenate(samples, axis=1) if samples else np.zeros((batch, 0, n, 3))
    return result, stack, np.asarray(sample_sweeps)
