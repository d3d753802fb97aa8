"""Batched physics: jitted, vmapped wrappers of the gripper controller over K live scenes of one model.

Physics is ``mjx.step`` (Euler, 5 ms timestep by default, ``GripperConfig.n_substeps`` substeps per
0.05 s control period) inside ``arj.sim.gripper.step``; here it is vmapped over scenes (a batched
``mjx.Data``, e.g. from ``arj.sim.scene.live_data``) and rolled out with ``lax.scan``. The scene is a
static argument (hashed by identity) and its ``mjx.Model`` a traced argument (``with_mjx_model``): the model's
numbers are inputs of the compiled program, not constants in it, so scenes of one structure (the same objects
and gripper in another workspace, with another camera) compile to the same program, and JAX's persistent
compilation cache (``arj.jaxcache``) serves the second one, in this process or a later one.
``replay_shapes`` / ``pad_scenes``: the padded batch sizes that let one compiled replay serve several K and T.
"""
from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from arj.parallel import spans_devices, take_rows
from arj.sim import gripper as _gr
from arj.sim.scene import on_model_device

__all__ = ["batched_step", "batched_rollout", "batched_move_to_pose", "make_batched_step", "MAX_VMAP", "max_vmap",
           "with_mjx_model", "model_for", "replay_shapes", "pad_scenes", "ACTION_ROWS_MULTIPLE", "MIN_SCENES"]

ACTION_ROWS_MULTIPLE = 1024  # replayed action sequences are padded to a multiple of this many rows (never executed;
# 28 KB): every demo of up to 51.2 s at 20 Hz -- the studies' single- and multi-step demos all -- shares one program
MIN_SCENES = 4             # smaller replay batches are padded to this many scenes (copies of the last one)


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


def with_mjx_model(scene, model):
    """``scene`` with its ``mjx_model`` replaced by ``model`` (e.g. the traced model argument inside a jitted
    function): the controller and ``mjx.step`` then read the model's arrays from ``model``, and the program
    compiled for one scene serves every scene of the same structure."""
    return dataclasses.replace(scene, mjx_model=model)


def model_for(scene, data):
    """``scene.mjx_model`` placed where ``data`` is: replicated over its devices when ``data`` is laid over
    several (a jitted call's arguments must share devices), else as it is."""
    if not spans_devices(data):
        return scene.mjx_model
    devices = sorted(jax.tree_util.tree_leaves(data)[0].sharding.device_set, key=lambda d: d.id)
    mesh = jax.sharding.Mesh(np.asarray(devices), ("devices",))
    return jax.device_put(scene.mjx_model, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))


def replay_shapes(k: int, t: int, data=None) -> tuple[int, int]:
    """``(k_pad, t_pad)``: the padded batch of a physics replay of ``k`` scenes and ``t`` action rows -- at
    least ``MIN_SCENES`` scenes (``k`` itself when larger, or when ``data`` is laid over several devices: their
    layout is kept) and ``t`` rounded up to a multiple of ``ACTION_ROWS_MULTIPLE`` (at least one row). The
    demo check (K = 1), small live batches and demos of similar length then share one compiled replay; a
    study's K scenes run unpadded."""
    for name, v, lo in (("k", k, 1), ("t", t, 0)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise ValueError(f"{name}={v!r}: expected an integer >= {lo} ({'scenes' if name == 'k' else 'action rows'})")
    k_pad = int(k) if (data is not None and spans_devices(data)) else max(int(k), MIN_SCENES)
    t_pad = max(1, -(-int(t) // ACTION_ROWS_MULTIPLE)) * ACTION_ROWS_MULTIPLE
    return k_pad, t_pad


def pad_scenes(tree, n: int):
    """The batched pytree ``tree`` (leading axis K) padded to ``n`` scenes by repeating its last scene."""
    k = int(jax.tree_util.tree_leaves(tree)[0].shape[0])
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not k <= n or k < 1:
        raise ValueError(f"n={n!r}: expected an integer >= the batch's {k} scenes (and at least one scene)")
    if k == n:
        return tree
    idx = np.minimum(np.arange(n), k - 1)
    return take_rows(tree, idx)


@partial(jax.jit, static_argnums=0)
def _bstep(scene, model, data, actions):
    scene = with_mjx_model(scene, model)
    return _chunked(lambda d, a: _gr.step(scene, d, a), max_vmap(), data, actions)


def batched_step(scene, data, actions):
    """One control period for K scenes: ``data`` batched mjx.Data [K], ``actions`` float[K, 7]. Returns the
    next batched mjx.Data. ValueError for a malformed action batch."""
    a = _gr.check_action(actions)
    if a.ndim != 2:
        raise ValueError(f"actions.shape={tuple(a.shape)}: expected (K, 7)")
    data, a = on_model_device(scene, (data, a))
    return _bstep(scene, model_for(scene, data), data, a)


@partial(jax.jit, static_argnums=0)
def _broll(scene, model, data, actions):
    scene = with_mjx_model(scene, model)
    return _chunked(lambda d, a: _gr.rollout(scene, d, a), max_vmap(), data, actions)


def batched_rollout(scene, data, actions):
    """Roll out ``actions`` float[K, T, 7] in K scenes (``data`` batched [K]). Returns ``(data, traj)`` as
    ``arj.sim.gripper.rollout`` with a leading K axis."""
    a = _gr.check_action(actions)
    if a.ndim != 3:
        raise ValueError(f"actions.shape={tuple(a.shape)}: expected (K, T, 7)")
    data, a = on_model_device(scene, (data, a))
    return _broll(scene, model_for(scene, data), data, a)


@partial(jax.jit, static_argnums=(0, 5))
def _bmove(scene, model, data, T_target, g, n_steps):
    scene = with_mjx_model(scene, model)
    return _chunked(lambda d, T: _gr.move_to_pose(scene, d, T, g, n_steps), max_vmap(), data, T_target)


def batched_move_to_pose(scene, data, T_target, g=0.0, n_steps: int = 40):
    """Pose-target move in K scenes: ``T_target`` float[K, 4, 4] ``T_world_ee``; ``n_steps`` control periods
    of ``arj.sim.gripper.move_to_pose``. Returns the batched mjx.Data."""
    T = jnp.asarray(T_target, jnp.float32)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"T_target.shape={tuple(T.shape)}: expected (K, 4, 4)")
    data, T, g = on_model_device(scene, (data, T, jnp.float32(g)))
    return _bmove(scene, model_for(scene, data), data, T, g, int(n_steps))


def make_batched_step(scene, chunk: int | None = None):
    """A jitted ``step(data[K], actions[K, 7]) -> data[K]`` closed over ``scene`` (no input checks), vmapped
    in chunks of at most ``chunk`` scenes (default ``max_vmap()``)."""
    chunk = max_vmap() if chunk is None else int(chunk)
    return jax.jit(lambda d, a: _chunked(lambda dd, aa: _gr.step(scene, dd, aa), chunk, d, a))
