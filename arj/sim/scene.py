"""Table-top scenes: the table, one object of interaction (plus optional distractors) and the gripper.

One scene = ONE compiled model; the object's pose is per-scene STATE in ``mjx.Data``, so a batch of live
scenes is a vmapped ``mjx.Data`` over one ``mjx.Model`` (one compile for demo and all live scenes):

* a free object (the mug) is posed through its free joint's ``qpos``;
* a fixed single-body object (camera, kettle, shoe, peg, distractors) is a MOCAP body, posed through
  ``mocap_pos`` / ``mocap_quat``;
* an articulated object (drawer cabinet, button) has its root on planar joints (slide x, slide y, hinge
  yaw: its pose is their ``qpos``), heavy (armature) and damped, and the controller re-imposes their values
  with zero velocity after every physics substep (``hold_root``), so the root does not move however hard
  the gripper pushes. Mocap roots would be simpler but MJX 3.17's ``kinematics`` ignores a mocap body's
  pose when placing its CHILD bodies (drawers, the button cap), and a batched model (``body_pos`` under
  vmap ``in_axes`` as in MuJoCo Playground) would make every caller carry model axes; keeping the pose in
  ``mjx.Data`` means one unbatched ``mjx.Model`` and plain ``vmap`` over data everywhere.

World frame (docs/design.md): z up, table plane at z = 0, workspace ``[-w/2, w/2]^2`` centred on the origin.
The demo scene has the object at the workspace centre with yaw 0; the interaction starts with the gripper
facing down with its TCP at z = 0.5 m above the centre (``START_HEIGHT``).
"""
from __future__ import annotations

import dataclasses
import math
from functools import partial

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from arj.geometry import HeightmapSpec, yaw_of
from arj.parallel import commit_to_one_device
from arj.sim import gripper as _gr
from arj.sim.clutter import PARK, add_clutter
from arj.sim.catalog import add_object, check_name as _check_name, object_info, object_label
from arj.sim.objects import (BIT_TABLE, DEFAULT_WORKSPACE, GROUP_DISTRACTOR, GROUP_GRIPPER, GROUP_TABLE, OBJECT_NAME_HELP,
                             REACH_OBJECTS, ObjectInfo, add_distractors, add_material)

__all__ = ["Scene", "SceneInfo", "SceneIds", "make_scene", "default_workspace", "set_object_pose", "object_pose",
           "object_T", "reset", "live_data", "sample_live_poses", "heightmap_spec", "set_distractor_poses",
           "sample_distractor_poses", "placed_extents", "check_object_names", "hold_root", "root_qpos", "START_HEIGHT", "render_mask",
           "joint_qpos", "check_distractor_poses", "on_model_device"]

START_HEIGHT = 0.5  # m, TCP height at the start of the interaction (thesis 5.2.1)
TABLE_RGBA = (0.33, 0.55, 0.35, 1.0)


@dataclasses.dataclass(frozen=True)
class SceneIds:
    """Model indices resolved at build time (tuples of ints; -1 = absent)."""

    arm_qpos: tuple
    arm_dof: tuple
    arm_act: tuple
    finger_qpos: tuple
    finger_dof: tuple
    finger_act: tuple
    tcp_site: int
    obj_body: int
    obj_qpos: int      # free joint qpos address (7 values) or -1
    obj_dof: int       # free joint dof address (6 values) or -1
    obj_mocap: int     # mocap index or -1
    obj_root_qpos: tuple  # qpos addresses of the planar root joints (x, y, yaw) or ()
    obj_root_dof: tuple
    obj_joint_qpos: tuple  # qpos address of each non-free object joint (ObjectInfo.joints order, free skipped)
    obj_joint_dof: tuple
    distractor_mocap: tuple
    object_geoms: tuple
    gripper_geoms: tuple
    table_geom: int
    # the planar root joints of the scene's OTHER interacting objects (``make_scene(extra_objects=...)``,
    # ``arj.sim.multi``): held by the controller like the object's own (``arj.sim.gripper``); () otherwise
    extra_root_qpos: tuple = ()
    extra_root_dof: tuple = ()


