"""Floating parallel-jaw gripper with a rigidly mounted wrist camera, its kinematics and its controller.

Model (added to a scene's MjSpec by ``add_gripper``): one base body on six joints -- world slides x, y, z,
then hinges yaw (about z), pitch (about the new y), roll (about the new x), so the base rotation is
``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` as ``arj.geometry.pose_from_xyzrpy`` -- carrying the palm, the wrist
camera housing and two finger bodies on slide joints. Every joint is driven by a stiff position actuator
(PD: actuator gain kp, joint damping D integrated implicitly by MuJoCo's Euler integrator, velocity
feed-forward ``D * v_target`` through ``qfrc_applied``); every gripper body is gravity compensated
(``gravcomp = 1``), so in free space the gripper tracks its joint targets without steady-state error.

End-effector (EE) frame: origin at the tool centre point (TCP), midway between the finger pads,
``tip_offset`` (2.5 cm) above the finger tips; z = approach axis (out of the palm towards the finger
tips), x = finger-opening axis, y = z x x. ``T_world_ee = pose_from_xyzrpy(x, y, z, roll, pitch, yaw) @
Rx(pi)`` of the six arm joints, so all-zero arm angles mean "facing down" with EE x along world +x.

Wrist camera: OpenCV frame with the EE frame's axes (x along the finger-opening axis, y = EE y, z along
the approach axis: it looks down when the gripper faces down), at ``GripperConfig.cam_offset`` in the EE
frame (default 9 cm behind the TCP along the approach axis and 5 cm to the side), D435 depth field of
view at 320 x 180 by default. ``GripperInfo.T_ee_cam`` and ``GripperInfo.gripper_box_cam`` (camera-frame
box holding the fingers and palm, for ``arj.geometry.fuse_heightmap(gripper_box=...)``).

Actions: ``[vx, vy, vz, w_roll, w_pitch, w_yaw, g]``: linear (m/s) and angular (rad/s) velocity of the EE
frame expressed in the EE frame (w_roll about EE x, w_pitch about EE y, w_yaw about EE z -- facing down,
EE z points down, so +w_yaw turns the gripper clockwise seen from above, i.e. world yaw decreases), held
for one control period ``control_dt`` (0.05 s = 10 physics substeps of 5 ms by default); ``g`` in [0, 1]
is the gripper command (0 open, 1 closed). The commanded target pose integrates the twist exactly:
``T_target <- T_target @ expm(dt * [w, v])`` (constant body-frame twist over the period); the joint
targets are interpolated linearly over the substeps. Pose-target mode (``step_to_pose`` /
``move_to_pose``) drives the targets towards a given ``T_world_ee`` with a speed limit.

The gripper state is ``mjx.Data`` itself: ``ctrl[:6]`` holds the current arm joint targets, ``ctrl[6:8]``
the finger targets.
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax import lax
from mujoco import mjx

from arj.geometry import Intrinsics, d435, matmul, pose_from_xyzrpy, se3_exp, wrap_angle, xyzrpy_from_pose
from arj.sim.objects import (BIT_FINGER, BIT_GRASP, BIT_TABLE, GROUP_GRIPPER, GROUP_OBJECT, _BOX, _Builder,
                             add_material)

__all__ = [
    "GripperConfig", "GripperInfo", "add_gripper", "ARM_JOINTS", "FINGER_JOINTS",
    "fk", "ik", "ee_pose", "camera_pose", "set_gripper_pose", "check_action", "finger_target",
    "step", "step_to_pose", "move_to_pose", "rollout", "se3_exp", "RX_PI", "facing_down", "integrate_twists",
]

ARM_JOINTS = ("gripper_x", "gripper_y", "gripper_z", "gripper_yaw", "gripper_pitch", "gripper_roll")
FINGER_JOINTS = ("gripper_finger_l", "gripper_finger_r")
RX_PI = np.diag([1.0, -1.0, -1.0, 1.0])  # 4x4 rotation by pi about x: base frame -> EE frame

FINGER_HALF = (0.005, 0.01, 0.03)  # finger box half sizes (x: thickness along the opening axis)
FINGER_OPEN = 0.035                # m, gap between a finger's inner face and the TCP when open
FINGER_CLOSED = -0.01              # m, target when closed (past contact, so the fingers squeeze)
TIP_OFFSET = 0.025                 # m, finger tips below the TCP along the approach axis


@dataclasses.dataclass(frozen=True)
class GripperConfig:
    """Gripper and wrist-camera settings (hashable).

    width, height: wrist-camera image size in pixels (default 320 x 180); hfov_deg, vfov_deg: its field of
    view (D435 depth: 87 x 58). cam_offset: camera position in the EE frame (m). control_dt: control period
    (s); n_substeps: physics steps per control period (timestep = control_dt / n_substeps). kp_lin (N/m),
    kp_rot (N m/rad), kp_finger (N/m): actuator gains; armature_lin (kg), armature_rot (kg m^2): added joint
    inertia (keeps the stiff servo stable at the timestep). finger_force: max finger force (N).
    ring: hold the square ring of the ring-on-peg task between the fingers.
    """

    width: int = 320
    height: int = 180
    hfov_deg: float = 87.0
    vfov_deg: float = 58.0
    cam_offset: tuple = (0.0, -0.05, -0.09)
    control_dt: float = 0.05
    n_substeps: int = 10
    kp_lin: float = 20000.0
    kp_rot: float = 500.0
    kp_finger: float = 1500.0
    armature_lin: float = 1.0
    armature_rot: float = 0.1
    finger_force: float = 30.0
    ring: bool = False

    def __post_init__(self):
        for name in ("width", "height", "n_substeps"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v <= 0:
                raise ValueError(f"GripperConfig.{name}={v!r}: expected a positive integer")
        for name in ("control_dt", "kp_lin", "kp_rot", "kp_finger", "armature_lin", "armature_rot", "finger_force"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"GripperConfig.{name}={v!r}: expected a positive finite number")
        if len(self.cam_offset) != 3:
            raise ValueError(f"GripperConfig.cam_offset={self.cam_offset!r}: expected 3 numbers (m, EE frame)")

    @property
    def timestep(self) -> float:
        """Physics timestep (s)."""
        return self.control_dt / self.n_substeps

    @property
    def intrinsics(self) -> Intrinsics:
        """The wrist camera's ``Intrinsics``."""
        return d435(self.width, self.height, self.hfov_deg, self.vfov_deg)


