"""Procedural object library (MjSpec builders) for the table-top studies.

The objects of the studies (``OBJECT_NAMES``) are built from boxes, capsules and spheres only, so that MJX can
both ray-cast and collide them (docs/design.md, "Known limits of MJX"). Cylinders are a supported part too
(``can``, in ``EXTRA_OBJECTS``: MJX collides cylinders with the table plane, spheres and capsules, not with
boxes, so a cylinder may be a support but not a part the box fingers grasp), and any triangle-mesh file
(OBJ, STL, PLY) is an object named by its path (``arj.sim.mesh_objects``, docs/objects.md). Each builder
adds one body tree under the world body of an ``mujoco.MjSpec`` and returns an ``ObjectInfo`` with what the
scene, the scripted experts and the success checks need: the root body, how the object is posed per scene
(``kind``), its footprint for placement, named interaction frames in the object frame, joint names and task
parameters.

Object frame: origin on the table top (z = 0) at the centre of the footprint, z up. An object posed at
``(x, y, yaw)`` has ``T_world_obj = planar_pose(x, y, yaw)``.

Interaction frames are top-down end-effector poses ``(x, y, z, yaw)`` in the object frame: the tool centre
point (TCP, between the finger pads, see ``arj.sim.gripper``) at ``(x, y, z)`` with the gripper facing down
and its finger-opening axis (EE x) at angle ``yaw`` about the object's +z; ``ObjectInfo.ee_pose(name)``
turns one into a 4x4 ``T_obj_ee``. Frames per object: ``reach`` (every object: the reference pose of the
reach study, TCP above the object); ``grasp`` (mug: the vertical handle bar, fingers straddling it along
the object's y; drawer: the bottom drawer's handle bar, fingers straddling it along the pull direction)
and ``handle0..2`` (drawer, bottom to top); ``press`` (button: the centre of the cap's TOP face -- the
closed finger tips go there, i.e. the TCP ``tip_offset`` above it, then push down); ``insert`` (peg top).
Experts should travel at TCP z >= ``height + tip_offset + 0.03`` above the object before descending
(a diagonal descent can sweep the fingers through handles). The drawer pulls along the object's -y
(params ``pull_axis_x/y``), the button presses along -z.

Contact groups (``contype`` / ``conaffinity`` bits) keep only the pairs the tasks need, all of them pairs
MJX supports: table plane - {object supports: boxes, the can's cylinder, a free mesh object's convex hull;
fingers}, fingers - {grasp geoms: handles, button cap, peg}. Everything else (mug staves, cabinet panels,
distractors, reach objects, the visual mesh of a mesh object) is visual only: ray-cast, never collided.
"""
from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np

__all__ = [
    "ObjectInfo", "DistractorInfo", "OBJECT_NAMES", "REACH_OBJECTS", "TASK_OBJECTS", "EXTRA_OBJECTS",
    "DEFAULT_WORKSPACE", "add_distractors", "add_material", "OBJECT_NAME_HELP",
    "GROUP_TABLE", "GROUP_OBJECT", "GROUP_DISTRACTOR", "GROUP_GRIPPER",
    "BIT_TABLE", "BIT_FINGER", "BIT_GRASP", "BIT_SUPPORT",
]

# geom groups (visual classes, used by renders to include/exclude geoms)
GROUP_TABLE = 0
GROUP_OBJECT = 1
GROUP_DISTRACTOR = 2
GROUP_GRIPPER = 3

# collision bits
BIT_TABLE = 1    # the table plane
BIT_FINGER = 2   # gripper fingers (and the held ring)
BIT_GRASP = 4    # geoms the fingers may touch: handles, the button cap, the peg
BIT_SUPPORT = 8  # geoms of free objects that rest on the table

REACH_OBJECTS = ("mug", "camera", "kettle", "shoe")
TASK_OBJECTS = ("button", "mug", "drawer")
OBJECT_NAMES = ("mug", "camera", "kettle", "shoe", "drawer", "button", "peg")
# built-in objects outside the studies' tables: "can" (cylinders; rotationally symmetric seen from above, so
# the alignment refuses it -- docs/objects.md) and "coaster" (a flat mat with a tab: the multi-step tasks put a mug
# down on it, docs/multistep.md)
EXTRA_OBJECTS = ("can", "coaster")
OBJECT_NAME_HELP = "a built-in object name or a mesh file path (.obj, .stl, .ply; options: docs/objects.md)"
DEFAULT_WORKSPACE = {"drawer": 1.0}  # m; every other object: 0.5

