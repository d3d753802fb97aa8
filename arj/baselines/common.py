"""Shared pieces of the learned baselines (BC, C2F): planar pose offsets, wrist-camera observations with
randomised lighting, a batched MSE regression trainer, checkpoints, and the replay of the recorded
interaction from wherever a baseline left the gripper.

Planar poses. Every baseline acts at the known start height (0.5 m, gripper facing down, thesis 5.2.1), so a
gripper pose is ``facing_down(x, y, z, yaw)``. An *offset* from a current pose ``T_cur`` to a goal ``T_goal``
is ``[dx, dy, dyaw]``: the goal's position in the current END-EFFECTOR frame (m; EE x = finger-opening axis,
EE y = EE z x EE x, EE z = approach axis pointing down) and the WORLD yaw difference of the finger axes (rad,
CCW about +z, wrapped to (-pi, pi]). ``apply_offset(T_cur, planar_offset(T_cur, T_goal)) == T_goal`` for facing-down poses at the same
height.

Observations (thesis 5.2.1): the wrist camera's grayscale (flat-shaded luma times a Lambert term of a light
whose direction and intensity are randomised) and depth (m), each resized to 64 x 64 with antialiasing,
stacked as float32[..., 64, 64, 2] = (gray in [0, 1], depth in m; 0 = no reading, NaN / inf -> 0).

Interaction. As for align-and-repeat, the baselines only decide WHERE the interaction starts (the
bottleneck: the demo's start pose carried by the object's motion); the recorded interaction is then replayed
with physics by ``arj.imitation.live.replay`` and scored with the same checks (``arj.sim``).
"""
from __future__ import annotations

import dataclasses
import math
import time
from functools import partial
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from arj import optim, sim
from arj.config import field
from arj.geometry import einsum, matmul, pose_from_xyzrpy
from arj.imitation.live import LiveConfig, replay
from arj.io import load_pytree, save_pytree
from arj.nn import cnn_regressor, hashrng
from arj.progress import Progress
from arj.sim import camera as _cam
from arj.sim.scan import SCAN_MAX_DEPTH

__all__ = ["IMAGE_SIZE", "NOMINAL_LIGHT", "NetSettings", "TrainConfig", "Regressor", "planar_offset",
           "apply_offset", "planar_T", "bottleneck_poses", "random_start_poses", "random_lights", "observe",
           "make_net", "train_regressors", "predict", "member", "regressor_template", "save_regressor",
           "load_regressor", "replay_outcome",
           "Outcome", "clip_to_workspace"]

IMAGE_SIZE = 64
NOMINAL_LIGHT = (0.0, 0.0, -1.0)  # the scene's "sun", straight down; used at test time
CKPT_FMT = "arj.baselines.regressor"
CKPT_VERSION = 1


# ----------------------------------------------------------------------------------------------------------
# planar poses
# ----------------------------------------------------------------------------------------------------------
def _yaw(T):
    return jnp.arctan2(T[..., 1, 0], T[..., 0, 0])


def _wrap(a):
    return jnp.arctan2(jnp.sin(a), jnp.cos(a))


def planar_offset(T_cur, T_goal):
    """float32[..., 3] offset ``[dx, dy, dyaw]`` from ``T_cur`` to ``T_goal`` (float[..., 4, 4] TCP poses):
    the goal position in the current EE frame (x, y components, m) and the world-yaw difference of the
    finger axes (rad, wrapped). Broadcasts over leading axes."""
    T_cur = jnp.asarray(T_cur, jnp.float32)
    T_goal = jnp.asarray(T_goal, jnp.float32)
    d = T_goal[..., :3, 3] - T_cur[..., :3, 3]
    R = T_cur[..., :3, :3]
    local = einsum("...ji,...j->...i", R, d)
    return jnp.stack([local[..., 0], local[..., 1], _wrap(_yaw(T_goal) - _yaw(T_cur))], -1)


