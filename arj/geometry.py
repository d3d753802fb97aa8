"""Layer 1 perception: cameras, SE(3), depth -> points -> fused orthographic heightmap, masks, V(h).

Conventions (docs/design.md): meters and radians; world frame z up with the table top at z = 0; camera frame
OpenCV (x right, y down, z along the optical axis) holding z-depth; ``T_a_b`` maps points in frame b to
frame a; heightmap ``height[i, j]`` has row i along +y and column j along +x with cell centres
``x = x_min + (j + 0.5) * pixel_size`` and ``y = y_min + (i + 0.5) * pixel_size``.
"""
from __future__ import annotations

import dataclasses
import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "Intrinsics", "d435", "check_intrinsics", "depth_to_points", "valid_depth",
    "compose", "invert", "pose_from_xyzrpy", "xyzrpy_from_pose", "rot_x", "rot_y", "rot_z",
    "planar_pose", "yaw_pose_2d", "yaw_of", "wrap_angle", "transform_points", "skew", "se3_exp", "se3_log",
    "HeightmapSpec", "Heightmap", "fuse_heightmap", "empty_heightmap", "merge_heightmaps",
    "object_mask", "object_area", "crop_to_object", "cell_centers",
    "DEFAULT_OBJECT_THRESHOLD", "DEFAULT_MAX_DEPTH", "matmul", "einsum", "HIGHEST",
    "planar_offset", "apply_planar_offset",
    "RobustFusionConfig", "RobustHeightmap", "fuse_heightmap_robust", "empty_robust_heightmap",
    "merge_robust_heightmaps", "robust_height", "filter_depth", "despeckle_heights",
    "LevelConfig", "TablePlane", "level_camera_poses", "table_planes",
]

# Geometry runs its small matrix products at full float32 precision. On GPUs (A100, H100) XLA's default
# lets float32 dots use TF32 (a 10-bit mantissa): a point 0.5 m from the camera then moves by ~0.3 mm and
# depth missed MuJoCo's by > 1e-4 m on 29 % of the pixels (measured on an H100). The neural layers keep
# the default precision; only poses, points and rays pass through these two.
HIGHEST = jax.lax.Precision.HIGHEST


def matmul(a, b):
    """``a @ b`` (jnp broadcasting rules) at full float32 precision on every backend (no TF32 on GPUs)."""
    return jnp.matmul(a, b, precision=HIGHEST)


def einsum(subscripts: str, *operands):
    """``jnp.einsum`` at full float32 precision on every backend (no TF32 on GPUs)."""
    return jnp.einsum(subscripts, *operands, precision=HIGHEST)


DEFAULT_MAX_DEPTH = 10.0  # m, RealSense D435 ideal range upper end; beyond it a reading is "no reading"
DEFAULT_OBJECT_THRESHOLD = 0.005  # m above the table that counts as object in V(h)


# ----------------------------------------------------------------------------------------------------------
# Cameras
# ----------------------------------------------------------------------------------------------------------
class Intrinsics(NamedTuple):
    """Pinhole intrinsics in pixels. A pixel (u, v) has its centre at integer coordinates; (cx, cy) is the
    principal point, so the ray through pixel u has x/z = (u - cx) / fx. ``width``/``height`` in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        """3x3 camera matrix, float64."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


def d435(width: int = 320, height: int = 180, hfov_deg: float = 87.0, vfov_deg: float = 58.0) -> Intrinsics:
    """Intrinsics of the RealSense D435 depth field of view (87 x 58 deg) at ``width`` x ``height`` pixels.

    The field of view spans the outer pixel edges: ``tan(hfov / 2) = (width / 2) / fx``; the principal
    point is the image centre ``((width - 1) / 2, (height - 1) / 2)``.
    """
    for name, val in (("width", width), ("height", height)):
        if not isinstance(val, (int, np.integer)) or val <= 0:
            raise ValueError(f"{name}={val!r}: expected a positive integer number of pixels")
    for name, val in (("hfov_deg", hfov_deg), ("vfov_deg", vfov_deg)):
        if not (0.0 < float(val) < 180.0):
            raise ValueError(f"{name}={val!r}: expected a field of view in (0, 180) degrees")
    fx = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    fy = (height / 2.0) / math.tan(math.radians(vfov_deg) / 2.0)
    return Intrinsics(fx=fx, fy=fy, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, width=int(width), height=int(height))


def check_intrinsics(intrinsics, name: str = "intrinsics") -> Intrinsics:
    """Return ``intrinsics`` if it is an ``Intrinsics`` with finite positive focal lengths (px), a finite
    principal point (px) and a positive integer image size; else raise ValueError naming the field."""
    if not isinstance(intrinsics, Intrinsics):
        raise ValueError(f"{name}={intrinsics!r}: expected an arj.geometry.Intrinsics")
    for f in ("fx", "fy", "cx", "cy"):
        v = getattr(intrinsics, f)
        if not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(float(v)):
            raise ValueError(f"{name}.{f}={v!r}: expected a finite number of pixels")
        if f in ("fx", "fy") and not float(v) > 0:
            raise ValueError(f"{name}.{f}={v!r}: expected a positive focal length in pixels")
    for f in ("width", "height"):
        v = getattr(intrinsics, f)
        if not isinstance(v, (int, np.integer)) or v <= 0:
            raise ValueError(f"{name}.{f}={v!r}: expected a positive integer number of pixels")
    return intrinsics


def valid_depth(depth: jax.Array, max_depth: float = DEFAULT_MAX_DEPTH) -> jax.Array:
    """bool[...]: True where ``depth`` (z-depth, m) is a real reading: finite, > 0 and <= ``max_depth``."""
    depth = jnp.asarray(depth)
    return jnp.isfinite(depth) & (depth > 0.0) & (depth <= max_depth)


def depth_to_points(depth: jax.Array, intrinsics: Intrinsics, max_depth: float = DEFAULT_MAX_DEPTH):
    """Back-project a z-depth image into camera-frame points.

    Args:
      depth: float[H, W] z-depth in meters (OpenCV camera frame). 0, NaN, inf and values beyond
        ``max_depth`` are "no reading".
      intrinsics: the camera's ``Intrinsics``; ``H, W`` must equal ``(intrinsics.height, intrinsics.width)``.
        Non-finite or non-positive focal lengths, a non-finite principal point: ValueError.
    Returns:
      ``(points, valid)``: float32[H, W, 3] camera-frame points in meters and bool[H, W]. Invalid readings
      are never turned into points: their entries are 0 and ``valid`` is False there.
    """
    check_intrinsics(intrinsics)
    depth = jnp.asarray(depth, jnp.float32)
    if depth.ndim != 2 or depth.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(f"depth.shape={tuple(depth.shape)}: expected (height, width) = "
                         f"({intrinsics.height}, {intrinsics.width}) from the intrinsics")
    valid = valid_depth(depth, max_depth)
    z = jnp.where(valid, depth, 0.0)
    u = jnp.arange(intrinsics.width, dtype=jnp.float32)[None, :]
    v = jnp.arange(intrinsics.height, dtype=jnp.float32)[:, None]
    x = (u - intrinsics.cx) / intrinsics.fx * z
    y = (v - intrinsics.cy) / intrinsics.fy * z
    return jnp.stack([x, y, z], axis=-1), valid


