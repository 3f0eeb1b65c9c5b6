"""Named random streams: every random draw is a pure function of (key, sweep, purpose).

Keys are never carried in the state. A sweep's randomness is derived as
``fold_in(fold_in(key, sweep), STREAM)``, so a restart from a checkpoint at sweep ``s`` draws
exactly what the uninterrupted run drew, and the trial displacements, the acceptance draws, the
visiting order, the checkerboard grid shift and colour order never share bits.

An ensemble has one *order key* (the sequential strategy's visiting order per sweep, shared by
all members; see :mod:`hsjax.metropolis` for why and what it implies) and one *member key* per
packing. :func:`ensemble_keys` derives both from one seed; running member ``b`` alone with
``(order_key, member_keys[b])`` reproduces it bit for bit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "STREAM_ORDER",
    "STREAM_TRIAL",
    "STREAM_ACCEPT",
    "STREAM_SHIFT",
    "STREAM_COLOUR",
    "STREAM_CELL_ORDER",
    "as_key",
    "stream",
    "ensemble_keys",
    "key_to_data",
    "data_to_key",
    "numpy_generator",
]

STREAM_ORDER, STREAM_TRIAL, STREAM_ACCEPT, STREAM_SHIFT, STREAM_COLOUR, STREAM_CELL_ORDER = range(6)
_ORDER_ROOT, _MEMBER_ROOT, _INIT_ROOT = 101, 102, 103


def as_key(seed_or_key) -> jax.Array:
    """A typed JAX key from an int seed or an existing key (typed or raw uint32 data)."""
    if isinstance(seed_or_key, (int, np.integer)):
        return jax.random.key(int(seed_or_key))
    key = jnp.asarray(seed_or_key) if not hasattr(seed_or_key, "dtype") else seed_or_key
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        return key
    return jax.random.wrap_key_data(jnp.asarray(key, jnp.uint32))


def stream(key: jax.Array, sweep, purpose: int) -> jax.Array:
    """The key of one purpose in one sweep."""
    return jax.random.fold_in(jax.random.fold_in(key, sweep), purpose)


def ensemble_keys(seed_or_key, num_members: int):
    """``(order_key, member_keys (B,), init_keys (B,))`` for an ensemble of ``num_members``."""
    root = as_key(seed_or_key)
    order_key = jax.random.fold_in(root, _ORDER_ROOT)
    member_keys = jax.random.split(jax.random.fold_in(root, _MEMBER_ROOT), num_members)
    init_keys = jax.random.split(jax.random.fold_in(root, _INIT_ROOT), num_members)
    return order_key, member_keys, init_keys


def key_to_data(key) -> np.ndarray:
    """Raw uint32 key data (orbax and npz cannot store typed keys)."""
    return np.asarray(jax.random.key_data(key))


def data_to_key(data) -> jax.Array:
    """Inverse of :func:`key_to_data`."""
    return jax.random.wrap_key_data(jnp.asarray(data, jnp.uint32))


def numpy_generator(key) -> np.random.Generator:
    """A NumPy generator seeded from a JAX key (host-side initial configurations)."""
    data = key_to_data(key).astype(np.uint64).ravel()
    return np.random.default_rng([int(v) for v in data])


def permutation(key, n: int) -> jax.Array:
    """A uniform random permutation of ``0..n-1`` (int32), fast on CPU.

    XLA:CPU sorts a single uint32 array about 5x faster than a key/value pair, so each round packs
    random high bits and the index in the low ``ceil(log2 n)`` bits of one uint32 and sorts that.
    Equal random parts would leave a pair in index order; composing rounds with independent keys
    (at least 3 log2(n) + 8 random bits in total, like ``jax.random.permutation``'s multiple
    rounds) makes such a bias negligible: each round resolves the previous round's ties at random.
    """
    index_bits = max(1, int(np.ceil(np.log2(max(n, 2)))))
    if index_bits > 24:
        return jax.random.permutation(key, n).astype(jnp.int32)
    random_bits = 32 - index_bits
    rounds = max(2, int(np.ceil((3 * index_bits + 8) / random_bits)))
    low_mask = jnp.uint32((1 << index_bits) - 1)
    iota = jnp.arange(n, dtype=jnp.uint32)
    result = jnp.arange(n, dtype=jnp.int32)
    for r in range(rounds):
        bits = jax.random.bits(jax.random.fold_in(key, r), (n,), jnp.uint32)
        packed = (bits & ~low_mask) | iota
        positions = (jnp.sort(packed) & low_mask).astype(jnp.int32)
        result = result[positions]
    return result