def apply_offset(T_cur, offset):
    """float32[..., 4, 4]: the facing-down pose at ``T_cur``'s height whose position is ``T_cur``'s plus
    ``offset[..., :2]`` (m, in ``T_cur``'s EE frame) and whose finger-axis world yaw is ``T_cur``'s plus
    ``offset[..., 2]`` (rad). Inverse of ``planar_offset`` for facing-down poses."""
    T_cur = jnp.asarray(T_cur, jnp.float32)
    off = jnp.asarray(offset, jnp.float32)
    R = T_cur[..., :3, :3]
    p = T_cur[..., :3, 3] + R[..., :, 0] * off[..., 0:1] + R[..., :, 1] * off[..., 1:2]
    return sim.facing_down(p[..., 0], p[..., 1], T_cur[..., 2, 3], _yaw(T_cur) + off[..., 2])


def planar_T(pose):
    """float32[..., 4, 4] planar rigid motion ``Trans(x, y, 0) Rz(yaw)`` of ``pose`` float[..., 3]."""
    pose = jnp.asarray(pose, jnp.float32)
    z = jnp.zeros_like(pose[..., 0])
    return pose_from_xyzrpy(pose[..., 0], pose[..., 1], z, z, z, pose[..., 2])


def bottleneck_poses(scene, poses, X_demo_start):
    """float32[K, 4, 4]: the bottleneck (the demo's start pose ``X_demo_start`` float[4, 4] carried by the
    object's planar motion from the demo pose to ``poses`` float[K, 3]) -- the TRUE target of the viewpoint
    alignment, used for labels and scoring only."""
    demo = planar_T(jnp.asarray(scene.info.demo_pose, jnp.float32))
    motion = matmul(planar_T(poses), jnp.linalg.inv(demo))
    return matmul(motion, jnp.asarray(X_demo_start, jnp.float32))


def random_start_poses(key, n: int, workspace: float, height: float, xy_frac: float, yaw_deg: float):
    """float32[n, 4, 4] facing-down TCP poses at ``height`` (m): x, y uniform in ``+-xy_frac * workspace / 2``,
    world yaw uniform in ``+-yaw_deg``."""
    kx, ky = jax.random.split(key)
    xy = jax.random.uniform(kx, (n, 2), jnp.float32, -1.0, 1.0) * (xy_frac * workspace / 2.0)
    yaw = jnp.radians(jax.random.uniform(ky, (n,), jnp.float32, -yaw_deg, yaw_deg))
    return sim.facing_down(xy[:, 0], xy[:, 1], jnp.full((n,), height, jnp.float32), yaw)


def clip_to_workspace(T, workspace: float):
    """Clamp the TCP positions of ``T`` float[..., 4, 4] to the square ``+-workspace / 2`` (m): the robot's
    safety box; a policy cannot drive the gripper off the table."""
    h = workspace / 2.0
    p = jnp.clip(T[..., :2, 3], -h, h)
    return T.at[..., :2, 3].set(p)


def random_lights(key, n: int, max_tilt_deg: float = 45.0, gain_range=(0.6, 1.4)):
    """Randomised lighting for ``n`` images: ``(light float32[n, 3], gain float32[n])``: unit world directions
    the light travels, tilted from straight down by up to ``max_tilt_deg`` (uniform azimuth), and an intensity
    gain uniform in ``gain_range`` applied to the shaded gray image."""
    ka, kt, kg = jax.random.split(key, 3)
    az = jax.random.uniform(ka, (n,), jnp.float32, -math.pi, math.pi)
    tilt = jnp.radians(jax.random.uniform(kt, (n,), jnp.float32, 0.0, max_tilt_deg))
    light = jnp.stack([jnp.sin(tilt) * jnp.cos(az), jnp.sin(tilt) * jnp.sin(az), -jnp.cos(tilt)], -1)
    gain = jax.random.uniform(kg, (n,), jnp.float32, gain_range[0], gain_range[1])
    return light, gain