# ----------------------------------------------------------------------------------------------------------
# SE(3)
# ----------------------------------------------------------------------------------------------------------
def rot_x(a):
    """3x3 rotation about +x by ``a`` radians (counter-clockwise looking down the axis)."""
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(c), jnp.zeros_like(c)
    return jnp.stack([jnp.stack([o, z, z], -1), jnp.stack([z, c, -s], -1), jnp.stack([z, s, c], -1)], -2)


def rot_y(a):
    """3x3 rotation about +y by ``a`` radians."""
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(c), jnp.zeros_like(c)
    return jnp.stack([jnp.stack([c, z, s], -1), jnp.stack([z, o, z], -1), jnp.stack([-s, z, c], -1)], -2)


def rot_z(a):
    """3x3 rotation about +z by ``a`` radians."""
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(c), jnp.zeros_like(c)
    return jnp.stack([jnp.stack([c, -s, z], -1), jnp.stack([s, c, z], -1), jnp.stack([z, z, o], -1)], -2)


def _homogeneous(R, t):
    R = jnp.asarray(R)
    t = jnp.asarray(t, R.dtype)
    top = jnp.concatenate([R, t[..., :, None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], R.dtype), top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def pose_from_xyzrpy(x, y, z, roll, pitch, yaw):
    """4x4 pose from a position (m) and roll/pitch/yaw (rad): ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.
    Scalars or equally shaped arrays; returns float[..., 4, 4]."""
    x, y, z, roll, pitch, yaw = jnp.broadcast_arrays(*(jnp.asarray(v, jnp.float32) for v in (x, y, z, roll, pitch, yaw)))
    R = matmul(matmul(rot_z(yaw), rot_y(pitch)), rot_x(roll))
    return _homogeneous(R, jnp.stack([x, y, z], -1))


def xyzrpy_from_pose(T):
    """Inverse of ``pose_from_xyzrpy``: float[..., 6] = (x, y, z, roll, pitch, yaw), angles in (-pi, pi]."""
    T = jnp.asarray(T)
    R = T[..., :3, :3]
    yaw = jnp.arctan2(R[..., 1, 0], R[..., 0, 0])
    pitch = jnp.arctan2(-R[..., 2, 0], jnp.hypot(R[..., 2, 1], R[..., 2, 2]))
    roll = jnp.arctan2(R[..., 2, 1], R[..., 2, 2])
    return jnp.concatenate([T[..., :3, 3], jnp.stack([roll, pitch, yaw], -1)], -1)


def compose(*poses):
    """Product of 4x4 poses, left to right: ``compose(T_a_b, T_b_c) = T_a_c``. float[..., 4, 4]."""
    if not poses:
        raise ValueError("compose() needs at least one pose")
    out = jnp.asarray(poses[0])
    for p in poses[1:]:
        out = matmul(out, jnp.asarray(p))
    return out


def invert(T):
    """Inverse of a rigid 4x4 pose (R^T, -R^T t), exact for orthonormal R. float[..., 4, 4]."""
    T = jnp.asarray(T)
    Rt = jnp.swapaxes(T[..., :3, :3], -1, -2)
    t = -matmul(Rt, T[..., :3, 3:4])[..., 0]
    return _homogeneous(Rt, t)


def transform_points(T, points):
    """Apply 4x4 pose(s) ``T`` [..., 4, 4] to points [..., 3] (broadcasting over leading axes)."""
    T = jnp.asarray(T)
    points = jnp.asarray(points)
    return einsum("...ij,...j->...i", T[..., :3, :3], points) + T[..., :3, 3]


def planar_pose(x, y, yaw, z=0.0):
    """4x4 pose of a yaw-only motion: rotation ``yaw`` (rad, CCW about +z) and translation (x, y, z) m."""
    return pose_from_xyzrpy(x, y, z, 0.0, 0.0, yaw)


def yaw_pose_2d(x, y, yaw):
    """3x3 homogeneous 2-D pose (x, y in m, yaw in rad, CCW). float[..., 3, 3]."""
    x, y, yaw = jnp.broadcast_arrays(*(jnp.asarray(v, jnp.float32) for v in (x, y, yaw)))
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    o, z = jnp.ones_like(c), jnp.zeros_like(c)
    return jnp.stack([jnp.stack([c, -s, x], -1), jnp.stack([s, c, y], -1), jnp.stack([z, z, o], -1)], -2)


def yaw_of(T):
    """Yaw (rad, in (-pi, pi]) of poses ``T`` float[..., 4, 4] (or 3x3 rotations / 2-D poses): the world
    heading of the frame's x axis, ``atan2(R[1, 0], R[0, 0])``. float[...]."""
    T = jnp.asarray(T)
    return jnp.arctan2(T[..., 1, 0], T[..., 0, 0])


def wrap_angle(a):
    """Angles ``a`` float[...] (rad) wrapped into (-pi, pi] as ``atan2(sin a, cos a)``; e.g. the signed
    difference of two yaws is ``wrap_angle(yaw_of(T) - yaw_of(T_ref))``. float[...]."""
    a = jnp.asarray(a)
    return jnp.arctan2(jnp.sin(a), jnp.cos(a))


def skew(w):
    """float[..., 3, 3] cross-product matrix ``[w]x`` of vectors ``w`` float[..., 3]."""
    w = jnp.asarray(w)
    o = jnp.zeros_like(w[..., 0])
    return jnp.stack([jnp.stack([o, -w[..., 2], w[..., 1]], -1), jnp.stack([w[..., 2], o, -w[..., 0]], -1),
                      jnp.stack([-w[..., 1], w[..., 0], o], -1)], -2)


def se3_exp(twist):
    """float32[..., 4, 4] ``expm`` of a body-frame twist ``twist`` float[..., 6] = (v (m), w (rad)), already
    multiplied by the time: ``T @ se3_exp(dt * xi)`` integrates ``dp/dt = R v, dR/dt = R [w]x`` exactly for
    a constant twist ``xi`` (m/s, rad/s)."""
    twist = jnp.asarray(twist, jnp.float32)
    v, w = twist[..., :3], twist[..., 3:]
    th2 = jnp.sum(w * w, -1)[..., None, None]
    th = jnp.sqrt(jnp.maximum(th2, 1e-24))
    small = th2 < 1e-2  # Taylor series below 0.1 rad: float32 1 - cos(th) cancels there
    t4 = th2 * th2
    A = jnp.where(small, 1.0 - th2 / 6.0 + t4 / 120.0, jnp.sin(th) / th)
    B = jnp.where(small, 0.5 - th2 / 24.0 + t4 / 720.0, (1.0 - jnp.cos(th)) / jnp.maximum(th2, 1e-24))
    C = jnp.where(small, 1.0 / 6.0 - th2 / 120.0 + t4 / 5040.0, (th - jnp.sin(th)) / (th * jnp.maximum(th2, 1e-24)))
    K = skew(w)
    K2 = matmul(K, K)
    eye = jnp.eye(3, dtype=jnp.float32)
    R = eye + A * K + B * K2
    V = eye + B * K + C * K2
    return _homogeneous(R, matmul(V, v[..., None])[..., 0])


def se3_log(T):
    """float[..., 6] body twist (v (m), w (rad)) with ``se3_exp(se3_log(T)) == T`` for a rigid 4x4 ``T``
    whose rotation angle is below pi. The inverse of ``se3_exp``."""
    T = jnp.asarray(T, jnp.float32)
    R, t = T[..., :3, :3], T[..., :3, 3]
    vee = jnp.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin = 0.5 * jnp.linalg.norm(vee, axis=-1, keepdims=True)
    cos = 0.5 * (jnp.trace(R, axis1=-2, axis2=-1)[..., None] - 1.0)
    th = jnp.arctan2(sin, cos)  # accurate at small angles, unlike arccos in float32
    small = sin < 1e-6
    w = jnp.where(small, 0.5 * vee, th / (2.0 * jnp.where(small, 1.0, sin)) * vee)
    th2 = jnp.sum(w * w, -1)[..., None, None]
    K = skew(w)
    thv = jnp.sqrt(jnp.maximum(th2, 1e-24))
    # V^-1 = I - K/2 + (1/th^2) (1 - (th sin th) / (2 (1 - cos th))) K^2
    coef = jnp.where(th2 < 1e-2, 1.0 / 12.0 + th2 / 720.0 + th2 * th2 / 30240.0,
                     (1.0 - thv * jnp.sin(thv) / jnp.maximum(2.0 * (1.0 - jnp.cos(thv)), 1e-24)) / jnp.maximum(th2, 1e-24))
    Vinv = jnp.eye(3, dtype=jnp.float32) - 0.5 * K + coef * matmul(K, K)
    return jnp.concatenate([matmul(Vinv, t[..., None])[..., 0], w], -1)


# ----------------------------------------------------------------------------------------------------------
# Heightmaps
# ----------------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, kw_only=True)
class HeightmapSpec:
    """Orthographic top-down grid over the workspace (meters).

    The map has ``rows = round((y_max - y_min) / pixel_size)`` and ``cols = round((x_max - x_min) /
    pixel_size)``. Points below ``z_min`` (under the table) or above ``z_max`` are dropped.
    Hashable, so it can be a static argument of jitted functions.
    """

    x_min: float
    x_max: float
    y_min: float
    y_max: float
    pixel_size: float
    z_max: float = 0.5
    z_min: float = -0.01

    def __post_init__(self):
        for name in ("x_min", "x_max", "y_min", "y_max", "pixel_size", "z_max", "z_min"):
            v = getattr(self, name)
            if not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(float(v)):
                raise ValueError(f"HeightmapSpec.{name}={v!r}: expected a finite number (meters)")
        if self.pixel_size <= 0:
            raise ValueError(f"HeightmapSpec.pixel_size={self.pixel_size!r}: expected > 0 m")
        if self.x_max <= self.x_min or self.y_max <= self.y_min:
            raise ValueError(f"HeightmapSpec bounds x=[{self.x_min}, {self.x_max}], y=[{self.y_min}, {self.y_max}]:"
                             " expected x_max > x_min and y_max > y_min")
        if self.z_max <= 0 or self.z_min > 0:
            raise ValueError(f"HeightmapSpec z range [{self.z_min}, {self.z_max}]: expected z_min <= 0 < z_max")
        if self.rows < 1 or self.cols < 1:
            raise ValueError(f"HeightmapSpec gives a {self.rows}x{self.cols} map: pixel_size too large")

    @property
    def rows(self) -> int:
        return int(round((self.y_max - self.y_min) / self.pixel_size))

    @property
    def cols(self) -> int:
        return int(round((self.x_max - self.x_min) / self.pixel_size))

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols) of the map."""
        return (self.rows, self.cols)

    @classmethod
    def square(cls, size: float = 0.5, pixel_size: float = 0.002, z_max: float = 0.5) -> "HeightmapSpec":
        """A workspace ``size`` x ``size`` m centred on the origin."""
        h = size / 2.0
        return cls(x_min=-h, x_max=h, y_min=-h, y_max=h, pixel_size=pixel_size, z_max=z_max)


class Heightmap(NamedTuple):
    """Fused orthographic map: ``height`` float32[rows, cols] (m above the table, 0 where unseen or bare
    table) and ``seen`` bool[rows, cols] (any valid depth point fell in the cell)."""

    height: jax.Array
    seen: jax.Array


def cell_centers(spec: HeightmapSpec, *, offsets=None, numpy: bool = False):
    """World coordinates (m) of the cell centres: ``x[j] = x_min + (j + 0.5) * pixel_size`` of column j and
    ``y[i] = y_min + (i + 0.5) * pixel_size`` of row i -- the one place that formula lives.

    Args:
      spec: the grid.
      offsets: optional float[s] sub-cell offsets (in cells, e.g. within (-0.5, 0.5)) added to each centre:
        then ``x[j, k] = x_min + (j + 0.5 + offsets[k]) * pixel_size`` (points spread inside each cell).
      numpy: False: jax float32 arrays (for jitted code); True: numpy float64 arrays (host code: masks,
        plots, MuJoCo rays).
    Returns:
      ``(x, y)``: float[cols] and float[rows], or float[cols, s] and float[rows, s] with ``offsets``.
    """
    xp, dtype = (np, np.float64) if numpy else (jnp, jnp.float32)
    u, v = xp.arange(spec.cols, dtype=dtype) + 0.5, xp.arange(spec.rows, dtype=dtype) + 0.5
    if offsets is not None:
        off = xp.asarray(offsets, dtype)
        if off.ndim != 1:
            raise ValueError(f"offsets.shape={tuple(off.shape)}: expected (s,) sub-cell offsets in cells")
        u, v = u[:, None] + off[None, :], v[:, None] + off[None, :]
    return spec.x_min + u * spec.pixel_size, spec.y_min + v * spec.pixel_size


def empty_heightmap(spec: HeightmapSpec) -> Heightmap:
    """An all-unseen map of ``spec.shape``."""
    return Heightmap(jnp.zeros(spec.shape, jnp.float32), jnp.zeros(spec.shape, bool))


def merge_heightmaps(a: Heightmap, b: Heightmap) -> Heightmap:
    """Fuse two maps of one spec: max height, union of ``seen`` (the scatter-max of their points)."""
    return Heightmap(jnp.maximum(a.height, b.height), a.seen | b.seen)


def is_concrete(*xs) -> bool:
    """True when no leaf of ``xs`` is a jax tracer (the values can be checked on the host now)."""
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(xs))


def check_finite(name: str, x, what: str = "finite values") -> None:
    """Raise ValueError naming the first non-finite entry of a concrete array ``x`` along its first axis,
    e.g. ``T_world_cam[3] holds NaN: expected finite camera-to-world poses``; a traced ``x`` passes (inside
    jit the values are not known)."""
    if not is_concrete(x):
        return
    if isinstance(x, jax.Array):  # reduce on the device; fetch the array only to name a bad entry
        with jax.ensure_compile_time_eval():  # a concrete array closed over inside an outer jit stays concrete
            if not jnp.issubdtype(x.dtype, jnp.inexact) or bool(jnp.all(jnp.isfinite(x))):
                return
    a = np.asarray(x)
    if not np.issubdtype(a.dtype, np.inexact):
        return
    bad = ~np.isfinite(a)
    if not bad.any():
        return
    where = name if a.ndim == 0 else f"{name}[{int(np.nonzero(bad.reshape(a.shape[0], -1).any(-1))[0][0])}]"
    kind = " and ".join(k for k, m in (("NaN", np.isnan(a)), ("inf", np.isinf(a))) if m.any())
    raise ValueError(f"{where} holds {kind} ({int(bad.sum())} non-finite entries in {name}): expected {what}")


def _check_depth_batch(depths, intrinsics, T_world_cam):
    if depths.ndim != 3 or depths.shape[1:] != (intrinsics.height, intrinsics.width):
        raise ValueError(f"depths.shape={tuple(depths.shape)}: expected (N, {intrinsics.height}, {intrinsics.width})")
    if T_world_cam.shape != (depths.shape[0], 4, 4):
        raise ValueError(f"T_world_cam.shape={tuple(T_world_cam.shape)}: expected ({depths.shape[0]}, 4, 4)")


def _frame_cell_points(depth, T_world_cam, gripper_box, intrinsics, spec, max_depth):
    """The point rules of every fusion, for one frame ``depth`` float[H, W] (m) at ``T_world_cam`` float[4, 4]:
    ``(flat int32[H * W], z float32[H * W])`` -- each point's cell index ``row * cols + col`` (``rows * cols``,
    the dropped sentinel, for a point with no reading, inside ``gripper_box``, outside the grid or the height
    range, or non-finite) and its height above the table (m, clipped at 0)."""
    pts, valid = depth_to_points(depth, intrinsics, max_depth)
    in_gripper = jnp.all((pts >= gripper_box[0]) & (pts <= gripper_box[1]), axis=-1)
    world = einsum("ij,hwj->hwi", T_world_cam[:3, :3], pts) + T_world_cam[:3, 3]
    x, y, z = world[..., 0], world[..., 1], world[..., 2]
    col = jnp.floor((x - spec.x_min) / spec.pixel_size).astype(jnp.int32)
    row = jnp.floor((y - spec.y_min) / spec.pixel_size).astype(jnp.int32)
    # a non-finite pose (traced, so not rejected) makes non-finite points: drop them, never cast them to a cell
    keep = (valid & ~in_gripper & jnp.all(jnp.isfinite(world), axis=-1)
            & (col >= 0) & (col < spec.cols) & (row >= 0) & (row < spec.rows)
            & (z >= spec.z_min) & (z <= spec.z_max))
    flat = jnp.where(keep, row * spec.cols + col, spec.rows * spec.cols).reshape(-1)
    return flat, jnp.clip(z, 0.0, None).reshape(-1)


@partial(jax.jit, static_argnames=("intrinsics", "spec", "max_depth"))
def _fuse(depths, T_world_cam, gripper_box, prior_height, prior_seen, *, intrinsics, spec, max_depth):
    flat, zc = jax.vmap(lambda d, T: _frame_cell_points(d, T, gripper_box, intrinsics, spec, max_depth))(
        depths, T_world_cam)
    flat, zc = flat.reshape(-1), zc.reshape(-1)
    height = prior_height.reshape(-1).at[flat].max(zc, mode="drop").reshape(spec.shape)
    seen = prior_seen.reshape(-1).at[flat].set(True, mode="drop").reshape(spec.shape)
    return Heightmap(height, seen)


def _checked_frames(depths, intrinsics, T_world_cam, gripper_box, max_depth):
    """The argument checks every fusion of depth frames shares: ``intrinsics``, ``max_depth`` (positive,
    finite, m), the shapes of ``depths`` float[N, H, W] / ``T_world_cam`` float[N, 4, 4] and, when concrete,
    finite poses; ``gripper_box`` float[2, 3] (None = an empty box). Returns them as float32 arrays."""
    check_intrinsics(intrinsics)
    if not (math.isfinite(float(max_depth)) and float(max_depth) > 0):
        raise ValueError(f"max_depth={max_depth!r}: expected a positive finite depth in meters")
    depths = jnp.asarray(depths, jnp.float32)
    T_world_cam = jnp.asarray(T_world_cam, jnp.float32)
    _check_depth_batch(depths, intrinsics, T_world_cam)
    check_finite("T_world_cam", T_world_cam, "finite camera-to-world poses (m)")
    if gripper_box is None:
        gripper_box = jnp.array([[1.0, 1.0, 1.0], [-1.0, -1.0, -1.0]], jnp.float32)  # empty box
    gripper_box = jnp.asarray(gripper_box, jnp.float32)
    if gripper_box.shape != (2, 3):
        raise ValueError(f"gripper_box.shape={tuple(gripper_box.shape)}: expected (2, 3) = (min corner, max corner)")
    check_finite("gripper_box", gripper_box, "finite box corners (m, camera frame)")
    return depths, T_world_cam, gripper_box


def fuse_heightmap(depths, intrinsics: Intrinsics, T_world_cam, spec: HeightmapSpec, *,
                   gripper_box=None, max_depth: float = DEFAULT_MAX_DEPTH, prior: Heightmap | None = None) -> Heightmap:
    """Fuse N depth frames into one orthographic heightmap (max height per cell, scatter-max).

    Args:
      depths: float[N, H, W] z-depth (m) in each camera frame; invalid readings are ignored.
      intrinsics: the camera (``H, W`` from it).
      T_world_cam: float[N, 4, 4] camera-to-world poses.
      spec: the grid; points outside its x/y bounds, below ``z_min`` or above ``z_max`` are dropped.
      gripper_box: optional float[2, 3] (min corner, max corner) of an axis-aligned box in the CAMERA frame
        (m); points inside it belong to the gripper and are dropped.
      prior: optional map of the same spec to fuse into (incremental live fusion).
    Returns:
      ``Heightmap(height float32[rows, cols] m >= 0, seen bool[rows, cols])``. Jit-compiled; works under
      ``jax.vmap`` over a batch of scenes.
    Raises:
      ValueError for bad shapes, bad ``intrinsics`` or ``max_depth``, and -- for concrete (not traced)
      arrays -- a NaN/inf in ``T_world_cam``, ``gripper_box`` or ``prior.height``, naming the entry (e.g.
      ``T_world_cam[3]``). Inside ``jax.jit`` / ``jax.vmap`` values cannot raise: there a frame with a
      non-finite pose contributes no points (its points are dropped, never put in a cell).
    """
    depths, T_world_cam, gripper_box = _checked_frames(depths, intrinsics, T_world_cam, gripper_box, max_depth)
    if prior is None:
        prior = empty_heightmap(spec)
    if tuple(prior.height.shape) != spec.shape:
        raise ValueError(f"prior.height.shape={tuple(prior.height.shape)}: expected {spec.shape} from spec")
    check_finite("prior.height", prior.height, "finite heights (m; 0 where unseen)")
    return _fuse(depths, T_world_cam, gripper_box, jnp.asarray(prior.height, jnp.float32),
                 jnp.asarray(prior.seen, bool), intrinsics=intrinsics, spec=spec, max_depth=float(max_depth))


def object_mask(height, threshold: float = DEFAULT_OBJECT_THRESHOLD):
    """bool[rows, cols]: cells higher than ``threshold`` m above the table (background subtraction)."""
    return jnp.asarray(height) > threshold


def object_area(height, threshold: float = DEFAULT_OBJECT_THRESHOLD):
    """The thesis' V(h): the number of object cells (int32 scalar; batched over leading axes)."""
    return jnp.sum(object_mask(height, threshold), axis=(-2, -1), dtype=jnp.int32)


