"""Layer 3: the demonstration record of align-and-repeat and its file format.

A ``Demo`` holds what the thesis' demonstration phase produces (Section 5.1.1): the scan's depth frames and
their camera poses, the intrinsics, the fused orthographic map ``h_demo`` with V(h_demo), the end-effector
pose at the start of the interaction ``X_demo_start``, and the interaction pi_inter as end-effector-frame
velocities plus gripper commands at a fixed control period.

File format ``arj.demo`` version 1 (one ``.npz`` written atomically through ``arj.io.save_arrays``, loaded
with ``allow_pickle=False``, every array SHA-256 checked). ``DEMO_SCHEMA`` below is the format: ``make_demo``,
``save_demo`` and ``load_demo`` all check it (``arj.io.check_arrays`` / ``load_arrays``), so what is made or
saved always loads. Dtypes are exact (nothing is cast: a uint16 depth in mm is refused, not read as metres),
shapes have exactly these axes, and the named dimensions agree across arrays. A log recorded on a real robot
in this layout runs through the same pipeline:

==================  =====================  ============================================================
array               dtype / shape          meaning and accepted values
==================  =====================  ============================================================
``depths``          float32 [N, H, W]      z-depth (m), OpenCV camera frame; 0 / NaN / inf = no reading,
                                           finite readings >= 0; H, W = the intrinsics' height, width
``T_world_cam``     float32 [N, 4, 4]      camera-to-world pose of each frame (world: z up, table z = 0);
                                           finite rigid transforms
``intrinsics``      float64 [6]            fx, fy (> 0), cx, cy (pixels, finite), width, height (whole
                                           numbers in 1..16384)
``spec``            float64 [7]            x_min, x_max, y_min, y_max, pixel_size, z_max, z_min (m): a valid
                                           ``HeightmapSpec`` (x_min < x_max, y_min < y_max, pixel_size > 0,
                                           z_min <= 0 < z_max)
``h_demo``          float32 [rows, cols]   fused heightmap (m above the table), finite, in [0, z_max];
                                           (rows, cols) = ``spec.shape``
``seen``            bool    [rows, cols]   cells with any valid depth point
``X_demo_start``    float32 [4, 4]         world pose of the end effector when the interaction starts (rigid)
``actions``         float32 [T, 7]         [vx, vy, vz (m/s), w_roll, w_pitch, w_yaw (rad/s), g (0 open..1 closed)]
                                           in the end-effector frame, one row per control period; finite,
                                           |v| <= ``MAX_LINEAR_SPEED`` (2 m/s), |w| <= ``MAX_ANGULAR_SPEED``
                                           (2 pi rad/s), g in [0, 1]
``gripper_box``     float32 [2, 3]         camera-frame box (min, max corners, m) of gripper points to drop,
                                           finite (min > max on an axis = an empty box, nothing dropped)
==================  =====================  ============================================================

Header metadata: ``task`` (non-empty str), ``control_dt`` (s, a number in (0, 1]: the period of the action
rows; the live phase refuses to replay a demo whose period differs from the scene's, it does not resample),
``object_threshold`` (m, in (0, 1]), ``v_demo`` (int >= 1, must equal V(h_demo) at the threshold). Sizes:
N <= 10000 frames, H, W, rows, cols <= 16384, T <= 10**7, all arrays together <= 4 GiB. Anything else raises
``FileFormatError`` (a ValueError) naming the file, the array or field, the value and what was expected.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from arj.geometry import (DEFAULT_OBJECT_THRESHOLD, HeightmapSpec, Intrinsics, RobustFusionConfig, fuse_heightmap,
                          fuse_heightmap_robust, object_area)
from arj.io import Array, FileFormatError, Schema, Value, check_arrays, load_arrays, save_arrays

__all__ = ["Demo", "make_demo", "save_demo", "load_demo", "DEMO_FORMAT", "DEMO_VERSION", "DEMO_SCHEMA",
           "MAX_LINEAR_SPEED", "MAX_ANGULAR_SPEED"]

DEMO_FORMAT = "arj.demo"
DEMO_VERSION = 1
MAX_LINEAR_SPEED = 2.0            # m/s: faster end-effector speeds in a demo log are a unit or logging error
MAX_ANGULAR_SPEED = 2.0 * math.pi  # rad/s
_MAX_PIXELS = 16384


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


def _spec_of(s: np.ndarray) -> HeightmapSpec:
    return HeightmapSpec(x_min=float(s[0]), x_max=float(s[1]), y_min=float(s[2]), y_max=float(s[3]),
                         pixel_size=float(s[4]), z_max=float(s[5]), z_min=float(s[6]))


def _intrinsics_of(k: np.ndarray) -> Intrinsics:
    return Intrinsics(float(k[0]), float(k[1]), float(k[2]), float(k[3]), int(k[4]), int(k[5]))


# -------- the format's checks (DEMO_SCHEMA): each returns what is wrong, or None
def _rigid(T: np.ndarray) -> str | None:
    R = T[..., :3, :3].astype(np.float64)
    err = float(np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max()) if R.size else 0.0
    det = np.linalg.det(R) if R.size else np.ones(1)
    if err > 1e-3 or np.abs(T[..., 3, :] - np.array([0, 0, 0, 1.0])).max(initial=0.0) > 1e-6 or np.any(det < 0):
        return f"is not a rigid transform (|R R^T - I| = {err:.2g}, last row / det(R) checked)"
    return None


def _intrinsics_problem(k: np.ndarray) -> str | None:
    if not (k[0] > 0 and k[1] > 0):
        return f"has fx={k[0]!r}, fy={k[1]!r}: expected focal lengths > 0 (pixels)"
    for i, name in ((4, "width"), (5, "height")):
        if not (k[i] == round(k[i]) and 1 <= k[i] <= _MAX_PIXELS):
            return f"has {name}={k[i]!r}: expected a whole number of pixels in 1..{_MAX_PIXELS}"
    return None


def _spec_problem(s: np.ndarray) -> str | None:
    try:
        spec = _spec_of(s)
    except ValueError as e:
        return f"is not a valid HeightmapSpec ({e})"
    if spec.rows > _MAX_PIXELS or spec.cols > _MAX_PIXELS:
        return f"gives a {spec.rows}x{spec.cols} map: expected at most {_MAX_PIXELS} cells a side"
    return None


def _actions_problem(a: np.ndarray) -> str | None:
    if not a.size:
        return None
    v = np.linalg.norm(a[:, :3].astype(np.float64), axis=1)
    w = np.linalg.norm(a[:, 3:6].astype(np.float64), axis=1)
    if v.max() > MAX_LINEAR_SPEED:
        return (f"row {int(v.argmax())} has |v| = {v.max():.4g} m/s: expected <= {MAX_LINEAR_SPEED} m/s "
                "(velocities in m/s, not mm/s?)")
    if w.max() > MAX_ANGULAR_SPEED:
        return (f"row {int(w.argmax())} has |w| = {w.max():.4g} rad/s: expected <= {MAX_ANGULAR_SPEED:.4g} rad/s "
                "(rates in rad/s, not deg/s?)")
    g = a[:, 6]
    if g.min() < 0 or g.max() > 1:
        return f"column 6 (gripper command g) spans [{g.min():.4g}, {g.max():.4g}]: expected [0, 1] (0 open, 1 closed)"
    return None


def _demo_problem(arrays: dict, meta: dict) -> str | None:
    """Checks across arrays: the depths' size vs the intrinsics, the maps vs the spec, V(h_demo) vs v_demo."""
    intr = _intrinsics_of(arrays["intrinsics"])
    if arrays["depths"].shape[1:] != (intr.height, intr.width):
        return (f"depths.shape={arrays['depths'].shape}: expected (N, {intr.height}, {intr.width}) from the "
                "intrinsics' height and width")
    spec = _spec_of(arrays["spec"])
    for name in ("h_demo", "seen"):
        if arrays[name].shape != spec.shape:
            return f"{name}.shape={arrays[name].shape}: expected {spec.shape} from spec"
    h = arrays["h_demo"]
    if h.size and h.max() > spec.z_max:
        return f"h_demo holds {h.max():.4g} m: expected heights <= spec.z_max = {spec.z_max} m"
    if meta["v_demo"] <= 0:
        return f"v_demo={meta['v_demo']}: the demo heightmap holds no object cell (is the object in the scan?)"
    v = int(object_area(h, meta["object_threshold"]))
    if v != meta["v_demo"]:
        return f"v_demo={meta['v_demo']} disagrees with h_demo (V(h_demo) = {v} cells)"
    return None


