"""Layer 3: demonstrations in and out of the formats robots record -- image folders, ROS 2 bags, LeRobot datasets.

arj keeps ONE internal demo format, ``arj.demo`` v1 (``arj.imitation.demo``). This module converts a
recording into it and back (see ``docs/recordings.md``):

* **Image folder** (``import_folder`` / ``export_folder``): ``recording.json`` + 16-bit PNG depth images in
  millimetres (0 = no reading), read and written with OpenCV (``cv2.imread(..., cv2.IMREAD_UNCHANGED)``).
* **ROS 2 bag** (``import_rosbag`` / ``export_rosbag``, the optional extra ``arj[ros]``): MCAP or sqlite3
  storage read and written with the pure-Python ``rosbags`` package (no ROS install): ``sensor_msgs/Image``
  depth (16UC1 mm or 32FC1 m), ``sensor_msgs/CameraInfo`` (a distorted lens -- plumb_bob,
  rational_polynomial, equidistant -- is undone, ``undistort_depth``), ``tf2_msgs/TFMessage`` on ``/tf`` and
  ``/tf_static`` (the chains world -> camera optical frame and world -> end effector), the end-effector twist
  ``geometry_msgs/TwistStamped`` (in the end-effector frame; optional: without it the twists are
  differentiated from the EE poses) and the gripper command ``std_msgs/Float32``.
* **LeRobot dataset** v3.0 (``import_lerobot`` / ``export_lerobot``, the optional extra ``arj[lerobot]`` =
  pyarrow; ``arj.imitation.rec_lerobot``).

Every importer builds an intermediate ``Recording`` (``arj.imitation.rec_common``: timestamps in s from the
recording's first message, depths in m, poses as 4x4 camera/EE-to-world transforms) and finishes by
``recording_to_demo``, which

1. splits the recording: the scan segment = the depth frames before the interaction start (an option:
   ``interaction_start`` in s, or ``scan_frames`` = the first N frames; default the stored start, else the
   first twist message, else the first gripper command), the interaction = the twists and gripper commands
   from that time on;
2. keeps the scan frames that have a camera pose within ``tolerance`` s of their stamp (the others are dropped
   and counted in the ``ImportReport``);
3. takes ``X_demo_start`` = the EE pose nearest the interaction start (within ``tolerance``);
4. resamples the interaction to ``control_dt`` by zero-order hold (the live phase replays one row per control
   period and holds it): row k is the last twist / gripper command stamped at or before
   ``t_start + k control_dt + tolerance``; a gap longer than one period plus the tolerance is refused.
   With ``twist='poses'`` (the default when the recording has no twists) row k's twist is instead
   ``se3_log(inv(T_k) @ T_{k+1}) / control_dt`` of the EE poses nearest ``t_start + k control_dt``;
5. calls ``arj.imitation.demo.make_demo``, which fuses ``h_demo`` and checks the ``arj.demo`` format.

Bad input raises ``RecordingError`` (a ``arj.io.FileFormatError``, so a ``ValueError``) naming the file,
topic, feature or field and what was expected: a missing topic or file, an unknown image encoding, a broken
tf chain, timestamps that do not increase, a depth unit that cannot be right (a median reading outside
``DEPTH_MEDIAN_RANGE``), an unknown lens model, an empty segment. A partly broken recording never gives a
silently wrong demo; the only tolerated loss is a scan frame without a pose (dropped and counted).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import numpy as np

from arj.geometry import Intrinsics
from arj.imitation.demo import Demo
from arj.imitation.rec_common import (DEFAULT_TOLERANCE, DEPTH_MEDIAN_RANGE, DISTORTION_MODELS, TWIST_SOURCES,
                                      ImportReport, Recording, RecordingError, _check_depth_unit, _demo_meta,
                                      _depth_mm, _export_times, _field, _matrix, _pose, _rot_to_quat,
                                      check_distortion, integrate_twists, recording_to_demo, twists_from_poses,
                                      undistort_depth)
from arj.imitation.rec_lerobot import (ARJ_META, LEROBOT_MAPPING, LEROBOT_VERSION, export_lerobot, import_lerobot,
                                       load_mapping, read_lerobot)
from arj.io import atomic_write_json

__all__ = ["RecordingError", "Recording", "ImportReport", "recording_to_demo", "read_folder", "read_rosbag",
           "read_lerobot", "import_folder", "export_folder", "import_rosbag", "export_rosbag", "import_lerobot",
           "export_lerobot", "FORMATS", "import_recording", "export_recording", "twists_from_poses",
           "integrate_twists", "undistort_depth", "DEFAULT_TOLERANCE", "DEPTH_MEDIAN_RANGE", "ROS_TOPICS",
           "ROS_FRAMES", "FOLDER_FORMAT", "FOLDER_VERSION", "LEROBOT_MAPPING", "LEROBOT_VERSION", "ARJ_META",
           "load_mapping", "TWIST_SOURCES", "DISTORTION_MODELS"]

FOLDER_FORMAT = "arj.recording.folder"
FOLDER_VERSION = 1
ROS_TOPICS = {"depth": "/camera/depth/image_rect_raw", "info": "/camera/depth/camera_info",
              "twist": "/ee/twist", "gripper": "/gripper/command", "meta": "/arj/demo_meta"}
ROS_FRAMES = {"world": "world", "camera": "camera_depth_optical_frame", "ee": "ee_link"}
_NS = 1_000_000_000
_EXPORT_T0_NS = 1_700_000_000 * _NS   # export: the recording's first stamp (an arbitrary fixed epoch)


# ------------------------------------------------------------------------------------------------- image folder

def export_folder(demo: Demo, out: str | Path, *, frame_period: float = 0.1) -> Path:
    """Write ``demo`` as an image folder: ``OUT/recording.json`` + ``OUT/depth/NNNNNN.png`` (uint16 mm).

    The scan frames are stamped ``frame_period`` s apart from t = 0, the interaction starts one period after
    the last frame, one row per ``control_dt``. ``out`` must be missing or empty. Returns the folder."""
    import cv2

    from arj.io import claim_out_dir

    out = claim_out_dir(out)
    (out / "depth").mkdir()
    t_frames, t0 = _export_times(demo, frame_period)
    frames = []
    for i, (d, T) in enumerate(zip(demo.depths, demo.T_world_cam)):
        name = f"depth/{i:06d}.png"
        if not cv2.imwrite(str(out / name), _depth_mm(d)):
            raise OSError(f"{out / name}: OpenCV could not write the PNG")
        frames.append({"file": name, "t": float(t_frames[i]), "T_world_cam": np.asarray(T, np.float64).tolist()})
    a = np.asarray(demo.actions, np.float64)
    inter = [{"t": t0 + k * demo.control_dt, "twist": a[k, :6].tolist(), "gripper": float(a[k, 6])}
             for k in range(a.shape[0])]
    k = demo.intrinsics
    doc = {"format": FOLDER_FORMAT, "version": FOLDER_VERSION, "depth_unit": "mm",
           "intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": int(k.width),
                          "height": int(k.height)},
           "frames": frames,
           "ee_poses": [{"t": t0, "T_world_ee": np.asarray(demo.X_demo_start, np.float64).tolist()}],
           "interaction": inter, **_demo_meta(demo)}
    atomic_write_json(out / "recording.json", doc)
    return out


def read_folder(path: str | Path) -> Recording:
    """Read an image folder (``recording.json`` + 16-bit PNG depth in mm) into a ``Recording``, checked."""
    import cv2

    root = Path(path)
    jpath = root / "recording.json"
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such folder (expected a folder holding recording.json)")
    if not jpath.is_file():
        raise FileNotFoundError(f"{jpath}: missing (an image-folder recording holds recording.json)")
    try:
        doc = json.loads(jpath.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as e:
        raise RecordingError(f"{jpath}: not valid JSON ({e})") from e
    w = str(jpath)
    if not isinstance(doc, dict) or doc.get("format") != FOLDER_FORMAT:
        raise RecordingError(f"{w}: format {doc.get('format') if isinstance(doc, dict) else doc!r}: expected "
                             f"{FOLDER_FORMAT!r}")
    if doc.get("version") != FOLDER_VERSION:
        raise RecordingError(f"{w}: version {doc.get('version')!r}: expected {FOLDER_VERSION}")
    unit = doc.get("depth_unit", "mm")
    scale = {"mm": 1e-3, "m": 1.0}.get(unit)
    if scale is None:
        raise RecordingError(f"{w}: depth_unit {unit!r}: expected 'mm' (uint16 PNG) or 'm'")
    ki = _field(doc, "intrinsics", w, dict)
    num = (int, float)
    intr = Intrinsics(*(float(_field(ki, n, f"{w}: intrinsics", num)) for n in ("fx", "fy", "cx", "cy")),
                      int(_field(ki, "width", f"{w}: intrinsics", int)), int(_field(ki, "height", f"{w}: intrinsics", int)))
    frames = _field(doc, "frames", w, list)
    ts, depths, poses = [], [], []
    for i, f in enumerate(frames):
        fw = f"{w}: frames[{i}]"
        ts.append(float(_field(f, "t", fw, num)))
        p = root / str(_field(f, "file", fw, str))
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise RecordingError(f"{p}: missing or not an image OpenCV can read ({fw}.file)")
        if img.ndim != 2 or img.dtype != np.uint16:
            raise RecordingError(f"{p}: {img.dtype}{list(img.shape)} image: expected a single-channel 16-bit PNG "
                                 f"(depth in {unit})")
        if img.shape != (intr.height, intr.width):
            raise RecordingError(f"{p}: {img.shape[1]}x{img.shape[0]} pixels: expected {intr.width}x{intr.height} "
                                 "from the intrinsics")
        depths.append((img.astype(np.float64) * scale).astype(np.float32))   # the float32 nearest mm / 1000
        T = f.get("T_world_cam") if isinstance(f, dict) else None
        poses.append(np.full((4, 4), np.nan) if T is None else _matrix(T, f"{fw}.T_world_cam"))
    ee = _field(doc, "ee_poses", w, list)
    ee_t = np.array([float(_field(e, "t", f"{w}: ee_poses[{i}]", num)) for i, e in enumerate(ee)], np.float64)
    T_ee = np.array([_matrix(_field(e, "T_world_ee", f"{w}: ee_poses[{i}]"), f"{w}: ee_poses[{i}].T_world_ee")
                     for i, e in enumerate(ee)]).reshape(-1, 4, 4)
    inter = _field(doc, "interaction", w, list)
    it, tw, gr = [], [], []
    for i, r in enumerate(inter):
        rw = f"{w}: interaction[{i}]"
        it.append(float(_field(r, "t", rw, num)))
        v = _field(r, "twist", rw, list)
        if len(v) != 6 or not all(isinstance(x, num) for x in v):
            raise RecordingError(f"{rw}.twist: {str(v)[:80]}: expected 6 numbers [vx, vy, vz, wx, wy, wz] (m/s, rad/s)")
        tw.append(v)
        gr.append(float(_field(r, "gripper", rw, num)))
    dep = np.array(depths, np.float32).reshape(-1, intr.height, intr.width)
    if dep.size:
        _check_depth_unit(dep, f"{root / 'depth'}", unit)
    meta = {k: doc[k] for k in ("task", "control_dt", "spec", "gripper_box", "object_threshold") if k in doc}
    t_all = np.array(ts, np.float64)
    return Recording(t_all, dep, np.array(poses, np.float64).reshape(-1, 4, 4), intr, ee_t, T_ee,
                     np.array(it, np.float64), np.array(tw, np.float64).reshape(-1, 6), np.array(it, np.float64),
                     np.array(gr, np.float64), meta, str(jpath))


def import_folder(path: str | Path, **options) -> tuple[Demo, ImportReport]:
    """An image folder -> ``(Demo, ImportReport)``; ``options`` as ``recording_to_demo``. A frame whose
    ``T_world_cam`` is null has no pose: dropped and counted."""
    return recording_to_demo(read_folder(path), **options)


# ------------------------------------------------------------------------------------------------- ROS 2 bags

def _rosbags():
    try:
        from rosbags.rosbag2 import Reader, StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore
    except ImportError as e:  # pragma: no cover - depends on the install
        raise RecordingError("ROS 2 bags need the optional package rosbags: pip install 'arj[ros]'") from e
    return Reader, Writer, StoragePlugin, get_typestore(Stores.ROS2_HUMBLE)


def _stamp(ts, ns: int):
    Time = ts.types["builtin_interfaces/msg/Time"]
    return Time(sec=int(ns // _NS), nanosec=int(ns % _NS))


def export_rosbag(demo: Demo, out: str | Path, *, storage: str = "mcap", depth_encoding: str = "16UC1",
                  frame_period: float = 0.1, topics: dict | None = None, frames: dict | None = None,
                  twist_topic: bool = True) -> Path:
    """Write ``demo`` as a ROS 2 bag (``storage`` 'mcap' or 'sqlite3') with the messages a RealSense + arm
    driver publishes: depth (``depth_encoding`` '16UC1' = uint16 mm as a RealSense, rounded to the millimetre;
    '32FC1' = float32 m, lossless) and CameraInfo per scan frame, ``/tf`` world -> camera optical frame
    per frame and world -> EE at the start of every control period and after the last one (the commanded
    path ``integrate_twists``, from ``X_demo_start``), one TwistStamped (EE frame; none with ``twist_topic``
    False: an arm driver that publishes poses only) and one Float32 gripper command per control period, plus
    the demo's spec / task / gripper box / control_dt as JSON on ``/arj/demo_meta`` (``std_msgs/String``).
    Stamps start at 1.7e9 s; ``topics`` / ``frames`` override ``ROS_TOPICS`` / ``ROS_FRAMES``. ``out`` (the
    bag folder) must not exist. Returns it."""
    Reader, Writer, StoragePlugin, ts = _rosbags()
    plugins = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
    if storage not in plugins:
        raise ValueError(f"storage={storage!r}: expected one of {sorted(plugins)}")
    if depth_encoding not in ("16UC1", "32FC1"):
        raise ValueError(f"depth_encoding={depth_encoding!r}: expected '16UC1' (mm) or '32FC1' (m)")
    tp, fr = {**ROS_TOPICS, **(topics or {})}, {**ROS_FRAMES, **(frames or {})}
    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out}: exists; a bag is written into a new folder")
    T_ = ts.types
    Header, Image, Info = T_["std_msgs/msg/Header"], T_["sensor_msgs/msg/Image"], T_["sensor_msgs/msg/CameraInfo"]
    TF, TfS = T_["tf2_msgs/msg/TFMessage"], T_["geometry_msgs/msg/TransformStamped"]
    Tr, V3, Q = T_["geometry_msgs/msg/Transform"], T_["geometry_msgs/msg/Vector3"], T_["geometry_msgs/msg/Quaternion"]
    TwS, Tw = T_["geometry_msgs/msg/TwistStamped"], T_["geometry_msgs/msg/Twist"]
    F32, Str, Roi = T_["std_msgs/msg/Float32"], T_["std_msgs/msg/String"], T_["sensor_msgs/msg/RegionOfInterest"]

    def tf_msg(parent, child, T, ns):
        T = np.asarray(T, np.float64)
        q = _rot_to_quat(T[:3, :3])
        return TF(transforms=[TfS(header=Header(stamp=_stamp(ts, ns), frame_id=parent), child_frame_id=child,
                                  transform=Tr(translation=V3(x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                                               rotation=Q(x=q[0], y=q[1], z=q[2], w=q[3])))])

    k = demo.intrinsics
    K = np.array([k.fx, 0, k.cx, 0, k.fy, k.cy, 0, 0, 1], np.float64)
    P = np.array([k.fx, 0, k.cx, 0, 0, k.fy, k.cy, 0, 0, 0, 1, 0], np.float64)
    t_frames, t0 = _export_times(demo, frame_period)
    ns = lambda t: _EXPORT_T0_NS + int(round(t * _NS))  # noqa: E731
    with Writer(out, version=9, storage_plugin=plugins[storage]) as w:
        c = {n: w.add_connection(tp[n], m, typestore=ts) for n, m in (
            ("depth", "sensor_msgs/msg/Image"), ("info", "sensor_msgs/msg/CameraInfo"),
            ("twist", "geometry_msgs/msg/TwistStamped"), ("gripper", "std_msgs/msg/Float32"),
            ("meta", "std_msgs/msg/String")) if twist_topic or n != "twist"}
        c["tf"] = w.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=ts)
        put = lambda name, msg, stamp: w.write(c[name], stamp, ts.serialize_cdr(msg, msg.__msgtype__))  # noqa: E731
        put("meta", Str(data=json.dumps(_demo_meta(demo))), ns(0.0))
        for i, (d, T) in enumerate(zip(demo.depths, demo.T_world_cam)):
            s = ns(t_frames[i])
            hdr = Header(stamp=_stamp(ts, s), frame_id=fr["camera"])
            img = (_depth_mm(d).astype("<u2") if depth_encoding == "16UC1"
                   else np.where(np.isfinite(d), d, 0).astype("<f4"))
            put("tf", tf_msg(fr["world"], fr["camera"], T, s), s)
            put("info", Info(header=hdr, height=k.height, width=k.width, distortion_model="plumb_bob",
                             d=np.zeros(5), k=K, r=np.eye(3).ravel(), p=P, binning_x=0, binning_y=0,
                             roi=Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)), s)
            put("depth", Image(header=hdr, height=k.height, width=k.width, encoding=depth_encoding, is_bigendian=0,
                               step=img.itemsize * k.width, data=img.view(np.uint8).ravel()), s)
        a = np.asarray(demo.actions, np.float64)
        path = integrate_twists(demo.X_demo_start, a, demo.control_dt)
        for r in range(a.shape[0] + 1):
            s = ns(t0 + r * demo.control_dt)
            put("tf", tf_msg(fr["world"], fr["ee"], path[r], s), s)
            if r == a.shape[0]:
                break
            if twist_topic:
                put("twist", TwS(header=Header(stamp=_stamp(ts, s), frame_id=fr["ee"]),
                                 twist=Tw(linear=V3(x=a[r, 0], y=a[r, 1], z=a[r, 2]),
                                          angular=V3(x=a[r, 3], y=a[r, 4], z=a[r, 5]))), s)
            put("gripper", F32(data=float(a[r, 6])), s)
    return out


class _TfTree:
    """/tf + /tf_static samples: ``lookup(world, frame, t_ns, tol_ns)`` composes the chain frame -> ... ->
    world, each edge taken from its sample nearest in time (static edges at any time); None if an edge has
    no sample within the tolerance. A missing link (the chain does not reach ``world``) or a frame with two
    parents raises ``RecordingError``."""

    def __init__(self, where: str):
        self.where = where
        self.parent: dict[str, str] = {}
        self.static: dict[str, np.ndarray] = {}
        self.samples: dict[str, list] = {}

    def add(self, parent: str, child: str, T: np.ndarray, t_ns: int, static: bool):
        if self.parent.setdefault(child, parent) != parent:
            raise RecordingError(f"{self.where}: tf frame {child!r} has two parents ({self.parent[child]!r} and "
                                 f"{parent!r}): expected a tree")
        if static:
            self.static[child] = T
        else:
            self.samples.setdefault(child, []).append((t_ns, T))

    def chain(self, world: str, frame: str) -> list[str]:
        out, f = [], frame
        while f != world:
            if f not in self.parent:
                known = sorted(set(self.parent) | set(self.parent.values()))
                path = " -> ".join([frame, *[self.parent[x] for x in out]]) if out else frame
                raise RecordingError(f"{self.where}: broken tf chain {path} -> ? : no transform from {f!r} towards "
                                     f"{world!r} on /tf or /tf_static (frames: {known[:12]})")
            out.append(f)
            f = self.parent[f]
            if len(out) > 64:
                raise RecordingError(f"{self.where}: tf chain from {frame!r} loops")
        return out

    def finish(self):
        self.times = {c: np.array([t for t, _ in s], np.int64) for c, s in self.samples.items()}
        for c, s in self.samples.items():
            order = np.argsort(self.times[c], kind="stable")
            self.times[c] = self.times[c][order]
            self.samples[c] = [s[i][1] for i in order]

    def lookup(self, world: str, frame: str, t_ns: int, tol_ns: int):
        T = np.eye(4)
        for f in self.chain(world, frame):
            if f in self.static:
                E = self.static[f]
            else:
                tt = self.times[f]
                j = int(np.clip(np.searchsorted(tt, t_ns), 1, len(tt) - 1)) if len(tt) > 1 else 0
                if len(tt) > 1 and abs(tt[j - 1] - t_ns) <= abs(tt[j] - t_ns):
                    j -= 1
                if abs(int(tt[j]) - t_ns) > tol_ns:
                    return None
                E = self.samples[f][j]
            T = E @ T
        return T


def read_rosbag(path: str | Path, *, topics: dict | None = None, frames: dict | None = None,
                tolerance: float = DEFAULT_TOLERANCE, twist: str | None = None) -> Recording:
    """Read a ROS 2 bag folder (or its .mcap / .db3 file's folder) into a ``Recording``, checked.

    topics: overrides of ``ROS_TOPICS`` (depth, info, twist, gripper; meta is optional); frames: overrides of
    ``ROS_FRAMES`` (world, camera = the depth optical frame, ee). Times: header stamps (the gripper's
    Float32 has none: its bag record time). ``tolerance`` (s): a depth frame needs the camera chain within it.
    twist: ``'topic'`` requires the twist topic, ``'poses'`` ignores it, None reads it when the bag has it
    (``Recording.twists`` is then empty without it). A CameraInfo with nonzero distortion (``DISTORTION_MODELS``)
    has its depth images undistorted (``undistort_depth``) onto the pinhole camera P (K where P is unset); the
    ``Recording``'s intrinsics are then P's."""
    if twist not in (None, *TWIST_SOURCES):
        raise RecordingError(f"{path}: twist={twist!r}: expected 'topic', 'poses' or None")
    Reader, _, _, ts = _rosbags()
    tp, fr = {**ROS_TOPICS, **(topics or {})}, {**ROS_FRAMES, **(frames or {})}
    path = Path(path)
    if path.is_file():
        path = path.parent
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such bag")
    src = str(path)
    try:
        reader = Reader(path)
        reader.open()
    except Exception as e:  # noqa: BLE001 - rosbags raises its own ReaderError / yaml errors
        raise RecordingError(f"{src}: not a readable ROS 2 bag ({type(e).__name__}: {str(e)[:200]})") from e
    try:
        by_topic = {c.topic: c for c in reader.connections}
        expect = {"depth": ("sensor_msgs/msg/Image",), "info": ("sensor_msgs/msg/CameraInfo",),
                  "twist": ("geometry_msgs/msg/TwistStamped",), "gripper": ("std_msgs/msg/Float32",
                                                                            "std_msgs/msg/Float64")}
        if twist == "poses" or (twist is None and tp["twist"] not in by_topic):
            del expect["twist"]                       # twists from the EE poses (recording_to_demo)
        for key, types in expect.items():
            c = by_topic.get(tp[key])
            if c is None:
                raise RecordingError(f"{src}: missing topic {tp[key]!r} ({key}); the bag has {sorted(by_topic)}")
            if c.msgtype not in types:
                raise RecordingError(f"{src}: topic {tp[key]!r} is {c.msgtype}: expected {' or '.join(types)}")
        if "/tf" not in by_topic and "/tf_static" not in by_topic:
            raise RecordingError(f"{src}: missing topic '/tf' (and '/tf_static'): no camera or end-effector poses")
        tree = _TfTree(src)
        depth_ns, depth_imgs, info, twist_ns, twists, grip_ns, grips, meta = [], [], None, [], [], [], [], {}
        conns = [c for c in reader.connections if c.topic in {tp[k] for k in expect} | {"/tf", "/tf_static", tp["meta"]}]
        first_ns = None
        for conn, t_rec, raw in reader.messages(connections=conns):
            msg = ts.deserialize_cdr(raw, conn.msgtype)
            topic = conn.topic
            stamp = (msg.header.stamp.sec * _NS + msg.header.stamp.nanosec) if hasattr(msg, "header") else t_rec
            first_ns = stamp if first_ns is None else min(first_ns, stamp)
            if topic in ("/tf", "/tf_static"):
                for x in msg.transforms:
                    tr, q = x.transform.translation, x.transform.rotation
                    T = _pose((tr.x, tr.y, tr.z), (q.x, q.y, q.z, q.w), f"{src}: {topic} {x.header.frame_id!r} -> "
                              f"{x.child_frame_id!r}")
                    tree.add(x.header.frame_id.lstrip("/"), x.child_frame_id.lstrip("/"), T,
                             x.header.stamp.sec * _NS + x.header.stamp.nanosec, topic == "/tf_static")
            elif topic == tp["depth"]:
                depth_ns.append(stamp)
                depth_imgs.append(_decode_depth(msg, f"{src}: topic {topic!r} message {len(depth_imgs)}"))
            elif topic == tp["info"]:
                k = _camera_info(msg, f"{src}: topic {topic!r}")
                if info is None:
                    info = k
                elif k != info:
                    raise RecordingError(f"{src}: topic {topic!r}: the intrinsics change during the recording "
                                         f"({info} then {k}): expected one camera calibration")
            elif topic == tp["twist"] and "twist" in expect:
                fid = msg.header.frame_id.lstrip("/")
                if fid != fr["ee"]:
                    raise RecordingError(f"{src}: topic {topic!r}: twist in frame {fid!r}: expected the end-effector "
                                         f"frame {fr['ee']!r} (pass frames={{'ee': ...}})")
                v, w_ = msg.twist.linear, msg.twist.angular
                twist_ns.append(stamp)
                twists.append((v.x, v.y, v.z, w_.x, w_.y, w_.z))
            elif topic == tp["gripper"]:
                grip_ns.append(t_rec)
                grips.append(float(msg.data))
            elif topic == tp["meta"]:
                try:
                    meta = json.loads(msg.data)
                except ValueError as e:
                    raise RecordingError(f"{src}: topic {topic!r}: not JSON ({e})") from e
    finally:
        reader.close()
    if not depth_imgs:
        raise RecordingError(f"{src}: topic {tp['depth']!r} holds no message")
    if info is None:
        raise RecordingError(f"{src}: topic {tp['info']!r} holds no message")
    encs = {e for _, e in depth_imgs}
    shapes = {im.shape for im, _ in depth_imgs}
    size = (info.intrinsics.height, info.intrinsics.width)
    if shapes != {size}:
        raise RecordingError(f"{src}: topic {tp['depth']!r}: images of {sorted(shapes)} pixels, the camera info "
                             f"says {size[0]}x{size[1]} (rows x cols)")
    depths = np.stack([im for im, _ in depth_imgs]).astype(np.float32)
    _check_depth_unit(depths, f"{src}: topic {tp['depth']!r}", "mm (16UC1)" if encs == {"16UC1"} else "m (32FC1)")
    if info.D:
        depths = undistort_depth(depths, info.K, info.D, info.model, new_K=info.new_K,
                                 where=f"{src}: topic {tp['info']!r}")
    tree.finish()
    tol_ns = int(round(tolerance * _NS))
    tree.chain(fr["world"], fr["camera"])  # structural errors once, before the per-frame lookups
    tree.chain(fr["world"], fr["ee"])
    T_cam = np.stack([_or_nan(tree.lookup(fr["world"], fr["camera"], s, tol_ns)) for s in depth_ns])
    ee_ns = sorted({int(t) for c in tree.chain(fr["world"], fr["ee"]) for t in tree.times.get(c, [])})
    ee_ns = ee_ns or [first_ns]  # a fully static chain: one pose, at the recording's start
    ee_poses = [(s, T) for s in ee_ns if (T := tree.lookup(fr["world"], fr["ee"], s, tol_ns)) is not None]
    rel = lambda x: (np.asarray(x, np.int64) - first_ns) / _NS  # noqa: E731
    return Recording(rel(depth_ns), depths, T_cam, info.intrinsics, rel([s for s, _ in ee_poses]),
                     np.array([T for _, T in ee_poses]).reshape(-1, 4, 4), rel(twist_ns),
                     np.array(twists, np.float64).reshape(-1, 6), rel(grip_ns), np.array(grips, np.float64),
                     meta, src)


def _or_nan(T):
    return np.full((4, 4), np.nan) if T is None else T


def _decode_depth(msg, where: str):
    """sensor_msgs/Image -> (float32 [H, W] depth in m, encoding)."""
    enc = msg.encoding
    dt = {"16UC1": np.uint16, "mono16": np.uint16, "32FC1": np.float32}.get(enc)
    if dt is None:
        raise RecordingError(f"{where}: unknown depth encoding {enc!r}: expected '16UC1' (mm) or '32FC1' (m)")
    dt = np.dtype(dt).newbyteorder(">" if msg.is_bigendian else "<")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, np.uint8)
    if step < w * dt.itemsize or data.size != step * h:
        raise RecordingError(f"{where}: {data.size} bytes with step {step} for {w}x{h} {enc}: expected "
                             f"step >= {w * dt.itemsize} and step * height bytes")
    img = data.reshape(h, step)[:, :w * dt.itemsize].copy().view(dt).reshape(h, w)
    if enc == "32FC1":
        return img.astype(np.float32), "32FC1"
    return (img.astype(np.float64) * 1e-3).astype(np.float32), "16UC1"   # the float32 nearest mm / 1000


class _Calibration(NamedTuple):
    """A CameraInfo: ``intrinsics`` of the depth images arj gets (after undistortion), the lens ``model``, its
    coefficients ``D`` (empty: none, or all zero), ``K`` and the pinhole camera ``new_K`` undistorted onto."""

    intrinsics: Intrinsics
    model: str
    D: tuple
    K: tuple
    new_K: tuple


def _camera_info(msg, where: str) -> _Calibration:
    d = np.asarray(msg.d, np.float64).ravel()
    k = np.asarray(msg.k, np.float64).ravel()
    if k.size != 9 or not (k[0] > 0 and k[4] > 0) or not (msg.width > 0 and msg.height > 0) \
            or not np.all(np.isfinite(k)):
        raise RecordingError(f"{where}: K = {k.tolist()}, {msg.width}x{msg.height}: expected fx, fy > 0 and a size")
    model, size = str(msg.distortion_model), (int(msg.width), int(msg.height))
    if not (d.size and np.any(d != 0)):
        return _Calibration(Intrinsics(float(k[0]), float(k[4]), float(k[2]), float(k[5]), *size), model, (),
                            tuple(k), tuple(k))
    check_distortion(model, d, where)
    r = np.asarray(msg.r, np.float64).ravel()
    if r.size == 9 and np.any(r != 0) and not np.allclose(r.reshape(3, 3), np.eye(3), atol=1e-9):
        raise RecordingError(f"{where}: rectification rotation R = {r.tolist()}: expected the identity (a "
                             "stereo-rectified frame is not the depth camera's optical frame on /tf)")
    p = np.asarray(msg.p, np.float64).ravel()
    new_k = (np.array([p[0], p[1], p[2], p[4], p[5], p[6], 0.0, 0.0, 1.0]) if p.size == 12 and p[0] > 0 and p[5] > 0
             and np.all(np.isfinite(p)) else k)
    return _Calibration(Intrinsics(float(new_k[0]), float(new_k[4]), float(new_k[2]), float(new_k[5]), *size),
                        model, tuple(d), tuple(k), tuple(new_k))


def import_rosbag(path: str | Path, *, topics: dict | None = None, frames: dict | None = None,
                  tolerance: float = DEFAULT_TOLERANCE, twist: str | None = None,
                  **options) -> tuple[Demo, ImportReport]:
    """A ROS 2 bag -> ``(Demo, ImportReport)``: ``read_rosbag`` then ``recording_to_demo(**options)``.
    twist: ``'topic'`` (the TwistStamped topic, required), ``'poses'`` (differentiate the world -> EE tf at the
    control period), None (the topic when the bag has it, else the poses; ``ImportReport.twist`` says which)."""
    return recording_to_demo(read_rosbag(path, topics=topics, frames=frames, tolerance=tolerance, twist=twist),
                             tolerance=tolerance, twist=twist, **options)


# --------------------------------------------------------------------------------------------------- dispatch

FORMATS = {"folder": (import_folder, export_folder), "rosbag": (import_rosbag, export_rosbag),
           "lerobot": (import_lerobot, export_lerobot)}


def import_recording(fmt: str, src: str | Path, **options) -> tuple[Demo, ImportReport]:
    """``FORMATS[fmt]``'s importer (``'folder'``, ``'rosbag'``, ``'lerobot'``)."""
    if fmt not in FORMATS:
        raise ValueError(f"format {fmt!r}: expected one of {sorted(FORMATS)}")
    return FORMATS[fmt][0](src, **options)


def export_recording(fmt: str, demo: Demo, out: str | Path, **options) -> Path:
    """``FORMATS[fmt]``'s exporter (``'folder'``, ``'rosbag'``, ``'lerobot'``)."""
    if fmt not in FORMATS:
        raise ValueError(f"format {fmt!r}: expected one of {sorted(FORMATS)}")
    return FORMATS[fmt][1](demo, out, **options)