def crop_to_object(height, margin: int = 2, threshold: float = DEFAULT_OBJECT_THRESHOLD):
    """Crop a map to the bounding box of its object mask, grown by ``margin`` cells (clipped to the map).

    Eager (the crop's shape depends on the data), for notebooks and reports; jitted code uses fixed-size
    windows. Returns ``(crop float[h, w], (row0, col0))`` with ``crop = height[row0:row0+h, col0:col0+w]``.
    Raises ValueError when the map holds no object cell.
    """
    h = np.asarray(height)
    if h.ndim != 2:
        raise ValueError(f"height.shape={h.shape}: expected a 2-D map")
    if not np.all(np.isfinite(h)):
        raise ValueError("height holds NaN or inf: expected finite heights in meters")
    if margin < 0:
        raise ValueError(f"margin={margin!r}: expected >= 0 cells")
    rows, cols = np.nonzero(h > threshold)
    if rows.size == 0:
        raise ValueError(f"height has no object cell above threshold={threshold} m: nothing to crop")
    r0, r1 = max(rows.min() - margin, 0), min(rows.max() + margin + 1, h.shape[0])
    c0, c1 = max(cols.min() - margin, 0), min(cols.max() + margin + 1, h.shape[1])
    return h[r0:r1, c0:c1], (int(r0), int(c0))