@dataclasses.dataclass(frozen=True)
class SceneInfo:
    """Static description of a scene (hashable; safe as a static jit argument).

    object: the ``ObjectInfo``; gripper: the ``GripperInfo``; workspace: side of the square workspace (m);
    bounds: (x_min, x_max, y_min, y_max) m; demo_pose: (x, y, yaw) of the object in the demo scene;
    distractors: tuple of ``DistractorInfo``; ids: ``SceneIds``.
    """

    object: ObjectInfo
    gripper: _gr.GripperInfo
    workspace: float
    bounds: tuple
    demo_pose: tuple
    distractors: tuple
    ids: SceneIds

    @property
    def intrinsics(self):
        """The wrist camera's ``arj.geometry.Intrinsics``."""
        return self.gripper.intrinsics


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """A built scene: ``mj_model`` (mujoco.MjModel), ``mjx_model`` (mjx.Model), ``info`` (``SceneInfo``) and
    ``data0`` (mjx.Data of the demo scene: object at ``info.demo_pose``, gripper facing down at
    ``START_HEIGHT`` above the workspace centre, fingers open, after kinematics). Hashed by identity, so it
    can be a static argument of ``jax.jit``."""

    mj_model: mujoco.MjModel
    mjx_model: mjx.Model
    info: SceneInfo
    data0: mjx.Data


def default_workspace(object_name: str) -> float:
    """Workspace side (m): 1.0 for the drawer, 0.5 otherwise (mesh objects included; thesis 5.2.1, 5.2.4)."""
    _check_name(object_name)
    return float(DEFAULT_WORKSPACE.get(object_name, 0.5))


def placed_extents(info: ObjectInfo, yaw):
    """World-axis half extents (ex, ey) (m) of the object's footprint rectangle turned by ``yaw`` (rad)."""
    hx, hy = info.half_extents
    c, s = jnp.abs(jnp.cos(yaw)), jnp.abs(jnp.sin(yaw))
    return c * hx + s * hy, s * hx + c * hy


def _check_workspace(workspace, info: ObjectInfo, yaws):
    is_num = isinstance(workspace, (int, float, np.floating, np.integer))
    if not (is_num and math.isfinite(workspace) and workspace > 0):
        raise ValueError(f"workspace={workspace!r}: expected a positive workspace side in meters")
    yaws = np.atleast_1d(np.asarray(yaws, np.float64))
    ex, ey = placed_extents(info, yaws)
    need = 2.0 * float(np.max(np.maximum(ex, ey)))
    if need > workspace:
        from arj.sim.mesh_objects import check_fits, is_mesh_name

        if is_mesh_name(info.name):  # one error naming the file, with what to change
            lo, hi = np.degrees(yaws.min()), np.degrees(yaws.max())
            at = f"at yaw {lo:.0f} deg" if hi - lo < 1e-9 else f"at yaws {lo:.0f} to {hi:.0f} deg"
            check_fits(info, workspace, need, at)
        raise ValueError(f"workspace={workspace!r} m is too small for object {info.name!r}: its footprint needs "
                         f"{need:.3f} m at the yaws used (half extents {info.half_extents} m)")


def _quat_z(yaw):
    yaw = jnp.asarray(yaw, jnp.float32)
    z = jnp.zeros_like(yaw)
    return jnp.stack([jnp.cos(yaw / 2), z, z, jnp.sin(yaw / 2)], -1)


