"""Shared pieces of the learned baselines (BC, C2F): the gripper poses they act at, a batched MSE regression
trainer, checkpoints, and the scoring of the recorded interaction replayed from wherever a baseline left the
gripper.

One job per module, so these live elsewhere: the planar pose algebra (offsets ``[dx, dy, dyaw]`` between
facing-down poses) is ``arj.geometry.planar_offset`` / ``apply_planar_offset``; the wrist-camera observations
with randomised lighting are ``arj.sim.wrist``; the training loop is ``arj.optim.fit``; the replay with
physics and its success check are the live phase's (``arj.imitation.live.check_outcome``).

Poses. Every baseline acts at the known start height (0.5 m, gripper facing down, thesis 5.2.1), so a gripper
pose is ``arj.sim.facing_down(x, y, z, yaw)``. ``bottleneck_poses`` is the true target (the demo's start pose
carried by the object's motion), used for labels and scoring only.

Interaction. As for align-and-repeat, the baselines only decide WHERE the interaction starts (the
bottleneck); the recorded interaction is then replayed with physics and scored by the live phase's outcome
check (``replay_outcome``).
"""
from __future__ import annotations

import dataclasses
from functools import partial
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from arj import optim, parallel, sim
from arj.config import field
from arj.geometry import matmul, planar_offset, planar_pose
from arj.imitation.live import LiveConfig, check_outcome
from arj.io import load_pytree, save_pytree
from arj.nn import cnn_regressor, hashrng
from arj.progress import Progress
from arj.sim.wrist import IMAGE_SIZE

__all__ = ["NetSettings", "TrainConfig", "Regressor", "bottleneck_poses", "random_start_poses",
           "clip_to_workspace", "make_net", "train_regressors", "predict", "member", "regressor_template",
           "save_regressor", "load_regressor", "replay_outcome", "Outcome"]

CKPT_FMT = "arj.baselines.regressor"
CKPT_VERSION = 1


# ----------------------------------------------------------------------------------------------------------
# gripper poses
# ----------------------------------------------------------------------------------------------------------
def _planar(pose):
    """float32[..., 4, 4] planar rigid motion ``Trans(x, y, 0) Rz(yaw)`` of ``pose`` float[..., 3]."""
    pose = jnp.asarray(pose, jnp.float32)
    return planar_pose(pose[..., 0], pose[..., 1], pose[..., 2])


def bottleneck_poses(scene, poses, X_demo_start):
    """float32[K, 4, 4]: the bottleneck (the demo's start pose ``X_demo_start`` float[4, 4] carried by the
    object's planar motion from the demo pose to ``poses`` float[K, 3] = (x m, y m, yaw rad)) -- the TRUE target
    of the viewpoint alignment, used for labels and scoring only."""
    demo = _planar(scene.info.demo_pose)
    motion = matmul(_planar(poses), jnp.linalg.inv(demo))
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
    ``batch_size``, learning rate ``lr`` with cosine decay to ``lr * 0.05``; ``chunks``: on GPU / TPU the training
    (one ``lax.scan``) is split into that many jitted calls, for the progress bar (``arj.optim.fit``). ``members``:
    how members of one group run: "vmap" (one batched program) or "map" (one member after the other, the same
    compiled single-member program) or "auto" (map on every backend: XLA lowers a vmapped convolution to a grouped
    convolution, measured slower than running the members one after the other on the 2-core CPU, 0.90 s vs 2 x 0.21
    s per step of batch 64, and on one H100, 1.10 s vs 0.40 s for the four C2F networks on 2,500 samples).
    ``cpu_unroll``: on CPU each jitted call runs that many FULLY UNROLLED steps (``arj.optim.fit``'s CPU policy:
    XLA:CPU runs convolutions inside a while loop ~20x slower than outside one, measured 1.37 s vs 0.04-0.07 s per
    step)."""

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


def _make_step(net, batch: int, total_steps: int, lr0: float, wd: float):
    """``(opt, step)``: ``step(state, t, x, y, keys, n, off, steps_m, stats) -> (state, loss float32[G])``, one
    Adam step of G vmapped members (``state`` = (params, opt state) with a leading [G] axis) on minibatches of
    ``batch`` rows drawn uniformly from each member's rows by ``fold_in(key_m, t)``."""
    opt = optim.adam()
    sched = optim.cosine_decay(lr0, total_steps, 0.05)

    def loss_fn(params, xb, yb):
        return jnp.mean((net.apply(params, xb) - yb) ** 2)

    def member_step(state, t, key, x, y, n, off, steps_m, xm, xs, ym, ys):
        params, ostate = state
        k = hashrng.fold_in(key, t)
        idx = jnp.floor(hashrng.uniform(k, (batch,)) * n).astype(jnp.int32)
        idx = off + jnp.clip(idx, 0, n - 1)
        xb = (x[idx] - xm) / xs
        yb = (y[idx] - ym) / ys
        loss, g = jax.value_and_grad(loss_fn)(params, xb, yb)
        lr = sched(jnp.minimum(t, steps_m).astype(jnp.float32) * (total_steps / jnp.maximum(steps_m, 1)))
        return opt.update(g, ostate, params, lr, wd), loss

    def step(state, t, x, y, keys, n_j, o_j, steps_j, stats):
        return jax.vmap(member_step, in_axes=(0, None, 0, None, None, 0, 0, 0, 0, 0, 0, 0))(
            state, t, keys, x, y, n_j, o_j, steps_j, *stats)

    return opt, step


