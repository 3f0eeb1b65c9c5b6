"""What the chunk-level profiles (``profile_draws.py``, ``profile_layout.py``) share: the user's
one-packing chunk on a settled thesis bed, builds of it traced with one piece of hsjax swapped,
and the float64 recheck of the bed a timed chunk ends with."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from hsjax import initial, run
from hsjax.scene import thesis_scene


def settled_thesis_chunk(members: int, settle: int, chunk: int):
    """``(scene, ens, chunk_fn)``: the thesis pour (N = 1000, d = 0.3, athermal, delta = 0.05) of
    ``members`` packings from random insertion (seeds 0..members-1), settled for ``settle``
    sweeps, and ``chunk_fn(state) -> state``, the chunk ``hsjax run`` executes
    (:func:`hsjax.run.chunk_body`: ``chunk`` sweeps, random numbers drawn ahead in blocks, list
    upkeep, per-sweep diagnostics), to be jitted by the caller."""
    scene = thesis_scene()
    starts = np.stack([np.asarray(initial.random_insertion(scene, k)) for k in range(members)])
    ens = run.run_sweeps(run.make_ensemble(scene, starts, seed=0), settle, chunk=500).ensemble
    table = run.member_table(ens, chunk)

    def chunk_fn(state):
        return run.chunk_body(scene, ens.order_key, ens.member_keys, state, table, ens.diameters, ens.weights,
                              None, jnp.int32(0), spec=ens.spec, cell_capacity=ens.cell_capacity,
                              independent_orders=ens.independent_orders, monitor=None)[0]

    return scene, ens, chunk_fn


def traced_with(module, name: str, value, fn):
    """``fn`` jitted, traced while ``module.name`` is ``value`` (the attribute is put back after
    tracing, so every other caller keeps hsjax's own)."""
    def wrapped(*args):
        original = getattr(module, name)
        setattr(module, name, value)
        try:
            return fn(*args)
        finally:
            setattr(module, name, original)
    return jax.jit(wrapped)


def check_beds(scene, positions) -> None:
    """Exit unless every member of ``positions`` (B, N, 3) has no overlapping pair, no centre
    outside the walls and no non-finite coordinate in a float64 recheck."""
    for member in np.asarray(positions):
        report = initial.check_configuration(scene, member)
        if report["overlaps"] or report["outside"] or report["nonfinite"]:
            raise SystemExit(f"the chunk's bed is not valid: {report}")