def object_ids(m: mujoco.MjModel, info: ObjectInfo) -> dict:
    """The object fields of ``SceneIds`` for object ``info`` built into ``m``: ``obj_body``, ``obj_qpos`` /
    ``obj_dof`` (free joint, else -1), ``obj_mocap``, ``obj_root_qpos`` / ``obj_root_dof`` (planar roots),
    ``obj_joint_qpos`` / ``obj_joint_dof`` (its other joints) and ``object_geoms`` (the geoms of its body
    subtree). ValueError when its root body is not in ``m``."""
    def jid(name):
        return int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name))

    ob = int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, info.root_body))
    if ob < 0:
        raise ValueError(f"object {info.name!r}: body {info.root_body!r} is not in the model")
    free_q = free_d = -1
    joints = []
    for jn in info.joints:
        j = jid(jn)
        if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
            free_q, free_d = int(m.jnt_qposadr[j]), int(m.jnt_dofadr[j])
        else:
            joints.append(j)
    root_j = [jid(n) for n in info.root_joints]
    in_obj = np.array([m.body_rootid[b] == ob for b in range(m.nbody)])
    return dict(obj_body=ob, obj_qpos=free_q, obj_dof=free_d, obj_mocap=int(m.body_mocapid[ob]),
                obj_root_qpos=tuple(int(m.jnt_qposadr[j]) for j in root_j),
                obj_root_dof=tuple(int(m.jnt_dofadr[j]) for j in root_j),
                obj_joint_qpos=tuple(int(m.jnt_qposadr[j]) for j in joints),
                obj_joint_dof=tuple(int(m.jnt_dofadr[j]) for j in joints),
                object_geoms=tuple(int(g) for g in np.nonzero(in_obj[m.geom_bodyid])[0]))


