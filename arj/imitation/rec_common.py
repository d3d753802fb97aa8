"""Layer 3: what every recording importer shares -- the ``Recording`` in SI units, ``recording_to_demo`` (split,
sync, resample, check), end-effector twists from poses, and depth undistortion.

``arj.imitation.recordings`` (image folders, ROS 2 bags, the dispatch) and ``arj.imitation.rec_lerobot``
(LeRobot datasets) read a source into a ``Recording`` and finish with ``recording_to_demo``; see that module's
docstring and ``docs/recordings.md``. Bad input raises ``RecordingError`` naming the file, topic, feature or
field, the value and what was expected.
"""
from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import jax
import numpy as np

from arj.geometry import DEFAULT_OBJECT_THRESHOLD, HeightmapSpec, Intrinsics, se3_exp, se3_log
from arj.imitation.demo import Demo, make_demo
from arj.io import FileFormatError

__all__ = ["RecordingError", "Recording", "ImportReport", "recording_to_demo", "twists_from_poses",
           "integrate_twists", "undistort_depth", "DEFAULT_TOLERANCE", "DEPTH_MEDIAN_RANGE", "TWIST_SOURCES",
           "DISTORTION_MODELS"]

DEFAULT_TOLERANCE = 0.005          # s: time-sync tolerance between a message and the pose / command it needs
DEPTH_MEDIAN_RANGE = (0.02, 20.0)  # m: a scan whose median valid reading lies outside is in the wrong unit
TWIST_SOURCES = ("topic", "poses")  # recorded twists (bag topic, LeRobot feature, folder rows) / differentiated
# CameraInfo distortion models arj undoes (ROS sensor_msgs/distortion_models.h names) and their coefficients
DISTORTION_MODELS = {"plumb_bob": (4, 5), "rational_polynomial": (8,), "equidistant": (4,)}
_MAX_STEP_ROTATION = 0.5 * math.pi  # rad: an EE that turns more between two control periods is sampled too sparsely
_se3_exp, _se3_log = jax.jit(se3_exp), jax.jit(se3_log)


def _bucketed(fn, x: np.ndarray, fill: np.ndarray) -> np.ndarray:
    """``fn`` (jitted, batched over axis 0) of float32 ``x``, the batch padded with ``fill`` to a power of two
    (at least 64): a few compiled shapes serve every recording length."""
    n = x.shape[0]
    m = max(64, 1 << max(n - 1, 0).bit_length())
    pad = np.concatenate([x, np.broadcast_to(fill, (m - n, *x.shape[1:]))]).astype(np.float32)
    return np.asarray(fn(pad))[:n]


class RecordingError(FileFormatError):
    """A recording (folder, bag, dataset) is missing something, inconsistent, or in a unit / encoding arj
    cannot read."""


class Recording(NamedTuple):
    """A recording in SI units before it becomes a ``Demo`` (times in s from the recording's first message).

    frame_t: float64 [N]; depths: float32 [N, H, W] (m, 0 / NaN = no reading); T_world_cam: float64 [N, 4, 4]
    camera(optical, OpenCV)-to-world, NaN where the frame has no pose within the tolerance; intrinsics;
    ee_t: float64 [M] and T_world_ee: float64 [M, 4, 4] EE-to-world poses; twist_t: float64 [T] and twists:
    float64 [T, 6] ``[vx, vy, vz (m/s), wx, wy, wz (rad/s)]`` in the EE frame (T = 0: the source has none);
    grip_t: float64 [G] and grip: float64 [G] gripper command in [0, 1]. ``meta``: what the source stored of
    the demo (task, control_dt, spec, gripper_box, object_threshold, interaction_start in s), possibly empty.
    ``source``: the file/folder name for messages."""

    frame_t: np.ndarray
    depths: np.ndarray
    T_world_cam: np.ndarray
    intrinsics: Intrinsics
    ee_t: np.ndarray
    T_world_ee: np.ndarray
    twist_t: np.ndarray
    twists: np.ndarray
    grip_t: np.ndarray
    grip: np.ndarray
    meta: dict
    source: str