_BOX = mujoco.mjtGeom.mjGEOM_BOX
_CAPSULE = mujoco.mjtGeom.mjGEOM_CAPSULE
_SPHERE = mujoco.mjtGeom.mjGEOM_SPHERE
_CYLINDER = mujoco.mjtGeom.mjGEOM_CYLINDER


@dataclasses.dataclass(frozen=True)
class ObjectInfo:
    """Metadata of one built object (hashable; usable as a static jit argument).

    Fields:
      name: object name (one of ``OBJECT_NAMES`` / ``EXTRA_OBJECTS``, or a mesh object's whole name: its file
        path with options, ``arj.sim.mesh_objects``).
      root_body: name of the object's root body in the model.
      kind: how the pose is per-scene state in ``mjx.Data``: ``"free"`` (root has a free joint, pose in
        ``qpos``), ``"mocap"`` (single rigid body, a mocap body: pose in ``mocap_pos`` / ``mocap_quat``) or
        ``"planar"`` (articulated object -- drawer cabinet, button: root on slide x, slide y, hinge yaw
        joints ``<root>_x``, ``<root>_y``, ``<root>_yaw``, heavy and damped, whose qpos the controller
        re-imposes after every physics substep, so the root stays put exactly). Why not mocap for
        articulated objects: MJX 3.17's ``kinematics`` places children of a mocap body relative to the
        body's model pose, not its mocap pose (MuJoCo C does it right).
      half_extents: (hx, hy) m, half extents of an axis-aligned rectangle in the object frame, centred on
        the object origin, that contains the object's top-down projection (for placement).
      radius: m, radius of the circle about the origin that contains the projection.
      height: m, top of the object above the table.
      joints: names of the object's own joints (the free joint for the mug; drawer slides bottom to top;
        the button's press slide); ``root_joints``: the planar root joints (empty unless kind "planar").
      frames: ((name, (x, y, z, yaw)), ...) interaction frames in the object frame (see module doc).
      params: ((name, value), ...) task parameters in SI units (thresholds, travels, sizes).
      geom_prefix: prefix of every geom name of this object.
    """

    name: str
    root_body: str
    kind: str
    half_extents: tuple
    radius: float
    height: float
    joints: tuple
    frames: tuple
    params: tuple
    geom_prefix: str
    root_joints: tuple = ()

    def frame(self, name: str) -> tuple:
        """Interaction frame ``(x, y, z, yaw)`` (m, rad) in the object frame; ValueError if unknown."""
        d = dict(self.frames)
        if name not in d:
            raise ValueError(f"frame={name!r}: object {self.name!r} has frames {sorted(d)}")
        return d[name]

    def param(self, name: str) -> float:
        """Task parameter ``name`` (SI units); ValueError if unknown."""
        d = dict(self.params)
        if name not in d:
            raise ValueError(f"param={name!r}: object {self.name!r} has params {sorted(d)}")
        return d[name]

    def ee_pose(self, name: str) -> np.ndarray:
        """float64[4, 4] ``T_obj_ee`` of interaction frame ``name``: gripper facing down (EE z = -z_obj),
        finger-opening axis EE x at ``yaw`` about +z_obj, TCP at the frame's point."""
        x, y, z, yaw = self.frame(name)
        c, s = math.cos(yaw), math.sin(yaw)
        # R = Rz(yaw) @ Rx(pi)
        R = np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = (x, y, z)
        return T


@dataclasses.dataclass(frozen=True)
class DistractorInfo:
    """One distractor: a mocap body ``body`` holding one geom of ``shape`` ("sphere", "box", "capsule")
    with ``size`` (MuJoCo geom size, m), resting at height ``z`` (m, its centre) with footprint ``radius``."""

    body: str
    shape: str
    size: tuple
    z: float
    radius: float


# ----------------------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------------------
def _planar_names(prefix):
    return (f"{prefix}_x", f"{prefix}_y", f"{prefix}_yaw")