def make_scene(object_name: str, workspace: float | None = None, pose=(0.0, 0.0, 0.0), *,
               gripper: _gr.GripperConfig = _gr.GripperConfig(), n_distractors: int = 0, distractor_seed: int = 0,
               distractors: int = 0, target_copy: bool = False, solver_iterations: int = 20,
               extra_objects: tuple = ()) -> Scene:
    """Build the table-top scene of ``object_name`` (one of ``OBJECT_NAMES`` / ``EXTRA_OBJECTS``, or a mesh
    file path with options, ``arj.sim.mesh_objects``: ``make_scene("models/drill.obj?size=0.18")``).

    Args:
      object_name: the object of interaction.
      workspace: side of the square workspace (m); default ``default_workspace(object_name)``.
      pose: (x, y, yaw) of the object in the demo scene (m, m, rad); default the centre with yaw 0.
      gripper: ``GripperConfig`` (camera size / field of view, control period, gains; ``ring=True`` for the
        ring-on-peg task).
      n_distractors, distractor_seed: add that many small random distractor bodies (spheres, boxes, capsules of
        1-4 cm; parked below the table until ``set_distractor_poses``).
      distractors: add that many clutter distractors (``arj.sim.clutter``: blocks the target's size, objects of
        the library, boxes; sizes drawn from ``distractor_seed``), parked far off the table until posed
        (``live_data(..., distractor_poses)``, ``arj.sim.clutter.sample_clutter``); one model serves 0..N.
        They follow the ``n_distractors`` ones in ``info.distractors``.
      target_copy: add one more clutter distractor, last: an identical copy of the target.
      solver_iterations: MuJoCo constraint solver iterations.
      extra_objects: names of further interacting objects (physics included), added after the object with
        prefixes ``obj1``, ``obj2``, ... at the origin; their poses are per-scene state set by
        ``arj.sim.multi`` (multi-step tasks), their planar roots are held as the object's own
        (``SceneIds.extra_root_qpos``). Default (): the single-object scene, unchanged.
    Returns: a ``Scene``. ValueError for an unknown object, a workspace too small for the object at ``pose``
    or an object outside the workspace; ``MeshFileError`` (a ValueError naming the file) for an unusable mesh
    file or a mesh footprint that does not fit the workspace.
    """
    _check_name(object_name)
    workspace = default_workspace(object_name) if workspace is None else workspace
    info = object_info(object_name)
    pose = tuple(float(v) for v in pose)
    if len(pose) != 3 or not all(math.isfinite(v) for v in pose):
        raise ValueError(f"pose={pose!r}: expected finite (x, y, yaw) in m, m, rad")
    _check_workspace(workspace, info, [pose[2]])
    ex, ey = placed_extents(info, pose[2])
    h = workspace / 2.0
    if abs(pose[0]) + float(ex) > h + 1e-9 or abs(pose[1]) + float(ey) > h + 1e-9:
        raise ValueError(f"pose={pose!r}: object {object_name!r} does not fit inside the {workspace} m workspace")

    spec = mujoco.MjSpec()
    spec.modelname = f"arj_{object_label(object_name)}"
    opt = spec.option
    opt.timestep = gripper.timestep
    opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    opt.iterations = int(solver_iterations)
    opt.ls_iterations = 10
    spec.worldbody.add_light(name="sun", pos=[0, 0, 2.0], dir=[0, 0, -1])
    spec.worldbody.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[workspace, workspace, 0.01],
                            rgba=list(TABLE_RGBA), material=add_material(spec, TABLE_RGBA), group=GROUP_TABLE,
                            contype=BIT_TABLE, conaffinity=0, friction=[1.0, 0.005, 0.0001])
    obj = add_object(spec, object_name)
    extras = [add_object(spec, n, prefix=f"obj{k + 1}") for k, n in enumerate(extra_objects)]
    dis = add_distractors(spec, n_distractors, distractor_seed)
    dis = dis + add_clutter(spec, object_name, distractors, seed=distractor_seed, target_copy=target_copy)
    ginfo = _gr.add_gripper(spec, gripper)
    try:
        m = spec.compile()
    except ValueError as e:  # MuJoCo's compiler refused the model: for a mesh object, say which file
        from arj.sim.mesh_objects import MeshFileError, is_mesh_name, parse_mesh_name

        if not is_mesh_name(object_name):
            raise
        raise MeshFileError(f"mesh file {parse_mesh_name(object_name).path!r}: MuJoCo's compiler refused the "
                            f"scene built from it ({e})") from None

    def jid(name):
        return int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name))

    def aid(name):
        return int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, name))

    arm = [jid(n) for n in ginfo.arm_joints]
    fing = [jid(n) for n in ginfo.finger_joints]
    ggroup = m.geom_group
    ids = SceneIds(
        arm_qpos=tuple(int(m.jnt_qposadr[j]) for j in arm), arm_dof=tuple(int(m.jnt_dofadr[j]) for j in arm),
        arm_act=tuple(aid(f"act_{n}") for n in ginfo.arm_joints),
        finger_qpos=tuple(int(m.jnt_qposadr[j]) for j in fing), finger_dof=tuple(int(m.jnt_dofadr[j]) for j in fing),
        finger_act=tuple(aid(f"act_{n}") for n in ginfo.finger_joints),
        tcp_site=int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, ginfo.site)),
        **object_ids(m, obj),
        distractor_mocap=tuple(int(m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, d.body)])
                               for d in dis),
        gripper_geoms=tuple(int(g) for g in np.nonzero(ggroup == GROUP_GRIPPER)[0]),
        table_geom=int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table")),
        extra_root_qpos=tuple(int(m.jnt_qposadr[jid(n)]) for e in extras for n in e.root_joints),
        extra_root_dof=tuple(int(m.jnt_dofadr[jid(n)]) for e in extras for n in e.root_joints),
    )
    h = workspace / 2.0
    sinfo = SceneInfo(object=obj, gripper=ginfo, workspace=float(workspace), bounds=(-h, h, -h, h),
                      demo_pose=pose, distractors=dis, ids=ids)
    mx = mjx.put_model(m)
    scene = Scene(mj_model=m, mjx_model=mx, info=sinfo, data0=None)
    d0 = mjx.make_data(mx)
    d0 = _reset_jit(scene, d0, jnp.asarray(pose, jnp.float32))
    return dataclasses.replace(scene, data0=d0)


def joint_qpos(scene: Scene, data, name: str):
    """float32 scalar: qpos of the object joint ``name`` (one of ``scene.info.object.joints``, not the free
    joint)."""
    names = [j for j in scene.info.object.joints if not j.endswith("_free")]
    if name not in names:
        raise ValueError(f"name={name!r}: expected one of the object's joints {names}")
    return data.qpos[scene.info.ids.obj_joint_qpos[names.index(name)]]