def _resize(img, size):
    return jax.image.resize(img, img.shape[:-2] + (size, size), "linear", antialias=True)


@partial(jax.jit, static_argnums=(0, 5))
def _observe(scene, obj_poses, T_world_ee, light, gain, size):
    mask = sim.render_mask(scene)
    intr = scene.info.intrinsics

    def one(pose, T, L, g):
        d = sim.set_object_pose(scene, scene.data0, pose)
        d = sim.set_gripper_pose(scene, d, T)
        T_cam = sim.camera_pose(scene, d)
        d1 = jax.tree_util.tree_map(lambda x: x[None], d)
        # one image per vmapped call: keep the CPU tile (8192 rays) on every backend -- on one H100 the
        # C2F benchmark (2,500 images) ran 85 s with it and past 110 s with the GPU default (2**22)
        r = _cam.render_depth_scenes(scene.mjx_model, d1, T_cam[None], intr, max_depth=SCAN_MAX_DEPTH,
                                     geom_mask=mask, light=L, chunk=_cam.DEFAULT_CHUNK)
        gray = jnp.clip(r.gray[0] * g, 0.0, 1.0)
        depth = r.depth[0]
        depth = jnp.where(jnp.isfinite(depth), depth, 0.0)
        return jnp.stack([_resize(gray, size), _resize(depth, size)], -1)

    return jax.vmap(one)(obj_poses, T_world_ee, light, gain)


def observe(scene, obj_poses, T_world_ee, light=None, gain=None, *, size: int = IMAGE_SIZE, chunk: int = 256,
            desc: str | None = None):
    """Wrist-camera observations float32[B, size, size, 2] (gray, depth m) with the object of ``scene`` at
    ``obj_poses`` float[B, 3] (x, y, yaw) and the TCP at ``T_world_ee`` float[B, 4, 4]; ``light`` float[B, 3]
    and ``gain`` float[B] from ``random_lights`` (default: ``NOMINAL_LIGHT``, gain 1). Rendered in chunks of
    ``chunk`` images (with a progress bar when ``desc`` is given); jittable per chunk."""
    obj_poses = jnp.asarray(obj_poses, jnp.float32)
    T = jnp.asarray(T_world_ee, jnp.float32)
    if obj_poses.ndim != 2 or obj_poses.shape[1] != 3:
        raise ValueError(f"obj_poses.shape={tuple(obj_poses.shape)}: expected (B, 3) = (x, y, yaw)")
    B = obj_poses.shape[0]
    if T.shape != (B, 4, 4):
        raise ValueError(f"T_world_ee.shape={tuple(T.shape)}: expected ({B}, 4, 4)")
    if light is None:
        light = jnp.broadcast_to(jnp.asarray(NOMINAL_LIGHT, jnp.float32), (B, 3))
    if gain is None:
        gain = jnp.ones((B,), jnp.float32)
    out = []
    with Progress(total=B, desc=desc or "", enabled=desc is not None) as bar:
        for i in range(0, B, chunk):
            j = min(B, i + chunk)
            # pad the last chunk to the chunk size: one compile per chunk shape
            pad = chunk - (j - i) if B > chunk else 0
            sl = [jnp.concatenate([a[i:j], jnp.repeat(a[j - 1:j], pad, 0)]) if pad else a[i:j]
                  for a in (obj_poses, T, light, gain)]
            o = _observe(scene, *sl, int(size))
            out.append(o[: j - i])
            bar.update(j - i)
    return jnp.concatenate(out, 0)


