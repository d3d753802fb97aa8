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

Format version 2 (``DEMO_SCHEMA_V2``): a multi-step demonstration (``Demo.segments``, docs/multistep.md): every
v1 array and field -- step 0's scan and map, and the WHOLE action stream -- plus ``seg_begin`` / ``seg_steps``
int64[S] (step k's rows of ``actions``), ``seg_X_start`` float32[S, 4, 4], ``seg_mask`` bool[S, rows, cols] (each
step's object in its map), ``later_depths`` float32[M, H, W] / ``later_T_world_cam`` float32[M, 4, 4] /
``later_frames`` int64[S - 1] (the scans before steps 1.., concatenated), ``later_h_demo`` float32[S - 1, rows,
cols] / ``later_seen`` (their maps); metadata ``segment_objects`` (S names) and ``later_v_demo``. ``save_demo``
writes a demo without segments as v1 (as before) and one with segments as v2; ``load_demo`` reads both.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from arj.geometry import (DEFAULT_OBJECT_THRESHOLD, HeightmapSpec, Intrinsics, RobustFusionConfig, fuse_heightmap,
                          fuse_heightmap_robust, object_area)
from arj.io import Array, FileFormatError, Schema, Value, check_arrays, load_arrays, read_version, save_arrays

__all__ = ["Demo", "DemoSegment", "make_demo", "make_segment_demo", "segment_demo", "save_demo", "load_demo",
           "DEMO_FORMAT", "DEMO_VERSION", "DEMO_VERSION_SEGMENTS", "DEMO_VERSIONS", "DEMO_SCHEMA", "DEMO_SCHEMA_V2",
           "MAX_SEGMENTS",
           "MAX_LINEAR_SPEED", "MAX_ANGULAR_SPEED"]

DEMO_FORMAT = "arj.demo"
DEMO_VERSION = 1          # the single-step layout, written for a demo without segments (as before)
DEMO_VERSION_SEGMENTS = 2  # the multi-step layout: v1's arrays plus the segments (module docstring)
DEMO_VERSIONS = (DEMO_VERSION, DEMO_VERSION_SEGMENTS)   # load_demo reads both
MAX_SEGMENTS = 64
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
    segments: tuple = ()   # () one step (v1); else a DemoSegment per step, segments[0] = the fields above


class DemoSegment(NamedTuple):
    """One step of a multi-step demonstration (format v2, see the module docstring).

    object: name of the step's object of interaction; depths float32[N, H, W] (m) / T_world_cam float32[N, 4, 4]:
    the scan taken before the step (after the previous one: the scene changed); h_demo float32[rows, cols] (m),
    seen bool[rows, cols], v_demo (cells): its fused map; X_start float32[4, 4]: the end-effector pose where the
    step's velocities start; begin, steps: the step's rows of the demo's whole action stream
    ``actions[begin:begin + steps]`` (rows between two steps are the demonstrator's transit, replayed only by a
    single-step pipeline); mask bool[rows, cols]: the step's object in ``h_demo`` (the map search's template)."""

    object: str
    depths: np.ndarray
    T_world_cam: np.ndarray
    h_demo: np.ndarray
    seen: np.ndarray
    v_demo: int
    X_start: np.ndarray
    begin: int
    steps: int
    mask: np.ndarray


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


def _segments_problem(arrays: dict, meta: dict) -> str | None:
    """v2's checks across arrays, after v1's (``_demo_problem``): the segments against each other and the rest."""
    msg = _demo_problem(arrays, meta)
    if msg:
        return msg
    S = arrays["seg_begin"].shape[0]
    objs = meta["segment_objects"]
    if len(objs) != S:
        return f"segment_objects has {len(objs)} names: expected one per segment ({S})"
    if arrays["later_frames"].shape[0] != S - 1:
        return f"later_frames.shape={arrays['later_frames'].shape}: expected ({S - 1},), one per segment after the first"
    if arrays["later_h_demo"].shape[0] != S - 1 or arrays["later_seen"].shape[0] != S - 1:
        return (f"later_h_demo / later_seen hold {arrays['later_h_demo'].shape[0]} / {arrays['later_seen'].shape[0]} "
                f"maps: expected {S - 1}, one per segment after the first")
    intr = _intrinsics_of(arrays["intrinsics"])
    if arrays["later_depths"].shape[1:] != (intr.height, intr.width):
        return (f"later_depths.shape={arrays['later_depths'].shape}: expected (M, {intr.height}, {intr.width}) "
                "from the intrinsics")
    spec = _spec_of(arrays["spec"])
    for name in ("seg_mask", "later_h_demo", "later_seen"):
        if arrays[name].shape[1:] != spec.shape:
            return f"{name}.shape={arrays[name].shape}: expected (n, {spec.rows}, {spec.cols}) from spec"
    frames = arrays["later_frames"]
    if frames.size and (frames.min() < 1 or int(frames.sum()) != arrays["later_depths"].shape[0]):
        return (f"later_frames={frames.tolist()} must be >= 1 and sum to the {arrays['later_depths'].shape[0]} "
                "frames of later_depths")
    begin, steps, T = arrays["seg_begin"], arrays["seg_steps"], arrays["actions"].shape[0]
    end = 0
    for k in range(S):
        if begin[k] < end or steps[k] < 1 or begin[k] + steps[k] > T:
            return (f"segment {k} spans action rows [{begin[k]}, {begin[k] + steps[k]}): expected >= 1 row, after "
                    f"the previous segment (row {end}) and within the {T} rows of actions")
        end = int(begin[k] + steps[k])
    if not np.array_equal(arrays["seg_X_start"][0], arrays["X_demo_start"]):
        return "seg_X_start[0] differs from X_demo_start: expected the first segment to start at the demo's start"
    for k in range(S):
        if not arrays["seg_mask"][k].any():
            return f"seg_mask[{k}] is empty: expected the cells of segment {k}'s object ({objs[k]!r})"
    later_v = meta["later_v_demo"]
    if len(later_v) != S - 1:
        return f"later_v_demo has {len(later_v)} values: expected {S - 1}"
    for k in range(S - 1):
        v = int(object_area(arrays["later_h_demo"][k], meta["object_threshold"]))
        if v != later_v[k]:
            return f"later_v_demo[{k}]={later_v[k]} disagrees with later_h_demo[{k}] (V = {v} cells)"
    return None


_SEG = (1, MAX_SEGMENTS)
DEMO_SCHEMA_V2 = Schema(
    arrays={**DEMO_SCHEMA.arrays,
            "seg_begin": Array("int64", ("S",), ge=0, doc="first action row of each segment"),
            "seg_steps": Array("int64", ("S",), ge=1, doc="action rows of each segment"),
            "seg_X_start": Array("float32", ("S", 4, 4), finite=True, check=_rigid,
                                 doc="end-effector pose where each segment starts"),
            "seg_mask": Array("bool", ("S", "rows", "cols"), doc="each segment's object in its map"),
            "later_depths": Array("float32", ("M", "H", "W"), finite=False, ge=0.0,
                                  doc="z-depth (m) of the scans before segments 1.., concatenated"),
            "later_T_world_cam": Array("float32", ("M", 4, 4), finite=True, check=_rigid,
                                       doc="camera-to-world poses of those frames"),
            "later_frames": Array("int64", (None,), ge=1, doc="frames of each later segment's scan"),
            "later_h_demo": Array("float32", (None, "rows", "cols"), finite=True, ge=0.0,
                                  doc="fused map before each later segment, m"),
            "later_seen": Array("bool", (None, "rows", "cols"), doc="observed cells of those maps")},
    metadata={**DEMO_SCHEMA.metadata,
              "segment_objects": Value(list, min_len=1, max_len=MAX_SEGMENTS, items=Value(str, min_len=1, max_len=200)),
              "later_v_demo": Value(list, max_len=MAX_SEGMENTS, items=Value(int, ge=1))},
    dims={**DEMO_SCHEMA.dims, "S": _SEG, "M": (0, 10_000 * MAX_SEGMENTS)},
    check=_segments_problem)


def make_segment_demo(task: str, segments, intrinsics: Intrinsics, spec: HeightmapSpec, actions, control_dt: float,
                      gripper_box=None, object_threshold: float = DEFAULT_OBJECT_THRESHOLD) -> Demo:
    """A multi-step ``Demo`` from ``segments`` (a list of dicts with ``object`` (str), ``depths`` float[N, H, W]
    (m), ``T_world_cam`` float[N, 4, 4], ``X_start`` float[4, 4], ``begin``, ``steps`` (rows of ``actions``) and
    ``mask`` bool[rows, cols]; each scan is fused into its map with ``fuse_heightmap``) and the whole action
    stream ``actions`` float[T, 7]. The top-level fields are segment 0's scan and map with the whole stream, so a
    single-step pipeline sees the demo as one step. Checked against ``DEMO_SCHEMA_V2`` (ValueError naming the
    field)."""
    if not 1 <= len(segments) <= MAX_SEGMENTS:
        raise ValueError(f"segments: {len(segments)} given, expected 1..{MAX_SEGMENTS}")
    gripper_box = (np.array([[1, 1, 1], [-1, -1, -1]], np.float32) if gripper_box is None
                   else np.asarray(gripper_box, np.float32))
    out = []
    for k, sg in enumerate(segments):
        depths = np.asarray(sg["depths"], np.float32)
        T_cam = np.asarray(sg["T_world_cam"], np.float32)
        hm = fuse_heightmap(depths, intrinsics, T_cam, spec, gripper_box=gripper_box)
        h = np.asarray(hm.height)
        mask = np.asarray(sg["mask"])
        if mask.dtype != bool or mask.shape != spec.shape:
            raise ValueError(f"segments[{k}]['mask']: dtype {mask.dtype}, shape {mask.shape}: expected "
                             f"bool{list(spec.shape)}")
        out.append(DemoSegment(object=str(sg["object"]), depths=depths, T_world_cam=T_cam, h_demo=h,
                               seen=np.asarray(hm.seen), v_demo=int(object_area(h, object_threshold)),
                               X_start=np.asarray(sg["X_start"], np.float32), begin=int(sg["begin"]),
                               steps=int(sg["steps"]), mask=mask))
    s0 = out[0]
    demo = Demo(task=task, depths=s0.depths, T_world_cam=s0.T_world_cam, intrinsics=intrinsics, spec=spec,
                h_demo=s0.h_demo, seen=s0.seen, v_demo=s0.v_demo, X_demo_start=s0.X_start,
                actions=np.asarray(actions, np.float32), control_dt=float(control_dt), gripper_box=gripper_box,
                object_threshold=float(object_threshold), segments=tuple(out))
    arrays, meta = _arrays_meta_v2(demo)
    check_arrays(DEMO_SCHEMA_V2, arrays, meta)
    return demo


def segment_demo(demo: Demo, k: int) -> Demo:
    """Step ``k`` of a multi-step ``demo`` as a single-step ``Demo`` (its own scan, map, start pose and action
    rows; ``task`` = ``"<task>/<k>:<object>"``) -- what ``arj.imitation.live.align_and_repeat`` replays for one
    step. ValueError for a demo without segments or a ``k`` out of range."""
    if not demo.segments:
        raise ValueError(f"demo {demo.task!r} has no segments: expected a multi-step demo (format v2)")
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 0 <= k < len(demo.segments):
        raise ValueError(f"k={k!r}: expected a segment index in 0..{len(demo.segments) - 1}")
    sg = demo.segments[k]
    return demo._replace(task=f"{demo.task}/{k}:{sg.object}", depths=sg.depths, T_world_cam=sg.T_world_cam,
                         h_demo=sg.h_demo, seen=sg.seen, v_demo=sg.v_demo, X_demo_start=sg.X_start,
                         actions=demo.actions[sg.begin:sg.begin + sg.steps], segments=())


def _arrays_meta_v2(d: Demo) -> tuple[dict, dict]:
    arrays, meta = _arrays_meta(d)
    sg = d.segments
    later = sg[1:]
    H, W = d.intrinsics.height, d.intrinsics.width
    rows, cols = d.spec.shape
    arrays.update({
        "seg_begin": np.array([s.begin for s in sg], np.int64), "seg_steps": np.array([s.steps for s in sg], np.int64),
        "seg_X_start": np.stack([np.asarray(s.X_start, np.float32) for s in sg]),
        "seg_mask": np.stack([np.asarray(s.mask) for s in sg]),
        "later_depths": (np.concatenate([s.depths for s in later]) if later else np.zeros((0, H, W), np.float32)),
        "later_T_world_cam": (np.concatenate([s.T_world_cam for s in later]) if later
                              else np.zeros((0, 4, 4), np.float32)),
        "later_frames": np.array([s.depths.shape[0] for s in later], np.int64),
        "later_h_demo": (np.stack([s.h_demo for s in later]) if later else np.zeros((0, rows, cols), np.float32)),
        "later_seen": (np.stack([s.seen for s in later]) if later else np.zeros((0, rows, cols), bool))})
    meta.update({"segment_objects": [s.object for s in sg], "later_v_demo": [int(s.v_demo) for s in later]})
    return arrays, meta


def save_demo(path: str | Path, demo: Demo) -> Path:
    """Write ``demo`` atomically as an ``arj.demo`` ``.npz``: a demo without segments in the v1 layout (as
    always), a multi-step demo as v2 (``DEMO_SCHEMA_V2``). Refused (ValueError) unless it satisfies its
    schema: what is saved always loads."""
    if demo.segments:
        arrays, meta = _arrays_meta_v2(demo)
        return save_arrays(path, arrays, fmt=DEMO_FORMAT, version=DEMO_VERSION_SEGMENTS, metadata=meta,
                           schema=DEMO_SCHEMA_V2)
    arrays, meta = _arrays_meta(demo)
    return save_arrays(path, arrays, fmt=DEMO_FORMAT, version=DEMO_VERSION, metadata=meta, schema=DEMO_SCHEMA)


def load_demo(path: str | Path) -> Demo:
    """Load an ``arj.demo`` file of version 1 (one step) or 2 (several steps: ``Demo.segments``), checked against
    ``DEMO_SCHEMA`` / ``DEMO_SCHEMA_V2`` (see the module docstring) before and while reading. A missing file
    raises ``FileNotFoundError``; anything else wrong -- corrupted, truncated, crafted, another format or
    version, a wrong dtype, shape, value or metadata type, segments that disagree -- ``FileFormatError`` (a
    ValueError) naming the file and the problem."""
    version = read_version(path, fmt=DEMO_FORMAT, version=DEMO_VERSIONS)
    schema = DEMO_SCHEMA_V2 if version == DEMO_VERSION_SEGMENTS else DEMO_SCHEMA
    arrays, meta = load_arrays(path, fmt=DEMO_FORMAT, version=version, schema=schema)
    intr, spec = _intrinsics_of(arrays["intrinsics"]), _spec_of(arrays["spec"])
    segments = ()
    if version == DEMO_VERSION_SEGMENTS:
        offs = np.concatenate([[0], np.cumsum(arrays["later_frames"])]).astype(int)
        segs = [DemoSegment(object=meta["segment_objects"][0], depths=arrays["depths"],
                            T_world_cam=arrays["T_world_cam"], h_demo=arrays["h_demo"], seen=arrays["seen"],
                            v_demo=int(meta["v_demo"]), X_start=arrays["seg_X_start"][0],
                            begin=int(arrays["seg_begin"][0]), steps=int(arrays["seg_steps"][0]),
                            mask=arrays["seg_mask"][0])]
        for k in range(1, arrays["seg_begin"].shape[0]):
            a, b = offs[k - 1], offs[k]
            segs.append(DemoSegment(object=meta["segment_objects"][k], depths=arrays["later_depths"][a:b],
                                    T_world_cam=arrays["later_T_world_cam"][a:b], h_demo=arrays["later_h_demo"][k - 1],
                                    seen=arrays["later_seen"][k - 1], v_demo=int(meta["later_v_demo"][k - 1]),
                                    X_start=arrays["seg_X_start"][k], begin=int(arrays["seg_begin"][k]),
                                    steps=int(arrays["seg_steps"][k]), mask=arrays["seg_mask"][k]))
        segments = tuple(segs)
    return Demo(task=meta["task"], depths=arrays["depths"], T_world_cam=arrays["T_world_cam"],
                intrinsics=intr, spec=spec,
                h_demo=arrays["h_demo"], seen=arrays["seen"], v_demo=int(meta["v_demo"]),
                X_demo_start=arrays["X_demo_start"], actions=arrays["actions"],
                control_dt=float(meta["control_dt"]), gripper_box=arrays["gripper_box"],
                object_threshold=float(meta["object_threshold"]), segments=segments)
