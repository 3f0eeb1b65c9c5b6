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
    "threefry2x32",
    "bits",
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


_THREEFRY_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))


def threefry2x32(key0, key1, count_hi, count_lo):
    """The Threefry-2x32 block cipher, 20 rounds (Salmon et al. 2011): ``(out0, out1)`` uint32.

    Written with plain uint32 adds, rotations and XORs so that XLA:CPU fuses the 20 rounds into
    one vectorised loop; the same function as JAX's ``threefry2x32`` primitive, whose lowering ran
    3-4x slower on XLA:CPU for a vector of 1000 blocks (``experiments/profile_draws.py`` times both;
    ``tests/test_metropolis.py`` checks the bits against ``jax.random.bits``).
    """
    def rotl(x, r):
        return jax.lax.shift_left(x, jnp.uint32(r)) | jax.lax.shift_right_logical(x, jnp.uint32(32 - r))

    key2 = key0 ^ key1 ^ jnp.uint32(0x1BD11BDA)
    schedule = (key0, key1, key2)
    x0 = count_hi + key0
    x1 = count_lo + key1
    for block in range(5):
        for r in _THREEFRY_ROTATIONS[block % 2]:
            x0 = x0 + x1
            x1 = rotl(x1, r) ^ x0
        x0 = x0 + schedule[(block + 1) % 3]
        x1 = x1 + schedule[(block + 2) % 3] + jnp.uint32(block + 1)
    return x0, x1


def bits(key, shape) -> jax.Array:
    """uint32 random bits of ``shape``: bit for bit ``jax.random.bits(key, shape, jnp.uint32)``
    with JAX's default (partitionable) Threefry layout, computed by :func:`threefry2x32`.

    Word ``i`` of the flattened array is ``out0 ^ out1`` of the block whose counter is the 64-bit
    index ``i`` (high word 0 below 2^32 words). The streams therefore do not depend on the
    ``jax_threefry_partitionable`` setting of the calling program. Keys of another PRNG
    implementation fall back to ``jax.random.bits``.
    """
    shape = tuple(int(s) for s in shape)
    size = int(np.prod(shape, dtype=np.int64))
    if size >= 2**32 or "threefry" not in str(jax.random.key_impl(key)):
        return jax.random.bits(key, shape, jnp.uint32)
    data = jax.random.key_data(key)
    index = jax.lax.iota(jnp.uint32, size)
    out0, out1 = threefry2x32(data[0], data[1], jnp.zeros_like(index), index)
    return (out0 ^ out1).reshape(shape)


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
        random = bits(jax.random.fold_in(key, r), (n,))
        packed = (random & ~low_mask) | iota
        positions = (jnp.sort(packed) & low_mask).astype(jnp.int32)
        result = result[positions]
    return result