# ----------------------------------------------------------------------------------------------------------
# planar offsets between facing-down gripper poses (the learned baselines' labels and actions)
# ----------------------------------------------------------------------------------------------------------
# 4x4 rotation by pi about x (EE z = world -z): the same constant as ``arj.sim.RX_PI`` (layer 2, not importable
# here); ``apply_planar_offset`` builds its pose exactly as ``arj.sim.facing_down`` does.
_RX_PI = np.diag([1.0, -1.0, -1.0, 1.0])


def planar_offset(T_cur, T_goal):
    """float32[..., 3] offset ``[dx, dy, dyaw]`` from TCP poses ``T_cur`` to ``T_goal`` (float[..., 4, 4],
    broadcast over leading axes): the goal's position in the current END-EFFECTOR frame (its x and y
    components, m; for a pose facing down EE x is the finger-opening axis and EE y = EE z x EE x with EE z
    pointing down) and the world-yaw difference of the finger axes, ``wrap_angle(yaw_of(T_goal) -
    yaw_of(T_cur))`` (rad, CCW about +z, in (-pi, pi]). ``apply_planar_offset`` inverts it for poses facing
    down at the same height."""
    T_cur = jnp.asarray(T_cur, jnp.float32)
    T_goal = jnp.asarray(T_goal, jnp.float32)
    d = T_goal[..., :3, 3] - T_cur[..., :3, 3]
    local = einsum("...ji,...j->...i", T_cur[..., :3, :3], d)
    return jnp.stack([local[..., 0], local[..., 1], wrap_angle(yaw_of(T_goal) - yaw_of(T_cur))], -1)


