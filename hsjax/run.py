"""The run driver: fixed-length jitted chunks of sweeps, a host loop between them.

A chunk is one jitted ``lax.scan`` over ``chunk`` sweeps of the whole ensemble. Its body rebuilds
the Verlet lists when needed, makes one sweep of every member and updates an optional per-member
*monitor* (for example a pour's convergence test, which freezes a member once it has settled, so
converged members stop changing while the rest go on). The body emits reduced per-sweep
observables (:class:`~hsjax.state.SweepInfo`), and configurations only when asked to record
them every E sweeps (``record_every``: a sample's records, made inside the scan, so a chunk holds
many of them). A long chunk of a small system draws the random numbers of a block of sweeps at
once, ahead of the sweeps (:func:`random_block`); the numbers, and so the trajectory, are the
same.

Between chunks the host:

* checks the error bits; on a neighbour or cell overflow it enlarges the capacity (a new static
  shape), rebuilds the list of the chunk's *start* state and reruns the chunk, so no neighbour is
  ever dropped from the physics;
* updates the progress bar, appends the trace, and calls the user's callback (checkpoints).

Every chunk has the same length, so a run compiles once per (scene statics, capacity); sweeps past
the requested total are run frozen (they change nothing).
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import math
import sys
import time
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import metropolis as mp
from . import neighbours as nbr_lib
from . import rng as rng_lib
from .state import (
    ERROR_CELL_OVERFLOW,
    ERROR_MAX_MOVE,
    ERROR_NEIGHBOUR_OVERFLOW,
    ERROR_NONFINITE,
    PackingState,
    SweepInfo,
    SweepParams,
    describe_error,
)

__all__ = [
    "Ensemble",
    "Monitor",
    "RunResult",
    "make_ensemble",
    "member_table",
    "reallocate",
    "params_table",
    "select_members",
    "run_chunk",
    "chunk_body",
    "register_sharded_runner",
    "run_sweeps",
    "TRACE_COUNTER",
]

OVERFLOW_BITS = ERROR_NEIGHBOUR_OVERFLOW | ERROR_CELL_OVERFLOW

# Incremented each time the chunk body is traced (tests assert no recompilation).
TRACE_COUNTER = {"chunk": 0}


@dataclasses.dataclass
class Ensemble:
    """Everything a run needs besides the protocol (host object, not a pytree).

    Attributes:
        scene: the :class:`~hsjax.scene.Scene`.
        state: batched :class:`PackingState` (leading axis B).
        spec: static :class:`~hsjax.neighbours.NeighbourSpec`.
        cell_capacity: static checkerboard cell capacity (0 for sequential).
        order_key: the ensemble's visiting-order key.
        member_keys: (B,) keys.
        diameters, weights: (B, N) per-member arrays.
        independent_orders: sequential strategy only: per-member visiting orders.
        defaults: optional per-member sweep parameters, a dict with any of ``temperature``,
            ``max_move``, ``gravity_strength`` mapping to (B,) arrays; they replace the scene's
            values in every table built by :func:`member_table` (padded size scans give each
            member its own ``delta``).
        sharding: ``None`` (one device), or the ``jax.sharding.NamedSharding`` of the member axis
            set by :func:`hsjax.parallel.shard_ensemble`; :func:`run_chunk` then runs each device's
            members in place (``shard_map``) and places each chunk's table with it.
    """

    scene: object
    state: PackingState
    spec: nbr_lib.NeighbourSpec
    cell_capacity: int
    order_key: jax.Array
    member_keys: jax.Array
    diameters: jax.Array
    weights: jax.Array
    independent_orders: bool = False
    defaults: Optional[dict] = None
    sharding: Optional[object] = None

    @property
    def size(self) -> int:
        return int(self.state.positions.shape[0])


def _build_lists(scene, positions, active, diameters, *, spec):
    return nbr_lib.build_batch(scene, positions, active, diameters, spec=spec)


def _ensemble_init(scene, positions, active, diameters, all_pairs=None):
    """:func:`hsjax.metropolis.ensemble_init` (the same module-level jitted list builder: it
    compiles once per scene statics, capacity and batch size, not once per ensemble)."""
    dtype = scene.float_dtype
    pos = jnp.asarray(positions, dtype)
    batch = pos.shape[0]
    if active is None:
        act = jnp.ones((batch, scene.num_spheres), bool)
    else:
        act = jnp.broadcast_to(jnp.asarray(active, bool), (batch, scene.num_spheres))
    diam = jnp.broadcast_to(jnp.asarray(diameters, dtype), (batch, scene.num_spheres))
    spec = nbr_lib.allocate(scene, np.asarray(pos), np.asarray(act), diameters=np.asarray(diam),
                            all_pairs=all_pairs)
    neighbours, error = _build_lists(scene, pos, act, diam, spec=spec)
    state = PackingState(positions=pos, active=act, neighbours=neighbours, reference_positions=pos,
                         sweep=jnp.zeros((batch,), jnp.int32), error=error)
    return state, spec


def make_ensemble(scene, positions, *, seed=0, active=None, order_key=None, member_keys=None,
                  diameters=None, masses=None, independent_orders=False, defaults=None,
                  all_pairs=None) -> Ensemble:
    """Build an :class:`Ensemble` from (B, N, 3) start positions.

    Args:
        scene: the scene.
        positions: (N, 3) or (B, N, 3) [length].
        seed: int seed or key; gives the order key and member keys (unless given explicitly).
        active: optional (B, N) mask of real (non-padding) spheres.
        order_key, member_keys: explicit keys (to rerun one member of an ensemble alone).
        diameters, masses: optional (B, N) per-member values (padded size scans).
        defaults: optional per-member sweep parameters (see :class:`Ensemble`).
        all_pairs: ``None`` (default: the scene's ``neighbour_list``; ``"auto"`` follows
            :func:`hsjax.neighbours.auto_all_pairs`), ``True`` or ``False`` to force the
            list-free kernel on or off (:func:`hsjax.neighbours.allocate`).
    """
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim == 2:
        pos = pos[None]
    n = scene.num_spheres
    if pos.ndim != 3 or pos.shape[1:] != (n, 3):
        raise ValueError(f"positions: expected shape (B, {n}, 3) or ({n}, 3), got {np.shape(positions)}")
    if not np.all(np.isfinite(pos)):
        raise ValueError("positions: every coordinate must be finite (no NaN or inf)")
    batch = pos.shape[0]
    if active is not None:
        act = np.asarray(active)
        if act.shape not in ((n,), (batch, n)):
            raise ValueError(f"active: expected shape ({batch}, {n}) or ({n},), got {act.shape}")
    d_max = scene.max_diameter
    for name, values in (("diameters", diameters), ("masses", masses)):
        if values is None:
            continue
        arr = np.asarray(values, dtype=np.float64)
        if arr.shape not in ((n,), (batch, n)):
            raise ValueError(f"{name}: expected shape ({batch}, {n}) or ({n},), got {arr.shape}")
        if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
            raise ValueError(f"{name}: every entry must be finite and > 0")
        if name == "diameters":
            if np.any(arr > d_max * (1 + 1e-6)):
                raise ValueError(f"diameters: per-member diameters must be <= the scene's largest "
                                 f"diameter {d_max:g} (the neighbour skin and cells are sized for it), "
                                 f"got {arr.max():g}")
            if scene.monodisperse and not np.allclose(arr, float(np.asarray(scene.diameters)[0])):
                raise ValueError("diameters: a monodisperse scene compiles one contact distance; build "
                                 "the scene with diameters=[...] (not all equal) to give members their "
                                 "own diameters")
    okey, mkeys, _ = rng_lib.ensemble_keys(seed, batch)
    if order_key is not None:
        okey = order_key
    if member_keys is not None:
        mkeys = jnp.asarray(member_keys)
        if mkeys.ndim == 0:
            mkeys = mkeys[None]
    d, w = mp.member_arrays(scene, batch, diameters, masses)
    state, spec = _ensemble_init(scene, pos, active, d, all_pairs)
    capacity = mp.checkerboard_capacity(scene, pos) if scene.strategy == "checkerboard" else 0
    ens = Ensemble(scene=scene, state=state, spec=spec, cell_capacity=capacity, order_key=okey,
                   member_keys=mkeys, diameters=d, weights=w, independent_orders=independent_orders)
    return dataclasses.replace(ens, defaults=_check_defaults(scene, batch, defaults, member_max_move(ens)))


def reallocate(ens: Ensemble, scene=None) -> Ensemble:
    """The ensemble under ``scene`` (default its own), its neighbour structure allocated and built
    anew from the current state: how a run continues with another neighbour kernel or skin.

    ``scene`` must hold the same physics, strategy and dtype (only the trajectory-neutral sampler
    options, :class:`hsjax.settings.SamplerOptions`, may differ). Positions, sweep counters, keys
    and per-member arrays are kept; the list is rebuilt from the current positions, which (like
    every rebuild, see :mod:`hsjax.neighbours`) changes no trajectory. The all-pairs kernel gets
    capacity 0 (no list).
    """
    scene = ens.scene if scene is None else scene
    state = ens.state
    spec = nbr_lib.allocate(scene, np.asarray(state.positions), np.asarray(state.active),
                            diameters=np.asarray(ens.diameters))
    neighbours, build_error = _build_lists(scene, state.positions, state.active, ens.diameters, spec=spec)
    state = state._replace(neighbours=neighbours, reference_positions=state.positions,
                           error=(state.error & ~OVERFLOW_BITS) | build_error)
    out = dataclasses.replace(ens, scene=scene, state=state, spec=spec)
    if out.defaults is not None:  # a thinner skin may no longer cover a member's own delta
        _check_defaults(scene, out.size, out.defaults, member_max_move(out))
    return out


def select_members(ens: Ensemble, members) -> Ensemble:
    """The sub-ensemble of the given members (same keys, state, sweep counters and lists).

    ``select_members(ens, [b])`` runs member ``b`` alone and reproduces it bit for bit (the
    sequential strategy's visiting order comes from the shared order key). The sub-ensemble is
    not sharded (``sharding=None``); :func:`hsjax.parallel.shard_ensemble` places it again.
    """
    idx = np.atleast_1d(np.asarray(members, np.int64))
    take = lambda v: jnp.asarray(v)[idx]  # noqa: E731
    defaults = None if ens.defaults is None else {k: np.asarray(v)[idx] for k, v in ens.defaults.items()}
    return dataclasses.replace(ens, state=jax.tree_util.tree_map(take, ens.state),
                               member_keys=take(ens.member_keys), diameters=take(ens.diameters),
                               weights=take(ens.weights), defaults=defaults, sharding=None)


# A prefix for progress-bar descriptions, set per thread by callers that run several jobs at
# once (a grouped size scan runs one job per system in a thread pool: "N=1000 pour").
_PROGRESS_LABEL = contextvars.ContextVar("hsjax_progress_label", default="")


@contextlib.contextmanager
def progress_label(prefix: str):
    """Prefix every progress bar started in this context (this thread) with ``prefix``."""
    token = _PROGRESS_LABEL.set(str(prefix))
    try:
        yield
    finally:
        _PROGRESS_LABEL.reset(token)


DEFAULT_KEYS = ("temperature", "max_move", "gravity_strength")


def member_max_move(ens: Ensemble) -> np.ndarray:
    """(B,) the largest ``delta`` each member's Verlet skin allows (the scene's ``max_move``,
    scaled like the member's skin when it has its own, smaller, diameters)."""
    scene = ens.scene
    if ens.spec.capacity == 0:  # all pairs: no list, no skin; the scene's own bound holds
        return np.full(ens.size, float(scene.max_move))
    diam = np.asarray(ens.diameters, np.float64)
    act = np.asarray(ens.state.active, bool)
    ratio = np.array([nbr_lib.member_skin_numpy(scene, d, a) for d, a in zip(diam, act)]) / scene.neighbour_skin
    return float(scene.max_move) * ratio


def _check_defaults(scene, batch, defaults, limits=None):
    if defaults is None:
        return None
    unknown = set(defaults) - set(DEFAULT_KEYS)
    if unknown:
        raise ValueError(f"defaults: unknown key(s) {sorted(unknown)}; allowed {list(DEFAULT_KEYS)}")
    out = {}
    for key, value in defaults.items():
        arr = np.broadcast_to(np.asarray(value, np.float64), (batch,))
        if not np.all(np.isfinite(arr)) or np.any(arr < 0):
            raise ValueError(f"defaults.{key}: expected finite values >= 0")
        out[key] = arr.copy()
    if "max_move" in out:
        limit = np.full(batch, float(scene.max_move)) if limits is None else np.asarray(limits, np.float64)
        bad = np.nonzero((out["max_move"] <= 0) | (out["max_move"] > limit * (1 + 1e-6)))[0]
        if bad.size:
            b = int(bad[0])
            raise ValueError(f"defaults.max_move: member {b}'s delta must be in (0, {limit[b]:g}], got "
                             f"{out['max_move'][b]:g} (the scene's max_move sized the neighbour skin; "
                             "a member with smaller diameters has a proportionally thinner skin)")
    return out


def member_table(ens: Ensemble, length: int, **columns) -> SweepParams:
    """A (length, B) table with the ensemble's per-member defaults, overridden by ``columns``.

    Each column may be a scalar, (B,), (length,) or (length, B) (see :func:`params_table`).
    """
    values = dict(ens.defaults or {})
    values.update({k: v for k, v in columns.items() if v is not None})
    return params_table(ens.scene, ens.size, length, **values)


def params_table(scene, batch: int, num_sweeps: int, *, temperature=None, max_move=None,
                 gravity_strength=None, lift=None, frozen=None) -> SweepParams:
    """A (num_sweeps, B) parameter table; each argument may be a scalar, (B,), (S,) or (S, B)."""
    dtype = scene.float_dtype

    def leaf(value, default, kind=dtype):
        value = default if value is None else value
        arr = jnp.asarray(value, kind)
        if arr.ndim == 1 and arr.shape[0] == num_sweeps and num_sweeps != batch:
            arr = arr[:, None]
        return jnp.broadcast_to(arr, (num_sweeps, batch)).astype(kind)

    return SweepParams(
        temperature=leaf(temperature, scene.temperature),
        max_move=leaf(max_move, scene.max_move),
        gravity_strength=leaf(gravity_strength, scene.gravity_strength),
        lift=leaf(lift, 0.0),
        frozen=leaf(frozen, False, bool),
    )


class Monitor(NamedTuple):
    """An in-scan per-member monitor (static functions; its state is a pytree with leading B).

    ``init(batch) -> monitor_state``;
    ``update(monitor_state, info, sweep_index, frozen_now) -> (monitor_state, frozen_next (B,))``;
    ``frozen(monitor_state) -> (B,) bool`` (members frozen at the start of a chunk).
    Monitors must be hashable (they are static arguments): build them from module-level functions
    and ``functools.partial`` with hashable arguments.
    """

    init: Callable
    update: Callable
    frozen: Callable


# Random numbers are drawn ahead for blocks of sweeps of at most RANDOM_BLOCK_TRIALS trial moves
# (members x spheres x sweeps; 1 MB per float32 array). Drawn in the sweep, the handful of numbers
# a small system needs cost more than its sweep (a threefry call and its fold_ins per sweep, for
# any size); drawn vectorised over a block they cost next to nothing: the sweep of one sphere x 4
# members is about 4x cheaper, of 64 x 4 about 2x (docs/speed.md). Drawing ahead about doubles
# the chunk's compile time, so only chunks of at least RANDOM_AHEAD_MIN_TRIALS trial moves do it
# (the sampling chunks of hsjax.protocols.sample are sized above it).
RANDOM_BLOCK_TRIALS = 1 << 16
RANDOM_AHEAD_MIN_TRIALS = 1 << 16


def random_block(scene, batch: int, sweeps: int, independent_orders: bool = False) -> int:
    """The most sweeps whose random numbers a chunk of ``sweeps`` sweeps of ``batch`` members
    draws at once (1: each sweep draws its own).

    Only the sequential strategy with a shared visiting order draws ahead
    (:func:`hsjax.metropolis.ensemble_randomness`); the numbers are the same either way.
    """
    trials = int(batch) * scene.num_spheres
    if scene.strategy != "sequential" or independent_orders or trials * int(sweeps) < RANDOM_AHEAD_MIN_TRIALS:
        return 1
    return max(1, RANDOM_BLOCK_TRIALS // trials)


def _divisor_at_most(n: int, cap: int) -> int:
    """The largest divisor of ``n`` that is ``<= cap`` (at least 1)."""
    for d in range(max(1, min(n, cap)), 0, -1):
        if n % d == 0:
            return d
    return 1


def _grouped_scan(f, carry, xs, size):
    """``lax.scan`` of ``f`` over consecutive groups of ``size`` along the leading axis of ``xs``
    (which it must divide); ``f`` sees xs with a leading axis of ``size``."""
    grouped = jax.tree_util.tree_map(lambda v: v.reshape((-1, size) + v.shape[1:]), xs)
    return jax.lax.scan(f, carry, grouped)


def _merge_leading(tree):
    """Merge the two leading axes of every leaf: (G, L, ...) -> (G L, ...)."""
    return jax.tree_util.tree_map(lambda v: v.reshape((-1,) + v.shape[2:]), tree)


def chunk_body(scene, order_key, member_keys, state, table, diameters, weights, monitor_state,
               start_index, *, spec, cell_capacity, independent_orders, monitor, record_every=None,
               draw_block=None):
    """One chunk of sweeps as nested ``lax.scan``s (traced; :func:`run_chunk` jits it, and
    :mod:`hsjax.parallel` runs the same body under ``shard_map``).

    Args:
        table: (S, B) :class:`SweepParams`, one row per sweep.
        record_every: ``None``, or E dividing S: also emit the positions after every E-th sweep
            of the chunk, (S / E, B, N, 3) [length].
        draw_block: the most sweeps whose random numbers are drawn at once (default
            :func:`random_block`; 1 draws them in each sweep). Any value gives the same
            trajectory.

    Returns:
        ``(state, monitor_state, infos)``: infos a :class:`SweepInfo` of (S, B) leaves, or with
        ``record_every`` the pair ``(infos, positions)``.
    """
    TRACE_COUNTER["chunk"] += 1
    batch = state.positions.shape[0]
    num = table.temperature.shape[0]
    if draw_block is None:
        draw_block = random_block(scene, batch, num, independent_orders)
    draw_block = max(1, int(draw_block))
    every = None if record_every is None else int(record_every)
    if every is not None and (every < 1 or num % every):
        raise ValueError(f"record_every: must divide the chunk's {num} sweeps, got {record_every!r}")

    def sweep(carry, x):
        st, mstate, frozen_mon = carry
        par, idx, randomness = x
        par = par._replace(frozen=par.frozen | frozen_mon)
        st, info = mp.ensemble_sweep(scene, spec, order_key, member_keys, st, par, diameters, weights,
                                     cell_capacity=cell_capacity, independent_orders=independent_orders,
                                     randomness=randomness)
        if monitor is not None:
            mstate, frozen_mon = monitor.update(mstate, info, idx, par.frozen)
        return (st, mstate, frozen_mon), info

    def draw_ahead(carry, xs):
        """xs with the random numbers of all its sweeps. Every sweep of a chunk advances the sweep
        counter by one (frozen ones too), so sweep j of xs draws with the counter at its start + j."""
        par, idx, _ = xs
        counter = carry[0].sweep[0] + jnp.arange(idx.shape[0], dtype=carry[0].sweep.dtype)
        randomness = jax.vmap(lambda c, m: mp.ensemble_randomness(scene, order_key, member_keys, c, m))(
            counter, par.max_move)
        return par, idx, randomness

    def in_blocks(carry, xs, size):
        """The sweeps of xs in blocks of ``size`` (dividing them), each block's random numbers drawn
        ahead (size 1: each sweep draws its own). Returns ``(carry, infos)``."""
        if size == 1:
            return jax.lax.scan(sweep, carry, xs)
        block = lambda c, x: jax.lax.scan(sweep, c, draw_ahead(c, x))  # noqa: E731
        if size == xs[1].shape[0]:
            return block(carry, xs)
        carry, infos = _grouped_scan(block, carry, xs, size)
        return carry, _merge_leading(infos)

    def then_record(run):
        """``run`` (sweeps), then emit the positions it ends with."""
        def body(carry, xs):
            carry, infos = run(carry, xs)
            return carry, (infos, carry[0].positions)
        return body

    frozen0 = jnp.zeros((batch,), bool)
    if monitor is not None:
        frozen0 = monitor.frozen(monitor_state)
    index = start_index + jnp.arange(num, dtype=jnp.int32)
    carry, xs = (state, monitor_state, frozen0), (table, index, None)
    if every is None:
        carry, infos = in_blocks(carry, xs, _divisor_at_most(num, draw_block))
    elif every <= draw_block:
        # a block of random numbers covers whole records: draw for the block, record every E sweeps
        size = every * _divisor_at_most(num // every, draw_block // every)

        def records_of_block(carry, xs):
            if size > 1:
                xs = draw_ahead(carry, xs)
            carry, (infos, positions) = _grouped_scan(
                then_record(lambda c, x: jax.lax.scan(sweep, c, x)), carry, xs, every)
            return carry, (_merge_leading(infos), positions)

        carry, (infos, positions) = _grouped_scan(records_of_block, carry, xs, size)
        infos, positions = _merge_leading(infos), _merge_leading(positions)
    else:
        # a record covers whole blocks of random numbers
        size = _divisor_at_most(every, draw_block)
        carry, (infos, positions) = _grouped_scan(then_record(lambda c, x: in_blocks(c, x, size)), carry, xs,
                                                  every)
        infos = _merge_leading(infos)
    state, monitor_state, _ = carry
    return state, monitor_state, (infos if every is None else (infos, positions))


_SHARDED_RUNNER = [None]  # set by register_sharded_runner


def register_sharded_runner(runner) -> None:
    """Set the function that runs a chunk of a sharded ensemble (``hsjax.parallel`` does, on
    import): ``runner(ens, table, monitor, monitor_state, start_index)``, and with
    ``record_every=E`` (a keyword, given only when recording) the chunk that also emits positions."""
    _SHARDED_RUNNER[0] = runner


_chunk_jit = jax.jit(chunk_body, static_argnames=("spec", "cell_capacity", "independent_orders", "monitor",
                                                  "record_every", "draw_block"))


def run_chunk(ens: Ensemble, table: SweepParams, monitor=None, monitor_state=None, start_index=0,
              record_every=None, draw_block=None):
    """Run one chunk (no host checks). Returns ``(state, monitor_state, infos (S, B))``, and with
    ``record_every`` (see :func:`chunk_body`) ``(state, monitor_state, infos, positions (S / E, B,
    N, 3))``."""
    if ens.sharding is not None:
        # only hsjax.parallel shards an ensemble, and it registers its runner when imported: this
        # module needs no import of it (parallel builds on run, not the reverse)
        if record_every is None:
            return _SHARDED_RUNNER[0](ens, table, monitor, monitor_state, start_index)
        state, mstate, (infos, positions) = _SHARDED_RUNNER[0](ens, table, monitor, monitor_state, start_index,
                                                               record_every=record_every)
        return state, mstate, infos, positions
    out = _chunk_jit(ens.scene, ens.order_key, ens.member_keys, ens.state, table, ens.diameters,
                     ens.weights, monitor_state, jnp.asarray(start_index, jnp.int32), spec=ens.spec,
                     cell_capacity=ens.cell_capacity, independent_orders=ens.independent_orders,
                     monitor=monitor, record_every=record_every, draw_block=draw_block)
    if record_every is None:
        return out
    state, mstate, (infos, positions) = out
    return state, mstate, infos, positions


@dataclasses.dataclass
class RunResult:
    """What :func:`run_sweeps` returns.

    Attributes:
        ensemble: the ensemble after the run (its ``state`` is the final state).
        infos: dict of per-sweep arrays, each (S, B): accepted, attempted, potential_energy,
            z_min, z_max, rebuilt.
        sweeps: sweeps run by this call (S; excludes a resumed run's ``start``).
        wall_time: seconds spent in chunks (compile excluded when ``warmup=True``).
        trial_moves: total trial moves attempted (active, non-frozen).
        reruns: chunks rerun after an overflow.
        monitor_state: the final monitor state (or None).
    """

    ensemble: Ensemble
    infos: dict
    sweeps: int
    wall_time: float
    trial_moves: int
    reruns: int
    monitor_state: object = None

    @property
    def trial_moves_per_second(self) -> float:
        return self.trial_moves / self.wall_time if self.wall_time > 0 else float("nan")


def _regrow(ens: Ensemble, error: int) -> Ensemble:
    """Bigger capacities after an overflow (:func:`hsjax.neighbours.regrow` for the lists; the
    checkerboard's cells here); the state is the chunk's unchanged start."""
    n = ens.scene.num_spheres
    spec, state = nbr_lib.regrow(ens.scene, ens.spec, ens.state, ens.diameters, error)
    cell_capacity = ens.cell_capacity
    if error & ERROR_CELL_OVERFLOW and ens.scene.strategy == "checkerboard":
        cell_capacity = min(n, int(math.ceil(cell_capacity * 1.5)) + 1)
    return dataclasses.replace(ens, state=state, spec=spec, cell_capacity=cell_capacity)


def run_sweeps(
    ens: Ensemble,
    num_sweeps: int,
    *,
    chunk: int = 200,
    table_fn: Optional[Callable[[int, int], SweepParams]] = None,
    start: int = 0,
    monitor: Optional[Monitor] = None,
    monitor_state=None,
    stop_fn: Optional[Callable] = None,
    callback: Optional[Callable] = None,
    progress: bool = False,
    description: str = "sweeps",
    warmup: bool = False,
    max_reruns: int = 20,
    postfix_fn: Optional[Callable] = None,
    record_every: Optional[int] = None,
    record_fn: Optional[Callable] = None,
    surplus_advances_counter: bool = True,
) -> RunResult:
    """Run ``num_sweeps`` sweeps of the ensemble in chunks of ``chunk``.

    Args:
        ens: the ensemble (not modified; the result holds the new one).
        num_sweeps: sweeps to run (rounded up to whole chunks; surplus sweeps are frozen).
        chunk: sweeps per jitted chunk (constant, so one compilation).
        table_fn: ``table_fn(start, length) -> SweepParams (length, B)``; default: the scene's
            values (or the ensemble's per-member ``defaults``) for every sweep.
        start: sweeps of this run already done (a resumed run): the loop starts there, so the
            tables and the trace continue where they stopped; the RNG stream continues from the
            state's own sweep counter. ``num_sweeps`` stays the run's total.
        monitor, monitor_state: optional in-scan monitor (see :class:`Monitor`).
        stop_fn: ``stop_fn(monitor_state) -> bool`` checked between chunks to end early (and
            before the first chunk, so a resumed run that had already stopped runs nothing).
        callback: ``callback(ens, done, infos_chunk, monitor_state)`` between chunks.
        progress: show a tqdm progress bar on stderr.
        warmup: compile on a throw-away copy first so ``wall_time`` excludes compilation.
        postfix_fn: ``postfix_fn(monitor_state, infos_chunk) -> dict`` of extra progress-bar
            fields (for example members converged).
        record_every: record configurations from inside the chunks: the positions after every
            ``record_every``-th sweep of each chunk (``chunk`` must be a multiple of it), and
            after the run's last sweep.
        record_fn: ``record_fn(positions (k, B, N, 3) numpy [length], sweeps (k,))`` with each
            chunk's records (``sweeps`` counts from this run's sweep 0, like ``done``), called
            before ``callback``.
        surplus_advances_counter: the frozen sweeps past ``num_sweeps`` that fill the last chunk
            advance the sweep counter, hence every later random number, like real sweeps (the
            default, as every protocol has always run); ``False`` winds the counter back to the
            sweeps asked for, so that what follows does not depend on the chunk length.

    Raises:
        RuntimeError: on a non-finite coordinate, or overflow persisting after ``max_reruns``.
    """
    if isinstance(num_sweeps, bool) or not isinstance(num_sweeps, (int, np.integer)) or num_sweeps < 0:
        raise ValueError(f"num_sweeps: expected an integer >= 0, got {num_sweeps!r}")
    if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise ValueError(f"chunk: expected an integer >= 1, got {chunk!r}")
    if isinstance(start, bool) or not isinstance(start, (int, np.integer)) or not 0 <= start <= num_sweeps:
        raise ValueError(f"start: expected an integer in [0, num_sweeps = {num_sweeps}], got {start!r}")
    if record_fn is not None and record_every is None:
        raise ValueError("record_fn: records need record_every (the sweeps between them)")
    if record_every is not None:
        if isinstance(record_every, bool) or not isinstance(record_every, (int, np.integer)) or record_every < 1:
            raise ValueError(f"record_every: expected an integer >= 1, got {record_every!r}")
        if chunk % record_every:
            raise ValueError(f"chunk: must be a multiple of record_every = {record_every}, got {chunk}")
        record_every = int(record_every)
    first_sweep = int(start)
    scene = ens.scene
    batch = ens.size
    if table_fn is None:
        def table_fn(first, length):
            return member_table(ens, length)
    if monitor is not None and monitor_state is None:
        monitor_state = monitor.init(batch)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=num_sweeps, initial=first_sweep, desc=_PROGRESS_LABEL.get() + description,
                   file=sys.stderr, leave=False,
                   disable=not sys.stderr.isatty() and progress != "always")
    done, reruns, wall, trials = first_sweep, 0, 0.0, 0
    collected = []
    if warmup and num_sweeps > done:
        table = table_fn(done, chunk)
        jax.block_until_ready(run_chunk(ens, table, monitor, monitor_state, done, record_every))
    # A resumed run whose monitor had already stopped it runs nothing (running a frozen chunk
    # would still advance the sweep counter and shift every later random number).
    stopped = stop_fn is not None and monitor_state is not None and bool(stop_fn(monitor_state))
    while done < num_sweeps and not stopped:
        length = chunk
        table = table_fn(done, length)
        if done + length > num_sweeps:
            surplus = jnp.arange(length) >= (num_sweeps - done)
            table = table._replace(frozen=table.frozen | surplus[:, None])
        tick = time.perf_counter()
        out = run_chunk(ens, table, monitor, monitor_state, done, record_every)
        state, new_mstate, infos = out[:3]
        error = int(np.bitwise_or.reduce(np.asarray(state.error)))
        elapsed = time.perf_counter() - tick
        if error & OVERFLOW_BITS:
            reruns += 1
            if reruns > max_reruns:
                raise RuntimeError(f"capacity overflow persists after {max_reruns} reallocations "
                                   f"({describe_error(error)})")
            ens = _regrow(ens, error)
            continue
        if error & ERROR_MAX_MOVE:
            bad = [int(b) for b in np.nonzero(np.asarray(state.error) & ERROR_MAX_MOVE)[0]]
            limits = member_max_move(ens)
            raise ValueError(f"max_move: a sweep table asked for a delta above the limit of member(s) "
                             f"{bad[:8]} (limits {[float(f'{limits[b]:.6g}') for b in bad[:8]]}): each "
                             "member's delta must satisfy 2 sqrt(3) delta < its neighbour skin")
        if error & ERROR_NONFINITE:
            raise RuntimeError("a non-finite coordinate appeared; this is a bug, please report it "
                               f"(scene {scene.to_dict()})")
        wall += elapsed
        keep = min(length, num_sweeps - done)
        if keep < length and not surplus_advances_counter:
            state = state._replace(sweep=state.sweep - (length - keep))
        ens = dataclasses.replace(ens, state=state)
        monitor_state = new_mstate
        infos_np = {k: np.asarray(v) for k, v in infos._asdict().items()}
        infos_np = {k: v[:keep] for k, v in infos_np.items()}
        if record_fn is not None:
            # the records whose sweeps began before the end; the last one may end in frozen
            # surplus sweeps, which change nothing: it is the configuration at num_sweeps
            kept = -(-keep // record_every)
            record_fn(np.asarray(out[3][:kept]),
                      done + np.minimum(record_every * np.arange(1, kept + 1), keep))
        trials += int(infos_np["attempted"].sum())
        collected.append(infos_np)
        done += keep
        if bar is not None:
            bar.update(keep)
            acc = infos_np["accepted"].sum() / max(1, infos_np["attempted"].sum())
            fields = dict(energy=f"{float(infos_np['potential_energy'][-1].mean()):.5g}",
                          acceptance=f"{acc:.3f}")
            if postfix_fn is not None:
                fields.update(postfix_fn(monitor_state, infos_np))
            bar.set_postfix(**fields)
        if callback is not None:
            callback(ens, done, infos_np, monitor_state)
        if stop_fn is not None and stop_fn(monitor_state):
            break
    if bar is not None:
        bar.close()
    if collected:
        infos_all = {k: np.concatenate([c[k] for c in collected]) for k in collected[0]}
    else:
        infos_all = {k: np.zeros((0, batch)) for k in SweepInfo._fields}
    return RunResult(ensemble=ens, infos=infos_all, sweeps=done - first_sweep, wall_time=wall, trial_moves=trials,
                     reruns=reruns, monitor_state=monitor_state)
