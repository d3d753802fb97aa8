"""Scripted planar scan of the workspace with the wrist camera, and ground-truth orthographic renders.

``scan`` puts the gripper (kinematically, no physics: at the scan height it touches nothing) at each
waypoint of a serpentine over the workspace, facing down at a fixed height, and renders the wrist
camera's depth there with ``arj.sim.camera``. ``fuse_scan`` turns the frames into the demo heightmap with
``arj.geometry.fuse_heightmap``. ``ortho_heightmap`` is the ground truth: straight-down rays through each
cell centre (optionally ``supersample`` x ``supersample`` rays per cell, max height), cast by MuJoCo C's
``mj_ray`` in float64 -- an independent reference for tests and figures.

Centre rays vs. max-fusion: ``fuse_heightmap`` gives a cell the HIGHEST point that fell in it, so a cell
that straddles an edge (the mug's rim, its outline) takes the high side's height even when its centre
lies on the low side. Against centre rays that is a systematic disagreement on about half of the edge
cells (measured on the default mug scan at 2 mm cells: 93.5 % of object cells within 2 mm, area +7 %);
against the max over a 7 x 7 grid of rays per cell -- the same "highest surface in the cell" semantics
-- the fused map agrees (96.8 % within 2 mm, area +2.5 %). Tests use the latter.
"""
from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from arj.geometry import HeightmapSpec, Heightmap, cell_centers, check_finite, fuse_heightmap
from arj.sim import camera as _cam
from arj.sim import gripper as _gr
from arj.sim import scene as _sc
from arj.sim.objects import GROUP_GRIPPER

__all__ = ["Scan", "scan_poses", "scan", "fuse_scan", "ortho_heightmap", "render_views", "default_scan_height",
           "default_scan_poses"]

SCAN_MAX_DEPTH = 2.0  # m


class Scan(NamedTuple):
    """Frames of one scan: ``depth`` float32[N, H, W] z-depth (m, 0 = no reading), ``gray`` float32[N, H, W]
    in [0, 1], ``T_world_cam`` float32[N, 4, 4], ``T_world_ee`` float32[N, 4, 4] (the TCP poses)."""

    depth: jax.Array
    gray: jax.Array
    T_world_cam: jax.Array
    T_world_ee: jax.Array


def scan_poses(workspace: float, height: float = _sc.START_HEIGHT, n_rows: int = 3, n_cols: int = 3,
               yaw: float = 0.0, extent: float | None = None, cam_offset=(0.0, 0.0, 0.0)):
    """float32[n_rows * n_cols, 4, 4] TCP poses of a serpentine scan: facing down with the TCP at ``height``
    (m), finger axis at world yaw ``yaw`` (rad), with the wrist camera -- at ``cam_offset`` (m, EE frame,
    e.g. ``GripperConfig.cam_offset``; default the TCP itself) -- above an ``n_rows`` x ``n_cols`` grid of
    cell centres over the square of side ``extent`` (default ``workspace``) centred on the origin; rows along
    +y, alternate rows reversed."""
    for name, v in (("n_rows", n_rows), ("n_cols", n_cols)):
        if not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name}={v!r}: expected a positive integer")
    if not (np.isfinite(height) and height > 0):
        raise ValueError(f"height={height!r}: expected a positive scan height in meters")
    if not (np.isfinite(workspace) and workspace > 0):
        raise ValueError(f"workspace={workspace!r}: expected a positive side in meters")
    if not np.isfinite(yaw):
        raise ValueError(f"yaw={yaw!r}: expected a finite angle in radians")
    if extent is not None and not (np.isfinite(extent) and extent > 0):
        raise ValueError(f"extent={extent!r}: expected a positive side in meters")
    if np.shape(cam_offset) != (3,) or not np.all(np.isfinite(cam_offset)):
        raise ValueError(f"cam_offset={cam_offset!r}: expected 3 finite numbers (m, EE frame)")
    e = float(workspace if extent is None else extent)
    xs = (np.arange(n_cols) + 0.5) / n_cols * e - e / 2.0
    ys = (np.arange(n_rows) + 0.5) / n_rows * e - e / 2.0
    pts = []
    for i, y in enumerate(ys):
        for x in (xs if i % 2 == 0 else xs[::-1]):
            pts.append((x, y))
    pts = np.asarray(pts, np.float32)
    off = np.asarray(cam_offset, np.float64)
    c, s_ = np.cos(yaw), np.sin(yaw)
    # facing down: EE x = (c, s), EE y = (s, -c) in the world plane
    pts = pts - np.array([c * off[0] + s_ * off[1], s_ * off[0] - c * off[1]], np.float32)
    n = len(pts)
    return _gr.facing_down(pts[:, 0], pts[:, 1], jnp.full(n, height, jnp.float32), jnp.full(n, yaw, jnp.float32))


@partial(jax.jit, static_argnums=(0,), static_argnames=("max_depth", "chunk", "with_gripper"))
def _render(scene, data, T_world_ee, *, max_depth, chunk, with_gripper):
    datas = jax.vmap(lambda T: _gr.set_gripper_pose(scene, data, T))(T_world_ee)
    T_cam = jax.vmap(lambda d: _gr.camera_pose(scene, d))(datas)
    mask = _sc.render_mask(scene, gripper=with_gripper)
    r = _cam.render_depth_scenes(scene.mjx_model, datas, T_cam, scene.info.intrinsics, max_depth=max_depth,
                                 geom_mask=mask, chunk=chunk)
    return r.depth, r.gray, T_cam