def _quat_z(yaw: float) -> list:
    return [math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)]


def _quat_axis(axis, angle: float) -> list:
    axis = np.asarray(axis, float)
    axis = axis / np.linalg.norm(axis)
    s = math.sin(angle / 2.0)
    return [math.cos(angle / 2.0), *(axis * s)]


def add_material(spec: mujoco.MjSpec, rgba) -> str:
    """Name of a material of colour ``rgba`` in ``spec`` (created on first use). Every geom gets a material:
    ``mjx.ray`` needs at least one in the model."""
    rgba = tuple(float(c) for c in rgba)
    name = "mat_" + "_".join(f"{int(round(c * 255)):02x}" for c in rgba)
    for m in spec.materials:
        if m.name == name:
            return name
    spec.add_material(name=name, rgba=list(rgba))
    return name


class _Builder:
    """Adds geoms with consistent naming, material, group and contact bits."""

    def __init__(self, spec: mujoco.MjSpec, prefix: str, group: int = GROUP_OBJECT):
        self.spec, self.prefix, self.group, self.n = spec, prefix, group, 0

    def geom(self, body, gtype, size, pos=(0, 0, 0), quat=(1, 0, 0, 0), rgba=(0.7, 0.7, 0.7, 1), *,
             contype=0, conaffinity=0, name=None, mass=None, fromto=None, friction=None, condim=None,
             solref=None):
        name = name or f"{self.prefix}_g{self.n}"
        self.n += 1
        kw = dict(name=name, type=gtype, size=list(size) + [0.0] * (3 - len(size)), rgba=list(rgba),
                  material=add_material(self.spec, rgba), contype=contype, conaffinity=conaffinity,
                  group=self.group)
        if fromto is not None:
            kw["fromto"] = list(fromto)
        else:
            kw["pos"] = list(pos)
            kw["quat"] = list(quat)
        if mass is not None:
            kw["mass"] = float(mass)
        if friction is not None:
            kw["friction"] = list(friction)
        if condim is not None:
            kw["condim"] = int(condim)
        if solref is not None:
            kw["solref"] = list(solref)
        return body.add_geom(**kw)


ROOT_ARMATURE = 1000.0   # planar root joints: heavy and damped, and re-imposed every physics substep
ROOT_DAMPING = 1.0e4


def _root(spec, name, kind):
    if kind == "mocap":
        return spec.worldbody.add_body(name=name, mocap=True)
    body = spec.worldbody.add_body(name=name)
    if kind == "free":
        body.add_freejoint(name=f"{name}_free")
        return body
    for jn, jt, axis in ((f"{name}_x", mujoco.mjtJoint.mjJNT_SLIDE, (1, 0, 0)),
                         (f"{name}_y", mujoco.mjtJoint.mjJNT_SLIDE, (0, 1, 0)),
                         (f"{name}_yaw", mujoco.mjtJoint.mjJNT_HINGE, (0, 0, 1))):
        body.add_joint(name=jn, type=jt, axis=list(axis), armature=ROOT_ARMATURE, damping=ROOT_DAMPING,
                       limited=mujoco.mjtLimited.mjLIMITED_FALSE)
    return body


# ----------------------------------------------------------------------------------------------------------
# reach objects (Table 5.1)
# ----------------------------------------------------------------------------------------------------------
MUG_RADIUS = 0.04
MUG_HEIGHT = 0.09
MUG_WALL = 0.006
MUG_STAVES = 16
MUG_HANDLE_X = 0.066       # handle bar axis, object x
MUG_HANDLE_R = 0.006
MUG_HANDLE_Z = (0.022, 0.072)