# ----------------------------------------------------------------------------------------------------------
# networks and training
# ----------------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class NetSettings:
    """CNN of C2F (Johns 2021): 4 strided conv layers + 4 fully connected layers (3 hidden + output)."""

    channels: tuple[int, ...] = (16, 32, 64, 128)
    fc: tuple[int, ...] = (256, 128, 64)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """MSE training. ``epochs`` per member over its own data (at least ``min_steps`` Adam steps), minibatch
    ``batch_size``, learning rate ``lr`` with cosine decay to ``lr * 0.05``; ``chunks``: the scan is split into
    that many jitted calls for the progress bar (GPU). ``members``: how members of one group run: "vmap" (one
    batched program) or "map" (one member after the other, the same compiled single-member program) or
    "auto" (map on every backend: XLA lowers a vmapped convolution to a grouped convolution, measured slower
    than running the members one after the other on the 2-core CPU, 0.90 s vs 2 x 0.21 s per step of batch
    64, and on one H100, 1.10 s vs 0.40 s for the four C2F networks on 2,500 samples). ``cpu_unroll``: on CPU each call runs that many FULLY UNROLLED steps -- XLA:CPU
    runs convolutions inside a while loop (``lax.scan``) ~20x slower than outside one (measured 1.37 s vs
    0.04-0.07 s per step), so CPU training is a Python loop over short unrolled blocks."""

    epochs: int = field(30, ge=1)
    batch_size: int = field(64, ge=1)
    lr: float = field(1e-3, gt=0.0)
    weight_decay: float = field(1e-5, ge=0.0)
    min_steps: int = field(300, ge=1)
    chunks: int = field(10, ge=1)
    members: str = field("auto", choices=("auto", "vmap", "map"))
    cpu_unroll: int = field(8, ge=1)


class Regressor(NamedTuple):
    """A trained regressor (or M of them with a leading member axis on every leaf): ``params`` (the net's
    pytree), ``x_mean`` / ``x_std`` float32[2] per-channel input normalisation, ``y_mean`` / ``y_std``
    float32[3] target normalisation."""

    params: object
    x_mean: jax.Array
    x_std: jax.Array
    y_mean: jax.Array
    y_std: jax.Array


def make_net(net: NetSettings = NetSettings(), outputs: int = 3):
    """The baseline CNN ``[B, 64, 64, 2] -> [B, outputs]`` (``arj.nn.cnn_regressor``)."""
    return cnn_regressor(outputs, channels=tuple(net.channels), fc=tuple(net.fc))


def _norm_stats(x, y, n, off):
    """Masked mean / std of rows ``off .. off + n - 1`` of x [N, H, W, C] (per channel) and y [N, D]."""
    r = jnp.arange(x.shape[0])
    w = ((r >= off) & (r < off + n)).astype(jnp.float32)
    s = jnp.maximum(jnp.sum(w), 1.0)
    xm = jnp.einsum("n,nhwc->c", w, x) / (s * x.shape[1] * x.shape[2])
    xv = jnp.einsum("n,nhwc->c", w, (x - xm) ** 2) / (s * x.shape[1] * x.shape[2])
    ym = jnp.einsum("n,nd->d", w, y) / s
    yv = jnp.einsum("n,nd->d", w, (y - ym) ** 2) / s
    return xm, jnp.sqrt(xv) + 1e-3, ym, jnp.sqrt(yv) + 1e-6


def _make_steps(net, batch: int, total_steps: int, lr0: float, wd: float):
    opt = optim.adam()
    sched = optim.cosine_decay(lr0, total_steps, 0.05)

    def loss_fn(params, xb, yb):
        return jnp.mean((net.apply(params, xb) - yb) ** 2)

    def member(state, key, x, y, n, off, steps_m, xm, xs, ym, ys, step0, length, unroll=1):
        def body(carry, t):
            params, ostate = carry
            k = hashrng.fold_in(key, t)
            idx = jnp.floor(hashrng.uniform(k, (batch,)) * n).astype(jnp.int32)
            idx = off + jnp.clip(idx, 0, n - 1)
            xb = (x[idx] - xm) / xs
            yb = (y[idx] - ym) / ys
            loss, g = jax.value_and_grad(loss_fn)(params, xb, yb)
            lr = sched(jnp.minimum(t, steps_m).astype(jnp.float32) * (total_steps / jnp.maximum(steps_m, 1)))
            new_p, new_o = opt.update(g, ostate, params, lr, wd)
            live = t < steps_m
            params = jax.tree_util.tree_map(lambda a, b: jnp.where(live, a, b), new_p, params)
            ostate = jax.tree_util.tree_map(lambda a, b: jnp.where(live, a, b), new_o, ostate)
            return (params, ostate), jnp.where(live, loss, jnp.nan)

        state, losses = lax.scan(body, state, step0 + jnp.arange(length), unroll=unroll)
        return state, losses

    return opt, member


