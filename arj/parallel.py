"""Batch axes over several devices, through ``jax.sharding`` (layer 0: no arj imports above ``arj.config``).

arj scales past one device with JAX itself: a batch of independent items (sweep runs, live scenes) is laid
out along its leading axis over a 1-D ``Mesh`` with ``NamedSharding(mesh, P(axis))``, and the jitted, vmapped
programs that consume it are partitioned by XLA. The same code runs on one CPU, on every local GPU, or in a
multi-host job started with ``jax.distributed.initialize()`` (``jax.devices()`` then spans all hosts and
each process places its own shards). ``--xla_force_host_platform_device_count=N`` splits a CPU into N
devices, which is how the tests check that N devices give the numbers of one.

Layer 0 in docs/design.md's table: these helpers were ``arj.sweep``'s (layer 4) until the live phase
(``arj.imitation``, layer 3) needed them too; a lower layer may not import a higher one, so they moved here.
"""
from __future__ import annotations

import functools
from typing import Callable

import numpy as np

from arj.config import ConfigError

__all__ = ["select_devices", "make_mesh", "shard_leading", "pad_leading", "padded_size", "spans_devices",
           "commit_to_one_device", "take_rows", "head_rows", "add_batch_axis", "where_rows", "stack_trees",
           "concat_trees"]


def select_devices(devices=None) -> list:
    """``None`` or 0: every device (``jax.devices()``, all hosts); an int K >= 1: the first K; or a list of
    devices. ``ConfigError`` (a ``ValueError``) for a count this process cannot serve."""
    import jax

    alld = jax.devices()
    if devices is None or (isinstance(devices, int) and not isinstance(devices, bool) and devices == 0):
        return list(alld)
    if isinstance(devices, int) and not isinstance(devices, bool):
        if not 1 <= devices <= len(alld):
            raise ConfigError(f"devices={devices}: expected 1..{len(alld)}, or 0 for all (this process sees "
                              f"{len(alld)} {alld[0].platform} device(s))")
        return list(alld[:devices])
    devices = list(devices)
    if not devices:
        raise ConfigError("devices: expected at least one device")
    return devices


def make_mesh(devices=None, axis: str = "batch"):
    """A 1-D ``jax.sharding.Mesh`` with axis name ``axis`` over ``select_devices(devices)``."""
    from jax.sharding import Mesh

    return Mesh(np.asarray(select_devices(devices), dtype=object).reshape(-1), (axis,))


def shard_leading(mesh) -> Callable:
    """``put(tree) -> tree``: places every array of ``tree`` (leading axis B, B divisible by the mesh size)
    with ``NamedSharding(mesh, P(mesh.axis_names[0]))``, so each device holds B / n_devices items. Built with
    ``jax.make_array_from_callback`` from the host value (every process holds the whole array and places its
    own shards), so it works in multi-host jobs too. ``ValueError`` when B is not divisible (``pad_leading``)."""
    import jax
    from jax.sharding import NamedSharding, PartitionSpec as P

    sharding = NamedSharding(mesh, P(mesh.axis_names[0]))
    n = mesh.devices.size

    def one(x):
        x = np.asarray(x)
        if x.ndim == 0 or x.shape[0] % n:
            raise ValueError(f"leading axis of shape {x.shape} is not divisible by {n} devices: pad it first "
                             "(arj.parallel.pad_leading)")
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

    return lambda tree: jax.tree_util.tree_map(one, tree)