def _mug(spec, prefix):
    b = _Builder(spec, prefix)
    body = _root(spec, prefix, "free")
    white = (0.85, 0.82, 0.75, 1.0)
    half_w = MUG_RADIUS * math.tan(math.pi / MUG_STAVES) + 0.0005
    for k in range(MUG_STAVES):
        a = 2.0 * math.pi * k / MUG_STAVES
        r = MUG_RADIUS - MUG_WALL / 2.0
        b.geom(body, _BOX, (MUG_WALL / 2.0, half_w, MUG_HEIGHT / 2.0),
               pos=(r * math.cos(a), r * math.sin(a), MUG_HEIGHT / 2.0), quat=_quat_z(a), rgba=white, mass=0.005)
    # bottom (8 mm thick), filling the inside of the wall: a centre square (the only mug geom that touches
    # the table) and a ring of 8 radial boxes out to the wall's inner faces
    r_in = MUG_RADIUS - MUG_WALL
    b.geom(body, _BOX, (0.024, 0.024, 0.004), pos=(0, 0, 0.004), rgba=white, mass=0.01,
           contype=BIT_SUPPORT, conaffinity=BIT_TABLE, friction=(1.0, 0.005, 0.0001))
    r0 = 0.018
    for k in range(8):
        a = k * math.pi / 4.0
        rc = 0.5 * (r0 + r_in)
        b.geom(body, _BOX, (0.5 * (r_in - r0), r_in * math.tan(math.pi / 8.0), 0.004),
               pos=(rc * math.cos(a), rc * math.sin(a), 0.004), quat=_quat_z(a), rgba=white, mass=0.003)
    # handle: a vertical bar joined to the wall by two horizontal bars; all graspable
    red = (0.75, 0.2, 0.15, 1.0)
    z0, z1 = MUG_HANDLE_Z
    grip = dict(contype=BIT_GRASP, conaffinity=0, friction=(1.5, 0.03, 0.001), condim=4, solref=(0.01, 1.0))
    b.geom(body, _CAPSULE, (MUG_HANDLE_R,), fromto=(MUG_HANDLE_X, 0, z0, MUG_HANDLE_X, 0, z1), rgba=red,
           mass=0.01, name=f"{prefix}_handle", **grip)
    for z in (z0, z1):
        b.geom(body, _CAPSULE, (MUG_HANDLE_R,), fromto=(MUG_RADIUS - 0.002, 0, z, MUG_HANDLE_X, 0, z),
               rgba=red, mass=0.004, **grip)
    zc = 0.5 * (z0 + z1)
    hx = max(MUG_RADIUS, MUG_HANDLE_X + MUG_HANDLE_R)
    return ObjectInfo(
        name="mug", root_body=prefix, kind="free",
        half_extents=(hx, MUG_RADIUS / math.cos(math.pi / MUG_STAVES) + 0.001), radius=hx + 0.002,
        height=MUG_HEIGHT, joints=(f"{prefix}_free",),
        frames=(
            ("reach", (0.0, -0.02, MUG_HEIGHT + 0.06, 0.3)),
            # grasp the vertical handle bar: fingers straddle it along object y (EE x = object y)
            ("grasp", (MUG_HANDLE_X, 0.0, zc, math.pi / 2.0)),
            ("handle", (MUG_HANDLE_X, 0.0, zc, math.pi / 2.0)),
        ),
        params=(("lift_height", 0.05), ("handle_radius", MUG_HANDLE_R), ("handle_z_min", z0),
                ("handle_z_max", z1), ("rest_z", 0.0)),
        geom_prefix=prefix,
    )


def _camera(spec, prefix):
    b = _Builder(spec, prefix)
    body = _root(spec, prefix, "mocap")
    dark, grey, glass = (0.2, 0.2, 0.22, 1.0), (0.55, 0.55, 0.58, 1.0), (0.1, 0.15, 0.3, 1.0)
    b.geom(body, _BOX, (0.065, 0.035, 0.04), pos=(0, 0, 0.04), rgba=dark)                     # body
    b.geom(body, _BOX, (0.018, 0.022, 0.012), pos=(0.015, 0.0, 0.092), rgba=grey)             # viewfinder hump
    b.geom(body, _CAPSULE, (0.024,), fromto=(0.01, -0.03, 0.04, 0.01, -0.075, 0.04), rgba=glass)  # lens
    b.geom(body, _BOX, (0.012, 0.03, 0.045), pos=(-0.062, -0.005, 0.045), rgba=grey)          # hand grip
    b.geom(body, _SPHERE, (0.009,), pos=(-0.045, 0.012, 0.084), rgba=(0.8, 0.1, 0.1, 1.0))    # shutter
    return ObjectInfo(
        name="camera", root_body=prefix, kind="mocap", half_extents=(0.075, 0.10), radius=0.115,
        height=0.104, joints=(),
        frames=(("reach", (0.03, -0.01, 0.16, -0.4)),),
        params=(), geom_prefix=prefix,
    )


