"""Layer 4: videos of the live phase of align-and-repeat (``video = true`` in ``reach``, ``oneshot``, ``arj demo``).

One MP4 per object or task (``OUT/video_<object>.mp4``, OpenCV ``cv2.VideoWriter``, codec ``mp4v``) shows a few
live scenes side by side (the study's ``video_scenes``, default 3: scenes 0, 1, 2). Each scene is a column of
three tiles under a text header (scene index, what it is doing, its outcome: the reach error in mm / deg, or
success / failure of the task, or REFUSED):

1. an external view of the scene from a fixed oblique camera looking at the workspace, rendered with arj's own
   colour caster (``arj.sim.camera.render_depth_scenes(with_rgb=True)``, one directional light ``LIGHT``) with
   the gripper's geoms drawn (``arj.sim.render_mask(scene, gripper=True)``; the wrist camera and the ring-on-peg
   images leave them out);
2. the wrist camera's depth image of the current frame (near = yellow, far = purple, no reading = black);
3. h_live, the fused heightmap (+y up; unseen cells dark grey, seen cells coloured by height), filling up
   during the exploration; from the move on, the demo object carried by the estimated ``T`` is outlined in
   red on it.

Timeline (one clock for every column): the exploration, one video frame per fused frame (the frame and the map
after fusing it; a scene that has stopped holds its last frame), then the move to ``T @ X_demo_start`` and the
replay of the demo's velocities, one video frame every ``stride`` control periods (default 2, at ``fps`` 12:
1.2x real time). A refused scene shows REFUSED from the move on and its column holds still. The simulator
state of the move and the replay comes from ``arj.imitation.live.replay_trajectory`` (one ``lax.scan``, run on
the video's scenes only, after ``align_and_repeat``: the results and the compiled programs of the live phase
do not depend on the video). Exploration frames are re-rendered and re-fused from the explorer's poses: the
scripted scan's poses with the scene's ``frames_used``, or the renderer-guided walk re-run on the video's
scenes (same renderer and settings; the scenes that looked again get the scripted scan's frames after the
walk). The video fuses the exact depth (no sensor model, no table levelling). Between the exploration and
the move the gripper jumps back to the start pose: the walk and the scan put it kinematically, the replay
starts from the live scene's initial state, as ``align_and_repeat`` does.

Size: three 320 x 180 tiles per column under a 36-pixel header, three columns 8 pixels apart: 976 x 576 pixels.
``arj demo video=true`` wrote 80 frames (14 of the walk, 66 of the move and the replay; 6.7 s) in 0.77 MB; a
scripted-scan reach video of 3 scenes (36 + 66 frames, 128 x 72 wrist camera) was 1.2 MB.
"""
from __future__ import annotations

import dataclasses
import math
import os
import time
from functools import partial
from pathlib import Path
from typing import Iterator, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from arj import sim
from arj.geometry import (Intrinsics, cell_centers, empty_heightmap, empty_robust_heightmap, fuse_heightmap,
                          fuse_heightmap_robust, object_area)
from arj.imitation.live import LiveConfig, LiveResult, ReplayTrajectory, replay_trajectory
from arj.progress import Progress
from arj.sim.scan import SCAN_MAX_DEPTH, default_scan_height, default_scan_poses

__all__ = ["TILE", "FPS", "STRIDE", "LIGHT", "AMBIENT", "VideoFrames", "external_camera", "look_at",
           "exploration_plan", "live_video_frames", "write_video", "write_live_video", "video_scene_indices"]

TILE = (320, 180)              # (width, height) px of one tile
FPS = 12                       # video frames per second
STRIDE = 2                     # control periods per video frame during the move and the replay
LIGHT = (0.35, 0.25, -1.0)     # world direction the external view's light travels
AMBIENT = 0.35
BACKGROUND_RGB = (0.93, 0.93, 0.90)   # external-view pixels whose ray hits nothing
GAP = 8                        # px between columns
EXTERNAL_HFOV_DEG = 60.0


