"""Layer 2: scenes with SEVERAL objects of interaction, for multi-step tasks (docs/multistep.md).

One model per scene, as everywhere (docs/design.md): ``make_multi_scene(task)`` builds ONE ``mujoco.MjModel`` /
``mjx.Model`` holding every object of the task (``make_scene(first, extra_objects=rest)``), each with its own
pose slot in ``mjx.Data`` (a free joint's ``qpos``, a mocap body, or planar root joints -- the controller holds
every planar root, ``SceneIds.extra_root_qpos``), and its physics where it is touched: a mug put down on the
coaster rests on it, the drawer's slides and the button's spring work as in their own scenes. A batch of live
scenes is one vmapped ``mjx.Data``.

The scene is seen through *views*: ``MultiScene.views[i]`` is an ordinary ``arj.sim.Scene`` sharing the one
model whose object of interaction (``info.object``, ``info.ids.obj_*``) is object ``i``. Everything written for
one object -- ``set_object_pose``, ``object_T``, the task checks of ``arj.sim.tasks``, and the whole live phase
``arj.imitation.live.align_and_repeat`` -- runs on a view unchanged, with the other objects simply present in
the state. All views share ``data0`` (every object at its demo pose) and the gripper; they differ only in which
object is "the" object, so their physics and depth renders are the same programs.

Tasks (``MULTI_TASKS``; demo poses (x, y, yaw) m, m, rad; success on the simulator state, ``task_success``):

* ``mug_coaster`` (0.5 m workspace): the mug at (-0.10, 0.08, 0), the coaster at (0.10, -0.06, 0). Step 1 picks
  the mug up by its handle, step 2 puts it down on the coaster. Success: the mug stands upright (tilt < 10 deg)
  on the coaster's mat (its base within 4 mm below / 10 mm above the mat top, its centre within 4.5 cm of the
  mat's centre along both mat axes) and the gripper has let go (finger command open).
* ``drawer_button`` (1.0 m workspace): the drawer cabinet at (-0.15, 0.10, 0), the button at (0.25, -0.25, 0).
  Step 1 opens the bottom drawer and lets go of it, step 2 presses the button. Success: the bottom drawer open
  more than 15 cm AND the button depressed more than 8 mm with the gripper closed (``arj.sim.tasks``), at the
  end.

Live poses: ``sample_multi_poses`` draws every object's pose independently (yaw: demo yaw + uniform
``yaw_range_deg``; the footprint rectangle -- ``MultiTask.footprints``, e.g. the cabinet with its drawer pulled
out -- uniform inside the workspace) and keeps footprints at least ``MultiPlacementConfig.min_gap`` apart
(``arj.sim.clutter.footprint_gap``, rejection over ``candidates`` draws per object, jitted and vmapped over
scenes).
"""
from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from arj.config import check_fields, field
from arj.sim import gripper as _gr
from arj.sim import scene as _sc
from arj.sim import tasks as _tasks
from arj.sim.catalog import add_object
from arj.sim.clutter import footprint_gap

__all__ = ["MULTI_TASKS", "MultiTask", "MultiScene", "MultiPlacementConfig", "make_multi_scene", "object_ids",
           "multi_live_data", "multi_demo_data", "sample_multi_poses", "task_success", "object_poses",
           "mug_on_coaster", "check_multi_poses", "footprints"]


@dataclasses.dataclass(frozen=True)
class MultiTask:
    """A multi-step task: ``objects`` (names, the first is the model's primary object), ``demo_poses``
    ((x, y, yaw) per object, m, m, rad), ``workspace`` (m), ``steps`` (object name per step, in order),
    ``footprints`` (per object None -- its ``ObjectInfo.half_extents`` about its origin -- or (cx, cy, hx, hy),
    m: the rectangle in the object frame that must lie inside the workspace and clear of the others, e.g. the
    drawer cabinet with its bottom drawer pulled out)."""

    name: str
    objects: tuple
    demo_poses: tuple
    workspace: float
    steps: tuple
    footprints: tuple = ()