def _kettle(spec, prefix):
    b = _Builder(spec, prefix)
    body = _root(spec, prefix, "mocap")
    steel, black = (0.7, 0.72, 0.75, 1.0), (0.12, 0.12, 0.12, 1.0)
    for a in (0.0, math.pi / 4.0):  # octagonal body
        b.geom(body, _BOX, (0.065, 0.065, 0.07), pos=(0, 0, 0.07), quat=_quat_z(a), rgba=steel)
    b.geom(body, _SPHERE, (0.03,), pos=(0.0, 0.0, 0.14), rgba=black)                                  # lid knob
    b.geom(body, _CAPSULE, (0.012,), fromto=(0.07, 0.0, 0.05, 0.135, 0.0, 0.12), rgba=steel)       # spout
    for x in (-0.055, 0.02):                                                                              # handle
        b.geom(body, _CAPSULE, (0.01,), fromto=(x, 0.0, 0.14, x, 0.0, 0.2), rgba=black)
    b.geom(body, _CAPSULE, (0.011,), fromto=(-0.055, 0.0, 0.2, 0.02, 0.0, 0.2), rgba=black)
    return ObjectInfo(
        name="kettle", root_body=prefix, kind="mocap", half_extents=(0.148, 0.093), radius=0.148,
        height=0.211, joints=(),
        frames=(("reach", (-0.02, 0.03, 0.27, 0.5)),),
        params=(), geom_prefix=prefix,
    )


def _shoe(spec, prefix):
    b = _Builder(spec, prefix)
    body = _root(spec, prefix, "mocap")
    sole, upper, lace = (0.25, 0.2, 0.18, 1.0), (0.6, 0.35, 0.2, 1.0), (0.9, 0.9, 0.85, 1.0)
    b.geom(body, _BOX, (0.12, 0.042, 0.01), pos=(0.0, 0.0, 0.01), rgba=sole)                     # sole
    b.geom(body, _CAPSULE, (0.03,), fromto=(0.07, 0.0, 0.03, 0.115, 0.0, 0.03), rgba=upper)     # toe cap
    b.geom(body, _BOX, (0.045, 0.04, 0.025), pos=(0.04, 0.0, 0.035), rgba=upper)                # vamp
    b.geom(body, _BOX, (0.055, 0.042, 0.045), pos=(-0.065, 0.0, 0.055), rgba=upper)             # heel / quarter
    b.geom(body, _BOX, (0.03, 0.012, 0.006), pos=(0.02, 0.012, 0.064), quat=_quat_axis((0, 1, 0), 0.3),
           rgba=lace)  # tongue, off-centre
    b.geom(body, _SPHERE, (0.012,), pos=(-0.118, 0.0, 0.09), rgba=sole)                            # heel tab
    return ObjectInfo(
        name="shoe", root_body=prefix, kind="mocap", half_extents=(0.146, 0.043), radius=0.15,
        height=0.102, joints=(),
        frames=(("reach", (0.04, 0.0, 0.13, 0.2)),),
        params=(), geom_prefix=prefix,
    )


# ----------------------------------------------------------------------------------------------------------
# task objects (Table 5.2)
# ----------------------------------------------------------------------------------------------------------
CAB_W, CAB_D, CAB_H = 0.36, 0.30, 0.27     # cabinet width (x), depth (y), height; front face at y = -D/2
CAB_PANEL = 0.01
DRAWER_TRAVEL = 0.25
HANDLE_STANDOFF = (0.09, 0.02, 0.02)      # bottom, middle, top drawer: bar axis distance from the front
HANDLE_R = 0.007
HANDLE_HALF_LEN = 0.05


