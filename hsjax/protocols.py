"""Protocols: pour (settle until converged) and sample (equilibrium sampling).

A pour runs the athermal (or any) dynamics until each member has settled. Convergence is tested
*inside* the jitted scan, per member, so a converged member is frozen from the next sweep on
(it stops changing) while the others go on, and each member reports its own pass count; the host
only stops the run when every member has converged (no data-dependent ``while_loop`` per member).

Two criteria:

* ``"plateau"`` (default): block means of the potential energy over windows of ``window`` sweeps;
  a member has converged when its block mean fell by less than ``tolerance`` per sphere (in units
  of ``m_ref g d_ref``, i.e. a mean centre drop of ``tolerance * d_ref``) from one window to the
  next. It certifies a plateau on a fixed time scale.
* ``"thesis"``: the thesis's running-mean ratio (seed-spec 4.2). With e(1) the energy before the
  first pass and e(p+1) after pass p, ``ebrp`` starts as the mean of e(1..20); after every 100th
  pass ``emean`` = the mean of e(1..p+1), ``ebrat = emean / ebrp``, ``ebrp = emean``; converged
  when ``|ebrat - 1| <= eps``. True means are used; ``fortran_mean=True`` reproduces the listing's
  biased SDEV mean (sum / (n - 1)) for exact replays. The criterion dilutes as 1/k^2 and does not
  certify a plateau (see the spec); it is here for fidelity.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import run as run_lib

__all__ = ["PourResult", "pour", "sample", "pour_monitor", "PourMonitorState"]


class PourMonitorState(NamedTuple):
    """Per-member convergence bookkeeping (each leaf has leading axis B)."""

    converged: jax.Array  # bool
    passes: jax.Array  # int32 passes run until convergence (or so far)
    block_sum: jax.Array
    block_count: jax.Array
    previous_block_mean: jax.Array  # NaN before the first full window
    cumulative_sum: jax.Array
    cumulative_count: jax.Array
    previous_ratio_mean: jax.Array  # thesis ebrp
    last_ratio: jax.Array  # thesis ebrat


def _init(batch, *, initial_energy, dtype):
    e0 = jnp.broadcast_to(jnp.asarray(initial_energy, dtype), (batch,))
    zero = jnp.zeros((batch,), dtype)
    return PourMonitorState(
        converged=jnp.zeros((batch,), bool),
        passes=jnp.zeros((batch,), jnp.int32),
        block_sum=zero,
        block_count=jnp.zeros((batch,), jnp.int32),
        previous_block_mean=jnp.full((batch,), jnp.nan, dtype),
        cumulative_sum=e0,
        cumulative_count=jnp.ones((batch,), jnp.int32),
        previous_ratio_mean=jnp.full((batch,), jnp.nan, dtype),
        last_ratio=jnp.full((batch,), jnp.nan, dtype),
    )


def _update(m: PourMonitorState, info, index, frozen_now, *, criterion, window, tolerance, eps,
            num_spheres, fortran_mean, max_sweeps):
    running = ~m.converged & ~frozen_now
    energy = info.potential_energy
    passes = m.passes + running.astype(jnp.int32)
    converged = m.converged
    if criterion == "plateau":
        block_sum = jnp.where(running, m.block_sum + energy, m.block_sum)
        block_count = m.block_count + running.astype(jnp.int32)
        full = running & (block_count == window)
        mean = block_sum / jnp.maximum(block_count, 1)
        drop = (m.previous_block_mean - mean) / num_spheres
        settled = full & (drop <= tolerance) & ~jnp.isnan(m.previous_block_mean)
        converged = converged | settled
        previous = jnp.where(full, mean, m.previous_block_mean)
        m = m._replace(block_sum=jnp.where(full, 0.0, block_sum),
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
        settled = check & (jnp.abs(ratio - 1.0) <= eps)
        converged = converged | settled
        m = m._replace(cumulative_sum=csum, cumulative_count=ccount,
                       previous_ratio_mean=jnp.where(check, mean, prev),
                       last_ratio=jnp.where(check, ratio, m.last_ratio))
    converged = converged | (passes >= max_sweeps)
    m = m._replace(converged=converged, passes=passes)
    return m, converged


def _frozen(m):
    return m.converged


def pour_monitor(scene, *, criterion="plateau", window=500, tolerance=2e-4, eps=1e-6,
                 fortran_mean=False, max_sweeps=100_000, initial_energy=None, batch=1):
    """Build the in-scan convergence monitor and its initial state."""
    if criterion not in ("plateau", "thesis"):
        raise ValueError(f"criterion: must be 'plateau' or 'thesis', got {criterion!r}")
    for name, value in (("window", window), ("max_sweeps", max_sweeps)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"{name}: expected an integer >= 1, got {value!r}")
    for name, value in (("tolerance", tolerance), ("eps", eps)):
        if not np.isfinite(value) or value < 0:
            raise ValueError(f"{name}: expected a finite number >= 0, got {value!r}")
    monitor = run_lib.Monitor(
        init=functools.partial(_init, initial_energy=0.0, dtype=scene.float_dtype),
        update=functools.partial(_update, criterion=criterion, window=int(window),
                                 tolerance=float(tolerance), eps=float(eps),
                                 num_spheres=float(scene.num_spheres), fortran_mean=bool(fortran_mean),
                                 max_sweeps=int(max_sweeps)),
        frozen=_frozen,
    )
    state = _init(batch, initial_energy=0.0 if initial_energy is None else initial_energy,
                  dtype=scene.float_dtype)
    return monitor, state


@dataclasses.dataclass
class PourResult:
    """Outcome of :func:`pour`.

    Attributes:
        run: the :class:`~hsjax.run.RunResult` (its ensemble holds the settled packings).
        passes: (B,) passes each member ran until it converged (or the cap).
        converged: (B,) whether the criterion (not the cap) ended the member's pour.
    """

    run: run_lib.RunResult
    passes: np.ndarray
    converged: np.ndarray


def pour(ens: run_lib.Ensemble, *, criterion="plateau", window=500, tolerance=2e-4, eps=1e-6,
         fortran_mean=False, max_sweeps=100_000, chunk=None, progress=False, callback=None,
         warmup=False) -> PourResult:
    """Settle every member until its convergence criterion fires (or ``max_sweeps``).

    Raises:
        ValueError: if the scene has no gravity or no floor (nothing to settle onto).
    """
    scene = ens.scene
    if not scene.has_gravity or not scene.has_floor:
        raise ValueError("pour: the scene needs gravity = true and a floor (periodic z = false)")
    batch = ens.size
    from .metropolis import potential_energy

    e0 = jax.vmap(lambda p, a, w: potential_energy(scene, p, a, w, scene.gravity_strength))(
        ens.state.positions, ens.state.active, ens.weights)
    monitor, mstate = pour_monitor(scene, criterion=criterion, window=window, tolerance=tolerance,
                                   eps=eps, fortran_mean=fortran_mean, max_sweeps=max_sweeps,
                                   initial_energy=e0, batch=batch)
    if chunk is None:
        chunk = int(window) if criterion == "plateau" else 500
    result = run_lib.run_sweeps(
        ens, int(max_sweeps), chunk=chunk, monitor=monitor, monitor_state=mstate,
        stop_fn=lambda m: bool(np.all(np.asarray(m.converged))), callback=callback,
        progress=progress, description="pour", warmup=warmup)
    m = result.monitor_state
    passes = np.asarray(m.passes)
    converged = np.asarray(m.converged) & (passes < max_sweeps)
    return PourResult(run=result, passes=passes, converged=converged)


def sample(ens: run_lib.Ensemble, sweeps: int, *, equilibrate: int = 0, every: int = 100,
           progress=False, callback=None):
    """Equilibrate, then record configurations every ``every`` sweeps.

    Returns:
        ``(run_result, samples (B, S, N, 3) numpy, sample_sweeps (S,))``.
    """
    for name, value in (("sweeps", sweeps), ("equilibrate", equilibrate)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
            raise ValueError(f"{name}: expected an integer >= 0, got {value!r}")
    if isinstance(every, bool) or not isinstance(every, (int, np.integer)) or every < 1:
        raise ValueError(f"every: expected an integer >= 1, got {every!r}")
    infos = []
    if equilibrate:
        eq = run_lib.run_sweeps(ens, int(equilibrate), chunk=min(int(every), int(equilibrate)) if every <= equilibrate else int(equilibrate),
                                progress=progress, description="equilibrate")
        ens = eq.ensemble
        infos.append(eq)
    samples, sample_sweeps = [], []

    def record(e, done, infos_chunk, mstate):
        samples.append(np.asarray(e.state.positions))
        sample_sweeps.append(int(equilibrate) + done)
        if callback is not None:
            callback(e, done, infos_chunk, mstate)

    result = run_lib.run_sweeps(ens, int(sweeps), chunk=int(every), callback=record, progress=progress,
                                description="sample")
    if infos:
        result.infos = {k: np.concatenate([infos[0].infos[k], result.infos[k]]) for k in result.infos}
        result.wall_time += infos[0].wall_time
        result.trial_moves += infos[0].trial_moves
    stack = np.stack(samples, axis=1) if samples else np.zeros((ens.size, 0, ens.scene.num_spheres, 3))
    return result, stack, np.asarray(sample_sweeps)