_PIX = (1, _MAX_PIXELS)
DEMO_SCHEMA = Schema(
    arrays={
        "depths": Array("float32", ("N", "H", "W"), finite=False, ge=0.0, doc="z-depth in m, NaN / inf / 0 = no reading"),
        "T_world_cam": Array("float32", ("N", 4, 4), finite=True, check=_rigid, doc="camera-to-world poses"),
        "intrinsics": Array("float64", (6,), finite=True, check=_intrinsics_problem, doc="fx, fy, cx, cy, width, height"),
        "spec": Array("float64", (7,), finite=True, check=_spec_problem,
                      doc="x_min, x_max, y_min, y_max, pixel_size, z_max, z_min in m"),
        "h_demo": Array("float32", ("rows", "cols"), finite=True, ge=0.0, doc="heightmap in m above the table"),
        "seen": Array("bool", ("rows", "cols"), doc="observed cells"),
        "X_demo_start": Array("float32", (4, 4), finite=True, check=_rigid, doc="end-effector start pose"),
        "actions": Array("float32", ("T", 7), finite=True, check=_actions_problem,
                         doc="[v (m/s), w (rad/s), g] per control period"),
        "gripper_box": Array("float32", (2, 3), finite=True, doc="camera-frame box of gripper points, m"),
    },
    metadata={"task": Value(str, min_len=1, max_len=200), "control_dt": Value(float, gt=0.0, le=1.0),
              "object_threshold": Value(float, gt=0.0, le=1.0), "v_demo": Value(int)},
    dims={"N": (1, 10_000), "H": _PIX, "W": _PIX, "rows": _PIX, "cols": _PIX, "T": (0, 10_000_000)},
    check=_demo_problem)