def _drawer(spec, prefix):
    b = _Builder(spec, prefix)
    body = _root(spec, prefix, "planar")
    wood, dark, metal = (0.6, 0.45, 0.3, 1.0), (0.45, 0.32, 0.2, 1.0), (0.75, 0.75, 0.78, 1.0)
    W, D, H, t = CAB_W, CAB_D, CAB_H, CAB_PANEL
    # carcass: top, bottom, left, right, back
    b.geom(body, _BOX, (W / 2, D / 2, t / 2), pos=(0, 0, H - t / 2), rgba=wood)
    b.geom(body, _BOX, (W / 2, D / 2, t / 2), pos=(0, 0, t / 2), rgba=wood)
    for x in (-W / 2 + t / 2, W / 2 - t / 2):
        b.geom(body, _BOX, (t / 2, D / 2, H / 2), pos=(x, 0, H / 2), rgba=wood)
    b.geom(body, _BOX, (W / 2, t / 2, H / 2), pos=(0, D / 2 - t / 2, H / 2), rgba=wood)
    inner_h = (H - 2 * t) / 3.0
    joints, handles = [], []
    for k in range(3):  # k = 0 bottom, 1 middle, 2 top
        zc = t + inner_h * (k + 0.5)
        db = body.add_body(name=f"{prefix}_drawer{k}", pos=[0, 0, zc])
        jn = f"{prefix}_drawer{k}_slide"
        db.add_joint(name=jn, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, -1, 0], range=[0, DRAWER_TRAVEL],
                     limited=mujoco.mjtLimited.mjLIMITED_TRUE, damping=3.0, armature=0.05)
        joints.append(jn)
        fh = inner_h / 2 - 0.004    # front half height
        iw = W / 2 - t - 0.003       # tray half width
        b.geom(db, _BOX, (W / 2 - t - 0.001, 0.01, fh), pos=(0, -D / 2 + 0.01, 0), rgba=dark, mass=0.3)  # front
        b.geom(db, _BOX, (iw, D / 2 - 0.03, 0.004), pos=(0, 0.0, -fh + 0.004), rgba=wood, mass=0.2)       # tray bottom
        for x in (-iw + 0.004, iw - 0.004):
            b.geom(db, _BOX, (0.004, D / 2 - 0.03, fh * 0.6), pos=(x, 0.0, -fh * 0.4), rgba=wood, mass=0.1)
        b.geom(db, _BOX, (iw, 0.004, fh * 0.6), pos=(0, D / 2 - 0.034, -fh * 0.4), rgba=wood, mass=0.1)
        # handle: a bar along x at the stand-off, on two posts; the fingers straddle the bar along y
        so = HANDLE_STANDOFF[k]
        yb = -D / 2 - so
        grip = dict(contype=BIT_GRASP, conaffinity=0, friction=(1.5, 0.01, 0.001), condim=4)
        b.geom(db, _CAPSULE, (HANDLE_R,), fromto=(-HANDLE_HALF_LEN, yb, 0, HANDLE_HALF_LEN, yb, 0), rgba=metal,
               mass=0.02, name=f"{prefix}_handle{k}", **grip)
        for x in (-HANDLE_HALF_LEN + 0.005, HANDLE_HALF_LEN - 0.005):
            b.geom(db, _CAPSULE, (0.005,), fromto=(x, -D / 2, 0, x, yb, 0), rgba=metal, mass=0.01)
        handles.append((0.0, yb, zc))
    hy_front = D / 2 + HANDLE_STANDOFF[0] + HANDLE_R
    frames = tuple((f"handle{k}", (hx, hy, hz, math.pi / 2.0)) for k, (hx, hy, hz) in enumerate(handles))
    frames = frames + (("grasp", frames[0][1]), ("reach", (0.0, -0.05, H + 0.08, 0.0)))
    return ObjectInfo(
        name="drawer", root_body=prefix, kind="planar", root_joints=_planar_names(prefix),
        half_extents=(W / 2, hy_front), radius=math.hypot(W / 2, hy_front),
        height=H, joints=tuple(joints), frames=frames,
        params=(("open_threshold", 0.15), ("travel", DRAWER_TRAVEL), ("handle_radius", HANDLE_R),
                ("pull_axis_x", 0.0), ("pull_axis_y", -1.0)),
        geom_prefix=prefix,
    )


BUTTON_TRAVEL = 0.015
BUTTON_CAP = (0.02, 0.02, 0.012)   # half sizes
BUTTON_BASE = (0.08, 0.05, 0.015)
BUTTON_X = 0.03                    # cap centre offset along the base (breaks the base's symmetry)