@dataclasses.dataclass(frozen=True)
class GripperInfo:
    """What a built gripper exposes (hashable).

    config: its ``GripperConfig``; T_ee_cam: 4x4 (tuple of tuples) camera -> EE pose; gripper_box_cam:
    ((xmin, ymin, zmin), (xmax, ymax, zmax)) camera-frame box (m) holding the fingers (fully open) and the
    palm; tip_offset: finger tips along the approach axis from the TCP (m); finger_open / finger_closed:
    finger joint targets for g = 0 / 1 (m, inner face from the TCP); body: base body name; site: TCP site
    name; arm_joints, finger_joints: joint names; damping: per-arm-joint damping (for the feed-forward).
    """

    config: GripperConfig
    T_ee_cam: tuple
    gripper_box_cam: tuple
    tip_offset: float
    finger_open: float
    finger_closed: float
    body: str
    site: str
    arm_joints: tuple
    finger_joints: tuple
    damping: tuple

    @property
    def intrinsics(self) -> Intrinsics:
        return self.config.intrinsics

    def T_ee_cam_array(self) -> np.ndarray:
        """float64[4, 4] camera -> EE pose."""
        return np.asarray(self.T_ee_cam, float)

    def gripper_box_array(self) -> np.ndarray:
        """float32[2, 3] camera-frame gripper box for ``fuse_heightmap(gripper_box=...)``."""
        return np.asarray(self.gripper_box_cam, np.float32)


def facing_down(x, y, z, yaw=0.0):
    """float32[..., 4, 4] EE pose facing down with the TCP at (x, y, z) m and the finger-opening axis EE x at
    world yaw ``yaw`` (rad, CCW about +z): ``planar_pose(x, y, yaw, z) @ Rx(pi)``."""
    return matmul(pose_from_xyzrpy(x, y, z, 0.0, 0.0, yaw), jnp.asarray(RX_PI, jnp.float32))