def set_object_pose(scene: Scene, data, pose):
    """Place the object at ``pose`` float[3] = (x, y, yaw) (m, m, rad) in ``data``: the free joint's qpos
    (resting on the table, velocities zeroed) or the mocap root's pose; the object's own joints (drawers,
    button) are reset to their rest values. No kinematics (call ``mjx.kinematics`` or use ``reset``).
    Pure; vmappable over (data, pose)."""
    pose = jnp.asarray(pose, jnp.float32)
    if pose.shape != (3,):
        raise ValueError(f"pose.shape={tuple(pose.shape)}: expected (3,) = (x, y, yaw) per scene")
    ids = scene.info.ids
    x, y, yaw = pose[0], pose[1], pose[2]
    q = _quat_z(yaw)
    qpos, qvel = data.qpos, data.qvel
    if ids.obj_qpos >= 0:
        z0 = scene.info.object.param("rest_z")
        qpos = qpos.at[ids.obj_qpos:ids.obj_qpos + 7].set(jnp.concatenate([jnp.stack([x, y, jnp.float32(z0)]), q]))
        qvel = qvel.at[ids.obj_dof:ids.obj_dof + 6].set(0.0)
    if ids.obj_root_qpos:
        qpos = qpos.at[np.asarray(ids.obj_root_qpos)].set(pose)
        qvel = qvel.at[np.asarray(ids.obj_root_dof)].set(0.0)
    mocap_pos, mocap_quat = data.mocap_pos, data.mocap_quat
    if ids.obj_mocap >= 0:
        mocap_pos = mocap_pos.at[ids.obj_mocap].set(jnp.stack([x, y, jnp.float32(0.0)]))
        mocap_quat = mocap_quat.at[ids.obj_mocap].set(q)
    if ids.obj_joint_qpos:
        jq = np.asarray(ids.obj_joint_qpos)
        qpos = qpos.at[jq].set(jnp.asarray(scene.mj_model.qpos0[jq], qpos.dtype))
        qvel = qvel.at[np.asarray(ids.obj_joint_dof)].set(0.0)
    return data.replace(qpos=qpos, qvel=qvel, mocap_pos=mocap_pos, mocap_quat=mocap_quat)


def hold_root(scene: Scene, data, root_qpos):
    """Re-impose the planar root joints of an articulated object (kind "planar") at ``root_qpos`` float[3]
    with zero velocity (a no-op for other kinds). Called by the controller after every physics substep."""
    ids = scene.info.ids
    if not ids.obj_root_qpos:
        return data
    q = np.asarray(ids.obj_root_qpos)
    return data.replace(qpos=data.qpos.at[q].set(root_qpos), qvel=data.qvel.at[np.asarray(ids.obj_root_dof)].set(0.0))


def root_qpos(scene: Scene, data):
    """float32[3] planar root joint values (x, y, yaw) of an articulated object; zeros(0) for other kinds."""
    ids = scene.info.ids
    if not ids.obj_root_qpos:
        return jnp.zeros((0,), data.qpos.dtype)
    return data.qpos[np.asarray(ids.obj_root_qpos)]


def object_T(scene: Scene, data):
    """float32[4, 4] ``T_world_obj`` of the object's root body in ``data`` (after kinematics)."""
    b = scene.info.ids.obj_body
    R = data.xmat[b].reshape(3, 3)
    top = jnp.concatenate([R, data.xpos[b][:, None]], -1)
    return jnp.concatenate([top, jnp.array([[0.0, 0.0, 0.0, 1.0]], top.dtype)], 0)


def object_pose(scene: Scene, data):
    """float32[3] (x, y, yaw) of the object's root body in ``data`` (after kinematics)."""
    T = object_T(scene, data)
    return jnp.stack([T[0, 3], T[1, 3], yaw_of(T)])


