"""Batched physics: jitted, vmapped wrappers of the gripper controller over K live scenes of one model.

Physics is ``mjx.step`` (Euler, 5 ms timestep by default, ``GripperConfig.n_substeps`` substeps per
0.05 s control period) inside ``arj.sim.gripper.step``; here it is vmapped over scenes (a batched
``mjx.Data``, e.g. from ``arj.sim.scene.live_data``) and rolled out with ``lax.scan``. The scene is a
static argument (hashed by identity), so each scene compiles once per batch shape; with JAX's persistent
compilation cache (``arj.jaxcache``) later processes reuse the compiled code.
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from arj.sim import gripper as _gr

__all__ = ["batched_step", "batched_rollout", "batched_move_to_pose", "make_batched_step", "MAX_VMAP", "max_vmap"]


MAX_VMAP = 128  # CPU: scenes per vmapped kernel; larger batches run as lax.map over chunks (see _chunked)
MAX_VMAP_ACCEL = 8192  # GPU/TPU: one kernel covers this many scenes (the CPU hang was not seen there)


def max_vmap() -> int:
    """Scenes per vmapped kernel on the default backend: ``MAX_VMAP`` (128) on CPU, where XLA hung at
    K >= 255, else ``MAX_VMAP_ACCEL`` (8192), so that a GPU batch runs as one wide kernel."""
    return MAX_VMAP if jax.default_backend() == "cpu" else MAX_VMAP_ACCEL


def _chunked(fn, chunk, *args):
    """``jax.vmap(fn)(*args)`` over the leading axis K, as ``lax.map`` over chunks of at most ``chunk``
    scenes (padding the last chunk by repeating scene 0). On the 2-core CPU, XLA hung (idle, never
    finishing) executing the vmapped control step at K = 255 and 256 while K <= 200 ran normally; chunks of
    128 keep every kernel at a batch size that works and cost nothing measurable."""
    k = jax.tree_util.tree_leaves(args)[0].shape[0]
    if k <= chunk:
        return jax.vmap(fn)(*args)
    n = -(-k // chunk)
    pad = n * chunk - k

    def split(x):
        if pad:
            x = jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad,) + x.shape[1:])], 0)
        return x.reshape((n, chunk) + x.shape[1:])

    out = jax.lax.map(lambda a: jax.vmap(fn)(*a), jax.tree_util.tree_map(split, args))
    return jax.tree_util.tree_map(lambda x: x.reshape((n * chunk,) + x.shape[2:])[:k], out)


@partial(jax.jit, static_argnums=0)
def _bstep(scene, data, actions):
    return _chunked(lambda d, a: _gr.step(scene, d, a), max_vmap(), data, actions)


def batched_step(scene, data, actions):
    """One control period for K scenes: ``data`` batched mjx.Data [K], ``actions`` float[K, 7]. Returns the
    next batched mjx.Data. ValueError for a malformed action batch."""
    a = _gr.check_action(actions)
    if a.ndim != 2:
        raise ValueError(f"actions.shape={tuple(a.shape)}: expected (K, 7)")
    return _bstep(scene, data, a)


@partial(jax.jit, static_argnums=0)
def _broll(scene, data, actions):
    return _chunked(lambda d, a: _gr.rollout(scene, d, a), max_vmap(), data, actions)


def batched_rollout(scene, data, actions):
    """Roll out ``actions`` float[K, T, 7] in K scenes (``data`` batched [K]). Returns ``(data, traj)`` as
    ``arj.sim.gripper.rollout`` with a leading K axis."""
    a = _gr.check_action(actions)
    if a.ndim != 3:
        raise ValueError(f"actions.shape={tuple(a.shape)}: expected (K, T, 7)")
    return _broll(scene, data, a)


@partial(jax.jit, static_argnums=(0, 4))
def _bmove(scene, data, T_target, g, n_steps):
    return _chunked(lambda d, T: _gr.move_to_pose(scene, d, T, g, n_steps), max_vmap(), data, T_target)


def batched_move_to_pose(scene, data, T_target, g=0.0, n_steps: int = 40):
    """Pose-target move in K scenes: ``T_target`` float[K, 4, 4] ``T_world_ee``; ``n_steps`` control periods
    of ``arj.sim.gripper.move_to_pose``. Returns the batched mjx.Data."""
    T = jnp.asarray(T_target, jnp.float32)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"T_target.shape={tuple(T.shape)}: expected (K, 4, 4)")
    return _bmove(scene, data, T, jnp.float32(g), int(n_steps))


def make_batched_step(scene, chunk: int | None = None):
    """A jitted ``step(data[K], actions[K, 7]) -> data[K]`` closed over ``scene`` (no input checks), vmapped
    in chunks of at most ``chunk`` scenes (default ``max_vmap()``)."""
    chunk = max_vmap() if chunk is None else int(chunk)
    return jax.jit(lambda d, a: _chunked(lambda dd, aa: _gr.step(scene, dd, aa), chunk, d, a))