def add_gripper(spec: mujoco.MjSpec, config: GripperConfig = GripperConfig()) -> GripperInfo:
    """Add the floating gripper (base body ``gripper``, TCP site ``gripper_tcp``, wrist camera
    ``gripper_cam``) and its 8 position actuators (ctrl order: 6 arm joints as ``ARM_JOINTS``, then the
    two fingers) to ``spec``. Returns its ``GripperInfo``."""
    b = _Builder(spec, "gripper", group=GROUP_GRIPPER)
    dark, steel = (0.15, 0.15, 0.17, 1.0), (0.6, 0.6, 0.65, 1.0)
    base = spec.worldbody.add_body(name="gripper", pos=[0, 0, 0], gravcomp=1.0)
    lin_damp = 2.0 * math.sqrt(config.kp_lin * (config.armature_lin + 0.6))
    rot_damp = 2.0 * math.sqrt(config.kp_rot * (config.armature_rot + 0.003))
    damping = []
    for name, jt, axis in zip(ARM_JOINTS, ["slide"] * 3 + ["hinge"] * 3,
                              [(1, 0, 0), (0, 1, 0), (0, 0, 1), (0, 0, 1), (0, 1, 0), (1, 0, 0)]):
        lin = jt == "slide"
        base.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_SLIDE if lin else mujoco.mjtJoint.mjJNT_HINGE,
                       axis=list(axis), armature=config.armature_lin if lin else config.armature_rot,
                       damping=lin_damp if lin else rot_damp, limited=mujoco.mjtLimited.mjLIMITED_FALSE)
        damping.append(lin_damp if lin else rot_damp)
    # geometry in the base frame B (z up when facing down); EE = B @ Rx(pi)
    b.geom(base, _BOX, (0.05, 0.02, 0.01), pos=(0, 0, 0.045), rgba=dark, mass=0.3)            # palm
    b.geom(base, _BOX, (0.02, 0.02, 0.03), pos=(0, 0, 0.085), rgba=steel, mass=0.1)           # wrist
    cx, cy, cz = config.cam_offset
    b.geom(base, _BOX, (0.045, 0.012, 0.012), pos=(cx, -cy, -cz + 0.012), rgba=dark, mass=0.05)  # camera housing
    base.add_site(name="gripper_tcp", pos=[0, 0, 0], quat=[0, 1, 0, 0])
    # MuJoCo camera (viewer only): looks along its -z = base -z = EE z, its x = EE x
    base.add_camera(name="gripper_cam", pos=[cx, -cy, -cz], quat=[1, 0, 0, 0], fovy=config.vfov_deg)
    if config.ring:  # square ring (4 boxes) between the fingers, visible to the camera, collides with the peg
        rb = _Builder(spec, "ring", group=GROUP_OBJECT)
        o, w, hz = 0.03, 0.008, 0.006
        for pos, size in (((o - w / 2, 0, 0), (w / 2, o, hz)), ((-o + w / 2, 0, 0), (w / 2, o, hz)),
                          ((0, o - w / 2, 0), (o - w, w / 2, hz)), ((0, -o + w / 2, 0), (o - w, w / 2, hz))):
            rb.geom(base, _BOX, size, pos=pos, rgba=(0.2, 0.4, 0.9, 1.0), mass=0.01,
                    contype=BIT_FINGER, conaffinity=BIT_TABLE | BIT_GRASP)
    fx, fy, fz = FINGER_HALF
    fdamp = 2.0 * math.sqrt(config.kp_finger * 0.1)
    for name, sgn in zip(FINGER_JOINTS, (-1.0, 1.0)):
        fb = base.add_body(name=name, pos=[0, 0, 0], gravcomp=1.0)
        fb.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[sgn, 0, 0], range=[0.0, FINGER_OPEN],
                     limited=mujoco.mjtLimited.mjLIMITED_TRUE, armature=0.1, damping=fdamp)
        b.geom(fb, _BOX, (fx, fy, fz), pos=(sgn * fx, 0, fz - TIP_OFFSET), rgba=steel, mass=0.03,
               contype=BIT_FINGER, conaffinity=BIT_TABLE | BIT_GRASP, friction=(1.5, 0.03, 0.001), condim=4,
               solref=(0.01, 1.0), name=f"{name}_pad")
    for name, kp in zip(ARM_JOINTS, [config.kp_lin] * 3 + [config.kp_rot] * 3):
        act = spec.add_actuator(name=f"act_{name}", target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=kp)
    for name in FINGER_JOINTS:
        act = spec.add_actuator(name=f"act_{name}", target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=config.kp_finger)
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-config.finger_force, config.finger_force]
    add_material(spec, dark)
    T_ee_cam = np.eye(4)
    T_ee_cam[:3, 3] = config.cam_offset
    # gripper box in the camera frame: fingers fully open and the palm, with a 1 cm margin
    reach_x = FINGER_OPEN + 2 * fx + 0.01
    lo_ee = np.array([-max(reach_x, 0.06), -0.03, -0.1])
    hi_ee = np.array([max(reach_x, 0.06), 0.03, TIP_OFFSET + 0.01])
    off = np.asarray(config.cam_offset)
    box = (tuple(float(v) for v in lo_ee - off), tuple(float(v) for v in hi_ee - off))
    return GripperInfo(config=config, T_ee_cam=tuple(tuple(float(v) for v in r) for r in T_ee_cam),
                       gripper_box_cam=box, tip_offset=TIP_OFFSET, finger_open=FINGER_OPEN,
                       finger_closed=FINGER_CLOSED, body="gripper", site="gripper_tcp", arm_joints=ARM_JOINTS,
                       finger_joints=FINGER_JOINTS, damping=tuple(damping))