def _arrays_meta(d: Demo) -> tuple[dict, dict]:
    arrays = {"depths": d.depths, "T_world_cam": d.T_world_cam,
              "intrinsics": np.array(tuple(d.intrinsics), np.float64), "spec": _spec_array(d.spec),
              "h_demo": d.h_demo, "seen": d.seen, "X_demo_start": d.X_demo_start,
              "actions": d.actions, "gripper_box": d.gripper_box}
    meta = {"task": d.task, "control_dt": d.control_dt, "object_threshold": d.object_threshold, "v_demo": d.v_demo}
    return arrays, meta


def _validate(d: Demo) -> Demo:
    """``DEMO_SCHEMA`` on an in-memory ``Demo``; ValueError naming the field."""
    arrays, meta = _arrays_meta(d)
    check_arrays(DEMO_SCHEMA, arrays, meta)
    return d


def make_demo(task: str, depths, T_world_cam, intrinsics: Intrinsics, spec: HeightmapSpec, X_demo_start, actions,
              control_dt: float, gripper_box=None, object_threshold: float = DEFAULT_OBJECT_THRESHOLD,
              fusion: RobustFusionConfig | None = None) -> Demo:
    """Fuse the scan into ``h_demo`` and assemble a ``Demo`` checked against ``DEMO_SCHEMA`` (arrays as float32
    NumPy; ``depths`` / ``T_world_cam`` / ``actions`` must be real numbers in the documented units).
    ``fusion``: None fuses with ``fuse_heightmap`` (each cell's highest point), a ``RobustFusionConfig`` with
    ``fuse_heightmap_robust`` (for noisy depth; the live phase should fuse the same way: ``LiveConfig.fusion``)."""
    for name, x in (("depths", depths), ("T_world_cam", T_world_cam), ("X_demo_start", X_demo_start),
                    ("actions", actions)):
        kind = np.asarray(x).dtype.kind
        if kind not in "fiu":
            raise ValueError(f"{name} has dtype {np.asarray(x).dtype}: expected real numbers")
    depths = np.asarray(depths, np.float32)
    T_world_cam = np.asarray(T_world_cam, np.float32)
    gripper_box = (np.array([[1, 1, 1], [-1, -1, -1]], np.float32) if gripper_box is None
                   else np.asarray(gripper_box, np.float32))
    if fusion is None:
        hm = fuse_heightmap(depths, intrinsics, T_world_cam, spec, gripper_box=gripper_box)
    else:
        hm = fuse_heightmap_robust(depths, intrinsics, T_world_cam, spec, gripper_box=gripper_box, config=fusion)
    h = np.asarray(hm.height)
    return _validate(Demo(task=task, depths=depths, T_world_cam=T_world_cam, intrinsics=intrinsics, spec=spec,
                          h_demo=h, seen=np.asarray(hm.seen), v_demo=int(object_area(h, object_threshold)),
                          X_demo_start=np.asarray(X_demo_start, np.float32), actions=np.asarray(actions, np.float32),
                          control_dt=float(control_dt), gripper_box=gripper_box, object_threshold=float(object_threshold)))


def save_demo(path: str | Path, demo: Demo) -> Path:
    """Write ``demo`` atomically as an ``arj.demo`` v1 ``.npz`` (refused, ValueError, unless it satisfies
    ``DEMO_SCHEMA``: what is saved always loads)."""
    arrays, meta = _arrays_meta(demo)
    return save_arrays(path, arrays, fmt=DEMO_FORMAT, version=DEMO_VERSION, metadata=meta, schema=DEMO_SCHEMA)


def load_demo(path: str | Path) -> Demo:
    """Load an ``arj.demo`` file, checked against ``DEMO_SCHEMA`` (see the module docstring) before and while
    reading. A missing file raises ``FileNotFoundError``; anything else wrong -- corrupted, truncated, crafted,
    another format or version, a wrong dtype, shape, value or metadata type -- ``FileFormatError`` (a
    ValueError) naming the file and the problem."""
    arrays, meta = load_arrays(path, fmt=DEMO_FORMAT, version=DEMO_VERSION, schema=DEMO_SCHEMA)
    return Demo(task=meta["task"], depths=arrays["depths"], T_world_cam=arrays["T_world_cam"],
                intrinsics=_intrinsics_of(arrays["intrinsics"]), spec=_spec_of(arrays["spec"]),
                h_demo=arrays["h_demo"], seen=arrays["seen"], v_demo=int(meta["v_demo"]),
                X_demo_start=arrays["X_demo_start"], actions=arrays["actions"],
                control_dt=float(meta["control_dt"]), gripper_box=arrays["gripper_box"],
                object_threshold=float(meta["object_threshold"]))