MULTI_TASKS = {
    "mug_coaster": MultiTask("mug_coaster", ("mug", "coaster"), ((-0.10, 0.08, 0.0), (0.10, -0.06, 0.0)), 0.5,
                             ("mug", "coaster")),
    "drawer_button": MultiTask("drawer_button", ("drawer", "button"), ((-0.15, 0.10, 0.0), (0.25, -0.25, 0.0)),
                               1.0, ("drawer", "button"),
                               # the cabinet (y in [-0.247, 0.15]) and its bottom drawer pulled 20 cm (to y = -0.46)
                               footprints=((0.0, -0.155, 0.18, 0.305), None)),
}


@dataclasses.dataclass(frozen=True)
class MultiPlacementConfig:
    """How the objects of a multi-step live scene are placed (``sample_multi_poses``).

    min_gap: m, the least gap between two objects' footprint rectangles; candidates: draws per object before
    the last one is kept (then the gap may be smaller: ``sample_multi_poses`` reports it)."""

    min_gap: float = field(0.03, ge=0.0, le=0.3, help="m, least gap between two objects' footprints")
    candidates: int = field(256, ge=1, le=8192, help="draws per object before the last one is kept")

    def __post_init__(self):
        check_fields(self)


@dataclasses.dataclass(frozen=True, eq=False)
class MultiScene:
    """A scene of several interacting objects (see the module docstring): ``task`` (``MultiTask``), ``views``
    (one ``arj.sim.Scene`` per object, in ``task.objects`` order, sharing one model and ``data0``). Hashed by
    identity (a static jit argument)."""

    task: MultiTask
    views: tuple

    @property
    def scene(self):
        """The first view (its object is the model's primary object)."""
        return self.views[0]

    def view(self, name: str):
        """The view whose object of interaction is ``name``; ValueError naming the objects otherwise."""
        if name not in self.task.objects:
            raise ValueError(f"name={name!r}: expected one of the task's objects {list(self.task.objects)}")
        return self.views[self.task.objects.index(name)]


def object_ids(m: mujoco.MjModel, info, base: _sc.SceneIds) -> _sc.SceneIds:
    """``base`` (a scene's ``SceneIds``) with the object fields (``obj_*``, ``object_geoms``) of object ``info``
    (an ``ObjectInfo`` built into ``m``; ``arj.sim.scene.object_ids``) and ``extra_root_*`` the planar roots of
    every other object, so that the controller holds the same roots whichever object a view is about."""
    own = _sc.object_ids(m, info)
    all_q = base.obj_root_qpos + base.extra_root_qpos
    all_d = base.obj_root_dof + base.extra_root_dof
    return dataclasses.replace(
        base, **own,
        extra_root_qpos=tuple(q for q in all_q if q not in own["obj_root_qpos"]),
        extra_root_dof=tuple(d for d in all_d if d not in own["obj_root_dof"]))


def check_multi_poses(task: MultiTask, poses, n: int | None = None, name: str = "poses") -> jnp.ndarray:
    """``poses`` as float32[K, n_objects, 3] (or [n_objects, 3] when ``n`` is None); ValueError naming ``name``
    for a wrong shape or non-finite values."""
    p = jnp.asarray(poses, jnp.float32)
    want = (len(task.objects), 3) if n is None else (n, len(task.objects), 3)
    if p.shape != want:
        raise ValueError(f"{name}.shape={tuple(p.shape)}: expected {want} = (x, y, yaw) per "
                         f"{'' if n is None else 'scene and '}object {list(task.objects)}")
    if not bool(jnp.all(jnp.isfinite(p))):
        raise ValueError(f"{name} holds NaN/inf: expected finite (x, y, yaw) in m, m, rad")
    return p


def _place(views, data, poses):
    for i, v in enumerate(views):
        data = _sc.set_object_pose(v, data, poses[i])
    return data


IMPRATIO = 10.0   # frictional-to-normal constraint impedance of the multi-step scenes (elliptic friction cones)


