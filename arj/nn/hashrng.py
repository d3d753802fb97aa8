"""Layer 0: a light, counter-based hash RNG that is cheap to compile inside ``jit`` / ``vmap`` / ``scan``.

``jax.random`` (threefry) is excellent but compiles slowly when it is drawn many times inside one big
jitted training program (a prototype of the 1D study spent 37 s compiling it). These functions derive
random bits from a key by a few integer multiply / xor-shift rounds (the "lowbias32" mixer of C. Wellons)
applied to a counter, so they lower to a handful of elementwise ops.

Keys: any of
* a typed JAX key (``jax.random.key(0)``) or a raw ``uint32[2]`` key (``jax.random.PRNGKey(0)``),
* a ``uint32[k]`` array (k != 2 is folded to 2 words).
Every function accepts them and ``as_key`` returns the canonical ``uint32[2]`` form. The same key always
gives the same numbers. This is NOT a cryptographic generator; its statistical quality is ample for weight
initialisation, data shuffling and dropout masks.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax._src import core as _jax_core  # trace_state_clean: whether bits runs outside every trace

__all__ = ["as_key", "split", "fold_in", "bits", "uniform", "normal", "bernoulli", "permutation", "key"]

_M1 = np.uint32(0x7FEB352D)
_M2 = np.uint32(0x846CA68B)
_GOLD = np.uint32(0x9E3779B9)
_C2 = np.uint32(0x85EBCA6B)


def _mix(x):
    """lowbias32: a bijective 32-bit integer mixer. ``x`` uint32 array -> uint32 array (same shape)."""
    x = x ^ (x >> 16)
    x = x * _M1
    x = x ^ (x >> 15)
    x = x * _M2
    return x ^ (x >> 16)


def key(seed: int) -> jax.Array:
    """A ``uint32[2]`` key from a Python int seed (any size; reduced modulo 2**64)."""
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed: expected an int, got {type(seed).__name__} {seed!r}")
    s = int(seed) % (1 << 64)
    return jnp.asarray([s & 0xFFFFFFFF, s >> 32], dtype=jnp.uint32)


def as_key(k) -> jax.Array:
    """Canonical ``uint32[2]`` key from a typed JAX key, a raw ``uint32[2]`` key or a ``uint32[k]`` array."""
    k = jnp.asarray(k) if not isinstance(k, jax.Array) else k
    if jax.dtypes.issubdtype(k.dtype, jax.dtypes.prng_key):
        if k.ndim != 0:
            raise ValueError(f"key: expected one key, got a key array of shape {k.shape}")
        k = jax.random.key_data(k)
    if k.ndim != 1 or k.shape[0] < 1:
        raise ValueError(f"key: expected a 1-D uint32 key, got shape {k.shape} dtype {k.dtype}")
    if not jnp.issubdtype(k.dtype, jnp.integer):
        raise ValueError(f"key: expected an integer key, got dtype {k.dtype}")
    k = k.astype(jnp.uint32)
    if k.shape[0] == 2:
        return k
    acc0, acc1 = jnp.uint32(0x243F6A88), jnp.uint32(0x13198A2E)
    for i in range(k.shape[0]):
        acc0 = _mix(acc0 ^ k[i])
        acc1 = _mix(acc1 + k[i] * _GOLD)
    return jnp.stack([acc0, acc1])


def _outside_traces(k) -> bool:
    """Whether ``k`` is a concrete array and no trace (``jit`` / ``vmap`` / ``grad``) is running."""
    if isinstance(k, jax.core.Tracer):
        return False
    clean = getattr(_jax_core, "trace_state_clean", None)
    return clean is not None and bool(clean())


def _hashed(k, fn):
    """``fn(k0, k1, xp)`` of the canonical key ``k``'s two words: outside ``jit`` / ``vmap`` in NumPy (``xp`` =
    numpy, the words uint32[1]; the same values, as uint32 arithmetic wraps alike, and no eager op to compile for
    each new shape), else in JAX. Returns a JAX array (on ``k``'s device when ``k`` is committed)."""
    if not _outside_traces(k):
        return fn(k[0], k[1], jnp)
    kw = np.asarray(k, np.uint32).reshape(2, 1)
    out = fn(kw[0], kw[1], np)
    return jax.device_put(out, k.sharding) if k.committed else jnp.asarray(out)


def split(k, num: int = 2) -> jax.Array:
    """``num`` new independent keys, ``uint32[num, 2]``."""
    def keys(k0, k1, xp):
        j = xp.arange(num, dtype=xp.uint32)
        a = _mix(_mix(k0 + _GOLD * (2 * j + 1)) ^ k1)
        b = _mix(_mix(k1 + _C2 * (2 * j + 2)) ^ _mix(k0))
        return xp.stack([a, b], axis=-1)

    return _hashed(as_key(k), keys)


def fold_in(k, data) -> jax.Array:
    """A new key from ``k`` and an integer (possibly traced) ``data``; ``uint32[2]``."""
    k = as_key(k)
    d = jnp.asarray(data).astype(jnp.uint32)
    a = _mix(k[0] ^ _mix(d + _GOLD))
    b = _mix(k[1] + _mix(d ^ _C2))
    return jnp.stack([a, b])


def bits(k, shape) -> jax.Array:
    """Random ``uint32`` array of ``shape``. For a fixed key the map counter -> bits is a bijection, so the
    values of one call are all distinct (used by ``permutation``). Outside ``jit`` / ``vmap`` the integer rounds
    run in NumPy (``_hashed``)."""
    shape = tuple(int(s) for s in shape)
    n = int(np.prod(shape)) if shape else 1

    def hashed(k0, k1, xp):
        c = xp.arange(n, dtype=xp.uint32)
        return _mix(_mix(c ^ _mix(k0 ^ np.uint32(0x5BD1E995))) + _mix(k1 + _GOLD)).reshape(shape)

    return _hashed(as_key(k), hashed)


def uniform(k, shape=(), dtype=jnp.float32, minval=0.0, maxval=1.0) -> jax.Array:
    """Uniform floats in the open interval (minval, maxval), of ``shape``."""
    u = ((bits(k, shape) >> 8).astype(jnp.float32) + 0.5) * np.float32(2.0 ** -24)
    return (minval + (maxval - minval) * u).astype(dtype)


def normal(k, shape=(), dtype=jnp.float32) -> jax.Array:
    """Standard normal floats of ``shape`` (Box-Muller on two hashed uniforms)."""
    k1, k2 = split(k, 2)
    u1 = uniform(k1, shape)
    u2 = uniform(k2, shape)
    return (jnp.sqrt(-2.0 * jnp.log(u1)) * jnp.cos(np.float32(2 * np.pi) * u2)).astype(dtype)


def bernoulli(k, p, shape=()) -> jax.Array:
    """Booleans of ``shape``, each True with probability ``p`` (scalar, possibly traced)."""
    return uniform(k, shape) < p


def permutation(k, n: int) -> jax.Array:
    """A uniformly random permutation of ``arange(n)`` (``int32[n]``), by sorting distinct hashed bits."""
    if int(n) < 1:
        raise ValueError(f"n: expected a positive length, got {n}")
    return jnp.argsort(bits(k, (int(n),))).astype(jnp.int32)