def video_scene_indices(n: int, scenes: int) -> tuple[int, ...]:
    """The scenes a video shows: the first ``n`` of ``scenes``; ValueError naming ``video_scenes`` unless
    1 <= n <= scenes."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= int(n) <= int(scenes):
        raise ValueError(f"video_scenes={n!r}: expected 1 to scenes={scenes} live scenes in the video")
    return tuple(range(int(n)))


def look_at(eye, target) -> np.ndarray:
    """float32[4, 4] ``T_world_cam`` (OpenCV camera frame: x right, y down, z along the view) of a camera at
    ``eye`` float[3] (m) looking at ``target`` float[3] (m), world +z up in the image."""
    eye, target = np.asarray(eye, np.float64), np.asarray(target, np.float64)
    z = target - eye
    if not np.all(np.isfinite(z)) or np.linalg.norm(z) == 0:
        raise ValueError(f"eye={eye.tolist()}, target={target.tolist()}: expected two distinct finite points (m)")
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: the view is vertical, expected an oblique one")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T.astype(np.float32)


def external_camera(scene, width: int, height: int, hfov_deg: float = EXTERNAL_HFOV_DEG,
                    elevation_deg: float = 40.0, azimuth_deg: float = -60.0):
    """The fixed oblique camera of the external view: ``(T_world_cam float32[4, 4], Intrinsics)`` for a
    ``width`` x ``height`` px image with square pixels and a horizontal field of view ``hfov_deg``. It looks at
    a point above the workspace centre from ``elevation_deg`` above the table and ``azimuth_deg`` about +z
    (-60: in front, the -y side, a little to +x), from the nearest distance (m) at which the table (workspace
    plus 3 cm), the gripper at its start pose (``START_HEIGHT`` above the centre) and at the scan height above
    the workspace corners all lie inside the image (5 % margins)."""
    s = float(scene.info.workspace)
    scan_z = float(default_scan_height(scene))
    top = max(sim.START_HEIGHT, scan_z) + 0.15            # the gripper's body reaches ~0.12 m above its TCP
    m, c = s / 2.0 + 0.03, 0.4 * s
    pts = [(x, y, 0.0) for x in (-m, m) for y in (-m, m)] + [(0.0, 0.0, top)] + \
        [(x, y, scan_z + 0.15) for x in (-c, c) for y in (-c, c)]
    pts = np.asarray(pts, np.float64)
    f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    intr = Intrinsics(fx=f, fy=f, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, width=int(width), height=int(height))
    target = np.array([0.0, 0.0, 0.3 * top])
    e, a = math.radians(elevation_deg), math.radians(azimuth_deg)
    direction = np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
    for d in np.arange(0.3, 20.0, 0.01):
        T = look_at(target + d * direction, target).astype(np.float64)
        q = (np.linalg.inv(T) @ np.c_[pts, np.ones(len(pts))].T)[:3]
        u = f * q[0] / q[2] + intr.cx
        v = f * q[1] / q[2] + intr.cy
        if np.all(q[2] > 0) and u.min() >= 0.05 * width and u.max() <= 0.95 * width \
                and v.min() >= 0.05 * height and v.max() <= 0.95 * height:
            break
    return T.astype(np.float32), intr


def _external(scene, intr: Intrinsics, datas, T_ext):
    """uint8[K, H, W, 3] RGB external views of the batched scenes ``datas`` (after kinematics), gripper drawn."""
    K = datas.qpos.shape[0]
    r = sim.render_depth_scenes(scene.mjx_model, datas, jnp.broadcast_to(T_ext, (K, 4, 4)), intr,
                                geom_mask=sim.render_mask(scene, gripper=True), with_rgb=True, light=LIGHT,
                                ambient=AMBIENT)
    rgb = jnp.where((r.geom_id >= 0)[..., None], r.rgb, jnp.asarray(BACKGROUND_RGB, jnp.float32))
    return jnp.clip(jnp.round(rgb * 255.0), 0, 255).astype(jnp.uint8)


@partial(jax.jit, static_argnums=(0,))
def _posed_states(scene, datas, T_ee):
    """The states of V scenes (batched ``datas``) with the gripper put (kinematically, fingers open) at each of
    ``T_ee`` float[V, E, 4, 4]: a ``ReplayTrajectory`` of E states per scene."""
    def one(d, Ts):
        def put(T):
            p = sim.set_gripper_pose(scene, d, T)
            return ReplayTrajectory(p.qpos, p.mocap_pos, p.mocap_quat, p.ctrl)

        return jax.vmap(put)(Ts)

    return jax.vmap(one)(datas, T_ee)


@partial(jax.jit, static_argnums=(0, 1, 2))
def _fuse_frame(scene, spec, fusion, hm, depth, T_cam, active):
    """Fuse each of V wrist frames (``depth`` float32[V, H, W] m, ``T_cam`` float32[V, 4, 4]) into its map of
    ``hm`` where ``active`` bool[V] (the live phase's rule: gripper box, ``SCAN_MAX_DEPTH``)."""
    intr = scene.info.intrinsics
    box = jnp.asarray(scene.info.gripper.gripper_box_array())

    def one(h, dp, T, a):
        if fusion is None:
            new = fuse_heightmap(dp[None], intr, T[None], spec, gripper_box=box, max_depth=SCAN_MAX_DEPTH, prior=h)
        else:
            new = fuse_heightmap_robust(dp[None], intr, T[None], spec, gripper_box=box, max_depth=SCAN_MAX_DEPTH,
                                        prior=h, config=fusion)
        return jax.tree_util.tree_map(lambda x, y: jnp.where(a, y, x), h, new)

    return jax.vmap(one)(hm, depth, T_cam, active)


@partial(jax.jit, static_argnums=(0, 1))
def _state_frame(scene, intr_ext, datas, T_ext, qpos, mocap_pos, mocap_quat, ctrl):
    """V scenes in a recorded state (``qpos`` float[V, nq], ``mocap_pos`` [V, nmocap, 3], ``mocap_quat``
    [V, nmocap, 4], ``ctrl`` [V, nu]): ``(wrist depth float32[V, H, W] m, T_world_cam float32[V, 4, 4] of the
    wrist camera, external view uint8[V, h, w, 3] RGB)``. The wrist frame is ``arj.sim.render_views``' (the
    gripper's geoms not drawn); the external view draws them."""
    d = datas.replace(qpos=qpos, mocap_pos=mocap_pos, mocap_quat=mocap_quat, ctrl=ctrl)
    d = jax.vmap(lambda x: mjx.kinematics(scene.mjx_model, x))(d)
    T_cam = jax.vmap(lambda x: sim.camera_pose(scene, x))(d)
    wrist = sim.render_depth_scenes(scene.mjx_model, d, T_cam, scene.info.intrinsics, max_depth=SCAN_MAX_DEPTH,
                                    geom_mask=sim.render_mask(scene))
    return wrist.depth, T_cam, _external(scene, intr_ext, d, T_ext)


def exploration_plan(scene, demo, result: LiveResult, cfg: LiveConfig, scenes: Sequence[int], data, walk=None):
    """The exploration of the video's scenes as TCP poses: ``(T_ee float32[V, E, 4, 4], n int[V])``, scene v
    fusing its frames 0..n[v]-1 (later entries repeat its last pose), E = max(n).

    ``walk``: None (the scripted scan: ``default_scan_poses(scene)``, ``n`` = the result's ``frames_used``) or
    ``(renderer, arj.explore.ExploreConfig)``, the renderer-guided walk, re-run here on ``data`` (the batched
    ``mjx.Data`` [V] of the video's scenes) with the live phase's stop rule; a scene that looked again
    (``result.looked_again``) continues with the scripted scan's first ``frames_used - walk frames`` poses."""
    idx = np.asarray(scenes)
    scan = np.asarray(default_scan_poses(scene), np.float32)
    used = np.asarray(result.frames_used)[idx].astype(int)
    if walk is None:
        per = [scan[:max(int(n), 1)] for n in used]
    else:
        from arj.explore import explore

        renderer, ecfg = walk
        ecfg = dataclasses.replace(ecfg, policy="guided")
        height = float(ecfg.height) if ecfg.height > 0 else float(default_scan_height(scene))
        v_demo = float(demo.v_demo) if result.search == "window" else float(2 ** 30)
        w = explore(scene, data, demo.spec, v_demo, ecfg, renderer, threshold=float(demo.object_threshold),
                    area_tolerance=float(cfg.area_tolerance), stop_at_target=True)
        xy, n_walk = np.asarray(w.xy_trace), np.asarray(w.frames_used).astype(int)
        looked = np.asarray(result.looked_again)[idx]
        off = [int(k) for k, nw, u, lk in zip(idx, n_walk, used, looked) if not lk and nw != u]
        if off:   # the walk is re-run on fewer scenes: float32 noise could change a step (not seen so far)
            import sys

            print(f"arj: video: the re-run walk of scenes {off} used other frame counts than the live phase's "
                  f"({n_walk.tolist()} against {used.tolist()}); the video shows the re-run", file=sys.stderr)
        per = []
        for v in range(len(idx)):
            xyv = xy[v, :n_walk[v]]
            P = np.asarray(sim.facing_down(xyv[:, 0], xyv[:, 1], np.full(len(xyv), height, np.float32),
                                           np.full(len(xyv), ecfg.yaw, np.float32)), np.float32)
            if looked[v]:
                P = np.concatenate([P, scan[:int(np.clip(used[v] - n_walk[v], 0, len(scan)))]], 0)
            per.append(P)
    n = np.array([len(P) for P in per], int)
    E = int(n.max())
    T = np.stack([np.concatenate([P, np.repeat(P[-1:], E - len(P), 0)], 0) for P in per])
    return T, n


# ----------------------------------------------------------------------------------------------------------
# composition (host, NumPy + OpenCV; images are BGR uint8 as cv2 writes them)
# ----------------------------------------------------------------------------------------------------------
def _cv2():
    import cv2

    return cv2


def _colour(values, valid, cmap):
    """uint8[H, W, 3] BGR: ``values`` float[H, W] in [0, 1] through the OpenCV colour map, black where not
    ``valid``."""
    cv2 = _cv2()
    u8 = np.clip(np.round(np.asarray(values, np.float64) * 255.0), 0, 255).astype(np.uint8)
    img = cv2.applyColorMap(u8, cmap)
    img[~np.asarray(valid, bool)] = 0
    return img


def depth_tile(depth, d_max: float, size) -> np.ndarray:
    """uint8[h, w, 3] BGR tile (``size`` = (w, h) px) of a wrist depth image float[H, W] (m, 0 = no reading):
    near yellow, ``d_max`` and beyond purple, no reading black."""
    cv2 = _cv2()
    d = np.asarray(depth, np.float32)
    img = _colour(1.0 - np.clip(d / d_max, 0.0, 1.0), d > 0, cv2.COLORMAP_VIRIDIS)
    return cv2.resize(img, tuple(size), interpolation=cv2.INTER_NEAREST)


def map_tile(height, seen, z_max: float, size, outline=None, text: str = "") -> np.ndarray:
    """uint8[h, w, 3] BGR tile (``size`` = (w, h) px, w >= h) of a heightmap (``height`` float[R, C] m,
    ``seen`` bool[R, C]; row i along +y, drawn +y up) scaled to the tile's height and centred: unseen cells dark
    grey, seen ones coloured by height up to ``z_max`` m; ``outline`` bool[R, C] cells drawn red; ``text``
    written in the left margin."""
    cv2 = _cv2()
    w, h = size
    img = _colour(np.clip(np.asarray(height) / z_max, 0.0, 1.0), seen, cv2.COLORMAP_VIRIDIS)
    img[~np.asarray(seen, bool)] = (60, 60, 60)
    if outline is not None:
        img[np.asarray(outline, bool)] = (40, 40, 230)
    img = cv2.resize(img[::-1], (h, h), interpolation=cv2.INTER_NEAREST)
    tile = np.zeros((h, w, 3), np.uint8)
    x0 = (w - h) // 2
    tile[:, x0:x0 + h] = img
    if text:
        _text(tile, text, (3, h - 4), h / 420.0, (235, 235, 235))
    return tile


def _text(img, s: str, org, scale: float, colour, thick: int = 1):
    cv2 = _cv2()
    cv2.putText(img, s, (int(org[0]), int(org[1])), cv2.FONT_HERSHEY_SIMPLEX, max(scale, 0.25), colour,
                max(int(thick), 1), cv2.LINE_AA)


def _label(img, s: str, colour=(255, 255, 255)):
    h = img.shape[0]
    _text(img, s, (3, max(9, int(h * 0.08))), h / 450.0, colour)


def _refused(img):
    cv2 = _cv2()
    h, w = img.shape[:2]
    scale = w / 230.0
    (tw, th), _ = cv2.getTextSize("REFUSED", cv2.FONT_HERSHEY_SIMPLEX, scale, max(int(scale * 2), 1))
    org = ((w - tw) // 2, (h + th) // 2)
    _text(img, "REFUSED", org, scale, (0, 0, 0), max(int(scale * 5), 2))
    _text(img, "REFUSED", org, scale, (30, 30, 235), max(int(scale * 2), 1))


def column(header: Sequence[str], external_rgb, wrist, hmap, header_px: int, refused: bool = False) -> np.ndarray:
    """uint8[header_px + 3 h, w, 3] BGR: the header lines over the external view (``external_rgb``
    uint8[h, w, 3] RGB), the wrist depth tile and the map tile (BGR); REFUSED over the external view."""
    ext = np.ascontiguousarray(np.asarray(external_rgb)[..., ::-1])
    _label(ext, "external", (60, 60, 60))
    wr, hm = wrist.copy(), hmap.copy()
    _label(wr, "wrist depth")
    _label(hm, "h_live")
    if refused:
        _refused(ext)
    w = ext.shape[1]
    head = np.full((header_px, w, 3), 28, np.uint8)
    line = header_px / max(len(header), 1)
    for i, s in enumerate(header):
        _text(head, s, (4, (i + 1) * line - line * 0.3), line / 36.0, (240, 240, 240))
    return np.concatenate([head, ext, wr, hm], 0)


def _outcome(result: LiveResult, task: str, k: int) -> str:
    if bool(result.refused[k]):
        return f"REFUSED (confidence {float(result.confidence[k]):.2f})"
    if task == "reach":
        ok = "ok" if bool(result.success[k]) else "FAIL"
        return f"{ok}: {float(result.pos_err_mm[k]):.2f} mm / {float(result.yaw_err_deg[k]):.2f} deg"
    return ("success" if bool(result.success[k]) else "failure") + \
        f" (align {float(result.align_pos_err_mm[k]):.1f} mm / {float(result.align_yaw_err_deg[k]):.1f} deg)"


def _moved_outline(demo, T, spec) -> np.ndarray:
    """bool[R, C]: the outline of the demo object's cells carried by ``T`` float[4, 4] onto the live grid."""
    cv2 = _cv2()
    h = np.asarray(demo.h_demo)
    rows, cols = np.nonzero(h > demo.object_threshold)
    xc, yc = cell_centers(demo.spec, numpy=True)
    px, py = xc[cols], yc[rows]
    T = np.asarray(T, np.float64)
    qx = T[0, 0] * px + T[0, 1] * py + T[0, 3]
    qy = T[1, 0] * px + T[1, 1] * py + T[1, 3]
    j = np.floor((qx - spec.x_min) / spec.pixel_size).astype(int)
    i = np.floor((qy - spec.y_min) / spec.pixel_size).astype(int)
    R, C = spec.shape
    ok = (i >= 0) & (i < R) & (j >= 0) & (j < C)
    m = np.zeros((R, C), np.uint8)
    m[i[ok], j[ok]] = 1
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    return (m > 0) & ~(cv2.erode(m, np.ones((3, 3), np.uint8)) > 0)


class VideoFrames(NamedTuple):
    """The frames of a live-phase video: ``count`` frames of ``size`` = (width, height) px, produced by the
    iterator ``frames`` (uint8[height, width, 3] BGR each); ``explore_frames`` of them show the exploration and
    ``refusal_frame`` is the index of the first frame after it (where a refused scene's column starts to hold
    still); ``scenes`` the scene indices, left to right; ``frames_used`` int[V] each scene's fused frames."""

    count: int
    size: tuple
    explore_frames: int
    refusal_frame: int
    scenes: tuple
    frames_used: np.ndarray
    frames: Iterator[np.ndarray]


def live_video_frames(scene, demo, result: LiveResult, task: str, cfg: LiveConfig, scenes: Sequence[int], *,
                      distractor_poses=None, walk=None, tile=TILE, stride: int = STRIDE) -> VideoFrames:
    """The video of ``scenes`` (indices into ``result``'s K live scenes, left to right) of one
    ``align_and_repeat`` call (``scene``, ``demo``, ``task``, ``cfg`` and ``distractor_poses`` float[K, N, 3] or
    None as given to it; ``walk`` as ``exploration_plan``). ``tile`` = (width, height) px of each tile (even
    numbers, at least 32 x 18); ``stride`` control periods per frame of the move and the replay. The device
    work of the exploration runs one frame at a time as ``frames`` is iterated; the move and the replay are
    one ``replay_trajectory`` call made here. Returns ``VideoFrames``."""
    K = int(result.poses.shape[0])
    idx = tuple(int(k) for k in scenes)
    if not idx or len(set(idx)) != len(idx) or min(idx) < 0 or max(idx) >= K:
        raise ValueError(f"scenes={list(idx)}: expected distinct scene indices in [0, {K})")
    tw, th = (int(v) for v in tile)
    if tw < 32 or th < 18 or tw % 2 or th % 2 or tw < th:
        raise ValueError(f"tile={tuple(tile)!r}: expected even (width, height) px, at least (32, 18), width >= "
                         "height")
    if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
        raise ValueError(f"stride={stride!r}: expected a positive number of control periods per frame")
    poses = jnp.asarray(result.poses[list(idx)], jnp.float32)
    dp = None if distractor_poses is None else jnp.asarray(np.asarray(distractor_poses)[list(idx)], jnp.float32)
    data = sim.live_data(scene, poses) if dp is None else sim.live_data(scene, poses, dp)
    V = len(idx)
    T_ext, intr_ext = external_camera(scene, tw, th)
    T_ext = jnp.asarray(T_ext)
    T_ee, n = exploration_plan(scene, demo, result, cfg, idx, data, walk)
    E = T_ee.shape[1]
    # the move and the replay: one lax.scan over the video's scenes (refused scenes hold their start pose)
    refused = np.asarray(result.refused)[list(idx)]
    X = np.asarray(demo.X_demo_start, np.float32)
    T_start = np.asarray(result.T, np.float32)[list(idx)] @ X
    T_here = np.asarray(jax.vmap(lambda d: sim.ee_pose(scene, d))(data))
    T_start = np.where(refused[:, None, None], T_here, T_start)
    _, traj = replay_trajectory(scene, data, jnp.asarray(T_start), demo.actions, cfg)
    S = int(traj.qpos.shape[1]) - 1
    steps = list(range(0, S + 1, int(stride)))
    if steps[-1] != S:
        steps.append(S)
    header_px = max(24, (th // 5) & ~1)
    size = (V * tw + (V - 1) * GAP, header_px + 3 * th)
    d_max = max(sim.START_HEIGHT, default_scan_height(scene)) + 0.2
    z_max = max(float(np.max(np.asarray(demo.h_demo))), 0.02) * 1.1
    spec = demo.spec
    v_demo = max(int(demo.v_demo), 1)
    move = int(cfg.move_steps)
    outlines = [_moved_outline(demo, result.T[k], spec) for k in idx]
    titles = [f"scene {k}" for k in idx]
    outcome = [_outcome(result, task, k) for k in idx]

    def compose(cols):
        gap = np.zeros((size[1], GAP, 3), np.uint8)
        parts = []
        for c in cols:
            parts += [c, gap]
        return np.concatenate(parts[:-1], 1)

    def gen():
        fusion = cfg.robust_fusion
        empty = empty_heightmap(spec) if fusion is None else empty_robust_heightmap(spec, fusion)
        hm = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (V,) + a.shape), empty)
        last = [None] * V
        maps = [None] * V
        posed = _posed_states(scene, data, jnp.asarray(T_ee))
        for i in range(E):
            depth, T_cam, ext = _state_frame(scene, intr_ext, data, T_ext, *(a[:, i] for a in posed))
            hm = _fuse_frame(scene, spec, fusion, hm, depth, T_cam, jnp.asarray(i < n))
            height, seen = np.asarray(hm.height), np.asarray(hm.seen)
            depth, ext = np.asarray(depth), np.asarray(ext)
            cols = []
            for v in range(V):
                if i < n[v] or last[v] is None:
                    area = int(np.asarray(object_area(height[v], demo.object_threshold)))
                    maps[v] = (height[v], seen[v])
                    phase = f"explore {min(i + 1, n[v])}/{n[v]}"
                    last[v] = column([f"{titles[v]}: {phase}", outcome[v]], ext[v],
                                     depth_tile(depth[v], d_max, (tw, th)),
                                     map_tile(height[v], seen[v], z_max, (tw, th),
                                              text=f"V {100.0 * area / v_demo:.0f}%"), header_px)
                cols.append(last[v])
            yield compose(cols)
        held = [column([f"{titles[v]}: refused", outcome[v]], np.asarray(ext[v]),
                       depth_tile(depth[v], d_max, (tw, th)),
                       map_tile(*maps[v], z_max, (tw, th), outline=outlines[v]), header_px, refused=True)
                if refused[v] else None for v in range(V)]
        qpos, mp, mq, ctrl = (np.asarray(a) for a in traj)
        for s in steps:
            wrist, _, ext = _state_frame(scene, intr_ext, data, T_ext, jnp.asarray(qpos[:, s]),
                                         jnp.asarray(mp[:, s]), jnp.asarray(mq[:, s]), jnp.asarray(ctrl[:, s]))
            wrist, ext = np.asarray(wrist), np.asarray(ext)
            phase = (f"move to T @ X_demo_start {s}/{move}" if s <= move else
                     f"replay {s - move}/{S - move}")
            cols = []
            for v in range(V):
                if held[v] is not None:
                    cols.append(held[v])
                    continue
                cols.append(column([f"{titles[v]}: {phase}", outcome[v]], ext[v], depth_tile(wrist[v], d_max, (tw, th)),
                                   map_tile(*maps[v], z_max, (tw, th), outline=outlines[v]), header_px))
            yield compose(cols)

    return VideoFrames(count=E + len(steps), size=size, explore_frames=E, refusal_frame=E, scenes=idx,
                       frames_used=n, frames=gen())


def write_video(path, frames: Iterator[np.ndarray], size, fps: float = FPS, count: int | None = None,
                progress: bool = True, desc: str = "video") -> int:
    """Write BGR uint8[height, width, 3] ``frames`` of ``size`` = (width, height) px to the MP4 ``path``
    (OpenCV, codec ``mp4v``, ``fps`` frames per second), through a temporary file in the same folder that
    replaces ``path`` when complete; a progress bar (``arj.progress.Progress``, ``count`` frames) while it
    renders. Returns the number of frames written; ValueError for a frame of another size, RuntimeError when
    OpenCV cannot open an MP4 writer."""
    cv2 = _cv2()
    path = Path(path)
    w, h = (int(v) for v in size)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.mp4")
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
    if not writer.isOpened():
        raise RuntimeError(f"{path}: OpenCV could not open an MP4 writer (codec mp4v, {w} x {h} px)")
    written = 0
    try:
        with Progress(total=count, desc=desc, enabled=progress) as bar:
            for f in frames:
                if f.shape != (h, w, 3) or f.dtype != np.uint8:
                    raise ValueError(f"frame {written}: shape {f.shape}, dtype {f.dtype}: expected uint8[{h}, {w}, 3]")
                writer.write(f)
                written += 1
                bar.update(1)
        writer.release()
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        writer.release()
        if tmp.exists():
            tmp.unlink()
    return written


def write_live_video(path, scene, demo, result: LiveResult, task: str, cfg: LiveConfig, scenes: Sequence[int], *,
                     distractor_poses=None, walk=None, tile=TILE, stride: int = STRIDE, fps: float = FPS,
                     progress: bool = True, desc: str = "video") -> dict:
    """``live_video_frames`` written to the MP4 ``path`` (``write_video``). Returns the JSON-ready record
    ``{"file", "scenes", "frames", "explore_frames", "width", "height", "fps", "stride", "bytes", "render_s"}``
    (``file`` the file name, ``bytes`` its size, ``render_s`` the wall time of it all: the walk's re-run, the
    trajectory, rendering and writing, compilation included)."""
    t0 = time.perf_counter()
    vf = live_video_frames(scene, demo, result, task, cfg, scenes, distractor_poses=distractor_poses, walk=walk,
                           tile=tile, stride=stride)
    n = write_video(path, vf.frames, vf.size, fps, vf.count, progress, desc)
    path = Path(path)
    return {"file": path.name, "scenes": list(vf.scenes), "frames": int(n), "explore_frames": int(vf.explore_frames),
            "width": int(vf.size[0]), "height": int(vf.size[1]), "fps": float(fps), "stride": int(stride),
            "bytes": int(path.stat().st_size), "render_s": time.perf_counter() - t0}