def apply_planar_offset(T_cur, offset):
    """float32[..., 4, 4]: the pose FACING DOWN (EE z = world -z, as ``arj.sim.facing_down``) at ``T_cur``'s
    height whose TCP position is ``T_cur``'s moved by ``offset[..., 0]`` along EE x and ``offset[..., 1]``
    along EE y (m) and whose finger-axis world yaw is ``yaw_of(T_cur) + offset[..., 2]`` (rad). ``T_cur``
    float[..., 4, 4], ``offset`` float[..., 3] (broadcast). Inverse of ``planar_offset`` for facing-down poses:
    ``apply_planar_offset(T, planar_offset(T, G)) == G`` for G facing down at T's height."""
    T_cur = jnp.asarray(T_cur, jnp.float32)
    off = jnp.asarray(offset, jnp.float32)
    R = T_cur[..., :3, :3]
    p = T_cur[..., :3, 3] + R[..., :, 0] * off[..., 0:1] + R[..., :, 1] * off[..., 1:2]
    planar = pose_from_xyzrpy(p[..., 0], p[..., 1], T_cur[..., 2, 3], 0.0, 0.0, yaw_of(T_cur) + off[..., 2])
    return matmul(planar, jnp.asarray(_RX_PI, jnp.float32))


# ----------------------------------------------------------------------------------------------------------
# Robust fusion of noisy depth (opt-in; docs/sensing.md): a per-cell quantile over frames, kept incrementally
# as each cell's K highest per-frame values, despeckling, an optional per-frame depth filter, and per-frame
# table levelling of the believed camera poses (the live phase's LiveConfig.fusion = "robust" / level_table).
# ----------------------------------------------------------------------------------------------------------
_FRAME_VALUES = ("mean", "max")
_EDGE_MODES = ("flying", "band")