def _reset(scene: Scene, data, pose, T_ee=None, g=0.0):
    data = set_object_pose(scene, data, pose)
    if T_ee is None:
        T_ee = _gr.facing_down(0.0, 0.0, START_HEIGHT, 0.0)
    data = data.replace(ctrl=jnp.zeros_like(data.ctrl))
    return _gr.set_gripper_pose(scene, data, T_ee, g)


_reset_jit = jax.jit(_reset, static_argnums=0)


def reset(scene: Scene, pose=None, T_ee=None, g=0.0):
    """mjx.Data of ``scene`` with the object at ``pose`` (x, y, yaw; default the demo pose) and the gripper
    at ``T_ee`` (default facing down at ``START_HEIGHT`` above the centre), fingers at command ``g``,
    everything at rest, after kinematics. Pure; vmappable over ``pose`` / ``T_ee``."""
    pose = jnp.asarray(scene.info.demo_pose if pose is None else pose, jnp.float32)
    return _reset_jit(scene, scene.data0, pose, T_ee, g)


def on_model_device(scene, tree):
    """``tree`` (a pytree of arrays: a batched ``mjx.Data``, poses, actions) committed to the device that holds
    ``scene.mjx_model``, unless one of its arrays is laid over several devices (then it is returned as it is).

    MJX commits the model and ``data0`` to a device, while a jitted program fed only host arrays returns
    uncommitted arrays; a program lowers to different code for committed and uncommitted inputs (sharding
    annotations), so without this one physics or exploration program compiled twice: once for data derived
    from ``data0`` (the demo), once for ``live_data``'s (``arj.parallel.commit_to_one_device``)."""
    return commit_to_one_device(tree, like=scene.mjx_model)


@partial(jax.jit, static_argnums=0)
def _live(scene, poses):
    return jax.vmap(lambda p: _reset(scene, scene.data0, p))(poses)


@partial(jax.jit, static_argnums=0)
def _live_cluttered(scene, poses, distractor_poses):
    def one(p, dp):
        return _reset(scene, set_distractor_poses(scene, scene.data0, dp), p)

    return jax.vmap(one)(poses, distractor_poses)


def check_distractor_poses(scene: Scene, distractor_poses, n: int):
    """``distractor_poses`` as float32[n, N, 3] (N = ``len(scene.info.distractors)``); ValueError naming the
    argument for a wrong shape or non-finite values (a parked distractor is at x = y = ``PARK``, finite)."""
    nd = len(scene.info.distractors)
    dp = jnp.asarray(distractor_poses, jnp.float32)
    if dp.shape != (n, nd, 3):
        raise ValueError(f"distractor_poses.shape={tuple(dp.shape)}: expected ({n}, {nd}, 3) = (x, y, yaw) per "
                         f"scene and distractor (the scene has {nd} distractors)")
    if not bool(jnp.all(jnp.isfinite(dp))):
        raise ValueError("distractor_poses holds NaN/inf: expected finite (x, y, yaw) in m, m, rad (park a "
                         f"distractor at x = y = {PARK:g})")
    return dp


def live_data(scene: Scene, poses, distractor_poses=None):
    """Batched ``mjx.Data`` [n] of ``n`` live scenes: object at ``poses[k]`` (float[n, 3], e.g. from
    ``sample_live_poses``), gripper at the start pose, and the scene's distractors at ``distractor_poses[k]``
    (float[n, N, 3] = (x, y, yaw) per distractor, e.g. from ``arj.sim.clutter.sample_clutter``; None = every
    distractor where ``data0`` has it: parked). One model for all (see the module docstring)."""
    poses = jnp.asarray(poses, jnp.float32)
    if poses.ndim != 2 or poses.shape[1] != 3:
        raise ValueError(f"poses.shape={tuple(poses.shape)}: expected (n, 3) = (x, y, yaw) per scene")
    if distractor_poses is None:
        return on_model_device(scene, _live(scene, poses))
    return on_model_device(scene, _live_cluttered(scene, poses,
                                                  check_distractor_poses(scene, distractor_poses, poses.shape[0])))


