"""Layer 3: the demonstration record of align-and-repeat and its file format.

A ``Demo`` holds what the thesis' demonstration phase produces (Section 5.1.1): the scan's depth frames and
their camera poses, the intrinsics, the fused orthographic map ``h_demo`` with V(h_demo), the end-effector
pose at the start of the interaction ``X_demo_start``, and the interaction pi_inter as end-effector-frame
velocities plus gripper commands at a fixed control period.

File format ``arj.demo`` version 1 (one ``.npz`` written atomically through ``arj.io.save_arrays``, loaded
with ``allow_pickle=False``, every array SHA-256 checked). A log recorded on a real robot in this layout runs
through the same pipeline:

==================  =====================  ============================================================
array               dtype / shape          meaning
==================  =====================  ============================================================
``depths``          float32 [N, H, W]      z-depth (m), OpenCV camera frame; 0 / NaN / inf = no reading
``T_world_cam``     float32 [N, 4, 4]      camera-to-world pose of each frame (world: z up, table z = 0)
``intrinsics``      float64 [6]            fx, fy, cx, cy (pixels), width, height
``spec``            float64 [7]            x_min, x_max, y_min, y_max, pixel_size, z_max, z_min (m)
``h_demo``          float32 [rows, cols]   fused heightmap (m above the table)
``seen``            bool    [rows, cols]   cells with any valid depth point
``X_demo_start``    float32 [4, 4]         world pose of the end effector when the interaction starts
``actions``         float32 [T, 7]         [vx, vy, vz (m/s), w_roll, w_pitch, w_yaw (rad/s), g (0 open..1 closed)]
                                           in the end-effector frame, one row per control period
``gripper_box``     float32 [2, 3]         camera-frame box (min, max corners, m) of gripper points to drop
==================  =====================  ============================================================

Header metadata: ``task`` (str), ``control_dt`` (s), ``object_threshold`` (m), ``v_demo`` (int).
"""
from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from arj.geometry import (DEFAULT_OBJECT_THRESHOLD, HeightmapSpec, Intrinsics, fuse_heightmap, object_area)
from arj.io import FileFormatError, load_arrays, save_arrays

__all__ = ["Demo", "make_demo", "save_demo", "load_demo", "DEMO_FORMAT", "DEMO_VERSION"]

DEMO_FORMAT = "arj.demo"
DEMO_VERSION = 1


class Demo(NamedTuple):
    """One demonstration (see the module docstring for fields, shapes and units)."""

    task: str
    depths: np.ndarray
    T_world_cam: np.ndarray
    intrinsics: Intrinsics
    spec: HeightmapSpec
    h_demo: np.ndarray
    seen: np.ndarray
    v_demo: int
    X_demo_start: np.ndarray
    actions: np.ndarray
    control_dt: float
    gripper_box: np.ndarray
    object_threshold: float = DEFAULT_OBJECT_THRESHOLD


def _spec_array(spec: HeightmapSpec) -> np.ndarray:
    return np.array([spec.x_min, spec.x_max, spec.y_min, spec.y_max, spec.pixel_size, spec.z_max, spec.z_min])


def _check_pose(name: str, T: np.ndarray) -> None:
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"{name}.shape={T.shape}: expected (..., 4, 4) poses")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} holds NaN or inf: expected finite poses")
    R = T[..., :3, :3].astype(np.float64)
    err = np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max() if R.size else 0.0
    if err > 1e-3 or np.abs(T[..., 3, :] - np.array([0, 0, 0, 1.0])).max() > 1e-6:
        raise ValueError(f"{name} is not a rigid transform (|R R^T - I| = {err:.2g})")


def _validate(d: Demo) -> Demo:
    if d.depths.ndim != 3 or d.depths.shape[1:] != (d.intrinsics.height, d.intrinsics.width):
        raise ValueError(f"depths.shape={d.depths.shape}: expected (N, {d.intrinsics.height}, {d.intrinsics.width})")
    if d.T_world_cam.shape != (d.depths.shape[0], 4, 4):
        raise ValueError(f"T_world_cam.shape={d.T_world_cam.shape}: expected ({d.depths.shape[0]}, 4, 4)")
    _check_pose("T_world_cam", d.T_world_cam)
    _check_pose("X_demo_start", d.X_demo_start)
    if d.h_demo.shape != d.spec.shape or d.seen.shape != d.spec.shape:
        raise ValueError(f"h_demo.shape={d.h_demo.shape}: expected {d.spec.shape} from spec")
    if not np.all(np.isfinite(d.h_demo)):
        raise ValueError("h_demo holds NaN or inf")
    if d.actions.ndim != 2 or d.actions.shape[1] != 7:
        raise ValueError(f"actions.shape={d.actions.shape}: expected (T, 7) = [vx, vy, vz, w_roll, w_pitch, w_yaw, g]")
    if not np.all(np.isfinite(d.actions)):
        raise ValueError("actions hold NaN or inf")
    if d.actions.size and (d.actions[:, 6].min() < 0 or d.actions[:, 6].max() > 1):
        raise ValueError("actions[:, 6] (gripper command) must lie in [0, 1] (0 open, 1 closed)")
    if not (d.control_dt > 0 and np.isfinite(d.control_dt)):
        raise ValueError(f"control_dt={d.control_dt!r}: expected a positive period in seconds")
    if d.gripper_box.shape != (2, 3):
        raise ValueError(f"gripper_box.shape={d.gripper_box.shape}: expected (2, 3)")
    if d.v_demo <= 0:
        raise ValueError(f"v_demo={d.v_demo}: the demo heightmap holds no object cell (is the object in the scan?)")
    return d