def train_regressors(key, x, y, counts, cfg: TrainConfig = TrainConfig(), net: NetSettings = NetSettings(), *,
                     offsets=None, desc: str | None = None):
    """Train M regressors with MSE; member m sees rows ``offsets[m] .. offsets[m] + counts[m] - 1`` of the
    shared data (no copies per member). Members with the same number of steps train together, vmapped in one
    ``lax.scan`` (C2F's approach and last-inch networks); groups with different step counts run one after the
    other (BC-1 / 50 / 100), so no member computes idle steps.

    Args:
      key: JAX key.
      x: float32[N, 64, 64, 2] observations; y: float32[N, D] targets (finite).
      counts: ints[M] rows per member; offsets: ints[M] first row per member (default 0). Member m runs
        ``max(min_steps, ceil(epochs * counts[m] / batch_size))`` Adam steps on minibatches drawn uniformly
        from its rows.
    Returns ``(Regressor with leading [M] axis, info)``: ``info`` has ``loss_first`` / ``loss_last`` float[M]
    (mean minibatch MSE on normalised targets over the first / last tenth of each member's steps), ``steps``
    int[M], ``compile_s`` (ahead-of-time compilation) and ``train_s`` (the training itself) summed over groups.
    ``cfg.members`` says whether a group's members are vmapped or mapped (see ``TrainConfig``).
    """
    counts = np.asarray(counts, np.int64)
    M = int(counts.shape[0])
    offsets = np.zeros(M, np.int64) if offsets is None else np.asarray(offsets, np.int64)
    x = jnp.asarray(x, jnp.float32)
    y = jnp.asarray(y, jnp.float32)
    if x.ndim != 4 or x.shape[-1] != 2:
        raise ValueError(f"x.shape={tuple(x.shape)}: expected (N, H, W, 2)")
    N = x.shape[0]
    if y.ndim != 2 or y.shape[0] != N:
        raise ValueError(f"y.shape={tuple(y.shape)}: expected ({N}, D)")
    if offsets.shape != (M,) or np.any(counts < 1) or np.any(offsets < 0) or np.any(offsets + counts > N):
        raise ValueError(f"counts={counts.tolist()}, offsets={offsets.tolist()}: expected rows inside 0..{N - 1}")
    if not np.all(np.isfinite(np.asarray(y))):
        raise ValueError("y holds NaN or inf: expected finite targets")
    steps = np.maximum(cfg.min_steps, np.ceil(cfg.epochs * counts / cfg.batch_size)).astype(np.int64)
    keys = jax.random.split(key, M)
    regs = [None] * M
    first, last = np.zeros(M), np.zeros(M)
    compile_s = train_s = 0.0
    with Progress(total=int(steps.sum()), desc=desc or "", enabled=desc is not None) as bar:
        for s_val in sorted(set(steps.tolist())):
            idx = np.nonzero(steps == s_val)[0]
            reg, L, cs, ts = _train_group(keys[idx], x, y, counts[idx], offsets[idx], int(s_val), cfg, net, bar)
            compile_s += cs
            train_s += ts
            k = max(1, int(s_val) // 10)
            for j, m in enumerate(idx):
                regs[m] = jax.tree_util.tree_map(lambda a: a[j], reg)
                first[m], last[m] = np.mean(L[j, :k]), np.mean(L[j, -k:])
    reg = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *regs)
    return reg, {"loss_first": first, "loss_last": last, "steps": steps, "compile_s": compile_s,
                 "train_s": train_s}