def make_multi_scene(task: str, *, gripper: _gr.GripperConfig = _gr.GripperConfig(),
                     solver_iterations: int = 20) -> MultiScene:
    """Build the scene of multi-step task ``task`` (a key of ``MULTI_TASKS``): one model with every object of the
    task, the gripper and the table; every view's ``data0`` has each object at its demo pose and the gripper
    facing down ``START_HEIGHT`` above the workspace centre. ValueError for an unknown task.

    Friction: ``impratio`` = ``IMPRATIO`` (the single-object scenes keep MuJoCo's 1; both pyramidal cones). A mug
    carried by its handle creeps in the grasp under soft friction: held still for 4 s (MuJoCo C, 5 ms steps,
    finger gain 5000) it tilted from 4 to 25 deg with impratio 1 and from 4 to 8 deg with 10 (elliptic cones
    with 10: to 5 deg, but in MJX the mug then stayed stuck to the opened fingers)."""
    if task not in MULTI_TASKS:
        raise ValueError(f"task={task!r}: expected one of the multi-step tasks {sorted(MULTI_TASKS)}")
    t = MULTI_TASKS[task]
    first = _sc.make_scene(t.objects[0], t.workspace, t.demo_poses[0], gripper=gripper,
                           solver_iterations=solver_iterations, extra_objects=t.objects[1:])
    m = first.mj_model
    m.opt.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    m.opt.impratio = IMPRATIO
    first = dataclasses.replace(first, mjx_model=mjx.put_model(m))
    infos = [first.info.object]
    for k, name in enumerate(t.objects[1:]):
        spec = mujoco.MjSpec()   # the extra's ObjectInfo under its prefix in the model (obj1, obj2, ...)
        infos.append(add_object(spec, name, prefix=f"obj{k + 1}"))
    fps = t.footprints or (None,) * len(infos)
    for info, pose, fp in zip(infos, t.demo_poses, fps):   # each object fits the workspace at its demo pose
        cx, cy, hx, hy = fp if fp is not None else (0.0, 0.0, *info.half_extents)
        c, s_ = math.cos(pose[2]), math.sin(pose[2])
        ex, ey = abs(c) * hx + abs(s_) * hy, abs(s_) * hx + abs(c) * hy
        px, py = pose[0] + c * cx - s_ * cy, pose[1] + s_ * cx + c * cy
        h = t.workspace / 2.0
        if abs(px) + ex > h + 1e-9 or abs(py) + ey > h + 1e-9:
            raise ValueError(f"task {task!r}: object {info.name!r} at {pose} does not fit the {t.workspace} m workspace")
    views = []
    for info in infos:
        ids = object_ids(m, info, first.info.ids)
        views.append(dataclasses.replace(first, info=dataclasses.replace(first.info, object=info, ids=ids,
                                                                         demo_pose=tuple(t.demo_poses[len(views)]))))
    d0 = mjx.make_data(first.mjx_model)   # the constraint arrays follow the model's friction cones
    d0 = _place(views, d0, jnp.asarray(t.demo_poses, jnp.float32))
    d0 = _gr.set_gripper_pose(views[0], d0, _gr.facing_down(0.0, 0.0, _sc.START_HEIGHT, 0.0), 0.0)
    views = tuple(dataclasses.replace(v, data0=d0) for v in views)
    return MultiScene(task=t, views=views)


@functools.partial(jax.jit, static_argnums=0)
def _live(ms, poses):
    T0 = _gr.facing_down(0.0, 0.0, _sc.START_HEIGHT, 0.0)
    base = ms.scene.data0.replace(ctrl=jnp.zeros_like(ms.scene.data0.ctrl))

    def one(p):
        return _gr.set_gripper_pose(ms.scene, _place(ms.views, base, p), T0, 0.0)

    return jax.vmap(one)(poses)


