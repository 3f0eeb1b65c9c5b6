"""Ensembles across devices (one process) and across processes (a cluster).

Members of an ensemble never interact: a chunk of sweeps is the same program applied to each
member's state, keys and parameter column. So the member axis (the leading axis B of the state,
the member keys, diameters and weights, and axis 1 of the (length, B) sweep tables) is split into
contiguous blocks, one per device, and no data ever crosses between devices inside a chunk.

**One process, several devices.** :func:`shard_ensemble` places the member axis on a 1-D
``jax.sharding.Mesh`` with axis name ``"members"`` (``NamedSharding(mesh, P("members"))``) and
records that sharding on the ensemble (``Ensemble.sharding``). :func:`hsjax.run.run_chunk` then
runs :func:`run_chunk_sharded`: the unchanged chunk body (:func:`hsjax.run.chunk_body`) under
``jax.shard_map``, so each device runs the sweeps of its own B / D members, the outputs keep the
member sharding, and each chunk's table is placed with ``P(None, "members")`` before the call.
``shard_map`` rather than letting the compiler partition a plain ``jit``: the sequential kernel
addresses members through a flattened batch-minor array, the list rebuild scans over members and
takes ``any`` over them, and the sweep counter is read from member 0; an automatic partitioner
would gather all of that onto every device. Under ``shard_map`` those steps act on the device's
own block, which gives the same numbers: per-member results never depend on the other members
(the sequential visiting order comes from the shared order key and the sweep counter, which is
the same for every member). :func:`chunk_collectives` lists the cross-device operations of the
compiled chunk (the tests assert there are none).

**By default** (:func:`split_ensemble`, which the job runner :mod:`hsjax.jobs` applies to every
run when there is more than one local device) an ensemble of B members uses
``ceil(B / ceil(B / D))`` of the D local devices (as few as give the same members per device: B = 5
on 4 devices uses 3) and keeps its size B. When B is a multiple of that count it is
:func:`shard_ensemble`; otherwise the ensemble stays on the default device and every chunk is
padded with duplicates of the last member up to the next multiple, run sharded, and cut back to
the B real members (a copy of the state per chunk, against a chunk's worth of sweeps), so every
result, trace and checkpoint has B members whatever the device count.

For :func:`shard_ensemble` itself B must be a multiple of the device count. ``shard_ensemble(ens, pad=True)`` instead appends
*duplicates* of the last member up to the next multiple (``Ensemble.size`` grows; the real
members are ``0 .. B - 1`` and :func:`unshard_ensemble` drops the rest). Duplicates rather than
members with every sphere inactive: a duplicate behaves exactly like a real member, so it
converges when its original does and never delays a pour's stop, and no per-sphere quantity is
divided by zero active spheres (the pour's plateau test is per sphere).

**Several processes.** Each process runs its own block of the global ensemble with the ordinary
host loop (:func:`hsjax.run.run_sweeps`, which reads error bits and traces on the host between
chunks, so every array it touches must be addressable by the process), sharded over its local
devices; the results are gathered with ``jax.experimental.multihost_utils.process_allgather``
over JAX's distributed runtime (``jax.distributed.initialize``). :func:`process_members` assigns
the blocks, :func:`local_ensemble` cuts a process's block out of the global ensemble with
:func:`hsjax.run.select_members` (same keys, state and capacities, so every member is bit-identical
to the same member of a one-process run), and :func:`run_distributed` runs and gathers. Every
process gets the same number of member slots (the last blocks padded with duplicates as above),
because ``process_allgather`` needs equal shapes.

Capacity growth after an overflow happens per process (only the process whose member overflowed
reallocates); capacities never change a trajectory (see :mod:`hsjax.run`), but the ``rebuilt``
trace of the other members of that process can then differ from a one-process run.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from . import run as run_lib

__all__ = [
    "MEMBER_AXIS",
    "member_mesh",
    "shard_ensemble",
    "unshard_ensemble",
    "pad_members",
    "member_devices",
    "split_ensemble",
    "run_chunk_sharded",
    "chunk_collectives",
    "hlo_collectives",
    "process_members",
    "local_ensemble",
    "build_local_ensemble",
    "allgather_host",
    "gather_members",
    "DistributedRun",
    "run_distributed",
]

MEMBER_AXIS = "members"

# HLO operations that move data between devices; a member-parallel chunk should contain none.
COLLECTIVE_OPS = ("all-gather", "all-reduce", "all-to-all", "collective-permute", "reduce-scatter",
                  "collective-broadcast")


def member_mesh(devices: Optional[Sequence] = None) -> Mesh:
    """A 1-D mesh with axis ``"members"`` over ``devices``.

    Args:
        devices: the devices to use; default ``jax.local_devices()`` (in a one-process program the
            same as ``jax.devices()``; in a multi-process program a process can only drive its own).
    """
    devs = list(jax.local_devices() if devices is None else devices)
    if not devs:
        raise ValueError("devices: expected at least one device, got an empty sequence")
    if len(set(devs)) != len(devs):
        raise ValueError(f"devices: each device may appear only once, got {devs}")
    return Mesh(np.asarray(devs, dtype=object), (MEMBER_AXIS,))


def pad_members(ens: run_lib.Ensemble, size: int) -> run_lib.Ensemble:
    """``ens`` with duplicates of its last member appended up to ``size`` members (see module doc)."""
    batch = ens.size
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < batch:
        raise ValueError(f"size: expected an integer >= the ensemble size {batch}, got {size!r}")
    if size == batch:
        return ens
    index = np.concatenate([np.arange(batch), np.full(size - batch, batch - 1)])
    return run_lib.select_members(ens, index)


def member_devices(batch: int, devices: Optional[Sequence] = None) -> list:
    """The devices :func:`split_ensemble` spreads ``batch`` members over.

    The first ``ceil(B / ceil(B / D))`` of the D ``devices`` (default ``jax.local_devices()``): as
    many as keep the largest number of members per device, ``ceil(B / D)``, so no more padding
    duplicates run than needed (B = 3 on 2 devices: 2 devices, one duplicate; B = 5 on 4: 3
    devices, one duplicate; B = 1: one device).
    """
    if isinstance(batch, bool) or not isinstance(batch, (int, np.integer)) or batch < 1:
        raise ValueError(f"batch: expected an integer >= 1, got {batch!r}")
    devs = list(jax.local_devices() if devices is None else devices)
    if not devs:
        raise ValueError("devices: expected at least one device, got an empty sequence")
    per_device = math.ceil(batch / len(devs))
    return devs[: math.ceil(batch / per_device)]


def split_ensemble(ens: run_lib.Ensemble, devices: Optional[Sequence] = None) -> run_lib.Ensemble:
    """``ens`` set to run its members over :func:`member_devices` (see the module doc), size kept.

    Returns ``ens`` itself when it is already sharded or one device would run it all. When B is a
    multiple of the device count the result is :func:`shard_ensemble`; otherwise its arrays stay
    where they are, ``sharding`` names the member sharding of the padded ensemble, and
    :func:`run_chunk_sharded` pads each chunk with duplicates of the last member and cuts the
    outputs back to B (bit-identical to the one-device run, like every sharded run).
    """
    if ens.sharding is not None:
        return ens
    devs = member_devices(ens.size, devices)
    if len(devs) == 1:
        return ens
    if ens.size % len(devs) == 0:
        return shard_ensemble(ens, devs)
    members, _, _ = _member_shardings(member_mesh(devs))
    return dataclasses.replace(ens, sharding=members)


def _member_shardings(mesh):
    return (NamedSharding(mesh, P(MEMBER_AXIS)), NamedSharding(mesh, P(None, MEMBER_AXIS)),
            NamedSharding(mesh, P()))


def _check_members(tree, batch, name):
    for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        shape = np.shape(leaf)
        if len(shape) == 0 or shape[0] != batch:
            raise ValueError(f"{name}: every leaf must have the member axis B = {batch} first, got shape "
                             f"{shape} at {jax.tree_util.keystr(path)}")


def shard_ensemble(ens: run_lib.Ensemble, devices: Optional[Sequence] = None, *,
                   pad: bool = False) -> run_lib.Ensemble:
    """Place the member axis of ``ens`` over ``devices`` (default: all local devices).

    Args:
        ens: the ensemble (one device or already sharded; not modified).
        devices: devices of the 1-D ``"members"`` mesh (see :func:`member_mesh`).
        pad: if B is not a multiple of the device count, append duplicates of the last member up
            to the next multiple (real members stay ``0 .. B - 1``); otherwise that is an error.

    Returns:
        the ensemble with every per-member array placed with ``NamedSharding(mesh, P("members"))``
        (scene and order key replicated) and ``sharding`` set, so :func:`hsjax.run.run_sweeps` runs
        each device's members in place.

    Raises:
        ValueError: if B is not a multiple of the device count and ``pad`` is false.
    """
    mesh = member_mesh(devices)
    count = mesh.devices.size
    batch = ens.size
    if batch % count:
        if not pad:
            raise ValueError(f"ens: the ensemble size B = {batch} must be a multiple of the device count "
                             f"{count} (pass pad=True to append duplicate members up to "
                             f"{count * math.ceil(batch / count)}, or use a B that divides evenly)")
        ens = pad_members(ens, count * math.ceil(batch / count))
    members, _, replicated = _member_shardings(mesh)
    put = lambda tree: jax.device_put(tree, members)  # noqa: E731
    defaults = None if ens.defaults is None else {k: np.asarray(v) for k, v in ens.defaults.items()}
    return dataclasses.replace(ens, state=put(ens.state), member_keys=put(ens.member_keys),
                               diameters=put(ens.diameters), weights=put(ens.weights),
                               order_key=jax.device_put(ens.order_key, replicated), defaults=defaults,
                               sharding=members)


def unshard_ensemble(ens: run_lib.Ensemble, batch: Optional[int] = None) -> run_lib.Ensemble:
    """The first ``batch`` members (default: all) of a sharded ensemble, on the default device."""
    size = ens.size
    batch = size if batch is None else batch
    if isinstance(batch, bool) or not isinstance(batch, (int, np.integer)) or not 1 <= batch <= size:
        raise ValueError(f"batch: expected an integer in [1, {size}], got {batch!r}")
    sub = run_lib.select_members(ens, np.arange(batch))
    device = jax.devices()[0] if jax.process_count() == 1 else jax.local_devices()[0]
    put = lambda tree: jax.device_put(tree, device)  # noqa: E731
    return dataclasses.replace(sub, state=put(sub.state), member_keys=put(sub.member_keys),
                               diameters=put(sub.diameters), weights=put(sub.weights),
                               order_key=put(sub.order_key))


@functools.lru_cache(maxsize=None)
def _sharded_chunk(mesh, spec, cell_capacity, independent_orders, monitor, record_every=None):
    """One jitted ``shard_map`` of the chunk body per (mesh, statics)."""
    m, t, r = P(MEMBER_AXIS), P(None, MEMBER_AXIS), P()

    def local(scene, order_key, member_keys, state, table, diameters, weights, monitor_state, start_index):
        return run_lib.chunk_body(scene, order_key, member_keys, state, table, diameters, weights,
                                   monitor_state, start_index, spec=spec, cell_capacity=cell_capacity,
                                   independent_orders=independent_orders, monitor=monitor,
                                   record_every=record_every)

    # check_vma=False: the body is per-member code with no collectives; its scans mix
    # per-device carries with replicated constants, which the varying-axes check would reject.
    # With record_every the last output is (infos, positions (S / E, B, N, 3)): members on axis 1.
    mapped = jax.shard_map(local, mesh=mesh, in_specs=(r, r, m, m, t, m, m, m, r), out_specs=(m, m, t),
                           check_vma=False)
    return jax.jit(mapped)


def _sharded_arguments(ens, table, monitor_state, start_index):
    members, columns, replicated = _member_shardings(ens.sharding.mesh)
    batch = ens.size
    if monitor_state is not None:
        _check_members(monitor_state, batch, "monitor_state")
    put = jax.device_put
    return (put(ens.scene, replicated), put(ens.order_key, replicated), put(ens.member_keys, members),
            put(ens.state, members), put(table, columns), put(ens.diameters, members),
            put(ens.weights, members), None if monitor_state is None else put(monitor_state, members),
            put(jnp.asarray(start_index, jnp.int32), replicated))


def run_chunk_sharded(ens: run_lib.Ensemble, table, monitor=None, monitor_state=None, start_index=0,
                      record_every=None):
    """:func:`hsjax.run.run_chunk` of a sharded ensemble (``ens.sharding`` set).

    Places the (length, B) ``table`` with ``P(None, "members")``, the monitor state (every leaf
    with leading B) and, if they were moved (after a reallocation), the state and member arrays
    with ``P("members")`` (``device_put`` of an array already placed so is free), then runs each
    device's members. Returns ``(state, monitor_state, infos)`` sharded the same way; with
    ``record_every`` the last is ``(infos, positions)`` (:func:`hsjax.run.chunk_body`).

    An ensemble of :func:`split_ensemble` whose B is not a multiple of the device count is padded
    for the chunk with duplicates of its last member (:func:`pad_members`); the outputs are then its
    B real members, on the default device.
    """
    if ens.sharding is None:
        raise ValueError("ens: not sharded (ens.sharding is None); use hsjax.parallel.shard_ensemble")
    if np.shape(table.temperature)[1:] != (ens.size,):
        raise ValueError(f"table: expected (length, B = {ens.size}) leaves, got {np.shape(table.temperature)}")
    batch = ens.size
    padded, table, monitor_state = _padded_chunk(ens, table, monitor_state)
    fn = _sharded_chunk(ens.sharding.mesh, ens.spec, ens.cell_capacity, ens.independent_orders, monitor,
                        record_every)
    state, monitor_state, infos = fn(*_sharded_arguments(padded, table, monitor_state, start_index))
    if padded is ens:
        return state, monitor_state, infos
    # the real members back on the default device (the next chunk pads them again)
    device = jax.local_devices()[0]
    first = lambda tree, axis=0: jax.tree_util.tree_map(  # noqa: E731
        lambda x: jax.lax.slice_in_dim(jax.device_put(x, device), 0, batch, axis=axis), tree)
    if record_every is not None:  # (infos (S, B), positions (S / E, B, N, 3)): members on axis 1
        return first(state), first(monitor_state), (first(infos[0], axis=1), first(infos[1], axis=1))
    return first(state), first(monitor_state), first(infos, axis=1)


def _padded_chunk(ens: run_lib.Ensemble, table, monitor_state):
    """``(ens, table, monitor_state)`` of an ensemble whose B is not a multiple of its mesh (see
    :func:`split_ensemble`) padded with duplicates of the last member to the next multiple
    (unchanged when B divides evenly)."""
    batch, count = ens.size, ens.sharding.mesh.devices.size
    if batch % count == 0:
        return ens, table, monitor_state
    slots = count * math.ceil(batch / count)
    index = np.concatenate([np.arange(batch), np.full(slots - batch, batch - 1)])
    padded = dataclasses.replace(pad_members(ens, slots), sharding=ens.sharding)
    if monitor_state is not None:
        _check_members(monitor_state, batch, "monitor_state")
        monitor_state = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[index], monitor_state)
    return padded, jax.tree_util.tree_map(lambda x: jnp.asarray(x)[:, index], table), monitor_state


run_lib.register_sharded_runner(run_chunk_sharded)  # run.run_chunk dispatches sharded ensembles here


def chunk_collectives(ens: run_lib.Ensemble, length: int, monitor=None, monitor_state=None) -> list:
    """Cross-device operations in the compiled chunk of a sharded ensemble (HLO op names).

    Compiles (or reuses) the chunk for a ``length``-sweep default table and scans the optimised
    HLO for :data:`COLLECTIVE_OPS`; a member-parallel chunk gives ``[]``.
    """
    if ens.sharding is None:
        raise ValueError("ens: not sharded (ens.sharding is None); use hsjax.parallel.shard_ensemble")
    table = run_lib.member_table(ens, length)
    padded, table, monitor_state = _padded_chunk(ens, table, monitor_state)
    fn = _sharded_chunk(ens.sharding.mesh, ens.spec, ens.cell_capacity, ens.independent_orders, monitor)
    return hlo_collectives(fn.lower(*_sharded_arguments(padded, table, monitor_state, 0)).compile().as_text())


def hlo_collectives(text: str) -> list:
    """The :data:`COLLECTIVE_OPS` instructions (sync or async ``-start``) in HLO ``text``."""
    found = []
    for line in text.splitlines():
        for op in COLLECTIVE_OPS:
            if f" {op}(" in line or f" {op}-start(" in line:
                found.append(op)
    return found


# ----------------------------------------------------------------------------- several processes
def _process(process_index, process_count):
    index = jax.process_index() if process_index is None else int(process_index)
    count = jax.process_count() if process_count is None else int(process_count)
    if count < 1 or not 0 <= index < count:
        raise ValueError(f"process_index: expected an integer in [0, process_count = {count}), got {index}")
    return index, count


def process_members(batch: int, *, process_index: Optional[int] = None, process_count: Optional[int] = None,
                    local_device_count: Optional[int] = None):
    """The block of global members this process runs, and the member slots every process has.

    Every process has ``slots = L * ceil(B / (P L))`` slots (P processes, L local devices each,
    so the slots divide over the local devices and all processes gather equal shapes). Process
    ``p`` runs the real members ``p * slots .. min(B, (p + 1) * slots) - 1`` (possibly none);
    slot ``s`` of process ``p`` is global member ``p * slots + s`` when that is ``< B``.

    Args:
        batch: global ensemble size B >= 1.
        process_index, process_count: default from ``jax.process_index()`` / ``jax.process_count()``
            (JAX's distributed runtime).
        local_device_count: L, default ``jax.local_device_count()``.

    Returns:
        ``(members, slots)``: (k,) int64 global indices (k <= slots) and the slot count.
    """
    if isinstance(batch, bool) or not isinstance(batch, (int, np.integer)) or batch < 1:
        raise ValueError(f"batch: expected an integer >= 1, got {batch!r}")
    index, count = _process(process_index, process_count)
    local = jax.local_device_count() if local_device_count is None else int(local_device_count)
    if local < 1:
        raise ValueError(f"local_device_count: expected an integer >= 1, got {local_device_count!r}")
    slots = local * math.ceil(batch / (count * local))
    lo = min(batch, index * slots)
    hi = min(batch, (index + 1) * slots)
    return np.arange(lo, hi, dtype=np.int64), slots


def local_ensemble(ens: run_lib.Ensemble, *, devices: Optional[Sequence] = None,
                   process_index: Optional[int] = None, process_count: Optional[int] = None):
    """This process's block of the global ensemble ``ens``, padded and sharded over its devices.

    The block is cut with :func:`hsjax.run.select_members` (same keys, state, capacities), so each
    member's run is bit-identical to the same member of the one-process run. Slots past the real
    members hold duplicates of the block's last member (of the global last member for a process
    with no real member).

    Returns:
        ``(local, members)``: the sharded local ensemble (``slots`` members, see
        :func:`process_members`) and the (k,) global indices of its first k (real) members.
    """
    devs = list(jax.local_devices() if devices is None else devices)
    members, slots = process_members(ens.size, process_index=process_index, process_count=process_count,
                                     local_device_count=len(devs))
    index = _padded_index(members, slots, ens.size)
    return shard_ensemble(run_lib.select_members(ens, index), devs), members


def _padded_index(members, slots, batch):
    last = members[-1] if members.size else batch - 1
    return np.concatenate([members, np.full(slots - members.size, last, np.int64)])


def build_local_ensemble(scene, batch: int, seed, start_fn, *, devices: Optional[Sequence] = None,
                         process_index: Optional[int] = None, process_count: Optional[int] = None,
                         **make_options):
    """Build only this process's block of a ``batch``-member ensemble (no global ensemble needed).

    The keys are the global ensemble's (``rng.ensemble_keys(seed, batch)``, as
    :func:`hsjax.jobs.execute` makes them), sliced to the block, and only the block's start
    configurations are made, so a process never inserts the other processes' members. The
    capacities are allocated from the block's own starts; capacities never change a trajectory,
    so each member is still bit-identical to the same member of the one-process run.

    Args:
        scene: the scene; batch: global ensemble size B; seed: int seed or key.
        start_fn: ``start_fn(member, init_key) -> (N, 3)`` start of global member ``member``
            (for example ``lambda b, k: jobs.initial_positions(scene, spec.init, k)``).
        devices, process_index, process_count: as :func:`local_ensemble`.
        make_options: passed to :func:`hsjax.run.make_ensemble` (``defaults``, ``diameters``...
            must then already be the block's: (slots,) / (slots, N)).

    Returns:
        ``(local, members)`` as :func:`local_ensemble`.
    """
    from . import rng as rng_lib

    devs = list(jax.local_devices() if devices is None else devices)
    members, slots = process_members(batch, process_index=process_index, process_count=process_count,
                                     local_device_count=len(devs))
    order_key, member_keys, init_keys = rng_lib.ensemble_keys(seed, batch)
    index = _padded_index(members, slots, batch)
    made = {}
    for b in np.unique(index):
        made[int(b)] = np.asarray(start_fn(int(b), init_keys[int(b)]))
    starts = np.stack([made[int(b)] for b in index])
    ens = run_lib.make_ensemble(scene, starts, order_key=order_key, member_keys=member_keys[index],
                                **make_options)
    return shard_ensemble(ens, devs), members


def allgather_host(array) -> np.ndarray:
    """(P,) + shape: every process's ``array`` (same shape and dtype on all), bit-exact.

    Gathered as raw bytes: ``process_allgather`` goes through JAX arrays, which would turn
    float64 / int64 host data into 32-bit values when x64 is off.
    """
    from jax.experimental import multihost_utils

    leaf = np.ascontiguousarray(np.asarray(array))
    if leaf.dtype == object:
        raise ValueError("array: object arrays cannot be gathered")
    raw = np.frombuffer(leaf.tobytes(), np.uint8)
    if raw.size == 0:
        return np.zeros((jax.process_count(),) + leaf.shape, leaf.dtype)
    rows = np.asarray(multihost_utils.process_allgather(raw)).reshape(-1, raw.size)
    return np.stack([np.frombuffer(row.tobytes(), leaf.dtype).reshape(leaf.shape) for row in rows])


def gather_members(tree, batch: int, *, axis: int = 0, fill=None):
    """Gather every process's member slots into the global member order and drop the padding.

    Args:
        tree: a pytree of arrays whose axis ``axis`` is this process's ``slots`` member slots
            (:func:`process_members`); every process passes the same structure and shapes (except,
            with ``fill``, along axis 0).
        batch: global ensemble size B.
        axis: the member axis of every leaf.
        fill: ``None`` (shapes must agree), or a function ``fill(leaf, length) -> leaf`` that pads
            a leaf's axis 0 to ``length``, used when processes ran different numbers of sweeps.

    Returns:
        the same pytree with numpy leaves whose member axis has length B, in global order.
    """
    leaves, treedef = jax.tree_util.tree_flatten(jax.tree_util.tree_map(np.asarray, tree))
    if fill is not None and leaves:
        lengths = allgather_host(np.asarray([leaf.shape[0] for leaf in leaves], np.int64))
        longest = lengths.max(axis=0)
        leaves = [fill(leaf, int(n)) for leaf, n in zip(leaves, longest)]
    out = []
    for leaf in leaves:
        stacked = allgather_host(leaf)
        moved = np.moveaxis(stacked, 0, axis)  # member axis: (..., P, slots, ...)
        shape = moved.shape[:axis] + (moved.shape[axis] * moved.shape[axis + 1],) + moved.shape[axis + 2:]
        out.append(np.take(moved.reshape(shape), np.arange(batch), axis=axis))
    return jax.tree_util.tree_unflatten(treedef, out)


def _pad_trace(leaf, length):
    """Pad a (S, slots) trace to ``length`` sweeps the way a frozen member records them.

    Counts (accepted, attempted, rebuilt) are zero; energies and heights repeat the last row.
    """
    missing = length - leaf.shape[0]
    if missing <= 0:
        return leaf
    if leaf.dtype.kind in "biu" and leaf.shape[0]:
        return np.concatenate([leaf, np.zeros((missing,) + leaf.shape[1:], leaf.dtype)])
    if leaf.shape[0] == 0:
        return np.full((length,) + leaf.shape[1:], np.nan if leaf.dtype.kind == "f" else 0, leaf.dtype)
    return np.concatenate([leaf, np.repeat(leaf[-1:], missing, axis=0)])


class DistributedRun(NamedTuple):
    """What :func:`run_distributed` returns (global arrays on every process).

    Attributes:
        positions: (B, N, 3) final positions [length], global member order.
        active: (B, N) bool.
        sweep: (B,) int32 final sweep counters.
        infos: dict of (S, B) traces (:class:`~hsjax.state.SweepInfo` fields); a process that
            stopped early (``stop_fn``) is padded like a frozen member (see ``_pad_trace``).
        members: (k,) global indices this process ran.
        local: this process's :class:`~hsjax.run.RunResult` (its ensemble is sharded, padded).
    """

    positions: np.ndarray
    active: np.ndarray
    sweep: np.ndarray
    infos: dict
    members: np.ndarray
    local: run_lib.RunResult


def run_distributed(ens: run_lib.Ensemble, num_sweeps: int, *, devices: Optional[Sequence] = None,
                    **run_options) -> DistributedRun:
    """Run the global ensemble ``ens`` split over all processes, and gather the results.

    Call it on every process of an initialised JAX distributed runtime
    (``jax.distributed.initialize``; with one process it simply runs sharded over the local
    devices) with the same ``ens`` (same seed, start positions and options). Each process runs
    its block (:func:`local_ensemble`) with :func:`hsjax.run.run_sweeps` (``run_options`` are passed
    on; a ``table_fn`` gets the local block's B), then the final state and the traces are gathered.

    Returns:
        a :class:`DistributedRun`, identical on every process.
    """
    local, members = local_ensemble(ens, devices=devices)
    result = run_lib.run_sweeps(local, num_sweeps, **run_options)
    state = result.ensemble.state
    gathered = gather_members(dict(positions=state.positions, active=state.active, sweep=state.sweep),
                              ens.size)
    infos = gather_members(result.infos, ens.size, axis=1, fill=_pad_trace)
    return DistributedRun(positions=gathered["positions"], active=gathered["active"], sweep=gathered["sweep"],
                          infos=infos, members=members, local=result)