def render_views(scene, data, T_world_ee, *, max_depth: float = SCAN_MAX_DEPTH, chunk: int | None = None,
                 with_gripper: bool = False) -> Scan:
    """Wrist-camera frames with the gripper put (kinematically) at each pose ``T_world_ee`` float[N, 4, 4] in
    the scene state ``data`` (one scene). The gripper's own geoms are not rendered unless ``with_gripper``
    (geoms it holds, such as the ring, are). Returns a ``Scan``."""
    T = jnp.asarray(T_world_ee, jnp.float32)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"T_world_ee.shape={tuple(T.shape)}: expected (N, 4, 4)")
    check_finite("T_world_ee", T, "finite TCP poses (m)")
    data, T = _sc.on_model_device(scene, (data, T))
    depth, gray, T_cam = _render(scene, data, T, max_depth=float(max_depth), chunk=int(_cam.default_chunk(chunk)),
                                 with_gripper=bool(with_gripper))
    return Scan(depth, gray, T_cam, T)


def default_scan_height(scene) -> float:
    """Default scan height (m, TCP above the table): 0.3 m, or 0.25 m above the object's top if higher
    (the drawer cabinet: 0.52 m). Lower scans see finer detail (the 320 x 180 D435 view spans about 1.8 mm
    per pixel on the table from 0.3 m) but need more frames to cover the workspace."""
    return float(max(0.3, scene.info.object.height + 0.25))


def default_scan_poses(scene):
    """float32[36, 4, 4] the default demo / live scan: facing down, yaw 0, at ``default_scan_height(scene)``,
    the wrist camera above a 6 x 6 serpentine grid over 80 % of the workspace side (views 6.7 cm apart on
    the 0.5 m workspace, so a mug's inside is seen from several nearly vertical views)."""
    return scan_poses(scene.info.workspace, default_scan_height(scene), 6, 6, extent=0.8 * scene.info.workspace,
                      cam_offset=scene.info.gripper.config.cam_offset)


def scan(scene, data=None, *, T_world_ee=None, max_depth: float = SCAN_MAX_DEPTH,
         chunk: int | None = None) -> Scan:
    """The scripted planar scan of ``scene`` in state ``data`` (default ``scene.data0``, the demo scene):
    ``default_scan_poses(scene)`` unless explicit TCP poses ``T_world_ee`` [N, 4, 4] (e.g. ``scan_poses``)
    are given. Returns a ``Scan`` with N frames of the scene's wrist camera (``scene.info.intrinsics``)."""
    data = scene.data0 if data is None else data
    if T_world_ee is None:
        T_world_ee = default_scan_poses(scene)
    return render_views(scene, data, T_world_ee, max_depth=max_depth, chunk=chunk)


def fuse_scan(scene, frames: Scan, spec: HeightmapSpec | None = None, prior: Heightmap | None = None) -> Heightmap:
    """Fuse a ``Scan`` into a heightmap over ``spec`` (default ``arj.sim.heightmap_spec(scene)``) with the
    gripper box of the scene's gripper (``arj.geometry.fuse_heightmap``: a NaN/inf camera pose raises
    ValueError naming the frame, ``T_world_cam[k]``)."""
    spec = _sc.heightmap_spec(scene) if spec is None else spec
    return fuse_heightmap(frames.depth, scene.info.intrinsics, frames.T_world_cam, spec,
                          gripper_box=scene.info.gripper.gripper_box_array(), max_depth=SCAN_MAX_DEPTH, prior=prior)


def ortho_heightmap(scene, data, spec: HeightmapSpec, *, supersample: int = 1, include_gripper: bool = False,
                    z_top: float = 2.0) -> np.ndarray:
    """Ground-truth top-down orthographic heightmap float32[rows, cols] (m above the table, >= 0; 0 where a
    ray hits nothing or only the table) of the scene state ``data`` (one scene, mjx.Data or mujoco.MjData).

    Casts straight-down rays from ``z_top`` through each cell centre (``supersample`` = 1) or through an
    ``s x s`` grid of points per cell, keeping the highest hit (``s > 1``), with MuJoCo C's ``mj_ray``
    (float64) -- host code, not jittable. The gripper's geoms are skipped unless ``include_gripper``.
    """
    if not isinstance(supersample, (int, np.integer)) or supersample < 1:
        raise ValueError(f"supersample={supersample!r}: expected a positive integer")
    if not (np.isfinite(z_top) and z_top > spec.z_max):
        raise ValueError(f"z_top={z_top!r}: expected a finite ray start height above spec.z_max={spec.z_max} m")
    m = scene.mj_model
    if isinstance(data, mujoco.MjData):
        md = data
    else:  # only the configuration matters for rays: copy qpos and the mocap poses
        md = mujoco.MjData(m)
        md.qpos[:] = np.asarray(data.qpos, np.float64)
        if m.nmocap:
            md.mocap_pos[:] = np.asarray(data.mocap_pos, np.float64)
            md.mocap_quat[:] = np.asarray(data.mocap_quat, np.float64)
    mujoco.mj_kinematics(m, md)
    group = np.ones(6, np.uint8)
    if not include_gripper:
        group[GROUP_GRIPPER] = 0
    s = int(supersample)
    off = (np.arange(s) + 0.5) / s - 0.5
    xs, ys = cell_centers(spec, offsets=off, numpy=True)  # [cols, s], [rows, s] float64
    out = np.zeros((spec.rows, spec.cols), np.float32)
    vec = np.array([0.0, 0.0, -1.0])
    gid = np.zeros(1, np.int32)
    pnt = np.zeros(3)
    pnt[2] = z_top
    for i in range(spec.rows):
        for j in range(spec.cols):
            best = 0.0
            for yy in ys[i]:
                for xx in xs[j]:
                    pnt[0], pnt[1] = xx, yy
                    dist = mujoco.mj_ray(m, md, pnt, vec, group, 1, -1, gid)
                    if dist >= 0:
                        best = max(best, z_top - dist)
            out[i, j] = best
    return out