def make_demo(task: str, depths, T_world_cam, intrinsics: Intrinsics, spec: HeightmapSpec, X_demo_start, actions,
              control_dt: float, gripper_box=None, object_threshold: float = DEFAULT_OBJECT_THRESHOLD) -> Demo:
    """Fuse the scan into ``h_demo`` and assemble a validated ``Demo`` (arrays as float32 NumPy)."""
    depths = np.asarray(depths, np.float32)
    T_world_cam = np.asarray(T_world_cam, np.float32)
    gripper_box = (np.array([[1, 1, 1], [-1, -1, -1]], np.float32) if gripper_box is None
                   else np.asarray(gripper_box, np.float32))
    hm = fuse_heightmap(depths, intrinsics, T_world_cam, spec, gripper_box=gripper_box)
    h = np.asarray(hm.height)
    return _validate(Demo(task=task, depths=depths, T_world_cam=T_world_cam, intrinsics=intrinsics, spec=spec,
                          h_demo=h, seen=np.asarray(hm.seen), v_demo=int(object_area(h, object_threshold)),
                          X_demo_start=np.asarray(X_demo_start, np.float32), actions=np.asarray(actions, np.float32),
                          control_dt=float(control_dt), gripper_box=gripper_box, object_threshold=float(object_threshold)))


def save_demo(path: str | Path, demo: Demo) -> Path:
    """Write ``demo`` atomically as an ``arj.demo`` v1 ``.npz``."""
    _validate(demo)
    arrays = {"depths": demo.depths, "T_world_cam": demo.T_world_cam,
              "intrinsics": np.array(demo.intrinsics, np.float64), "spec": _spec_array(demo.spec),
              "h_demo": demo.h_demo, "seen": demo.seen, "X_demo_start": demo.X_demo_start,
              "actions": demo.actions, "gripper_box": demo.gripper_box}
    meta = {"task": demo.task, "control_dt": demo.control_dt, "object_threshold": demo.object_threshold,
            "v_demo": int(demo.v_demo)}
    return save_arrays(path, arrays, fmt=DEMO_FORMAT, version=DEMO_VERSION, metadata=meta)


def load_demo(path: str | Path) -> Demo:
    """Load and validate an ``arj.demo`` file. Corrupted, truncated or inconsistent files raise
    ``FileFormatError`` (a ValueError) naming the file and the problem."""
    arrays, meta = load_arrays(path, fmt=DEMO_FORMAT, version=DEMO_VERSION)
    need = {"depths", "T_world_cam", "intrinsics", "spec", "h_demo", "seen", "X_demo_start", "actions", "gripper_box"}
    if set(arrays) != need:
        raise FileFormatError(f"{path}: arrays {sorted(arrays)}, expected {sorted(need)}")
    try:
        k = arrays["intrinsics"]
        intr = Intrinsics(float(k[0]), float(k[1]), float(k[2]), float(k[3]), int(k[4]), int(k[5]))
        s = arrays["spec"]
        spec = HeightmapSpec(x_min=float(s[0]), x_max=float(s[1]), y_min=float(s[2]), y_max=float(s[3]),
                             pixel_size=float(s[4]), z_max=float(s[5]), z_min=float(s[6]))
        demo = Demo(task=str(meta["task"]), depths=arrays["depths"].astype(np.float32),
                    T_world_cam=arrays["T_world_cam"].astype(np.float32), intrinsics=intr, spec=spec,
                    h_demo=arrays["h_demo"].astype(np.float32), seen=arrays["seen"].astype(bool),
                    v_demo=int(meta["v_demo"]), X_demo_start=arrays["X_demo_start"].astype(np.float32),
                    actions=arrays["actions"].astype(np.float32), control_dt=float(meta["control_dt"]),
                    gripper_box=arrays["gripper_box"].astype(np.float32),
                    object_threshold=float(meta["object_threshold"]))
        _validate(demo)
    except (KeyError, IndexError, ValueError) as e:
        raise FileFormatError(f"{path}: invalid demo ({e})") from e
    if int(object_area(demo.h_demo, demo.object_threshold)) != demo.v_demo:
        raise FileFormatError(f"{path}: v_demo={demo.v_demo} disagrees with h_demo")
    return demo