def padded_size(n_items: int, n_devices: int) -> int:
    """The smallest multiple of ``n_devices`` >= ``n_items`` (both >= 1)."""
    if n_items < 1 or n_devices < 1:
        raise ValueError(f"n_items={n_items!r}, n_devices={n_devices!r}: expected both >= 1")
    return -(-int(n_items) // int(n_devices)) * int(n_devices)


def pad_leading(x, size: int) -> np.ndarray:
    """numpy ``x`` [B, ...] padded to [size, ...] by repeating its last item (``size`` >= B >= 1); the padded
    items are computed and dropped, so they never change a real item's result."""
    x = np.asarray(x)
    if x.ndim == 0 or x.shape[0] < 1 or size < x.shape[0]:
        raise ValueError(f"x.shape={x.shape}, size={size!r}: expected a leading axis of 1..size items")
    if size == x.shape[0]:
        return x
    return np.concatenate([x, np.repeat(x[-1:], size - x.shape[0], axis=0)], axis=0)


def spans_devices(tree) -> bool:
    """Whether any array of the pytree ``tree`` is laid over more than one device (a sharded batch)."""
    import jax

    return any(len(getattr(getattr(a, "sharding", None), "device_set", ())) > 1 for a in jax.tree_util.tree_leaves(tree))


def commit_to_one_device(tree, like=None):
    """``tree`` (a pytree of arrays) committed to one device: the device of ``like``'s first array when given
    (e.g. an ``mjx.Model``), else of ``tree``'s first committed array, else ``jax.devices()[0]``. A ``tree``
    with an array laid over several devices is returned as it is (its layout is the caller's), and so is one
    being traced (inside ``jit`` / ``vmap`` placement is the outer program's).

    Why: a jitted program lowers to different code for committed and uncommitted inputs (sharding
    annotations), so the same call with arrays built on the host (uncommitted) and with arrays derived from a
    committed model (MJX commits ``put_model`` / ``make_data``) compiled twice."""
    import jax

    leaves = jax.tree_util.tree_leaves(tree)
    if not leaves:
        return tree
    if any(isinstance(a, jax.core.Tracer) for a in leaves):
        return tree
    if spans_devices(leaves):
        return tree
    refs = jax.tree_util.tree_leaves(like) if like is not None else \
        [a for a in leaves if isinstance(a, jax.Array) and a.committed]
    ref = next((a for a in refs if isinstance(a, jax.Array)), None)
    device = next(iter(ref.devices())) if ref is not None else jax.devices()[0]
    return jax.device_put(tree, device)


# ----------------------------------------------------------------------------------------------------------
# whole-pytree row operations, one compiled program per pytree
# ----------------------------------------------------------------------------------------------------------
# Outside jit, ``jax.tree_util.tree_map(lambda a: a[idx], tree)`` runs one eager op per array, and each new
# shape / dtype of an eager op is its own XLA compilation (~50 ms with its trace and lowering; an ``mjx.Data``
# holds ~100 arrays of different shapes). These helpers run the same ops inside one jitted program per pytree
# structure and shapes: the same values (indexing, slicing and selection are exact), committed inputs give
# committed outputs as the eager ops do.
@functools.cache
def _program(name: str):
    """The jitted pytree helper ``name`` (made on first use: this module does not import jax at import)."""
    import jax
    import jax.numpy as jnp

    def each(f, *trees):
        return jax.tree_util.tree_map(f, *trees)

    fns = {"take": (lambda tree, idx: each(lambda a: a[idx], tree), ()),
           "head": (lambda tree, k: each(lambda a: a[:k], tree), (1,)),
           "expand": (lambda tree: each(lambda a: a[None], tree), ()),
           "where": (lambda pick, a, b: each(lambda x, y: jnp.where(pick.reshape((-1,) + (1,) * (x.ndim - 1)), y, x),
                                             a, b), ()),
           "stack": (lambda trees: each(lambda *a: jnp.stack(a), *trees), ()),
           "concat": (lambda trees: each(lambda *a: jnp.concatenate(a), *trees), ())}
    fn, static = fns[name]
    return jax.jit(fn, static_argnums=static)


def _rows(tree, what: str) -> int:
    """The leading-axis length K shared by every array of ``tree``; ``ValueError`` naming ``what`` otherwise."""
    import jax

    shapes = [np.shape(a) for a in jax.tree_util.tree_leaves(tree)]
    if not shapes or any(len(sh) == 0 for sh in shapes) or len({sh[0] for sh in shapes}) != 1:
        raise ValueError(f"{what}: expected a pytree of arrays sharing one leading (batch) axis, got leading "
                         f"shapes {sorted({sh[:1] for sh in shapes})}")
    return int(shapes[0][0])


def take_rows(tree, idx):
    """Every array of ``tree`` (a pytree of arrays with a leading batch axis of length K) indexed ``a[idx]``
    along that axis: ``idx`` an int (the axis is dropped) or int[n] (rows in that order, repeats allowed), each
    in [-K, K) (``ValueError`` otherwise: JAX would clamp it silently). One compiled program per pytree structure
    and shapes."""
    n = _rows(tree, "take_rows tree")
    rows = np.asarray(idx)
    if rows.ndim > 1 or not np.issubdtype(rows.dtype, np.integer) or np.any((rows < -n) | (rows >= n)):
        raise ValueError(f"take_rows idx={idx!r}: expected an integer or 1-D integers in [-{n}, {n})")
    return _program("take")(tree, rows.astype(np.int32))


def head_rows(tree, k: int):
    """Every array of ``tree`` cut to its first ``k`` rows (``a[:k]``), ``k`` an integer in [0, K]. One compiled
    program per pytree and k."""
    n = _rows(tree, "head_rows tree")
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 0 <= k <= n:
        raise ValueError(f"head_rows k={k!r}: expected an integer in [0, {n}]")
    return _program("head")(tree, int(k))


def add_batch_axis(tree):
    """Every array of ``tree`` with a leading batch axis of one (``a[None]``). One compiled program per pytree."""
    return _program("expand")(tree)


def where_rows(pick, a, b):
    """Pytree ``b`` in the rows where ``pick`` bool[K] holds, else ``a`` (pytrees of one structure and shapes with
    leading axis K; ``ValueError`` for a ``pick`` of another shape or dtype). One compiled program per pytree."""
    n = _rows(a, "where_rows a")
    if not hasattr(pick, "reshape"):
        pick = np.asarray(pick)
    if tuple(pick.shape) != (n,) or pick.dtype != bool:
        raise ValueError(f"where_rows pick: shape {tuple(pick.shape)} dtype {pick.dtype}, expected bool[{n}]")
    return _program("where")(pick, a, b)


def stack_trees(trees):
    """The pytrees ``trees`` (a sequence of one structure and shapes) stacked along a new leading axis
    (``jnp.stack`` per array). One compiled program per count, structure and shapes."""
    return _program("stack")(list(trees))


def concat_trees(trees):
    """The pytrees ``trees`` (a sequence of one structure, shapes equal past the leading axis) concatenated along
    their leading axis (``jnp.concatenate`` per array). One compiled program per count, structure and shapes."""
    return _program("concat")(list(trees))