def sample_live_poses(key, n: int, object_name: str, workspace: float | None = None,
                      yaw_range_deg=(-45.0, 45.0), demo_yaw: float = 0.0):
    """Draw ``n`` live object poses float32[n, 3] = (x, y, yaw) (m, m, rad) from ``key``.

    yaw = ``demo_yaw`` (rad) + uniform(``yaw_range_deg``) (deg); then x and y uniform over the positions
    where the object's footprint rectangle, turned by that yaw, lies inside the workspace
    (``default_workspace(object_name)`` by default). ``object_name`` may be a mesh path (as ``make_scene``).
    Deterministic per key. ValueError for an unknown object, a bad ``n`` or range, or a workspace too small for
    the object at some yaw of the range.
    """
    _check_name(object_name)
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n={n!r}: expected a positive integer number of scenes")
    lo, hi = (float(v) for v in yaw_range_deg)
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
        raise ValueError(f"yaw_range_deg={yaw_range_deg!r}: expected (low, high) degrees with low <= high")
    workspace = default_workspace(object_name) if workspace is None else workspace
    info = object_info(object_name)
    yaws_check = float(demo_yaw) + np.radians(np.linspace(lo, hi, 181))
    _check_workspace(workspace, info, yaws_check)
    k_yaw, k_x, k_y = jax.random.split(key, 3)
    yaw = float(demo_yaw) + jnp.radians(jax.random.uniform(k_yaw, (n,), jnp.float32, lo, hi))
    ex, ey = placed_extents(info, yaw)
    h = workspace / 2.0
    x = (h - ex) * jax.random.uniform(k_x, (n,), jnp.float32, -1.0, 1.0)
    y = (h - ey) * jax.random.uniform(k_y, (n,), jnp.float32, -1.0, 1.0)
    return jnp.stack([x, y, yaw], -1)


def heightmap_spec(scene: Scene, pixel_size: float = 0.002, margin: float = 0.0, z_max: float = 0.5) -> HeightmapSpec:
    """The heightmap grid of a scene -- the one place it is derived: the workspace ``scene.info.bounds``
    grown by ``margin`` m on each side, at ``pixel_size`` m per cell, heights up to ``z_max`` m.

    E.g. ``heightmap_spec(scene)`` (2 mm cells over the workspace) or the live grid
    ``heightmap_spec(scene, cfg.pixel_size, cfg.map_margin)``. Raises ValueError for a negative or
    non-finite ``margin`` (and, from ``HeightmapSpec``, for a bad ``pixel_size`` / ``z_max``).
    """
    if not (isinstance(margin, (int, float, np.integer, np.floating)) and math.isfinite(float(margin))
            and margin >= 0):
        raise ValueError(f"margin={margin!r}: expected a finite margin >= 0 m around the workspace")
    x0, x1, y0, y1 = scene.info.bounds
    m = margin
    return HeightmapSpec(x_min=x0 - m, x_max=x1 + m, y_min=y0 - m, y_max=y1 + m, pixel_size=pixel_size, z_max=z_max)


def render_mask(scene: Scene, gripper: bool = False, table: bool = True, distractors: bool = True):
    """bool[ngeom] geom mask for ``arj.sim.camera.render_depth(geom_mask=...)``: the object always, the table,
    distractors and the gripper's own geoms as asked (default: everything but the gripper)."""
    m = scene.mj_model
    grp = np.asarray(m.geom_group)
    mask = np.ones(m.ngeom, bool)
    if not gripper:
        mask &= grp != GROUP_GRIPPER
    if not table:
        mask[scene.info.ids.table_geom] = False
    if not distractors:
        mask &= grp != GROUP_DISTRACTOR
    return mask