def _train_group(keys, x, y, counts, offsets, total, cfg: TrainConfig, net: NetSettings, bar):
    """Members with the same step count ``total``. Returns (Regressor [G], losses [G, total], compile_s,
    train_s)."""
    cpu = jax.default_backend() == "cpu"
    mode = "map" if cfg.members == "auto" else cfg.members
    if mode == "map" and len(counts) > 1:
        parts = [_train_group(keys[i:i + 1], x, y, counts[i:i + 1], offsets[i:i + 1], total, cfg, net, bar)
                 for i in range(len(counts))]
        reg = jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *[p[0] for p in parts])
        return (reg, np.concatenate([p[1] for p in parts]), sum(p[2] for p in parts), sum(p[3] for p in parts))
    netl = make_net(net, y.shape[-1])
    if cpu:
        length = unroll = max(1, min(int(cfg.cpu_unroll), total))
    else:
        length, unroll = int(math.ceil(total / max(1, min(int(cfg.chunks), total)))), 1
    calls = int(math.ceil(total / length))
    opt, member_fn = _make_steps(netl, int(cfg.batch_size), total, float(cfg.lr), float(cfg.weight_decay))
    n_j = jnp.asarray(counts, jnp.int32)
    o_j = jnp.asarray(offsets, jnp.int32)
    steps_j = jnp.full(n_j.shape, total, jnp.int32)
    in_shape = (1,) + tuple(x.shape[1:])
    params = jax.vmap(lambda k: netl.init(k, in_shape)[1])(keys)
    ostate = jax.vmap(opt.init)(params)
    stats = jax.vmap(_norm_stats, in_axes=(None, None, 0, 0))(x, y, n_j, o_j)

    # data and per-member arrays are ARGUMENTS of the compiled program, never closed-over constants (XLA
    # constant-folds closed-over arrays: 80 MB of images made compilation take many minutes)
    def run(state, step0, x, y, keys, n_j, o_j, steps_j, stats):
        return jax.vmap(member_fn, in_axes=(0, 0, None, None, 0, 0, 0, 0, 0, 0, 0, None, None, None))(
            state, keys, x, y, n_j, o_j, steps_j, *stats, step0, length, unroll)

    state = (params, ostate)
    args = (x, y, keys, n_j, o_j, steps_j, stats)
    t0 = time.perf_counter()
    compiled = jax.jit(run).lower(state, jnp.int32(0), *args).compile()
    compile_s = time.perf_counter() - t0
    losses = []
    reported = 0
    t0 = time.perf_counter()
    for c in range(calls):
        state, l = compiled(state, jnp.int32(c * length), *args)
        losses.append(l)
        if c % max(1, calls // 20) == 0 or c == calls - 1:
            done = min(length * (c + 1), total) * len(counts)
            bar.update(done - reported, postfix=f"loss={np.nanmean(np.asarray(l)):.4f}")
            reported = done
    losses = [np.asarray(l) for l in losses]
    train_s = time.perf_counter() - t0
    L = np.concatenate(losses, 1)[:, :total]
    return Regressor(state[0], *stats), L, compile_s, train_s


def member(reg: Regressor, m: int) -> Regressor:
    """Member ``m`` of a stacked ``Regressor``."""
    return jax.tree_util.tree_map(lambda a: a[m], reg)


def predict(reg: Regressor, obs, net: NetSettings = NetSettings()):
    """float32[B, 3] predictions of ONE regressor (no member axis) for observations float32[B, 64, 64, 2]."""
    netl = make_net(net, reg.y_mean.shape[-1])
    out = netl.apply(reg.params, (obs - reg.x_mean) / reg.x_std)
    return out * reg.y_std + reg.y_mean


def regressor_template(net: NetSettings = NetSettings(), members: int | None = None, outputs: int = 3,
                       size: int = IMAGE_SIZE) -> Regressor:
    """A ``Regressor`` of ``jax.ShapeDtypeStruct`` (with a leading ``members`` axis unless None), the
    template ``load_regressor`` needs."""
    netl = make_net(net, outputs)
    shapes = jax.eval_shape(lambda k: netl.init(k, (1, size, size, 2))[1], jax.random.PRNGKey(0))
    tree = Regressor(shapes, *(jax.ShapeDtypeStruct((n,), jnp.float32) for n in (2, 2, outputs, outputs)))
    if members is None:
        return tree
    return jax.tree_util.tree_map(lambda s: jax.ShapeDtypeStruct((int(members),) + tuple(s.shape), s.dtype), tree)


def save_regressor(path, reg: Regressor, metadata: dict | None = None) -> Path:
    """Checkpoint ``reg`` (any member axis kept) to ``path`` (``arj.io.save_pytree``, checksummed .npz)."""
    return save_pytree(path, reg._asdict(), fmt=CKPT_FMT, version=CKPT_VERSION, metadata=metadata)


def load_regressor(path, template: Regressor) -> tuple[Regressor, dict]:
    """Load a ``save_regressor`` checkpoint into the structure of ``template``. Returns ``(reg, metadata)``."""
    tree, meta = load_pytree(path, template._asdict(), fmt=CKPT_FMT, version=CKPT_VERSION)
    return Regressor(**jax.tree_util.tree_map(jnp.asarray, tree)), meta


# ----------------------------------------------------------------------------------------------------------
# replay of the recorded interaction and scoring
# ----------------------------------------------------------------------------------------------------------
class Outcome(NamedTuple):
    """Per-scene outcome (NumPy [K]): ``success`` (task success; for reaching pos < 10 mm and yaw < 5 deg),
    ``pos_err_mm`` / ``yaw_err_deg`` of the final TCP pose against the true reach reference,
    ``start_pos_err_mm`` / ``start_yaw_err_deg`` of the baseline's start pose against the bottleneck."""

    success: np.ndarray
    pos_err_mm: np.ndarray
    yaw_err_deg: np.ndarray
    start_pos_err_mm: np.ndarray
    start_yaw_err_deg: np.ndarray


@partial(jax.jit, static_argnums=0)
def _place(scene, data, T):
    return jax.vmap(lambda d, t: sim.set_gripper_pose(scene, d, t))(data, T)


def replay_outcome(scene, poses, T_start, actions, task: str, X_demo_start, cfg: LiveConfig = LiveConfig()):
    """Put the gripper (kinematically) at the baseline's start poses ``T_start`` float[K, 4, 4] in the live
    scenes ``poses`` float[K, 3], replay the recorded ``actions`` float[T, 7] with physics
    (``arj.imitation.live.replay``; its servo is then a hold) and score: the task's success on the simulator
    state, or for ``task == "reach"`` the pose error against the true reference. Returns an ``Outcome``."""
    poses = jnp.asarray(poses, jnp.float32)
    T_start = jnp.asarray(T_start, jnp.float32)
    data = _place(scene, sim.live_data(scene, poses), T_start)
    final = replay(scene, data, T_start, actions, cfg)
    err = jax.vmap(lambda d: sim.reach_error(scene, d))(final)
    pos, yaw = np.asarray(err.pos_err_mm), np.asarray(err.yaw_err_deg)
    if task == "reach":
        ok = (pos < 10.0) & (yaw < 5.0)
    else:
        ok = np.asarray(jax.vmap(lambda d: sim.task_success(scene, d))(final))
    b = bottleneck_poses(scene, poses, X_demo_start)
    off = planar_offset(T_start, b)
    return Outcome(ok, pos, yaw, np.asarray(jnp.linalg.norm(off[:, :2], axis=-1) * 1000.0),
                   np.asarray(jnp.degrees(jnp.abs(off[:, 2]))))