def multi_live_data(ms: MultiScene, poses):
    """Batched ``mjx.Data`` [K] of K live scenes: object ``i`` of scene ``k`` at ``poses[k, i]`` (float[K,
    n_objects, 3] = (x, y, yaw), m, m, rad; e.g. ``sample_multi_poses``), the objects' own joints at rest, the
    gripper facing down ``START_HEIGHT`` above the centre, open, at rest, after kinematics. One model for all."""
    p = jnp.asarray(poses, jnp.float32)
    if p.ndim != 3:
        raise ValueError(f"poses.shape={tuple(p.shape)}: expected (K, {len(ms.task.objects)}, 3)")
    p = check_multi_poses(ms.task, p, p.shape[0])
    return _sc.on_model_device(ms.scene, _live(ms, p))


def multi_demo_data(ms: MultiScene, qpos, mocap_pos, mocap_quat):
    """One ``mjx.Data`` of the scene with ``qpos`` float[nq], ``mocap_pos`` float[nmocap, 3] (m) and
    ``mocap_quat`` float[nmocap, 4] (a state recorded along a replay, ``arj.imitation.live.ReplayTrajectory``),
    velocities zero, after kinematics: what the wrist camera sees at that moment."""
    d = ms.scene.data0
    d = d.replace(qpos=jnp.asarray(qpos, jnp.float32), qvel=jnp.zeros_like(d.qvel),
                  mocap_pos=jnp.asarray(mocap_pos, jnp.float32), mocap_quat=jnp.asarray(mocap_quat, jnp.float32))
    return mjx.kinematics(ms.scene.mjx_model, d)


@functools.partial(jax.jit, static_argnames=("n", "candidates"))
def _sample(key, n, off, half, demo_yaw, lo, hi, half_ws, min_gap, *, candidates):
    n_obj = half.shape[0]

    def scene(key):
        def place(carry, i):
            poses, centres = carry
            k_yaw, k_xy = jax.random.split(jax.random.fold_in(key, i))
            yaw = demo_yaw[i] + jnp.radians(jax.random.uniform(k_yaw, (candidates,), jnp.float32, lo, hi))
            c, s = jnp.abs(jnp.cos(yaw)), jnp.abs(jnp.sin(yaw))
            ex, ey = c * half[i, 0] + s * half[i, 1], s * half[i, 0] + c * half[i, 1]
            cen = jax.random.uniform(k_xy, (candidates, 2), jnp.float32, -1.0, 1.0) \
                * jnp.stack([half_ws - ex, half_ws - ey], -1)                    # footprint centres, inside
            cy, sy = jnp.cos(yaw), jnp.sin(yaw)
            xy = cen - jnp.stack([cy * off[i, 0] - sy * off[i, 1], sy * off[i, 0] + cy * off[i, 1]], -1)
            gap = footprint_gap(cen[:, None], yaw[:, None], half[i][None, None], centres[None], poses[None, :, 2],
                                half[None])                                      # [candidates, n_obj]
            earlier = jnp.arange(n_obj) < i
            ok = jnp.all(jnp.where(earlier[None], gap >= min_gap, True), axis=1)
            pick = jnp.where(jnp.any(ok), jnp.argmax(ok), candidates - 1)
            cand = jnp.concatenate([xy[pick], yaw[pick][None]])
            gmin = jnp.min(jnp.where(earlier, gap[pick], jnp.inf))
            return (poses.at[i].set(cand), centres.at[i].set(cen[pick])), gmin

        poses0 = jnp.full((n_obj, 3), 1.0e3, jnp.float32)
        (poses, _), gmin = jax.lax.scan(place, (poses0, poses0[:, :2]), jnp.arange(n_obj))
        return poses, jnp.min(gmin)

    return jax.vmap(scene)(jax.random.split(key, n))