def _button(spec, prefix):
    b = _Builder(spec, prefix)
    body = _root(spec, prefix, "planar")
    grey, green, label = (0.5, 0.5, 0.52, 1.0), (0.1, 0.85, 0.15, 1.0), (0.95, 0.85, 0.1, 1.0)
    bx, by, bz = BUTTON_BASE
    b.geom(body, _BOX, (bx, by, bz), pos=(0, 0, bz), rgba=grey)
    b.geom(body, _BOX, (0.02, 0.03, 0.004), pos=(-0.045, 0.0, 2 * bz + 0.004), rgba=label)  # label plate
    cx, cy, cz = BUTTON_CAP
    rest_z = 2 * bz + cz
    cap = body.add_body(name=f"{prefix}_cap", pos=[BUTTON_X, 0, rest_z])
    jn = f"{prefix}_press"
    cap.add_joint(name=jn, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1], range=[-BUTTON_TRAVEL, 0.0],
                  limited=mujoco.mjtLimited.mjLIMITED_TRUE, stiffness=300.0, springref=0.0, damping=3.0,
                  armature=0.01)
    b.geom(cap, _BOX, (cx, cy, cz), rgba=green, mass=0.02, name=f"{prefix}_cap", contype=BIT_GRASP, conaffinity=0,
           friction=(1.0, 0.005, 0.0001))
    top = rest_z + cz
    return ObjectInfo(
        name="button", root_body=prefix, kind="planar", root_joints=_planar_names(prefix),
        half_extents=(bx, by), radius=math.hypot(bx, by),
        height=top, joints=(jn,),
        frames=(("press", (BUTTON_X, 0.0, top, 0.0)), ("reach", (BUTTON_X, 0.0, top + 0.08, 0.0))),
        params=(("press_threshold", 0.008), ("travel", BUTTON_TRAVEL), ("cap_top", top)),
        geom_prefix=prefix,
    )


PEG_HALF = (0.015, 0.015, 0.04)


def _peg(spec, prefix):
    b = _Builder(spec, prefix)
    body = _root(spec, prefix, "mocap")
    b.geom(body, _BOX, (0.05, 0.05, 0.005), pos=(0, 0, 0.005), rgba=(0.35, 0.35, 0.4, 1.0))
    px, py, pz = PEG_HALF
    b.geom(body, _BOX, (px, py, pz), pos=(0, 0, 0.01 + pz), rgba=(0.85, 0.5, 0.1, 1.0), name=f"{prefix}_peg",
           contype=BIT_GRASP, conaffinity=0)
    top = 0.01 + 2 * pz
    return ObjectInfo(
        name="peg", root_body=prefix, kind="mocap", half_extents=(0.05, 0.05), radius=0.05 * math.sqrt(2.0),
        height=top, joints=(),
        frames=(("insert", (0.0, 0.0, top, 0.0)), ("reach", (0.0, 0.0, 0.15, 0.0))),
        params=(("peg_half_width", px), ("peg_top", top)), geom_prefix=prefix,
    )


CAN_RADIUS = 0.033
CAN_HEIGHT = 0.116


def _can(spec, prefix):
    """A drink can: a cylinder (the support: MJX collides plane-cylinder pairs) and a recessed lid disc, both
    about the object's z axis -- rotationally symmetric seen from above, so the alignment must refuse it."""
    b = _Builder(spec, prefix)
    body = _root(spec, prefix, "free")
    alu, lid = (0.75, 0.15, 0.15, 1.0), (0.8, 0.8, 0.82, 1.0)
    lid_h = 0.002
    b.geom(body, _CYLINDER, (CAN_RADIUS, (CAN_HEIGHT - lid_h) / 2.0), pos=(0, 0, (CAN_HEIGHT - lid_h) / 2.0),
           rgba=alu, mass=0.1, contype=BIT_SUPPORT, conaffinity=BIT_TABLE, friction=(1.0, 0.005, 0.0001))
    b.geom(body, _CYLINDER, (CAN_RADIUS - 0.006, lid_h / 2.0), pos=(0, 0, CAN_HEIGHT - lid_h / 2.0), rgba=lid,
           mass=0.002)
    r = CAN_RADIUS
    return ObjectInfo(
        name="can", root_body=prefix, kind="free", half_extents=(r, r), radius=r, height=CAN_HEIGHT,
        joints=(f"{prefix}_free",), frames=(("reach", (0.0, 0.0, CAN_HEIGHT + 0.06, 0.0)),),
        params=(("rest_z", 0.0),), geom_prefix=prefix,
    )