class ImportReport(NamedTuple):
    """What an import kept: ``frames`` depth frames in the recording, ``scan_frames`` fused into h_demo,
    ``dropped`` scan frames without a camera pose within the tolerance, ``steps`` interaction rows at
    ``control_dt`` (s), ``interaction_start`` (s from the recording's first message), ``twist`` where the
    twists came from: ``'topic'`` (recorded: the bag's TwistStamped topic, the LeRobot velocity feature, the
    folder's rows) or ``'poses'`` (differentiated from the end-effector poses)."""

    frames: int
    scan_frames: int
    dropped: int
    steps: int
    control_dt: float
    interaction_start: float
    twist: str = "topic"


# ------------------------------------------------------------------------------------------------ small helpers

def _rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix [3, 3] -> unit quaternion (x, y, z, w), w >= 0."""
    R = np.asarray(R, np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = np.array([(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s])
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-300))
        q = np.zeros(4)
        q[i] = 0.25 * s
        q[j] = (R[j, i] + R[i, j]) / s
        q[k] = (R[k, i] + R[i, k]) / s
        q[3] = (R[k, j] - R[j, k]) / s
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def _quat_to_rot(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _pose(t: Sequence[float], q: Sequence[float], where: str) -> np.ndarray:
    """float64 [4, 4] from a translation (m) and a quaternion (x, y, z, w); refused unless finite and unit."""
    q = np.asarray(q, np.float64)
    n = float(np.linalg.norm(q))
    if not (np.all(np.isfinite(q)) and abs(n - 1.0) < 1e-3) or not np.all(np.isfinite(t)):
        raise RecordingError(f"{where}: translation {list(t)} / quaternion {list(q)} (x, y, z, w): expected finite "
                             "values and a unit quaternion")
    T = np.eye(4)
    T[:3, :3] = _quat_to_rot(q / n)
    T[:3, 3] = t
    return T


def _rigid(T: np.ndarray) -> np.ndarray:
    """A float64 [4, 4] near-rigid transform with its rotation made exactly orthonormal (via the quaternion)."""
    out = np.eye(4)
    out[:3, :3] = _quat_to_rot(_rot_to_quat(T[:3, :3]))
    out[:3, 3] = T[:3, 3]
    return out


def _increasing(t: np.ndarray, where: str) -> None:
    bad = np.nonzero(np.diff(t) <= 0)[0]
    if bad.size:
        i = int(bad[0])
        raise RecordingError(f"{where}: timestamps do not increase (message {i + 1} at {t[i + 1]:.6f} s after "
                             f"message {i} at {t[i]:.6f} s): expected strictly increasing stamps")


def _check_depth_unit(depths_m: np.ndarray, where: str, unit: str) -> None:
    v = depths_m[np.isfinite(depths_m) & (depths_m > 0)]
    if v.size == 0:
        raise RecordingError(f"{where}: no valid depth reading in the scan (all 0 / NaN)")
    med = float(np.median(v))
    lo, hi = DEPTH_MEDIAN_RANGE
    if not lo <= med <= hi:
        hint = "millimetres read as metres?" if med > hi else "metres stored in a millimetre image?"
        raise RecordingError(f"{where}: median depth reading {med:.4g} m with depth unit {unit!r}: expected "
                             f"{lo} .. {hi} m ({hint})")


def _hold(t_src: np.ndarray, grid: np.ndarray, tol: float, dt: float, where: str) -> np.ndarray:
    """Index of the last sample stamped at or before each grid time (+ tol), zero-order hold; a grid time
    with no such sample, or one older than dt + tol, is refused."""
    idx = np.searchsorted(t_src, grid + tol, side="right") - 1
    if np.any(idx < 0):
        k = int(np.nonzero(idx < 0)[0][0])
        raise RecordingError(f"{where}: no message at or before t = {grid[k]:.6f} s (interaction row {k}): "
                             f"expected one within {tol} s")
    age = grid - t_src[idx]
    if np.any(age > dt + tol):
        k = int(np.argmax(age))
        raise RecordingError(f"{where}: gap of {age[k]:.4g} s before interaction row {k} (t = {grid[k]:.6f} s): "
                             f"expected a message every control period ({dt} s, tolerance {tol} s)")
    return idx


def _nearest(t_src: np.ndarray, grid: np.ndarray, tol: float, where: str) -> np.ndarray:
    """Index of the sample nearest each grid time; one further than ``tol`` s is refused."""
    if len(t_src) == 1:
        j = np.zeros(len(grid), np.int64)
    else:
        j = np.clip(np.searchsorted(t_src, grid), 1, len(t_src) - 1)
        j = np.where(np.abs(t_src[j - 1] - grid) <= np.abs(t_src[j] - grid), j - 1, j)
    off = np.abs(t_src[j] - grid)
    if np.any(off > tol):
        k = int(np.argmax(off > tol))
        raise RecordingError(f"{where}: no end-effector pose within {tol} s of t = {grid[k]:.6f} s (interaction "
                             f"row {k}, nearest at {t_src[j[k]]:.6f} s): differentiating the poses needs one pose "
                             "per control period (record the EE pose at least at the control rate, or raise "
                             "the tolerance)")
    return j


_SPEC_KEYS = ("x_min", "x_max", "y_min", "y_max", "pixel_size", "z_max", "z_min")


def _spec_from(x, where: str) -> HeightmapSpec:
    if isinstance(x, HeightmapSpec):
        return x
    if isinstance(x, dict):
        missing = [k for k in _SPEC_KEYS if k not in x]
        if missing:
            raise RecordingError(f"{where}: heightmap spec lacks {missing}: expected the keys {list(_SPEC_KEYS)}")
        x = [x[k] for k in _SPEC_KEYS]
    try:
        vals = [float(v) for v in x]
        if len(vals) != 7:
            raise ValueError(f"{len(vals)} numbers")
        return HeightmapSpec(**dict(zip(_SPEC_KEYS, vals)))
    except (TypeError, ValueError) as e:
        raise RecordingError(f"{where}: heightmap spec {x!r}: expected x_min, x_max, y_min, y_max, pixel_size, "
                             f"z_max, z_min in m ({e})") from e


def _demo_meta(demo: Demo) -> dict:
    """What an export stores of the demo besides the streams: task, control_dt (s), spec (m), gripper_box, threshold."""
    s = demo.spec
    return {"task": demo.task, "control_dt": float(demo.control_dt),
            "spec": {k: float(getattr(s, k)) for k in _SPEC_KEYS},
            "gripper_box": np.asarray(demo.gripper_box, np.float64).tolist(),
            "object_threshold": float(demo.object_threshold)}


def _depth_mm(d: np.ndarray) -> np.ndarray:
    """float32 m -> uint16 mm (rounded; 0 / NaN / inf / beyond 65.535 m -> 0 = no reading)."""
    d = np.asarray(d, np.float64)
    ok = np.isfinite(d) & (d > 0) & (d * 1000.0 < 65535.5)
    return np.where(ok, np.round(np.where(ok, d, 0.0) * 1000.0), 0).astype(np.uint16)


def _export_times(demo: Demo, frame_period: float) -> tuple[np.ndarray, float]:
    n = demo.depths.shape[0]
    t_frames = frame_period * np.arange(n)
    return t_frames, float(t_frames[-1] + frame_period)


def _field(obj, key: str, where: str, kind=None):
    if not isinstance(obj, dict) or key not in obj:
        raise RecordingError(f"{where}: missing field {key!r}")
    v = obj[key]
    if kind is not None and (not isinstance(v, kind) or isinstance(v, bool)):
        raise RecordingError(f"{where}.{key} is {type(v).__name__} {str(v)[:60]}: expected "
                             f"{kind.__name__ if isinstance(kind, type) else 'a number'}")
    return v


def _matrix(x, where: str) -> np.ndarray:
    try:
        T = np.asarray(x, np.float64)
    except (TypeError, ValueError) as e:
        raise RecordingError(f"{where}: not a 4x4 matrix of numbers") from e
    if T.shape != (4, 4):
        raise RecordingError(f"{where}: shape {T.shape}, expected a 4x4 pose matrix")
    return T


# ----------------------------------------------------------------------------------------- twists <-> poses

def twists_from_poses(T_world_ee, control_dt: float, where: str = "end-effector poses") -> np.ndarray:
    """float64 [K, 6] body-frame twists ``[vx, vy, vz (m/s), wx, wy, wz (rad/s)]`` (in the EE frame) from K + 1
    EE-to-world poses ``T_world_ee`` float [K + 1, 4, 4] sampled every ``control_dt`` s: row k =
    ``se3_log(inv(T_k) @ T_{k+1}) / control_dt``, the constant twist that ``T_{k+1} = T_k @ expm(dt xi_k)``
    integrates exactly (the live phase's replay; ``arj.geometry.se3_log``, float32, so about 1e-6 m/s and
    rad/s of rounding at 5 cm / 0.05 s steps). A step that turns more than pi/2 is refused (``RecordingError``:
    the poses are sampled too sparsely for the log to be unique)."""
    P = np.asarray(T_world_ee, np.float64)
    if P.ndim != 3 or P.shape[1:] != (4, 4) or P.shape[0] < 2:
        raise RecordingError(f"{where}: shape {P.shape}: expected [K + 1, 4, 4] poses with K >= 1")
    if not (isinstance(control_dt, (int, float)) and control_dt > 0):
        raise RecordingError(f"{where}: control_dt={control_dt!r}: expected seconds > 0")
    rel = np.linalg.solve(P[:-1], P[1:])            # inv(T_k) @ T_{k+1}, float64
    cos = np.clip(0.5 * (np.trace(rel[:, :3, :3], axis1=1, axis2=2) - 1.0), -1.0, 1.0)
    turn = np.arccos(cos)
    if np.any(turn > _MAX_STEP_ROTATION):
        k = int(np.argmax(turn))
        raise RecordingError(f"{where}: the end effector turns {math.degrees(turn[k]):.1f} deg between poses {k} "
                             f"and {k + 1} ({control_dt} s apart): expected under 90 deg per control period")
    xi = _bucketed(_se3_log, rel.astype(np.float32), np.eye(4, dtype=np.float32))
    return xi.astype(np.float64) / float(control_dt)


def integrate_twists(X_start, twists, control_dt: float) -> np.ndarray:
    """float64 [K + 1, 4, 4] EE-to-world poses from ``X_start`` [4, 4] and K body-frame twists float [K, >= 6]
    (m/s, rad/s; only ``[:6]`` used) held ``control_dt`` s each: ``T_{k+1} = T_k @ expm(dt xi_k)``
    (``arj.geometry.se3_exp``, each step made exactly rigid; row 0 is ``X_start`` as given). The inverse of
    ``twists_from_poses``; the exports publish these poses as the EE trajectory."""
    a = np.asarray(twists, np.float64)
    E = _bucketed(_se3_exp, (a[:, :6] * float(control_dt)).astype(np.float32).reshape(-1, 6),
                  np.zeros(6, np.float32)).astype(np.float64).reshape(-1, 4, 4)
    X = np.asarray(X_start, np.float64)
    out, cur = [X], _rigid(X)               # row 0 is X_start as given (an export then stores it exactly)
    for e in E:
        cur = _rigid(cur @ _rigid(e))
        out.append(cur)
    return np.stack(out)


# ------------------------------------------------------------------------------------------------ undistortion

def check_distortion(model: str, D, where: str) -> None:
    """Refuse (``RecordingError`` naming ``where``) a lens model arj cannot undo, or coefficients ``D`` (float[n])
    of the wrong number for it or not finite."""
    D = np.asarray(D, np.float64).ravel()
    if model not in DISTORTION_MODELS:
        raise RecordingError(f"{where}: distortion_model {model!r} with d = {D.tolist()}: arj undistorts "
                             f"{sorted(DISTORTION_MODELS)} only (record a rectified stream, or undistort first)")
    if D.size not in DISTORTION_MODELS[model] or not np.all(np.isfinite(D)):
        raise RecordingError(f"{where}: distortion_model {model!r} with {D.size} coefficients {D.tolist()}: "
                             f"expected {' or '.join(map(str, DISTORTION_MODELS[model]))} finite numbers")


def undistort_depth(depths, K, D, model: str, *, new_K=None, where: str = "depth") -> np.ndarray:
    """Undistort depth images float32 [..., H, W] (m or mm, any unit; 0 / NaN = no reading) taken through a
    lens with distortion ``model`` and coefficients ``D`` (ROS CameraInfo names: ``'plumb_bob'`` k1 k2 p1 p2
    [k3], ``'rational_polynomial'`` k1 k2 p1 p2 k3 k4 k5 k6, ``'equidistant'`` k1 k2 k3 k4 via ``cv2.fisheye``)
    and camera matrix ``K`` [3, 3] (pixels). Returns float32 [..., H, W] as seen by the pinhole camera
    ``new_K`` [3, 3] (default ``K``): ``cv2.initUndistortRectifyMap`` + ``cv2.remap`` with INTER_NEAREST, so
    every output pixel holds one input reading (never a blend across a depth edge; z-depth is unchanged by
    undistortion) and pixels whose source lies outside the image read 0. Another model raises
    ``RecordingError`` naming it."""
    import cv2

    d = np.asarray(depths, np.float32)
    if d.ndim < 2:
        raise RecordingError(f"{where}: depth of shape {d.shape}: expected [..., H, W]")
    D = np.asarray(D, np.float64).ravel()
    K = np.asarray(K, np.float64).reshape(3, 3)
    new_K = K if new_K is None else np.asarray(new_K, np.float64).reshape(3, 3)
    check_distortion(model, D, where)
    h, w = d.shape[-2:]
    if model == "equidistant":
        m1, m2 = cv2.fisheye.initUndistortRectifyMap(K, D.reshape(4, 1), np.eye(3), new_K, (w, h), cv2.CV_32FC1)
    else:
        m1, m2 = cv2.initUndistortRectifyMap(K, D, np.eye(3), new_K, (w, h), cv2.CV_32FC1)
    flat = d.reshape(-1, h, w)
    out = np.stack([cv2.remap(f, m1, m2, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
                    for f in flat]) if flat.shape[0] else flat.copy()
    return out.reshape(d.shape).astype(np.float32)


# --------------------------------------------------------------------------------------------- recording -> Demo

def recording_to_demo(rec: Recording, *, spec: HeightmapSpec | None = None, task: str | None = None,
                      control_dt: float | None = None, interaction_start: float | None = None,
                      scan_frames: int | None = None, tolerance: float = DEFAULT_TOLERANCE, gripper_box=None,
                      object_threshold: float | None = None, twist: str | None = None) -> tuple[Demo, ImportReport]:
    """Split, sync, resample and check a ``Recording`` (``arj.imitation.recordings``, steps 1-5); returns
    (demo, report).

    spec / task / control_dt / gripper_box / object_threshold: None = what the recording stored (``rec.meta``;
    control_dt else the median twist period); spec and task must come from one of the two.
    interaction_start: s from the recording's first message (None: the stored one, else the first twist, else
    the first gripper command); scan_frames: use the first N depth frames as the scan (at most one of the two
    split options). tolerance: s (> 0). twist: ``'topic'`` replays the recorded twists, ``'poses'``
    differentiates the EE poses resampled to the control period (nearest pose within the tolerance of each
    period's start, ``twists_from_poses``; control_dt must then be given or stored); None = ``'topic'`` when
    the recording has twists, else ``'poses'``. ``ImportReport.twist`` says which was used."""
    src = rec.source
    if not (isinstance(tolerance, (int, float)) and 0 < tolerance < 1):
        raise RecordingError(f"{src}: tolerance={tolerance!r}: expected seconds in (0, 1)")
    if interaction_start is not None and scan_frames is not None:
        raise RecordingError(f"{src}: interaction_start and scan_frames are both given: expected at most one")
    has_twists = rec.twist_t.size > 0
    if twist is None:
        twist = "topic" if has_twists else "poses"
    if twist not in TWIST_SOURCES:
        raise RecordingError(f"{src}: twist={twist!r}: expected 'topic' (the recorded twists) or 'poses' "
                             "(differentiate the end-effector poses)")
    if twist == "topic" and not has_twists:
        raise RecordingError(f"{src}: no twists in the recording (twist='topic'): record the EE twist, or pass "
                             "twist='poses' to differentiate the end-effector poses")
    meta = rec.meta or {}
    task = task if task is not None else meta.get("task")
    if not isinstance(task, str) or not task:
        raise RecordingError(f"{src}: no task: pass task= (e.g. 'reach' or the object's name)")
    spec_src = spec if spec is not None else meta.get("spec")
    if spec_src is None:
        raise RecordingError(f"{src}: no heightmap spec: pass spec= (x_min, x_max, y_min, y_max, pixel_size, "
                             "z_max, z_min in m)")
    spec = _spec_from(spec_src, f"{src}: spec")
    if gripper_box is None:
        gripper_box = meta.get("gripper_box")
    if object_threshold is None:
        object_threshold = meta.get("object_threshold", DEFAULT_OBJECT_THRESHOLD)

    streams = [("depth frames", rec.frame_t), ("end-effector poses", rec.ee_t)]
    streams += [("twists", rec.twist_t)] if twist == "topic" else []
    for name, t in streams + [("gripper commands", rec.grip_t)]:
        if t.size == 0:
            raise RecordingError(f"{src}: no {name} in the recording")
        _increasing(t, f"{src}: {name}")
    # 1. the split
    if interaction_start is not None:
        t0 = float(interaction_start)
    elif meta.get("interaction_start") is not None:
        t0 = float(meta["interaction_start"])
    else:
        t0 = float(rec.twist_t[0] if has_twists else rec.grip_t[0])
    if scan_frames is not None:
        if not (isinstance(scan_frames, int) and 1 <= scan_frames <= rec.frame_t.size):
            raise RecordingError(f"{src}: scan_frames={scan_frames!r}: expected 1..{rec.frame_t.size} depth frames")
        in_scan = np.arange(rec.frame_t.size) < scan_frames
    else:
        in_scan = rec.frame_t < t0
    if not in_scan.any():
        raise RecordingError(f"{src}: empty scan segment: no depth frame before the interaction start "
                             f"{t0:.6f} s (first frame at {rec.frame_t[0]:.6f} s; pass interaction_start= or "
                             "scan_frames=)")
    # 2. frames with a pose
    posed = in_scan & np.all(np.isfinite(rec.T_world_cam.reshape(len(rec.frame_t), -1)), axis=1)
    n_scan, n_kept = int(in_scan.sum()), int(posed.sum())
    if n_kept == 0:
        raise RecordingError(f"{src}: all {n_scan} scan frames lack a camera pose within {tolerance} s")
    depths = rec.depths[posed]
    # 3. the start pose
    j = int(np.argmin(np.abs(rec.ee_t - t0)))
    if abs(rec.ee_t[j] - t0) > tolerance:
        raise RecordingError(f"{src}: no end-effector pose within {tolerance} s of the interaction start {t0:.6f} s "
                             f"(nearest at {rec.ee_t[j]:.6f} s)")
    X_start = rec.T_world_ee[j]
    # 4. the interaction, resampled to the control period
    if control_dt is None:
        control_dt = meta.get("control_dt")
    if twist == "topic":
        keep = rec.twist_t >= t0 - tolerance
        tw_t, tw = rec.twist_t[keep], rec.twists[keep]
        if tw_t.size == 0:
            raise RecordingError(f"{src}: empty interaction segment: no twist at or after {t0:.6f} s")
        if control_dt is None:
            if tw_t.size < 2:
                raise RecordingError(f"{src}: one twist message: pass control_dt= (s)")
            control_dt = float(np.median(np.diff(tw_t)))
    elif control_dt is None:
        raise RecordingError(f"{src}: twists from poses need the control period: pass control_dt= (s)")
    control_dt = float(control_dt)
    if not 0 < control_dt <= 1:
        raise RecordingError(f"{src}: control_dt={control_dt!r}: expected seconds in (0, 1]")
    if twist == "topic":
        steps = int(math.floor((tw_t[-1] - t0) / control_dt + 0.5)) + 1
        grid = t0 + control_dt * np.arange(steps)
        twists = tw[_hold(tw_t, grid, tolerance, control_dt, f"{src}: twists")]
    else:
        keep = rec.ee_t >= t0 - tolerance
        pe_t, pe = rec.ee_t[keep], rec.T_world_ee[keep]
        steps = int(math.floor((pe_t[-1] - t0) / control_dt + 0.5)) if pe_t.size else 0
        if steps < 1:
            raise RecordingError(f"{src}: empty interaction segment: no end-effector pose a control period "
                                 f"({control_dt} s) or more after the interaction start {t0:.6f} s to "
                                 "differentiate (twist='poses')")
        grid = t0 + control_dt * np.arange(steps + 1)
        P = pe[_nearest(pe_t, grid, tolerance, f"{src}: end-effector poses")]
        twists = twists_from_poses(P, control_dt, f"{src}: end-effector poses")
        grid = grid[:-1]
    ig = _hold(rec.grip_t, grid, tolerance, math.inf, f"{src}: gripper commands")  # sparse commands hold
    actions = np.concatenate([twists, rec.grip[ig][:, None]], axis=1)
    # 5. the demo, checked by the format
    try:
        demo = make_demo(task, depths, rec.T_world_cam[posed], rec.intrinsics, spec, X_start, actions, control_dt,
                         gripper_box=gripper_box, object_threshold=float(object_threshold))
    except FileFormatError:
        raise
    except ValueError as e:
        raise RecordingError(f"{src}: {e}") from e
    return demo, ImportReport(int(rec.frame_t.size), n_kept, n_scan - n_kept, steps, control_dt, float(t0), twist)