def sample_multi_poses(key, n: int, ms: MultiScene, yaw_range_deg=(-45.0, 45.0),
                       cfg: MultiPlacementConfig = MultiPlacementConfig()):
    """Draw ``n`` live scenes' object poses from ``key``: float32[n, n_objects, 3] (x, y, yaw; m, m, rad), every
    object independently (see the module docstring), and float32[n] the least footprint gap of each scene (m;
    below ``cfg.min_gap`` only when ``cfg.candidates`` draws found no free spot). Deterministic per key.
    ValueError for a bad ``n`` or yaw range."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n={n!r}: expected a positive integer number of scenes")
    lo, hi = (float(v) for v in yaw_range_deg)
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
        raise ValueError(f"yaw_range_deg={yaw_range_deg!r}: expected (low, high) degrees with low <= high")
    fp = np.asarray(footprints(ms), np.float32)
    off, half = jnp.asarray(fp[:, :2]), jnp.asarray(fp[:, 2:])
    demo_yaw = jnp.asarray([p[2] for p in ms.task.demo_poses], jnp.float32)
    poses, gap = _sample(key, n=int(n), off=off, half=half, demo_yaw=demo_yaw, lo=lo, hi=hi,
                         half_ws=jnp.float32(ms.task.workspace / 2.0), min_gap=jnp.float32(cfg.min_gap),
                         candidates=int(cfg.candidates))
    return poses, gap


def footprints(ms: MultiScene) -> tuple:
    """Per object (cx, cy, hx, hy) m: the placement rectangle in the object frame (``MultiTask.footprints``)."""
    fps = ms.task.footprints or (None,) * len(ms.views)
    return tuple(tuple(float(v) for v in fp) if fp is not None else (0.0, 0.0, *v.info.object.half_extents)
                 for fp, v in zip(fps, ms.views))


def object_poses(ms: MultiScene, data):
    """float32[..., n_objects, 3] (x, y, yaw) of every object in ``data`` (one or a batch of scenes)."""
    def one(d):
        return jnp.stack([_sc.object_pose(v, d) for v in ms.views])

    return one(data) if data.qpos.ndim == 1 else jax.vmap(one)(data)


def mug_on_coaster(mug_view, coaster_view, data, z_below: float = 0.004, z_above: float = 0.010,
                   centre_tol: float = 0.045, tilt_deg: float = 10.0):
    """bool: the mug stands on the coaster -- its base between ``z_below`` m below and ``z_above`` m above the
    mat top, its origin within ``centre_tol`` m of the mat's centre along both mat axes, its axis tilted less
    than ``tilt_deg`` -- and the gripper's finger command is open (it was put down, not held there)."""
    if mug_view.info.object.name != "mug" or coaster_view.info.object.name != "coaster":
        raise ValueError(f"views of {mug_view.info.object.name!r}, {coaster_view.info.object.name!r}: expected "
                         "the mug's and the coaster's")
    Tm = _sc.object_T(mug_view, data)
    Tc = _sc.object_T(coaster_view, data)
    top = Tc[2, 3] + coaster_view.info.object.param("top")
    d = Tm[:3, 3] - Tc[:3, 3]
    lx = jnp.abs(jnp.dot(Tc[:3, 0], d))
    ly = jnp.abs(jnp.dot(Tc[:3, 1], d))
    on = (Tm[2, 3] > top - z_below) & (Tm[2, 3] < top + z_above) & (lx < centre_tol) & (ly < centre_tol)
    upright = Tm[2, 2] > math.cos(math.radians(tilt_deg))
    ids, gi = mug_view.info.ids, mug_view.info.gripper
    mid = 0.5 * (gi.finger_open + gi.finger_closed)
    released = jnp.all(data.ctrl[np.asarray(ids.finger_act)] > mid)
    return on & upright & released


def task_success(ms: MultiScene, data):
    """bool (or bool[K] for a batch): the success criterion of ``ms``'s task on the simulator state (module
    docstring)."""
    name = ms.task.name

    def one(d):
        if name == "mug_coaster":
            return mug_on_coaster(ms.view("mug"), ms.view("coaster"), d)
        if name == "drawer_button":
            return _tasks.drawer_opened(ms.view("drawer"), d) & _tasks.button_pressed(ms.view("button"), d)
        raise ValueError(f"task {name!r}: no success check")

    return one(data) if data.qpos.ndim == 1 else jax.vmap(one)(data)