# ----------------------------------------------------------------------------------------------------------
# kinematics
# ----------------------------------------------------------------------------------------------------------
def fk(q):
    """float32[..., 4, 4] ``T_world_ee`` from arm joint values ``q`` float[..., 6] = (x, y, z, yaw, pitch, roll)
    (m, rad)."""
    q = jnp.asarray(q, jnp.float32)
    T = pose_from_xyzrpy(q[..., 0], q[..., 1], q[..., 2], q[..., 5], q[..., 4], q[..., 3])
    return matmul(T, jnp.asarray(RX_PI, jnp.float32))


def _ix(t):
    return np.asarray(t, np.int32)


def ik(T_world_ee, q_ref=None):
    """Arm joint values float32[..., 6] = (x, y, z, yaw, pitch, roll) reaching ``T_world_ee`` [..., 4, 4].
    Yaw and roll are unwrapped to lie within pi of ``q_ref`` [..., 6] (default 0), so targets turn the
    short way and the yaw joint may exceed pi. Exact away from pitch = +-90 deg (gimbal lock)."""
    T = matmul(jnp.asarray(T_world_ee, jnp.float32), jnp.asarray(RX_PI, jnp.float32))
    x, y, z, roll, pitch, yaw = jnp.moveaxis(xyzrpy_from_pose(T), -1, 0)
    if q_ref is not None:
        q_ref = jnp.asarray(q_ref, jnp.float32)
        yaw = q_ref[..., 3] + wrap_angle(yaw - q_ref[..., 3])
        roll = q_ref[..., 5] + wrap_angle(roll - q_ref[..., 5])
    return jnp.stack([x, y, z, yaw, pitch, roll], -1)


def integrate_twists(T_world_ee, actions, control_dt: float = 0.05):
    """Kinematic replay (no physics): the EE poses float32[T, 4, 4] after each of the actions float[T, 7]
    (only the twist ``[:6]`` is used) from ``T_world_ee`` [4, 4], ``T_{k+1} = T_k @ expm(control_dt * xi_k)``
    -- exactly the commanded target path of ``step``. For kinematic studies (reach) and expert checks."""
    a = check_action(actions)
    if a.ndim != 2:
        raise ValueError(f"actions.shape={tuple(a.shape)}: expected (T, 7)")

    def body(T, act):
        T = matmul(T, se3_exp(act[:6] * control_dt))
        return T, T

    _, traj = lax.scan(body, jnp.asarray(T_world_ee, jnp.float32), a)
    return traj


def ee_pose(scene, data):
    """float32[4, 4] ``T_world_ee`` of the TCP site in ``data`` (after kinematics; vmappable)."""
    sid = scene.info.ids.tcp_site
    R = data.site_xmat[sid].reshape(3, 3)
    top = jnp.concatenate([R, data.site_xpos[sid][:, None]], -1)
    return jnp.concatenate([top, jnp.array([[0.0, 0.0, 0.0, 1.0]], top.dtype)], 0)


def camera_pose(scene, data):
    """float32[4, 4] ``T_world_cam`` (OpenCV camera frame) of the wrist camera in ``data``."""
    return matmul(ee_pose(scene, data), jnp.asarray(scene.info.gripper.T_ee_cam, jnp.float32))