@dataclasses.dataclass(frozen=True)
class RobustFusionConfig:
    """Settings of ``fuse_heightmap_robust`` (frozen, validated, hashable: a static argument of its jitted core).

    Per frame, optional (``filter_depth``; off by default -- measured, it removes false cells but does not make
    the alignment better):
      jump_rel: a reading whose ``(2 edge_px + 1)^2`` window spans a depth jump of more than
        ``max(jump_rel z, 6 noise_at_1m z^2)`` (m) is tested; 0 = no filter.
      edge_px, edge_mode, min_support: ``"flying"`` drops a tested reading with fewer than ``min_support`` of
        its 8 neighbours within half a jump of it (flying pixels); ``"band"`` drops every tested reading (both
        sides of each edge).
      noise_at_1m: the camera's axial depth noise std at 1 m (m; z^2 law, e.g. ``arj.sim.sensor.axial_rms(1.0,
        fx, cfg)``): noise alone is not an edge.
    Per cell and frame:
      frame_value: each frame gives each cell ONE value from the points that fall in it: ``"mean"`` (default;
        the frame's axial noise averaged, no upward bias on slopes) or ``"max"`` (``fuse_heightmap``'s rule).
    Per cell over frames:
      quantile: the height is this quantile of the cell's per-frame values (0.5 = median: a vote of the views,
        against flying pixels, lateral jitter and noise; 1 = the max).
      top_k: how many of a cell's highest per-frame values the state keeps. The quantile is exact while its
        rank from the top, ``1 + floor((1 - quantile) (n - 1))`` of n frames, is <= ``top_k``; beyond, the
        ``top_k``-th highest value stands for it (an upper quantile: the estimate is never below the true one).
      min_count: cells seen by fewer frames have height 0 (a median of one or two readings is no vote).
    On the map:
      speckle_tol, speckle_support: ``despeckle_heights`` -- a cell that fewer than ``speckle_support`` of its
        8 neighbours reach within ``speckle_tol`` m takes its neighbourhood's median (0 = off): the few noisy
        cells far out at the map border that would otherwise touch it (a refused scene).
    ``RobustFusionConfig.max_fusion()`` reproduces ``fuse_heightmap`` bit for bit.
    """

    jump_rel: float = 0.0
    edge_px: int = 1
    edge_mode: str = "flying"
    min_support: int = 2
    noise_at_1m: float = 0.0
    frame_value: str = "mean"
    quantile: float = 0.5
    top_k: int = 8
    min_count: int = 3
    speckle_tol: float = 0.0015
    speckle_support: int = 2

    def __post_init__(self):
        for name, lo, hi in (("jump_rel", 0.0, 1.0), ("noise_at_1m", 0.0, 1.0), ("quantile", 0.0, 1.0),
                             ("speckle_tol", 0.0, 1.0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) \
                    or not (lo <= float(v) <= hi):
                raise ValueError(f"RobustFusionConfig.{name}={v!r}: expected a number in [{lo}, {hi}]")
        for name, lo, hi in (("edge_px", 1, 8), ("min_support", 0, 8), ("top_k", 1, 64), ("min_count", 1, 10000),
                             ("speckle_support", 0, 8)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not (lo <= int(v) <= hi):
                raise ValueError(f"RobustFusionConfig.{name}={v!r}: expected an integer in [{lo}, {hi}]")
        for name, choices in (("edge_mode", _EDGE_MODES), ("frame_value", _FRAME_VALUES)):
            if getattr(self, name) not in choices:
                raise ValueError(f"RobustFusionConfig.{name}={getattr(self, name)!r}: expected one of {choices}")

    @classmethod
    def max_fusion(cls) -> "RobustFusionConfig":
        """The settings under which ``fuse_heightmap_robust`` gives ``fuse_heightmap``'s map bit for bit."""
        return cls(jump_rel=0.0, frame_value="max", quantile=1.0, top_k=1, min_count=1, speckle_support=0)


class RobustHeightmap(NamedTuple):
    """A ``Heightmap`` (``height`` float32[rows, cols] m >= 0, ``seen`` bool[rows, cols]) plus the per-cell
    state of robust fusion: ``top`` float32[rows, cols, K] the cell's K highest per-frame values (m, descending,
    -inf where fewer than K frames saw the cell) and ``count`` int32[rows, cols] the frames that put a point in
    the cell. ``height`` is derived from ``top`` and ``count`` (``robust_height``, then ``despeckle_heights``)."""

    height: jax.Array
    seen: jax.Array
    top: jax.Array
    count: jax.Array


def empty_robust_heightmap(spec: HeightmapSpec, config: RobustFusionConfig = RobustFusionConfig()) -> RobustHeightmap:
    """An all-unseen ``RobustHeightmap`` of ``spec.shape`` with ``config.top_k`` slots per cell."""
    return RobustHeightmap(jnp.zeros(spec.shape, jnp.float32), jnp.zeros(spec.shape, bool),
                           jnp.full(spec.shape + (int(config.top_k),), -jnp.inf, jnp.float32),
                           jnp.zeros(spec.shape, jnp.int32))


def robust_height(top, count, quantile: float = 0.5, min_count: int = 1):
    """float32[rows, cols] heights (m, >= 0) from the state: the value of rank ``1 + floor((1 - quantile)
    (count - 1))`` from the top of ``top`` float[rows, cols, K] (clipped to K); 0 where ``count`` int[rows, cols]
    is below ``min_count`` (or 0)."""
    top = jnp.asarray(top, jnp.float32)
    count = jnp.asarray(count, jnp.int32)
    K = top.shape[-1]
    rank = 1 + jnp.floor((1.0 - jnp.float32(quantile)) * jnp.maximum(count - 1, 0).astype(jnp.float32))
    idx = jnp.clip(rank.astype(jnp.int32) - 1, 0, K - 1)
    h = jnp.take_along_axis(top, idx[..., None], axis=-1)[..., 0]
    return jnp.where(count >= max(int(min_count), 1), jnp.clip(h, 0.0, None), 0.0)


def despeckle_heights(height, tol: float = 0.0015, min_support: int = 2):
    """Remove specks from heightmaps ``height`` float[..., rows, cols] (m): a cell that fewer than
    ``min_support`` of its 8 neighbours reach within ``tol`` m (``h_neighbour >= h - tol``) is an isolated
    spike -- a noise reading that survived fusion, mostly at the far, few-times-seen border of the map -- and
    takes the median of its 3 x 3 neighbourhood (never more than its own height). A ridge one cell wide keeps
    its interior (two neighbours along it); its two end cells are specks. ``min_support = 0`` returns
    ``height`` unchanged. float32[..., rows, cols]."""
    h = jnp.asarray(height, jnp.float32)
    if min_support <= 0:
        return h
    R, C = h.shape[-2:]
    hp = jnp.pad(h, [(0, 0)] * (h.ndim - 2) + [(1, 1), (1, 1)])
    nb = jnp.stack([hp[..., 1 + di:1 + di + R, 1 + dj:1 + dj + C] for di in (-1, 0, 1) for dj in (-1, 0, 1)], 0)
    support = jnp.sum(nb >= h[None] - jnp.float32(tol), axis=0) - 1       # minus the cell itself
    med = jnp.sort(nb, axis=0)[4]
    return jnp.where(support < int(min_support), jnp.minimum(med, h), h)


def _derive_height(top, count, config):
    h = robust_height(top, count, config.quantile, config.min_count)
    return despeckle_heights(h, config.speckle_tol, config.speckle_support)


def filter_depth(depths, jump_rel: float = 0.02, edge_px: int = 1, mode: str = "flying", noise_at_1m: float = 0.0,
                 min_support: int = 2):
    """Per-frame edge filter of z-depth images ``depths`` float[..., H, W] (m; <= 0 / non-finite = no reading),
    in the spirit of RealSense's edge and speckle post-processing. A reading is tested when the valid depths of
    its ``(2 edge_px + 1)^2`` window span more than ``jump(z) = max(jump_rel z, 6 noise_at_1m z^2)`` (m) --
    relative to the depth as the sensor's own edge rule, and at least six axial noise stds (``noise_at_1m``: the
    std at 1 m, m, z^2 law) so that noise alone is not an edge -- and then dropped (set to 0):

    * ``mode="flying"``: when fewer than ``min_support`` of its 8 neighbours lie within ``jump(z) / 2`` of it
      -- an isolated reading between surfaces, a flying pixel. A smooth surface, however steep, has
      neighbours along its lines of equal depth, and plateaus next to an edge -- both sides of it, a step, a
      handle -- have neighbours on the plateau: they are kept.
    * ``mode="band"``: always (both sides of every edge, ``edge_px`` wide).

    ``jump_rel = 0`` returns the valid readings unchanged. float32[..., H, W]."""
    if mode not in _EDGE_MODES:
        raise ValueError(f"mode={mode!r}: expected one of {_EDGE_MODES}")
    d = jnp.asarray(depths, jnp.float32)
    if d.ndim < 2:
        raise ValueError(f"depths.shape={tuple(d.shape)}: expected (..., H, W) depth images")
    ok = jnp.isfinite(d) & (d > 0)
    d = jnp.where(ok, d, 0.0)
    if jump_rel <= 0:
        return d
    w = (1,) * (d.ndim - 2) + (2 * int(edge_px) + 1,) * 2
    st = (1,) * d.ndim
    zmax = jax.lax.reduce_window(jnp.where(ok, d, -jnp.inf), -jnp.inf, jax.lax.max, w, st, "SAME")
    zmin = jax.lax.reduce_window(jnp.where(ok, d, jnp.inf), jnp.inf, jax.lax.min, w, st, "SAME")
    jump = jnp.maximum(jnp.float32(jump_rel) * d, jnp.float32(6.0 * noise_at_1m) * d * d)
    tested = (zmax - zmin) > jump
    if mode == "band":
        return jnp.where(ok & ~tested, d, 0.0)
    H, W = d.shape[-2:]
    dp = jnp.pad(d, [(0, 0)] * (d.ndim - 2) + [(1, 1), (1, 1)])
    support = sum(jnp.abs(dp[..., 1 + di:1 + di + H, 1 + dj:1 + dj + W] - d) <= 0.5 * jump
                  for di in (-1, 0, 1) for dj in (-1, 0, 1) if (di, dj) != (0, 0))
    return jnp.where(ok & ~(tested & (support < int(min_support))), d, 0.0)


def _frame_cells(depths, T_world_cam, gripper_box, *, intrinsics, spec, max_depth, stat):
    """float32[N, rows * cols]: per frame and cell the mean (``stat="mean"``) or highest (``"max"``) height of
    the accepted points (-inf where none), with ``fuse_heightmap``'s point rules."""
    n_cells = spec.rows * spec.cols

    def one(depth, T):
        flat, zc = _frame_cell_points(depth, T, gripper_box, intrinsics, spec, max_depth)
        if stat == "mean":
            tot = jnp.zeros(n_cells, jnp.float32).at[flat].add(zc, mode="drop")
            cnt = jnp.zeros(n_cells, jnp.float32).at[flat].add(1.0, mode="drop")
            return jnp.where(cnt > 0, tot / jnp.maximum(cnt, 1.0), -jnp.inf)
        return jnp.full(n_cells, -jnp.inf, jnp.float32).at[flat].max(zc, mode="drop")

    return jax.vmap(one)(depths, T_world_cam)


def _merge_top(top, count, values):
    """Merge per-cell values float32[rows, cols, M] (-inf = none) into the state (top, count)."""
    new_top = jax.lax.top_k(jnp.concatenate([top, values], axis=-1), top.shape[-1])[0]
    return new_top, count + jnp.sum(values > -jnp.inf, axis=-1, dtype=jnp.int32)


@partial(jax.jit, static_argnames=("intrinsics", "spec", "max_depth", "config"))
def _fuse_robust(depths, T_world_cam, gripper_box, prior, *, intrinsics, spec, max_depth, config):
    depths = filter_depth(depths, config.jump_rel, config.edge_px, config.edge_mode, config.noise_at_1m,
                          config.min_support)
    vals = _frame_cells(depths, T_world_cam, gripper_box, intrinsics=intrinsics, spec=spec, max_depth=max_depth,
                        stat=config.frame_value)
    vals = jnp.moveaxis(vals, 0, -1).reshape(spec.shape + (depths.shape[0],))
    top, count = _merge_top(prior.top, prior.count, vals)
    return RobustHeightmap(_derive_height(top, count, config), prior.seen | (count > prior.count), top, count)


def _check_robust_prior(prior, spec, config):
    if not isinstance(prior, RobustHeightmap):
        raise ValueError(f"prior is a {type(prior).__name__}: expected a RobustHeightmap (empty_robust_heightmap("
                         "spec, config) to start; a plain Heightmap holds no per-cell state)")
    want = spec.shape + (int(config.top_k),)
    if tuple(prior.top.shape) != want or tuple(prior.count.shape) != spec.shape:
        raise ValueError(f"prior.top.shape={tuple(prior.top.shape)}, prior.count.shape={tuple(prior.count.shape)}:"
                         f" expected {want} and {spec.shape} from spec and config.top_k")
    check_finite("prior.height", prior.height, "finite heights (m; 0 where unseen)")


def fuse_heightmap_robust(depths, intrinsics: Intrinsics, T_world_cam, spec: HeightmapSpec, *, gripper_box=None,
                          max_depth: float = DEFAULT_MAX_DEPTH, prior: RobustHeightmap | None = None,
                          config: RobustFusionConfig = RobustFusionConfig()) -> RobustHeightmap:
    """``fuse_heightmap`` for noisy depth (a D435's axial noise, flying pixels and lateral jitter; docs/sensing.md).

    Same arguments, point rules (gripper box, bounds, ``max_depth``) and bad-input errors as ``fuse_heightmap``,
    plus ``config``. Each frame (optionally edge-filtered, ``filter_depth``) gives each cell one value from the
    points that fall in it (``config.frame_value``: their mean, or their max), and the cell's height is the
    ``config.quantile`` of those values over the frames so far (the median by default; cells seen by fewer than
    ``config.min_count`` frames are 0), despeckled (``despeckle_heights``). The map carries the state for that
    (``RobustHeightmap``: each cell's K highest per-frame values and its frame count), so fusing frames one
    call at a time with ``prior=`` gives the same map as one call with all of them, in any order.

    Args:
      prior: None or a ``RobustHeightmap`` of this spec and ``config.top_k`` (``empty_robust_heightmap``);
        a plain ``Heightmap`` raises ValueError (it has no per-cell state).
      config: ``RobustFusionConfig``; ``RobustFusionConfig.max_fusion()`` gives ``fuse_heightmap``'s map.
    Returns:
      ``RobustHeightmap(height float32[rows, cols] m >= 0, seen bool[rows, cols] (an accepted point fell in the
      cell), top float32[rows, cols, K], count int32[rows, cols])`` -- a drop-in for the ``Heightmap`` fields.
      Jit-compiled; works under ``jax.vmap`` (a batch of scenes) and in a ``lax.scan`` over frames.
    """
    if not isinstance(config, RobustFusionConfig):
        raise ValueError(f"config={config!r}: expected an arj.geometry.RobustFusionConfig")
    depths, T_world_cam, gripper_box = _checked_frames(depths, intrinsics, T_world_cam, gripper_box, max_depth)
    if prior is None:
        prior = empty_robust_heightmap(spec, config)
    _check_robust_prior(prior, spec, config)
    prior = RobustHeightmap(jnp.asarray(prior.height, jnp.float32), jnp.asarray(prior.seen, bool),
                            jnp.asarray(prior.top, jnp.float32), jnp.asarray(prior.count, jnp.int32))
    return _fuse_robust(depths, T_world_cam, gripper_box, prior, intrinsics=intrinsics, spec=spec,
                        max_depth=float(max_depth), config=config)


def merge_robust_heightmaps(a: RobustHeightmap, b: RobustHeightmap,
                            config: RobustFusionConfig = RobustFusionConfig()) -> RobustHeightmap:
    """Fuse two ``RobustHeightmap`` of one spec and ``config`` (``merge_heightmaps`` for robust maps): the union
    of their per-frame values (K highest kept), counts added, ``seen`` OR-ed, the height re-derived -- the map
    of all their frames fused at once. Works batched over leading axes."""
    top = jax.lax.top_k(jnp.concatenate([a.top, b.top], axis=-1), a.top.shape[-1])[0]
    count = a.count + b.count
    return RobustHeightmap(_derive_height(top, count, config), a.seen | b.seen, top, count)


# ----------------------------------------------------------------------------------------------------------
# table levelling of believed camera poses
# ----------------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class LevelConfig:
    """Settings of ``level_camera_poses`` (frozen, validated, hashable).

    search_m: first inliers: points within this distance (m) of the believed table plane z = 0 (a 1 deg tilt
      is ~5 mm at the edge of a 0.3 m view; objects taller than this are left out from the start).
    iters, k_sigma, min_tol_m: trimmed least-squares refits after the first; each keeps the points within
      max(k_sigma x the previous fit's RMS, min_tol_m) (m) of it.
    min_inliers: a frame with fewer table points than this fraction of its pixels keeps its pose.
    level_height: also move each camera vertically so that its table lies at z = 0 (else only rotate).
    max_tilt_deg: corrections above this tilt are not applied (the frame keeps its pose).
    """

    search_m: float = 0.03
    iters: int = 4
    k_sigma: float = 2.5
    min_tol_m: float = 0.002
    min_inliers: float = 0.1
    level_height: bool = True
    max_tilt_deg: float = 10.0

    def __post_init__(self):
        for name, lo, hi in (("search_m", 1e-4, 1.0), ("k_sigma", 0.5, 100.0), ("min_tol_m", 0.0, 1.0),
                             ("min_inliers", 0.0, 1.0), ("max_tilt_deg", 0.0, 90.0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) \
                    or not (lo <= float(v) <= hi):
                raise ValueError(f"LevelConfig.{name}={v!r}: expected a number in [{lo}, {hi}]")
        if isinstance(self.iters, bool) or not isinstance(self.iters, (int, np.integer)) or not 0 <= self.iters <= 50:
            raise ValueError(f"LevelConfig.iters={self.iters!r}: expected an integer in [0, 50]")
        if not isinstance(self.level_height, bool):
            raise ValueError(f"LevelConfig.level_height={self.level_height!r}: expected True or False")


class TablePlane(NamedTuple):
    """Per frame: the table plane seen in the believed world frame, ``z = slope[0] (x - cx) + slope[1] (y - cy)
    + offset`` around the camera centre (cx, cy): ``slope`` float32[N, 2], ``offset`` float32[N] (m),
    ``rms`` float32[N] (m, residual of the inliers), ``inliers`` float32[N] (fraction of the frame's pixels)."""

    slope: jax.Array
    offset: jax.Array
    rms: jax.Array
    inliers: jax.Array


def _fit_plane_one(depth, T, gripper_box, *, intrinsics, max_depth, config):
    pts, valid = depth_to_points(depth, intrinsics, max_depth)
    in_gripper = jnp.all((pts >= gripper_box[0]) & (pts <= gripper_box[1]), axis=-1)
    valid = valid & ~in_gripper
    world = einsum("ij,hwj->hwi", T[:3, :3], pts) + T[:3, 3]
    dx = (world[..., 0] - T[0, 3]).reshape(-1)
    dy = (world[..., 1] - T[1, 3]).reshape(-1)
    z = world[..., 2].reshape(-1)
    valid = valid.reshape(-1) & jnp.isfinite(z)
    A = jnp.stack([dx, dy, jnp.ones_like(dx)], -1)

    def fit(mask):
        w = mask.astype(jnp.float32)
        M = einsum("n,ni,nj->ij", w, A, A) + 1e-9 * jnp.eye(3, dtype=jnp.float32)
        p = jnp.linalg.solve(M, einsum("n,ni,n->i", w, A, jnp.where(mask, z, 0.0)))
        r = z - A @ p
        rms = jnp.sqrt(jnp.sum(jnp.where(mask, r * r, 0.0)) / jnp.maximum(jnp.sum(w), 1.0))
        return p, r, rms

    mask = valid & (jnp.abs(z) < config.search_m)
    p, r, rms = fit(mask)
    for _ in range(config.iters):
        mask = valid & (jnp.abs(r) < jnp.maximum(config.k_sigma * rms, config.min_tol_m))
        p, r, rms = fit(mask)
    frac = jnp.mean(mask.astype(jnp.float32))
    return p, rms, frac


@partial(jax.jit, static_argnames=("intrinsics", "max_depth", "config"))
def _level(depths, T_world_cam, gripper_box, *, intrinsics, max_depth, config):
    p, rms, frac = jax.vmap(lambda d, T: _fit_plane_one(d, T, gripper_box, intrinsics=intrinsics,
                                                        max_depth=max_depth, config=config))(depths, T_world_cam)
    a, b, c = p[:, 0], p[:, 1], p[:, 2]
    n = jnp.stack([-a, -b, jnp.ones_like(a)], -1)
    n = n / jnp.linalg.norm(n, axis=-1, keepdims=True)
    # the smallest rotation taking the seen normal n to +z: axis n x e_z, angle acos(n_z) (Rodrigues)
    k = jnp.stack([n[:, 1], -n[:, 0], jnp.zeros_like(a)], -1)
    s = jnp.linalg.norm(k, axis=-1)
    cth = n[:, 2]
    K = skew(k / jnp.maximum(s, 1e-12)[:, None])
    R = (jnp.eye(3, dtype=jnp.float32) + s[:, None, None] * K
         + (1.0 - cth)[:, None, None] * matmul(K, K))
    tilt_ok = (frac >= config.min_inliers) & (jnp.degrees(jnp.arccos(jnp.clip(cth, -1.0, 1.0))) <= config.max_tilt_deg)
    tilt_ok = tilt_ok & jnp.all(jnp.isfinite(p), axis=-1)
    c_cam = T_world_cam[:, :3, 3]
    # after rotating the world about the camera centre the table is level at c_z - d, d = n_z (c_z - c)
    height = cth * (c_cam[:, 2] - c)
    new_z = height if config.level_height else c_cam[:, 2]
    R_new = matmul(R, T_world_cam[:, :3, :3])
    t_new = jnp.stack([c_cam[:, 0], c_cam[:, 1], new_z], -1)
    T_new = _homogeneous(R_new, t_new)
    T_out = jnp.where(tilt_ok[:, None, None], T_new, T_world_cam)
    return T_out, TablePlane(jnp.stack([a, b], -1), c, rms, frac)


def table_planes(depths, intrinsics: Intrinsics, T_world_cam, *, gripper_box=None,
                 max_depth: float = DEFAULT_MAX_DEPTH, config: LevelConfig = LevelConfig()) -> TablePlane:
    """The table plane each frame sees through its believed pose (``TablePlane``; see ``level_camera_poses``)."""
    return _level_args(depths, intrinsics, T_world_cam, gripper_box, max_depth, config)[1]


def _level_args(depths, intrinsics, T_world_cam, gripper_box, max_depth, config):
    if not isinstance(config, LevelConfig):
        raise ValueError(f"config={config!r}: expected an arj.geometry.LevelConfig")
    depths, T_world_cam, gripper_box = _checked_frames(depths, intrinsics, T_world_cam, gripper_box, max_depth)
    return _level(depths, T_world_cam, gripper_box, intrinsics=intrinsics, max_depth=float(max_depth), config=config)


def level_camera_poses(depths, intrinsics: Intrinsics, T_world_cam, *, gripper_box=None,
                       max_depth: float = DEFAULT_MAX_DEPTH, config: LevelConfig = LevelConfig()):
    """Correct believed camera poses so that the table each frame sees is level at z = 0 (self-levelling).

    A hand-eye rotation error (or the arm's tilt noise) rotates each frame's points about its camera centre:
    the table a frame sees is tilted by it (1 deg is ~5 mm across the 87 deg view from 0.3 m), and the tilt
    also shifts the whole map sideways by about (camera height x the tilt), which a replay does not cancel when
    the live object is rotated. Per frame, a trimmed least-squares plane is fitted to its table points
    (starting from the believed points within ``config.search_m`` of z = 0) and the pose is rotated about its
    camera centre by the smallest rotation that makes that plane horizontal, then (``level_height``) moved
    vertically to put the plane at z = 0. The rotation about the vertical and horizontal position errors are
    not observable from a plane: they remain.

    Args:
      depths: float[N, H, W] z-depth (m; 0 = no reading); intrinsics: the (believed) camera;
      T_world_cam: float[N, 4, 4] believed camera-to-world poses; gripper_box, max_depth: as ``fuse_heightmap``.
      config: ``LevelConfig``. A frame with too few table points or a tilt above ``max_tilt_deg`` keeps its pose.
    Returns:
      float32[N, 4, 4] corrected poses (jit-compiled; works under ``jax.vmap``). ``table_planes`` gives the
      fitted planes.
    """
    return _level_args(depths, intrinsics, T_world_cam, gripper_box, max_depth, config)[0]