COASTER_HALF = 0.065      # m, half side of the coaster's square mat
COASTER_T = 0.012         # m, mat thickness: its top, where a mug is put down
COASTER_TAB = (0.025, 0.015, 0.012)   # half sizes of the raised tab on the mat's -y edge (breaks its symmetry)


def _coaster(spec, prefix):
    """A coaster (multi-step tasks, ``arj.sim.multi``): a square mat 13 cm a side and 12 mm thick with a raised
    tab on its -y edge, so that seen from above it has one yaw only. A mocap body; the mat collides with the
    supports of free objects (a mug put down rests on it) and with the fingers."""
    b = _Builder(spec, prefix)
    body = _root(spec, prefix, "mocap")
    cork, tab = (0.62, 0.45, 0.28, 1.0), (0.3, 0.22, 0.15, 1.0)
    h, t = COASTER_HALF, COASTER_T
    b.geom(body, _BOX, (h, h, t / 2), pos=(0, 0, t / 2), rgba=cork, name=f"{prefix}_mat", contype=BIT_TABLE,
           conaffinity=0, friction=(1.0, 0.005, 0.0001))
    tx, ty, tz = COASTER_TAB
    b.geom(body, _BOX, (tx, ty, tz), pos=(0.0, -h - ty, tz), rgba=tab)
    hy = h + 2 * ty
    return ObjectInfo(
        name="coaster", root_body=prefix, kind="mocap", half_extents=(h, hy),
        radius=max(math.hypot(h, h), math.hypot(tx, hy)), height=2 * tz, joints=(),
        frames=(("reach", (0.0, 0.0, 0.08, 0.0)), ("place", (0.0, 0.0, t, 0.0))),
        params=(("top", t), ("mat_half", h)), geom_prefix=prefix,
    )


_BUILDERS = {"mug": _mug, "camera": _camera, "kettle": _kettle, "shoe": _shoe, "drawer": _drawer,
             "button": _button, "peg": _peg, "can": _can, "coaster": _coaster}


def add_distractors(spec: mujoco.MjSpec, n: int, seed: int = 0, prefix: str = "distractor") -> tuple:
    """Add ``n`` distractor mocap bodies of random shape (sphere r 1.5-3 cm, box half sizes 1-3 cm, capsule
    r 1-2 cm lying flat, half length 2-4 cm) and colour, drawn from ``numpy.random.default_rng(seed)`` at
    build time. Visual only (no contacts). Returns a tuple of ``DistractorInfo``; their poses are per-scene
    state (``mocap_pos`` / ``mocap_quat``), parked far below the table until placed."""
    if not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"n={n!r}: expected a non-negative integer number of distractors")
    rng = np.random.default_rng(seed)
    b = _Builder(spec, prefix, group=GROUP_DISTRACTOR)
    out = []
    for k in range(int(n)):
        name = f"{prefix}{k}"
        body = spec.worldbody.add_body(name=name, mocap=True, pos=[0, 0, -10.0])
        rgba = (*rng.uniform(0.1, 0.95, 3), 1.0)
        shape = ("sphere", "box", "capsule")[int(rng.integers(3))]
        if shape == "sphere":
            r = float(rng.uniform(0.015, 0.03))
            size, z, rad = (r,), r, r
            b.geom(body, _SPHERE, size, rgba=rgba)
        elif shape == "box":
            size = tuple(float(v) for v in rng.uniform(0.01, 0.03, 3))
            z, rad = size[2], math.hypot(size[0], size[1])
            b.geom(body, _BOX, size, rgba=rgba)
        else:
            r, hl = float(rng.uniform(0.01, 0.02)), float(rng.uniform(0.02, 0.04))
            size, z, rad = (r, hl), r, r + hl
            b.geom(body, _CAPSULE, size, quat=_quat_axis((0, 1, 0), math.pi / 2.0), rgba=rgba)
        out.append(DistractorInfo(body=name, shape=shape, size=size, z=z, radius=rad))
    return tuple(out)