def finger_target(g, info: GripperInfo):
    """Finger joint target (m) for gripper command ``g`` in [0, 1] (clipped): open at 0, closed at 1."""
    g = jnp.clip(jnp.asarray(g, jnp.float32), 0.0, 1.0)
    return (1.0 - g) * info.finger_open + g * info.finger_closed


def _set_arm(scene, data, q, g):
    ids = scene.info.ids
    f = finger_target(g, scene.info.gripper)
    fq = jnp.clip(f, 0.0, scene.info.gripper.finger_open)
    qpos = data.qpos.at[_ix(ids.arm_qpos)].set(q).at[_ix(ids.finger_qpos)].set(fq)
    qvel = data.qvel.at[_ix(ids.arm_dof)].set(0.0).at[_ix(ids.finger_dof)].set(0.0)
    ctrl = data.ctrl.at[_ix(ids.arm_act)].set(q).at[_ix(ids.finger_act)].set(f)
    return data.replace(qpos=qpos, qvel=qvel, ctrl=ctrl)


def set_gripper_pose(scene, data, T_world_ee, g=0.0):
    """Kinematic pose setter: put the gripper at ``T_world_ee`` float[4, 4] (its joints AND its targets),
    fingers at the position of command ``g``, gripper velocities zero, then ``mjx.kinematics`` so
    ``ee_pose`` / ``camera_pose`` / geom poses (for rendering) are current. No physics integration.
    Returns the new ``mjx.Data``; pure and vmappable."""
    T = jnp.asarray(T_world_ee, jnp.float32)
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"T_world_ee.shape={tuple(T.shape)}: expected (4, 4)")
    q = ik(T, data.ctrl[_ix(scene.info.ids.arm_act)])
    data = _set_arm(scene, data, q, g)
    return mjx.kinematics(scene.mjx_model, data)


# ----------------------------------------------------------------------------------------------------------
# control
# ----------------------------------------------------------------------------------------------------------
def check_action(action):
    """Validate one action (or a batch [..., 7]): float, last axis 7, finite, g in [0, 1] (values checked
    when concrete, i.e. outside jit). Returns it as float32; ValueError otherwise."""
    a = jnp.asarray(action)
    if a.ndim < 1 or a.shape[-1] != 7:
        raise ValueError(f"action.shape={tuple(a.shape)}: expected (..., 7) = [vx, vy, vz, w_roll, w_pitch, "
                         "w_yaw, g] in the EE frame")
    if not (jnp.issubdtype(a.dtype, jnp.floating) or jnp.issubdtype(a.dtype, jnp.integer)):
        raise ValueError(f"action.dtype={a.dtype}: expected a real number dtype")
    a = a.astype(jnp.float32)
    if not isinstance(a, jax.core.Tracer):
        an = np.asarray(a)
        if not np.all(np.isfinite(an)):
            raise ValueError("action holds NaN or inf: expected finite velocities (m/s, rad/s) and g")
        if np.any(an[..., 6] < 0.0) or np.any(an[..., 6] > 1.0):
            raise ValueError(f"action g={an[..., 6]!r}: expected the gripper command in [0, 1]")
    return a


def _advance(scene, data, q0, q1, g):
    """One control period: arm targets ramp linearly q0 -> q1 over the substeps with velocity
    feed-forward, fingers at the target of ``g``; ``n_substeps`` calls of ``mjx.step``."""
    ids, cfg = scene.info.ids, scene.info.gripper.config
    n = cfg.n_substeps
    v = (q1 - q0) / cfg.control_dt
    damping = jnp.asarray(scene.info.gripper.damping, v.dtype)
    ff = jnp.zeros_like(data.qfrc_applied).at[_ix(ids.arm_dof)].set(damping * v)
    f = finger_target(g, scene.info.gripper)
    model = scene.mjx_model
    hold = ids.obj_root_qpos
    hold_dof = ids.obj_root_dof
    if ids.extra_root_qpos:   # several interacting objects (arj.sim.multi): every planar root is held, sorted
        order = np.argsort(np.asarray(hold + ids.extra_root_qpos))
        hold = tuple(int(v) for v in np.asarray(hold + ids.extra_root_qpos)[order])
        hold_dof = tuple(int(v) for v in np.asarray(ids.obj_root_dof + ids.extra_root_dof)[order])
    root = data.qpos[_ix(hold)] if hold else None

    def body(i, d):
        target = q0 + (i.astype(q0.dtype) / n) * (q1 - q0)
        ctrl = d.ctrl.at[_ix(ids.arm_act)].set(target).at[_ix(ids.finger_act)].set(f)
        d = mjx.step(model, d.replace(ctrl=ctrl, qfrc_applied=ff))
        if hold:  # articulated object's planar root: re-impose its pose (see arj.sim.scene)
            d = d.replace(qpos=d.qpos.at[_ix(hold)].set(root), qvel=d.qvel.at[_ix(hold_dof)].set(0.0))
        return d

    data = lax.fori_loop(0, n, body, data)
    ctrl = data.ctrl.at[_ix(ids.arm_act)].set(q1)
    return data.replace(ctrl=ctrl, qfrc_applied=jnp.zeros_like(data.qfrc_applied))