def train_regressors(key, x, y, counts, cfg: TrainConfig = TrainConfig(), net: NetSettings = NetSettings(), *,
                     offsets=None, desc: str | None = None):
    """Train M regressors with MSE; member m sees rows ``offsets[m] .. offsets[m] + counts[m] - 1`` of the shared data
    (no copies per member). Members with the same number of steps train together, vmapped in one training loop
    (``arj.optim.fit``; C2F's approach and last-inch networks); groups with different step counts run one after the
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
                regs[m] = parallel.take_rows(reg, j)
                first[m], last[m] = np.mean(L[j, :k]), np.mean(L[j, -k:])
    reg = parallel.stack_trees(regs)
    return reg, {"loss_first": first, "loss_last": last, "steps": steps, "compile_s": compile_s,
                 "train_s": train_s}


def _train_group(keys, x, y, counts, offsets, total, cfg: TrainConfig, net: NetSettings, bar):
    """Members with the same step count ``total``. Returns (Regressor [G], losses [G, total], compile_s,
    train_s)."""
    mode = "map" if cfg.members == "auto" else cfg.members
    if mode == "map" and len(counts) > 1:
        parts = [_train_group(keys[i:i + 1], x, y, counts[i:i + 1], offsets[i:i + 1], total, cfg, net, bar)
                 for i in range(len(counts))]
        reg = parallel.concat_trees([p[0] for p in parts])
        return (reg, np.concatenate([p[1] for p in parts]), sum(p[2] for p in parts), sum(p[3] for p in parts))
    netl = make_net(net, y.shape[-1])
    opt, step = _make_step(netl, int(cfg.batch_size), total, float(cfg.lr), float(cfg.weight_decay))
    n_j = jnp.asarray(counts, jnp.int32)
    o_j = jnp.asarray(offsets, jnp.int32)
    steps_j = jnp.full(n_j.shape, total, jnp.int32)
    in_shape = (1,) + tuple(x.shape[1:])
    params = jax.vmap(lambda k: netl.init(k, in_shape)[1])(keys)
    ostate = jax.vmap(opt.init)(params)
    stats = jax.vmap(_norm_stats, in_axes=(None, None, 0, 0))(x, y, n_j, o_j)
    # the data and the per-member arrays are arguments of the compiled steps (fit's ``args``)
    res = optim.fit(step, (params, ostate), total, args=(x, y, keys, n_j, o_j, steps_j, stats),
                    cpu_unroll=int(cfg.cpu_unroll), chunks=int(cfg.chunks), progress=bar,
                    progress_units=len(counts))
    return Regressor(res.state[0], *stats), np.asarray(res.losses).T, res.compile_s, res.run_s


def member(reg: Regressor, m: int) -> Regressor:
    """Member ``m`` of a stacked ``Regressor``."""
    return parallel.take_rows(reg, m)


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
    """Per-scene outcome (NumPy [K]): ``success`` (task success; for reaching ``arj.imitation.live.reach_success``: 10 mm, 5 deg),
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
    scenes ``poses`` float[K, 3], then score them by the live phase's outcome check
    (``arj.imitation.live.check_outcome``: the recorded ``actions`` float[T, 7] replayed with physics -- its
    servo is then a hold -- and ``task``'s success, "reach" or the scene's task object). Returns an
    ``Outcome``; its start errors are ``planar_offset`` from ``T_start`` to the true bottleneck."""
    poses = jnp.asarray(poses, jnp.float32)
    T_start = jnp.asarray(T_start, jnp.float32)
    data = _place(scene, sim.live_data(scene, poses), T_start)
    ok, pos, yaw = check_outcome(scene, task, data, T_start, actions, cfg)
    b = bottleneck_poses(scene, poses, X_demo_start)
    off = planar_offset(T_start, b)
    return Outcome(ok, pos, yaw, np.asarray(jnp.linalg.norm(off[:, :2], axis=-1) * 1000.0),
                   np.asarray(jnp.degrees(jnp.abs(off[:, 2]))))