def set_distractor_poses(scene: Scene, data, poses):
    """Place the distractors at ``poses`` float[n_distractors, 3] = (x, y, yaw) on the table (mocap). Use
    x = y = 1e3 or z below the table to hide one. No kinematics. Pure; vmappable."""
    ids = scene.info.ids
    nd = len(ids.distractor_mocap)
    poses = jnp.asarray(poses, jnp.float32)
    if poses.shape != (nd, 3):
        raise ValueError(f"poses.shape={tuple(poses.shape)}: expected ({nd}, 3) = (x, y, yaw) per distractor")
    if nd == 0:
        return data
    mid = np.asarray(ids.distractor_mocap)
    z = jnp.asarray([d.z for d in scene.info.distractors], jnp.float32)
    pos = jnp.stack([poses[:, 0], poses[:, 1], z], -1)
    return data.replace(mocap_pos=data.mocap_pos.at[mid].set(pos),
                        mocap_quat=data.mocap_quat.at[mid].set(_quat_z(poses[:, 2])))


def sample_distractor_poses(key, scene: Scene, object_pose_xyyaw, margin: float = 0.01, tries: int = 16):
    """float32[n_distractors, 3] random distractor poses inside the workspace whose footprint circles keep
    ``margin`` m clear of the object's footprint circle at ``object_pose_xyyaw`` (x, y, yaw); after
    ``tries`` rejected candidates the last one is kept. Deterministic per key; vmappable over keys."""
    dis = scene.info.distractors
    if not dis:
        return jnp.zeros((0, 3), jnp.float32)
    h = scene.info.workspace / 2.0
    r = jnp.asarray([d.radius for d in dis], jnp.float32)
    op = jnp.asarray(object_pose_xyyaw, jnp.float32)
    kxy, kyaw = jax.random.split(key)
    cand = jax.random.uniform(kxy, (tries, len(dis), 2), jnp.float32, -1.0, 1.0) * (h - r)[None, :, None]
    dist = jnp.linalg.norm(cand - op[None, None, :2], axis=-1)
    ok = dist > (scene.info.object.radius + r[None] + margin)
    first = jnp.where(jnp.any(ok, 0), jnp.argmax(ok, 0), tries - 1)
    xy = jnp.take_along_axis(cand, first[None, :, None], 0)[0]
    yaw = jax.random.uniform(kyaw, (len(dis),), jnp.float32, -math.pi, math.pi)
    return jnp.concatenate([xy, yaw[:, None]], -1)


def check_object_names(names, allowed=REACH_OBJECTS, *, key: str = "objects", workspace: float | None = None,
                       yaw_range_deg=(-45.0, 45.0), demo_yaw: float = 0.0) -> tuple:
    """Validate a study's object names before anything runs; returns them as a tuple.

    Each name must be one of ``allowed`` (default ``REACH_OBJECTS``) or a mesh file path that loads, passes
    the mesh checks (``arj.sim.mesh_objects``) and whose footprint fits the workspace (``workspace`` m, default
    that of the object, 0.5 m) at every yaw ``demo_yaw + yaw_range_deg`` that ``sample_live_poses`` may draw.
    Raises ``arj.config.ConfigError`` (a ValueError) naming ``key``, the value and the problem (for a mesh: the
    file). For a study config's ``__post_init__`` in place of ``choices=`` (which cannot accept paths)."""
    from arj.config import ConfigError
    from arj.sim import mesh_objects

    if isinstance(names, str) or not all(isinstance(n, str) for n in names):
        raise ConfigError(f"{key}: {names!r}: expected a list of object names ({OBJECT_NAME_HELP})")
    allowed = tuple(allowed)
    out = tuple(names)
    for n in out:
        if n in allowed:
            continue
        if not mesh_objects.is_mesh_name(n):
            raise ConfigError(f"{key}: {n!r} is not one of {list(allowed)} and not a mesh file path (ending in "
                              f"{', '.join(mesh_objects.MESH_SUFFIXES)})")
        try:
            info = object_info(n)
            lo, hi = (float(v) for v in yaw_range_deg)
            ws = 0.5 if workspace is None else workspace
            _check_workspace(ws, info, float(demo_yaw) + np.radians(np.linspace(lo, hi, 181)))
        except ValueError as e:
            raise ConfigError(f"{key}: {e}") from None
    return out