def step(scene, data, action):
    """One control period of the velocity action ``action`` float[7] = [vx, vy, vz, w_roll, w_pitch, w_yaw, g]
    (EE frame, m/s and rad/s; g in [0, 1]) from ``data`` (``mjx.Data``). Returns the next ``mjx.Data``.
    Pure; vmap over (data, action) for batches of scenes; jit with the scene static."""
    a = check_action(action)
    if a.shape != (7,):
        raise ValueError(f"action.shape={tuple(a.shape)}: expected (7,) per scene (vmap for batches)")
    q0 = data.ctrl[_ix(scene.info.ids.arm_act)]
    T1 = matmul(fk(q0), se3_exp(a[:6] * scene.info.gripper.config.control_dt))
    q1 = ik(T1, q0)
    return _advance(scene, data, q0, q1, a[6])


def step_to_pose(scene, data, T_target, g=0.0, max_speed=0.2, max_ang_speed=1.0):
    """One control period of pose-target mode: the arm targets move towards ``ik(T_target)`` (float[4, 4]
    ``T_world_ee``) by at most ``max_speed`` m/s (each of x, y, z) and ``max_ang_speed`` rad/s (each joint
    angle), scaled jointly so the path is a straight line in joint space. Returns the next ``mjx.Data``."""
    T = jnp.asarray(T_target, jnp.float32)
    if T.shape != (4, 4):
        raise ValueError(f"T_target.shape={tuple(T.shape)}: expected (4, 4) per scene")
    dt = scene.info.gripper.config.control_dt
    q0 = data.ctrl[_ix(scene.info.ids.arm_act)]
    dq = ik(T, q0) - q0
    lim = jnp.array([max_speed] * 3 + [max_ang_speed] * 3, jnp.float32) * dt
    s = jnp.minimum(1.0, jnp.min(lim / jnp.maximum(jnp.abs(dq), 1e-12)))
    return _advance(scene, data, q0, q0 + s * dq, g)


def move_to_pose(scene, data, T_target, g=0.0, n_steps: int = 40, max_speed=0.2, max_ang_speed=1.0):
    """``n_steps`` control periods of ``step_to_pose`` (``lax.scan``): reaches ``T_target`` if it lies within
    ``n_steps * control_dt`` at the speed limits; the remaining periods hold and settle."""
    def body(d, _):
        return step_to_pose(scene, d, T_target, g, max_speed, max_ang_speed), None

    data, _ = lax.scan(body, data, None, length=int(n_steps))
    return data


def rollout(scene, data, actions):
    """Roll out actions float[T, 7] (one per control period) with ``lax.scan``. Returns ``(data, traj)``:
    the final ``mjx.Data`` and a dict of per-step arrays after each period: ``ee_pose`` float32[T, 4, 4],
    ``qpos`` float32[T, nq], ``target`` float32[T, 4, 4] (the commanded ``fk(ctrl[:6])``)."""
    a = check_action(actions)
    if a.ndim != 2:
        raise ValueError(f"actions.shape={tuple(a.shape)}: expected (T, 7) per scene (vmap for batches)")

    def body(d, act):
        d = step(scene, d, act)
        return d, {"ee_pose": ee_pose(scene, d), "qpos": d.qpos,
                   "target": fk(d.ctrl[_ix(scene.info.ids.arm_act)])}

    return lax.scan(body, data, a)
