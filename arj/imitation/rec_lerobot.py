"""Layer 3: demonstrations in and out of LeRobot datasets (format v3.0), read and written with pyarrow alone.

The optional extra ``arj[lerobot]`` is just pyarrow; the ``lerobot`` package itself (torch, torchvision,
datasets, ...) is not needed. The layout (LeRobot's ``CODEBASE_VERSION = "v3.0"``, its
``lerobot/datasets/utils.py`` path templates; see ``docs/recordings.md``):

* ``meta/info.json``: ``codebase_version``, ``fps`` (one frame rate for every row), ``features`` (name ->
  ``dtype``, ``shape``, ``names``, optional ``info``), ``data_path`` / ``video_path`` templates,
  ``total_episodes``, ...;
* ``meta/episodes/chunk-XXX/file-XXX.parquet``: one row per episode -- ``episode_index``, ``length``,
  ``data/chunk_index``, ``data/file_index``, ``dataset_from_index``, ``dataset_to_index``, ``tasks``, ...;
* ``data/chunk-XXX/file-XXX.parquet``: one row per frame -- every non-video feature plus ``timestamp``
  (float32 s from the episode's start), ``frame_index``, ``episode_index``, ``index``, ``task_index``. An
  ``image`` feature is a struct ``{bytes, path}`` holding the encoded PNG (what LeRobot embeds);
* ``videos/<key>/chunk-XXX/file-XXX.mp4``: ``video`` features (never read: arj uses depth only, and a depth
  video is refused -- an 8-bit video cannot hold millimetre depth, LeRobot's 12-bit depth videos are
  log-quantised and lossy);
* ``meta/tasks.parquet``, ``meta/stats.json``; and arj's own ``meta/arj_demo.json`` (``ARJ_META``: task,
  control_dt, spec, gripper_box, object_threshold, and where the interaction starts).

LeRobot has no standard depth, camera pose or velocity feature, so which features hold what is a mapping
(``LEROBOT_MAPPING``, overridden by a dict or a TOML file): depth (an image feature of 16-bit PNGs in mm, or a
numeric [H, W] array feature: integers in mm, floats in m), the camera pose T_world_cam and the EE pose
T_world_ee (``[7]`` x y z qx qy qz qw, or ``[16]`` / ``[4, 4]`` row-major matrices), the intrinsics (a ``[4]``
feature fx fy cx cy, or four numbers), the EE-frame twist (a 6-wide slice; optional: without it the twists
are differentiated from the EE poses) and the gripper command (one column). A selector is a feature name,
optionally with ``[i]`` or ``[i:j]`` for columns of a 1-D feature (``action[0:6]``). NaN in a row means "no
value" (a pose-less frame is dropped and counted, like a bag frame without tf).

Reading executes no code from the files: JSON, parquet through pyarrow >= 14.0.1 (which no longer unpickles
``arrow.py_extension_type`` columns), PNG through OpenCV; sizes are checked from the JSON file sizes and the
parquet footers before anything big is read (``MAX_READ_BYTES``, ``MAX_DEPTH_BYTES``).
"""
from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

from arj.geometry import Intrinsics
from arj.imitation.demo import Demo
from arj.imitation.rec_common import (DEFAULT_TOLERANCE, TWIST_SOURCES, ImportReport, Recording, RecordingError,
                                      _check_depth_unit, _demo_meta, _depth_mm, _increasing, _pose, _rot_to_quat,
                                      integrate_twists, recording_to_demo)
from arj.io import atomic_write_bytes, atomic_write_json

__all__ = ["read_lerobot", "import_lerobot", "export_lerobot", "load_mapping", "LEROBOT_MAPPING",
           "LEROBOT_VERSION", "ARJ_META", "ARJ_META_FORMAT", "MAX_DEPTH_BYTES", "MAX_READ_BYTES"]

LEROBOT_VERSION = "v3.0"
DEFAULT_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_DIR = "meta/episodes"
ARJ_META = "meta/arj_demo.json"
ARJ_META_FORMAT = "arj.lerobot.demo"
ARJ_META_VERSION = 1
# which feature holds what: the defaults are what export_lerobot writes
LEROBOT_MAPPING = {
    "depth": "observation.images.depth",          # image (16-bit PNG, mm) or numeric [H, W] array feature
    "depth_unit": "",                            # '' = by dtype (integers: mm, floats: m), else 'mm' / 'm'
    "camera_pose": "observation.camera_pose",     # T_world_cam, camera(optical)-to-world
    "intrinsics": "observation.camera_intrinsics",  # fx fy cx cy (px), or a list of 4 numbers
    "ee_pose": "observation.ee_pose",             # T_world_ee
    "twist": "action[0:6]",                       # vx vy vz (m/s) wx wy wz (rad/s), EE frame; '' = none
    "gripper": "action[6]",                       # command in [0, 1]
}
_DEFAULT_NAMES = {"twist": ["vx", "vy", "vz", "wx", "wy", "wz"], "gripper": ["gripper"]}
_POSE_NAMES = ["x", "y", "z", "qx", "qy", "qz", "qw"]
_QUAT = ("qx", "qy", "qz", "qw")
MAX_JSON_BYTES = 64 << 20    # info.json / arj_demo.json / a mapping file larger than this is refused unread
MAX_READ_BYTES = 1 << 30     # uncompressed bytes of the columns read from one parquet row group / episode table
MAX_DEPTH_BYTES = 2 << 30    # float32 bytes of the decoded scan depth
_NUMERIC = {"float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64"}
_SELECTOR = re.compile(r"^(?P<name>[^\[\]]+?)(?:\[(?P<a>\d+)(?::(?P<b>\d+))?\])?$")


def _pyarrow():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as e:  # pragma: no cover - depends on the install
        raise RecordingError("LeRobot datasets need the optional package pyarrow: pip install 'arj[lerobot]'") from e
    return pa, pq


def _parquet(path: Path):
    """A ``pyarrow.parquet.ParquetFile`` (only its footer is read), or ``RecordingError`` naming the file."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        return pq.ParquetFile(path)
    except (pa.ArrowException, OSError) as e:
        raise RecordingError(f"{path}: not a readable parquet file ({type(e).__name__}: {str(e)[:200]})") from e


def _read_json(path: Path, what: str):
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing ({what})")
    size = path.stat().st_size
    if size > MAX_JSON_BYTES:
        raise RecordingError(f"{path}: {size} bytes: expected at most {MAX_JSON_BYTES} for {what}")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as e:
        raise RecordingError(f"{path}: not valid JSON ({e})") from e


def _inside(root: Path, rel: str, where: str) -> Path:
    """root / rel, refused if it leaves root (a crafted template or image path)."""
    p = (root / rel).resolve()
    if p != root.resolve() and root.resolve() not in p.parents:
        raise RecordingError(f"{where}: path {rel!r} leaves the dataset folder {root}")
    return p


# --------------------------------------------------------------------------------------------------- mapping

def load_mapping(mapping=None) -> dict:
    """The feature mapping: ``LEROBOT_MAPPING`` updated by ``mapping`` -- None, a dict, or the path of a TOML
    file with the same keys (``depth``, ``depth_unit``, ``camera_pose``, ``intrinsics``, ``ee_pose``,
    ``twist``, ``gripper``; strings, ``intrinsics`` may be 4 numbers fx fy cx cy in px, ``twist = ""`` = no
    velocity feature). Returns a new dict with ``'_given'``: the keys the caller set. Unknown keys and wrong
    types raise ``RecordingError`` naming the file / key."""
    where = "mapping"
    if mapping is None:
        given = {}
    elif isinstance(mapping, dict):
        given = dict(mapping)
    elif isinstance(mapping, (str, Path)):
        import tomllib

        p = Path(mapping)
        where = str(p)
        if not p.is_file():
            raise FileNotFoundError(f"{p}: no such mapping file (TOML)")
        if p.stat().st_size > MAX_JSON_BYTES:
            raise RecordingError(f"{p}: too large for a mapping file")
        try:
            given = tomllib.loads(p.read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
            raise RecordingError(f"{p}: not valid TOML ({e})") from e
    else:
        raise RecordingError(f"mapping={mapping!r}: expected None, a dict or a TOML file path")
    unknown = sorted(set(given) - set(LEROBOT_MAPPING))
    if unknown:
        raise RecordingError(f"{where}: unknown key(s) {unknown}: expected some of {sorted(LEROBOT_MAPPING)}")
    for k, v in given.items():
        if v is None and k in ("twist", "depth_unit"):
            given[k] = ""
        elif k == "intrinsics" and isinstance(v, (list, tuple)):
            if len(v) != 4 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v) \
                    or not (v[0] > 0 and v[1] > 0):
                raise RecordingError(f"{where}: intrinsics = {v!r}: expected a feature name or 4 numbers fx, fy "
                                     "(> 0), cx, cy in px")
        elif not isinstance(v, str) or (not v and k not in ("twist", "depth_unit")):
            raise RecordingError(f"{where}: {k} = {v!r}: expected a feature selector (a non-empty string)")
        elif k == "depth_unit" and v not in ("", "mm", "m"):
            raise RecordingError(f"{where}: depth_unit = {v!r}: expected 'mm', 'm' or '' (by dtype)")
    return {**LEROBOT_MAPPING, **given, "_given": set(given)}


def _selector(sel: str, key: str, features: dict, where: str) -> tuple[str, dict, slice | None]:
    """(feature name, its info.json entry, column slice or None) of a mapping selector; refused when the
    feature is missing or the slice does not fit a 1-D feature."""
    m = _SELECTOR.match(sel)
    if not m:
        raise RecordingError(f"{where}: mapping {key} = {sel!r}: expected NAME, NAME[i] or NAME[i:j]")
    name = m["name"]
    if name not in features:
        raise RecordingError(f"{where}: missing feature {name!r} (mapping key {key!r}); the dataset has "
                             f"{sorted(features)[:30]}")
    ft = features[name]
    shape = ft.get("shape") if isinstance(ft, dict) else None
    if not isinstance(ft, dict) or not isinstance(ft.get("dtype"), str) or not isinstance(shape, (list, tuple)) \
            or not shape or not all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in shape):
        raise RecordingError(f"{where}: feature {name!r}: {str(ft)[:120]}: expected a 'dtype' string and a 'shape' "
                             "list of positive integers")
    if m["a"] is None:
        return name, ft, None
    shape = list(ft["shape"])
    a = int(m["a"])
    b = int(m["b"]) if m["b"] is not None else a + 1
    if len(shape) != 1 or not a < b <= shape[0]:
        raise RecordingError(f"{where}: mapping {key} = {sel!r}: feature {name!r} has shape {shape}: expected a "
                             f"1-D feature with columns {a}..{b - 1}")
    return name, ft, slice(a, b)


def _width(ft: dict, sl: slice | None) -> int:
    return (sl.stop - sl.start) if sl is not None else int(np.prod(ft["shape"]))


# --------------------------------------------------------------------------------------------- arrow columns

def _leaf_ranges(schema) -> dict:
    """Top-level field name -> range of its parquet leaf columns (for size checks before reading)."""
    import pyarrow as pa

    def leaves(t) -> int:
        if pa.types.is_struct(t):
            return sum(leaves(t.field(i).type) for i in range(t.num_fields))
        if pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t):
            return leaves(t.value_type)
        if pa.types.is_map(t):
            return leaves(t.key_type) + leaves(t.item_type)
        if isinstance(t, pa.ExtensionType):
            return leaves(t.storage_type)
        return 1

    out, j = {}, 0
    for f in schema:
        n = leaves(f.type)
        out[f.name] = range(j, j + n)
        j += n
    return out


def _column_bytes(md, groups, leaf_range) -> int:
    return sum(md.row_group(g).column(j).total_uncompressed_size for g in groups for j in leaf_range)


def _numeric(col, shape: list, where: str) -> np.ndarray:
    """An arrow column of rows holding ``shape`` numbers (nested lists or a scalar column) -> float64
    [rows, prod(shape)]; nulls and rows of another shape are refused."""
    import pyarrow as pa

    arr = col.combine_chunks() if hasattr(col, "combine_chunks") else col
    if isinstance(arr.type, pa.ExtensionType):
        arr = arr.storage
    n = len(arr)
    for level, size in enumerate(shape):
        t = arr.type
        if not (pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t)):
            if level == 0 and list(shape) == [1]:
                break                                  # a (1,) feature is a plain value column
            raise RecordingError(f"{where}: column type {col.type}: expected {len(shape)} nested list level(s) "
                                 f"for shape {list(shape)}")
        if arr.null_count:
            raise RecordingError(f"{where}: {arr.null_count} null value(s): expected shape {list(shape)} in every row")
        lengths = (np.full(len(arr), t.list_size) if pa.types.is_fixed_size_list(t)
                   else np.asarray(arr.value_lengths()))
        if lengths.size and not np.all(lengths == size):
            k = int(np.argmax(lengths != size))
            raise RecordingError(f"{where}: a row has {int(lengths[k])} values at level {level}: expected shape "
                                 f"{list(shape)}")
        arr = arr.flatten()
    if arr.null_count:
        raise RecordingError(f"{where}: {arr.null_count} null value(s)")
    if not (pa.types.is_integer(arr.type) or pa.types.is_floating(arr.type)):
        raise RecordingError(f"{where}: values of type {arr.type}: expected numbers")
    w = int(np.prod(shape))
    vals = np.asarray(arr.to_numpy(zero_copy_only=False), np.float64)
    if vals.size != n * w:
        raise RecordingError(f"{where}: {vals.size} values in {n} rows: expected shape {list(shape)} per row")
    return vals.reshape(n, w)


def _pose_layout(ft: dict, sl: slice | None) -> tuple[list, list | None]:
    """(shape, names) of a pose selector: the feature's, or [width] and the sliced names."""
    names = ft.get("names")
    if sl is None:
        return list(ft["shape"]), names
    return [sl.stop - sl.start], (names[sl] if isinstance(names, list) else None)


def _poses(vals: np.ndarray, shape: list, names, where: str) -> np.ndarray:
    """float64 [n, 7 or 16] -> [n, 4, 4] (NaN rows: no pose); checked unit quaternions / rigid matrices."""
    out = np.full((len(vals), 4, 4), np.nan)
    ok = np.all(np.isfinite(vals), axis=1)
    if shape == [7]:
        order = [3, 4, 5, 6]
        if isinstance(names, list) and len(names) == 7 and set(names[3:]) == set(_QUAT):
            order = [names.index(q) for q in _QUAT]
        for i in np.nonzero(ok)[0]:
            out[i] = _pose(vals[i, :3], vals[i, order], f"{where} row {i}")
        return out
    if shape in ([16], [4, 4]):
        T = vals.reshape(-1, 4, 4)
        for i in np.nonzero(ok)[0]:
            R = T[i, :3, :3]
            if not (np.allclose(T[i, 3], [0, 0, 0, 1], atol=1e-6) and np.allclose(R @ R.T, np.eye(3), atol=1e-3)
                    and np.linalg.det(R) > 0):
                raise RecordingError(f"{where} row {i}: {T[i].tolist()}: expected a rigid 4x4 transform")
            out[i] = T[i]
        return out
    raise RecordingError(f"{where}: shape {shape}: expected [7] (x, y, z, qx, qy, qz, qw), [16] or [4, 4] "
                         "(a row-major 4x4 transform)")


def _decode_image(cell, root: Path, where: str) -> np.ndarray:
    """One ``image`` cell {bytes, path} -> the decoded array (cv2.IMREAD_UNCHANGED)."""
    import cv2

    if cell is None:
        raise RecordingError(f"{where}: null image")
    data = cell.get("bytes")
    if data is None:
        rel = cell.get("path")
        if not rel:
            raise RecordingError(f"{where}: image with neither bytes nor path")
        p = _inside(root, rel, where)
        if not p.is_file():
            raise FileNotFoundError(f"{p}: missing ({where})")
        if p.stat().st_size > MAX_READ_BYTES:
            raise RecordingError(f"{p}: too large for one depth image")
        data = p.read_bytes()
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise RecordingError(f"{where}: {len(data)} bytes OpenCV cannot decode as an image")
    return img


# ---------------------------------------------------------------------------------------------------- reading

def read_lerobot(path: str | Path, *, episode: int = 0, mapping=None, interaction_start: float | None = None,
                 scan_frames: int | None = None, twist: str | None = None) -> Recording:
    """Read one episode of a LeRobot v3.0 dataset folder into a ``Recording``, checked.

    episode: the ``episode_index`` (default 0). mapping: see ``load_mapping``. The interaction start is decided
    here (LeRobot rows carry every feature, so only the depth of the rows before it is decoded):
    ``interaction_start`` (s from the episode's first frame), else what ``meta/arj_demo.json`` stored for this
    episode, else row N of ``scan_frames`` = N, else refused (``recording_to_demo`` then takes the first
    ``scan_frames`` of those rows as the scan). The ``Recording`` holds those rows' depth frames (float32 m) and
    camera poses, every row's finite EE pose / twist / gripper value, and ``meta`` (the stored task, spec, ...,
    ``interaction_start``, ``control_dt`` = stored, else 1 / fps). twist: ``'poses'`` skips the velocity
    feature, ``'topic'`` requires it, None reads it when the dataset has it."""
    pa, _ = _pyarrow()
    try:
        return _read_lerobot(Path(path), episode, mapping, interaction_start, scan_frames, twist)
    except FileNotFoundError:
        raise
    except (pa.ArrowException, OSError) as e:   # a column pyarrow cannot decode (the footers were read by _parquet)
        raise RecordingError(f"{path}: a parquet file pyarrow cannot read ({type(e).__name__}: {str(e)[:200]})") from e


def _read_lerobot(root: Path, episode, mapping, interaction_start, scan_frames, twist) -> Recording:
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such folder (expected a LeRobot dataset holding meta/info.json)")
    info_path = root / "meta" / "info.json"
    info = _read_json(info_path, "the LeRobot dataset's info")
    w = str(info_path)
    if not isinstance(info, dict):
        raise RecordingError(f"{w}: expected a JSON object")
    ver = info.get("codebase_version")
    if not (isinstance(ver, str) and re.fullmatch(r"v3\.\d+", ver)):
        raise RecordingError(f"{w}: codebase_version {ver!r}: expected {LEROBOT_VERSION!r} (a v2.x dataset: convert it "
                             "with LeRobot's convert_dataset_v21_to_v30 first)")
    fps = info.get("fps")
    if not isinstance(fps, (int, float)) or isinstance(fps, bool) or not 0 < fps <= 10000:
        raise RecordingError(f"{w}: fps {fps!r}: expected a frame rate in (0, 10000] Hz")
    features = info.get("features")
    if not isinstance(features, dict):
        raise RecordingError(f"{w}: missing 'features' object")
    if twist not in (None, *TWIST_SOURCES):
        raise RecordingError(f"{root}: twist={twist!r}: expected 'topic', 'poses' or None")
    if not (isinstance(episode, int) and not isinstance(episode, bool) and episode >= 0):
        raise RecordingError(f"{root}: episode={episode!r}: expected an episode index >= 0")
    mp = load_mapping(mapping)
    given = mp.pop("_given")

    # which features
    sel = {}
    for key in ("depth", "camera_pose", "ee_pose", "gripper"):
        sel[key] = _selector(mp[key], key, features, w)
    if isinstance(mp["intrinsics"], str):
        sel["intrinsics"] = _selector(mp["intrinsics"], "intrinsics", features, w)
    if twist != "poses" and mp["twist"]:
        name = _SELECTOR.match(mp["twist"])
        if twist == "topic" or "twist" in given or (name and name["name"] in features):
            sel["twist"] = _selector(mp["twist"], "twist", features, w)
    if twist == "topic" and "twist" not in sel:
        raise RecordingError(f"{w}: twist='topic' but the mapping names no velocity feature (twist = '')")
    widths = {"twist": 6, "gripper": 1, "intrinsics": 4}
    for key, (name, ft, sl) in sel.items():
        if key == "depth":
            continue
        if ft["dtype"] not in _NUMERIC:
            raise RecordingError(f"{w}: feature {name!r} ({key}) has dtype {ft['dtype']!r}: expected numbers")
        if key in ("camera_pose", "ee_pose") and _pose_layout(ft, sl)[0] not in ([7], [16], [4, 4]):
            raise RecordingError(f"{w}: feature {name!r} ({key}) has shape {_pose_layout(ft, sl)[0]}: expected [7] "
                                 "(x, y, z, qx, qy, qz, qw), [16] or [4, 4] (a row-major 4x4 transform)")
        if key in widths and _width(ft, sl) != widths[key]:
            raise RecordingError(f"{w}: feature {name!r} ({key}) has shape {list(ft['shape'])}"
                                 f"{'' if sl is None else f' sliced [{sl.start}:{sl.stop}]'}: expected "
                                 f"{widths[key]} values per row")
        names = ft.get("names")
        if key in _DEFAULT_NAMES and key not in given and isinstance(names, list) and [len(names)] == list(ft["shape"]):
            got = names[sl] if sl is not None else names
            if got != _DEFAULT_NAMES[key]:
                raise RecordingError(f"{w}: feature {name!r} names {got} for the default mapping {key} = "
                                     f"{mp[key]!r}: expected {_DEFAULT_NAMES[key]} (pass a mapping for this dataset, "
                                     "or twist='poses')")
    dname, dft, _ = sel["depth"]
    if dft["dtype"] == "video":
        vi = dft.get("info") or {}
        fmt = ", ".join(f"{k} {vi[k]!r}" for k in ("video.codec", "video.pix_fmt") if k in vi)
        raise RecordingError(f"{w}: feature {dname!r} (depth) is a video{f' ({fmt})' if fmt else ''}: depth in a "
                             "lossy video cannot be read back in millimetres (an 8-bit video holds 256 levels per "
                             "pixel; LeRobot's 12-bit depth videos are log-quantised and lossy-compressed); store "
                             "the depth as an image feature (16-bit PNG, mm) or a float32 array feature (m)")
    dshape = [int(x) for x in dft["shape"]]
    if dft["dtype"] == "image":
        names = dft.get("names") or []
        chw = len(dshape) == 3 and isinstance(names, list) and names[:1] in (["channels"], ["channel"])
        hwc = dshape[1:] if chw else dshape[:2]
        channels = dshape[0] if chw else (dshape[2] if len(dshape) == 3 else 1)
        if len(dshape) not in (2, 3) or channels != 1:
            raise RecordingError(f"{w}: feature {dname!r} (depth) has shape {dshape}: expected a single-channel "
                                 "image [height, width, 1]")
        H, W = hwc
    elif dft["dtype"] in _NUMERIC:
        sq = [x for x in dshape if x != 1] if len(dshape) == 3 else dshape
        if len(sq) != 2:
            raise RecordingError(f"{w}: feature {dname!r} (depth) has shape {dshape}: expected [height, width] "
                                 "(or with a channel axis of 1)")
        H, W = sq
    else:
        raise RecordingError(f"{w}: feature {dname!r} (depth) has dtype {dft['dtype']!r}: expected 'image' (16-bit "
                             "PNG) or a numeric array")

    # the episode
    ep_files = sorted((root / EPISODES_DIR).glob("chunk-*/file-*.parquet"))
    if not ep_files:
        raise FileNotFoundError(f"{root / EPISODES_DIR}: no chunk-XXX/file-XXX.parquet (the episode metadata)")
    ep_row, known = None, []
    want = ["episode_index", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
            "dataset_to_index"]
    for f in ep_files:
        pf = _parquet(f)
        names = set(pf.schema_arrow.names)
        for c in ("episode_index", "data/chunk_index", "data/file_index"):
            if c not in names:
                raise RecordingError(f"{f}: no column {c!r}: expected LeRobot v3.0 episode metadata")
        cols = [c for c in want if c in names]
        lr = _leaf_ranges(pf.schema_arrow)
        if _column_bytes(pf.metadata, range(pf.num_row_groups), [j for c in cols for j in lr[c]]) > MAX_READ_BYTES:
            raise RecordingError(f"{f}: episode metadata larger than {MAX_READ_BYTES} bytes")
        t = pf.read(columns=cols).to_pydict()
        known += t["episode_index"]
        for i, e in enumerate(t["episode_index"]):
            if e == episode:
                ep_row = {c: t[c][i] for c in cols}
                ep_file = f
    if ep_row is None:
        total = info.get("total_episodes")
        raise RecordingError(f"{root}: episode {episode} out of range: {EPISODES_DIR} lists {len(known)} episode(s)"
                             f" (indices {min(known) if known else '-'}..{max(known) if known else '-'}; info.json "
                             f"total_episodes {total!r}): expected one of them")
    tmpl = info.get("data_path") or DEFAULT_DATA_PATH
    try:
        rel = str(tmpl).format(chunk_index=int(ep_row["data/chunk_index"]), file_index=int(ep_row["data/file_index"]),
                               episode_index=episode)
    except (KeyError, IndexError, ValueError, TypeError) as e:
        raise RecordingError(f"{w}: data_path {tmpl!r}: expected a template with {{chunk_index}} and "
                             f"{{file_index}} ({e})") from e
    data_file = _inside(root, rel, w)
    if not data_file.is_file():
        raise FileNotFoundError(f"{data_file}: missing (episode {episode}'s data, {ep_file})")
    dw = f"{data_file}"
    pf = _parquet(data_file)
    cols = set(pf.schema_arrow.names)
    small = ["episode_index", "timestamp"] + (["index"] if "index" in cols else [])
    small += sorted({name for key, (name, _, _) in sel.items() if key != "depth"} - set(small))
    for c in small + [dname]:
        if c not in cols:
            raise RecordingError(f"{dw}: no column {c!r} (feature in info.json): the data file lacks it")
    lr = _leaf_ranges(pf.schema_arrow)
    md = pf.metadata
    if _column_bytes(md, range(pf.num_row_groups), [j for c in small for j in lr[c]]) > MAX_READ_BYTES:
        raise RecordingError(f"{dw}: the numeric columns hold more than {MAX_READ_BYTES} bytes: too large to read")
    tab = pf.read(columns=small)
    ep_col = _numeric(tab.column("episode_index"), [1], f"{dw}: column 'episode_index'")[:, 0]
    rows = np.nonzero(ep_col == episode)[0]
    length = ep_row.get("length")
    if rows.size == 0 or (length is not None and rows.size != int(length)):
        raise RecordingError(f"{dw}: {rows.size} rows of episode {episode}: expected {length} ({ep_file})")
    if "index" in small and ep_row.get("dataset_from_index") is not None:
        idx = _numeric(tab.column("index"), [1], f"{dw}: column 'index'")[rows, 0]
        lo = int(ep_row["dataset_from_index"])
        if not np.array_equal(idx, np.arange(lo, lo + rows.size)):
            raise RecordingError(f"{dw}: episode {episode}'s rows have index {idx[:3].astype(int).tolist()}...: "
                                 f"expected {lo}..{lo + rows.size - 1} (dataset_from_index in {ep_file})")
    tab = tab.take(rows)
    ts = _numeric(tab.column("timestamp"), [1], f"{dw}: feature 'timestamp'")[:, 0]
    if not np.all(np.isfinite(ts)):
        raise RecordingError(f"{dw}: feature 'timestamp' of episode {episode}: non-finite values")
    _increasing(ts, f"{dw}: feature 'timestamp' (episode {episode})")
    t = ts - ts[0]

    def values(key):
        name, ft, sl = sel[key]
        v = _numeric(tab.column(name), list(ft["shape"]), f"{dw}: feature {name!r} ({key})")
        return v if sl is None else v[:, sl]

    T_cam = _poses(values("camera_pose"), *_pose_layout(*sel["camera_pose"][1:]),
                   f"{dw}: feature {sel['camera_pose'][0]!r} (camera_pose)")
    T_ee = _poses(values("ee_pose"), *_pose_layout(*sel["ee_pose"][1:]),
                  f"{dw}: feature {sel['ee_pose'][0]!r} (ee_pose)")
    grip = values("gripper")[:, 0]
    tw = values("twist") if "twist" in sel else np.zeros((0, 6))

    # arj's own metadata, the split
    meta_path = root / ARJ_META
    meta, stored = {}, None
    if meta_path.is_file():
        doc = _read_json(meta_path, "arj's demo metadata")
        if not (isinstance(doc, dict) and doc.get("format") == ARJ_META_FORMAT
                and doc.get("version") == ARJ_META_VERSION):
            raise RecordingError(f"{meta_path}: expected format {ARJ_META_FORMAT!r} version {ARJ_META_VERSION}")
        meta = {k: doc[k] for k in ("task", "control_dt", "spec", "gripper_box", "object_threshold") if k in doc}
        if doc.get("episode_index") == episode:
            stored = doc.get("scan_frames")
            if not (isinstance(stored, int) and not isinstance(stored, bool) and 1 <= stored < rows.size):
                raise RecordingError(f"{meta_path}: scan_frames {stored!r}: expected 1..{rows.size - 1} rows "
                                     f"(episode {episode} has {rows.size})")
    if interaction_start is not None:
        t0 = float(interaction_start)
    elif stored is not None:
        t0 = float(t[stored])
    elif scan_frames is not None:
        if not (isinstance(scan_frames, int) and 1 <= scan_frames < rows.size):
            raise RecordingError(f"{root}: scan_frames={scan_frames!r}: expected 1..{rows.size - 1} rows (episode "
                                 f"{episode} has {rows.size})")
        t0 = float(t[scan_frames])
    else:
        raise RecordingError(f"{root}: episode {episode}: no interaction start: pass interaction_start= (s from the "
                             f"episode's first frame) or scan_frames= (rows); the dataset has no {ARJ_META} for it")
    scan = np.nonzero(t < t0)[0]
    if scan.size == 0:
        raise RecordingError(f"{root}: empty scan segment: no row before the interaction start {t0:.6f} s")
    meta["interaction_start"] = t0
    meta.setdefault("control_dt", 1.0 / float(fps))

    # intrinsics (constant over the scan)
    if "intrinsics" in sel:
        k = values("intrinsics")[scan]
        kname = sel["intrinsics"][0]
        if not np.all(np.isfinite(k)):
            raise RecordingError(f"{dw}: feature {kname!r} (intrinsics): non-finite values in the scan rows")
        if np.any(np.abs(k - k[0]) > 1e-6 * np.maximum(1.0, np.abs(k[0]))):
            j = int(np.argmax(np.any(np.abs(k - k[0]) > 1e-6 * np.maximum(1.0, np.abs(k[0])), axis=1)))
            raise RecordingError(f"{dw}: feature {kname!r} (intrinsics) changes during the scan ({k[0].tolist()} "
                                 f"then {k[j].tolist()} at row {int(scan[j])}): expected one camera calibration")
        k = k[0]
    else:
        k = np.asarray(mp["intrinsics"], np.float64)
    if not (k[0] > 0 and k[1] > 0):
        raise RecordingError(f"{dw}: intrinsics {k.tolist()}: expected fx, fy > 0 (px)")
    intr = Intrinsics(float(k[0]), float(k[1]), float(k[2]), float(k[3]), int(W), int(H))

    # the scan's depth, row group by row group
    if scan.size * H * W * 4 > MAX_DEPTH_BYTES:
        raise RecordingError(f"{dw}: {scan.size} scan frames of {W}x{H} need {scan.size * H * W * 4} bytes as float32: "
                             f"expected at most {MAX_DEPTH_BYTES} (pass scan_frames= or interaction_start= earlier)")
    file_rows = rows[scan]
    starts = np.cumsum([0] + [md.row_group(g).num_rows for g in range(md.num_row_groups)])
    dwhere = f"{dw}: feature {dname!r} (depth)"
    depths, unit = [], mp["depth_unit"]
    for g in range(md.num_row_groups):
        local = file_rows[(file_rows >= starts[g]) & (file_rows < starts[g + 1])] - starts[g]
        if local.size == 0:
            continue
        if _column_bytes(md, [g], lr[dname]) > MAX_READ_BYTES:
            raise RecordingError(f"{dwhere}: row group {g} holds more than {MAX_READ_BYTES} bytes: too large to read")
        col = pf.read_row_group(g, columns=[dname]).column(dname).take(local)
        if dft["dtype"] == "image":
            for r, cell in zip(local, col.to_pylist()):
                at = f"{dwhere} row {int(r + starts[g])}"
                img = _decode_image(cell, root, at)
                if img.ndim == 3 and img.shape[2] == 1:
                    img = img[:, :, 0]
                if img.ndim != 2 or img.dtype not in (np.uint16, np.float32):
                    raise RecordingError(f"{at}: {img.dtype}{list(img.shape)} image: expected a single-channel 16-bit "
                                         "PNG (depth in mm; an 8-bit image cannot hold millimetre depth)")
                if img.shape != (H, W):
                    raise RecordingError(f"{at}: {img.shape[1]}x{img.shape[0]} pixels: expected {W}x{H} (the "
                                         "feature's shape)")
                u = unit or ("mm" if img.dtype == np.uint16 else "m")
                depths.append((img.astype(np.float64) * (1e-3 if u == "mm" else 1.0)).astype(np.float32))
        else:
            v = _numeric(col, dshape, dwhere).reshape(-1, H, W)
            u = unit or ("m" if dft["dtype"].startswith("float") else "mm")
            depths.extend((v * (1e-3 if u == "mm" else 1.0)).astype(np.float32))
    dep = np.stack(depths).astype(np.float32)
    u = unit or ("mm" if dft["dtype"] == "image" or not dft["dtype"].startswith("float") else "m")
    _check_depth_unit(dep, dwhere, u)

    fin = lambda a: np.all(np.isfinite(a.reshape(len(a), -1)), axis=1)  # noqa: E731
    ee_ok, tw_ok, g_ok = fin(T_ee), fin(tw) if tw.size else np.zeros(0, bool), np.isfinite(grip)
    return Recording(t[scan], dep, T_cam[scan], intr, t[ee_ok], T_ee[ee_ok], t[:len(tw_ok)][tw_ok], tw[tw_ok],
                     t[g_ok], grip[g_ok], meta, f"{root} (episode {episode})")


def import_lerobot(path: str | Path, *, episode: int = 0, mapping=None, tolerance: float = DEFAULT_TOLERANCE,
                   twist: str | None = None, interaction_start: float | None = None, scan_frames: int | None = None,
                   **options) -> tuple[Demo, ImportReport]:
    """A LeRobot v3.0 dataset's episode -> ``(Demo, ImportReport)``: ``read_lerobot`` then
    ``recording_to_demo(**options)`` (spec, task, control_dt, gripper_box, object_threshold). twist:
    ``'topic'`` (the velocity feature), ``'poses'`` (differentiate the EE pose feature), None (the feature
    when the dataset has it, else the poses)."""
    rec = read_lerobot(path, episode=episode, mapping=mapping, interaction_start=interaction_start,
                       scan_frames=scan_frames, twist=twist)
    return recording_to_demo(rec, tolerance=tolerance, twist=twist, interaction_start=interaction_start,
                             scan_frames=scan_frames, **options)


# ---------------------------------------------------------------------------------------------------- writing

def _pose7(T) -> list[float]:
    T = np.asarray(T, np.float64)
    return [*T[:3, 3].tolist(), *_rot_to_quat(T[:3, :3]).tolist()]


def _parquet_bytes(table) -> bytes:
    import pyarrow as pa
    import pyarrow.parquet as pq

    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression="snappy")
    return sink.getvalue().to_pybytes()


def _stats(columns: dict) -> dict:
    """LeRobot-style per-feature statistics (min, max, mean, std per dimension over the finite values; count)."""
    out = {}
    for name, v in columns.items():
        v = np.asarray(v, np.float64).reshape(len(v), -1)
        ok = np.isfinite(v)
        anyok = ok.any(axis=0)
        z = np.where(ok, v, 0.0)
        n = np.maximum(ok.sum(axis=0), 1)
        mean = z.sum(axis=0) / n
        std = np.sqrt(np.where(ok, (v - mean) ** 2, 0.0).sum(axis=0) / n)
        mn = np.where(anyok, np.where(ok, v, np.inf).min(axis=0), 0.0)
        mx = np.where(anyok, np.where(ok, v, -np.inf).max(axis=0), 0.0)
        out[name] = {"min": mn.tolist(), "max": mx.tolist(), "mean": mean.tolist(), "std": std.tolist(),
                     "count": [int(len(v))]}
    return out


def export_lerobot(demo: Demo, out: str | Path, *, depth_format: str = "png", frame_period: float | None = None,
                   robot_type: str | None = None) -> Path:
    """Write ``demo`` as a one-episode LeRobot v3.0 dataset in ``out`` (a missing or empty folder); returns it.

    fps = 1 / control_dt (it must be a whole number of Hz: LeRobot has one integer frame rate for every row).
    Rows 0..N-1 are the N scan frames, rows N..N+T-1 the T interaction rows, and one last row holds the EE
    pose after the last period, all 1 / fps apart from t = 0 (LeRobot has one frame rate, so ``frame_period``
    -- accepted for ``export_recording``'s common options -- has no effect). Features (``LEROBOT_MAPPING``):

    * ``observation.images.depth`` -- ``depth_format`` ``'png'`` (default, what LeRobot's own ``image``
      features and depth image writer do): an ``image`` feature, shape [H, W, 1], the 16-bit PNG in mm
      (rounded; 0 = no reading) embedded in the parquet, ``info`` ``{"image.is_depth_map": true}``;
      ``'float32'``: a float32 [H, W] array feature in m (lossless). Rows after the scan hold no reading.
    * ``observation.camera_pose`` / ``observation.ee_pose`` -- float64 [7] x y z qx qy qz qw (m, T_world_cam
      on the scan rows, T_world_ee = ``integrate_twists`` from ``X_demo_start`` on the rest; NaN = unknown).
    * ``observation.camera_intrinsics`` -- float64 [4] fx fy cx cy (px), every row.
    * ``action`` -- float32 [7] vx vy vz (m/s) wx wy wz (rad/s, EE frame) gripper, on the interaction rows
      (NaN elsewhere).

    Plus ``meta/episodes/chunk-000/file-000.parquet``, ``meta/tasks.parquet`` (the task), ``meta/stats.json``
    (numeric features only) and ``ARJ_META`` (task, control_dt, spec, gripper_box, object_threshold,
    scan_frames = N). Every file is written atomically."""
    pa, _ = _pyarrow()
    import cv2

    from arj.io import claim_out_dir

    if depth_format not in ("png", "float32"):
        raise ValueError(f"depth_format={depth_format!r}: expected 'png' (16-bit mm) or 'float32' (m)")
    if frame_period is not None and not (isinstance(frame_period, (int, float)) and frame_period > 0):
        raise ValueError(f"frame_period={frame_period!r}: expected None or seconds > 0 (no effect for LeRobot)")
    dt = float(demo.control_dt)
    fps = int(round(1.0 / dt))
    if fps < 1 or abs(1.0 / fps - dt) > 1e-9 * dt:
        raise ValueError(f"demo.control_dt={dt!r} s is {1.0 / dt:.6g} Hz: a LeRobot dataset needs a whole number "
                         "of frames per second")
    out = claim_out_dir(out)
    k = demo.intrinsics
    H, W = int(k.height), int(k.width)
    N, a = int(demo.depths.shape[0]), np.asarray(demo.actions, np.float64)
    S = int(a.shape[0])
    L = N + S + 1
    nan7 = [math.nan] * 7
    ee = integrate_twists(demo.X_demo_start, a, dt)
    cam_pose = [_pose7(T) for T in demo.T_world_cam] + [nan7] * (S + 1)
    ee_pose = [nan7] * N + [_pose7(T) for T in ee]
    action = np.full((L, 7), np.nan, np.float32)
    action[N:N + S] = np.asarray(demo.actions, np.float32)
    intr = [[float(k.fx), float(k.fy), float(k.cx), float(k.cy)]] * L
    fl = lambda rows, n, t: pa.array(rows, pa.list_(t, n))  # noqa: E731
    depth_name = LEROBOT_MAPPING["depth"]
    if depth_format == "png":
        def png(img):
            ok, buf = cv2.imencode(".png", img)
            if not ok:
                raise OSError("OpenCV could not encode a 16-bit PNG")
            return buf.tobytes()
        blank = png(np.zeros((H, W), np.uint16))
        cells = [{"bytes": png(_depth_mm(d)) if i < N else blank, "path": f"frame-{i:06d}.png"}
                 for i, d in enumerate(list(demo.depths) + [None] * (S + 1))]
        depth_col = pa.array(cells, pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
        depth_ft = {"dtype": "image", "shape": [H, W, 1], "names": ["height", "width", "channels"],
                    "info": {"image.is_depth_map": True}}
    else:
        z = np.zeros((H, W), np.float32)
        rows = [np.where(np.isfinite(d), d, 0).astype(np.float32).tolist() for d in demo.depths] + \
            [z.tolist()] * (S + 1)
        depth_col = pa.array(rows, pa.list_(pa.list_(pa.float32())))
        depth_ft = {"dtype": "float32", "shape": [H, W], "names": ["height", "width"],
                    "info": {"image.is_depth_map": True}}
    ts = (np.arange(L) / fps).astype(np.float32)
    ints = np.arange(L, dtype=np.int64)
    table = pa.table({
        depth_name: depth_col,
        "observation.camera_pose": fl(cam_pose, 7, pa.float64()),
        "observation.camera_intrinsics": fl(intr, 4, pa.float64()),
        "observation.ee_pose": fl(ee_pose, 7, pa.float64()),
        "action": fl(action.tolist(), 7, pa.float32()),
        "timestamp": pa.array(ts, pa.float32()), "frame_index": pa.array(ints),
        "episode_index": pa.array(np.zeros(L, np.int64)), "index": pa.array(ints),
        "task_index": pa.array(np.zeros(L, np.int64)),
    })
    vec = lambda dtype, names: {"dtype": dtype, "shape": [len(names)], "names": names}  # noqa: E731
    one = lambda dtype: {"dtype": dtype, "shape": [1], "names": None}  # noqa: E731
    features = {depth_name: depth_ft, "observation.camera_pose": vec("float64", _POSE_NAMES),
                "observation.camera_intrinsics": vec("float64", ["fx", "fy", "cx", "cy"]),
                "observation.ee_pose": vec("float64", _POSE_NAMES),
                "action": vec("float32", _DEFAULT_NAMES["twist"] + _DEFAULT_NAMES["gripper"]),
                "timestamp": one("float32"), "frame_index": one("int64"), "episode_index": one("int64"),
                "index": one("int64"), "task_index": one("int64")}
    info = {"codebase_version": LEROBOT_VERSION, "robot_type": robot_type, "total_episodes": 1, "total_frames": L,
            "total_tasks": 1, "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 200,
            "fps": fps, "splits": {"train": "0:1"}, "data_path": DEFAULT_DATA_PATH, "video_path": None,
            "features": features}
    episodes = pa.table({"episode_index": pa.array([0], pa.int64()), "tasks": pa.array([[demo.task]]),
                         "length": pa.array([L], pa.int64()), "data/chunk_index": pa.array([0], pa.int64()),
                         "data/file_index": pa.array([0], pa.int64()), "dataset_from_index": pa.array([0], pa.int64()),
                         "dataset_to_index": pa.array([L], pa.int64()),
                         "meta/episodes/chunk_index": pa.array([0], pa.int64()),
                         "meta/episodes/file_index": pa.array([0], pa.int64())})
    # meta/tasks.parquet: LeRobot reads it with pandas, the task string as the (named) index
    pandas_meta = {"index_columns": ["task"], "column_indexes": [{"name": None, "field_name": None,
                   "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
                   "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                                "numpy_type": "int64", "metadata": None},
                               {"name": "task", "field_name": "task", "pandas_type": "unicode",
                                "numpy_type": "object", "metadata": None}],
                   "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.3"}
    tasks = pa.table({"task_index": pa.array([0], pa.int64()), "task": pa.array([demo.task], pa.string())})
    tasks = tasks.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
    numeric = {n: np.asarray(table.column(n).to_pylist(), np.float64) for n in features
               if features[n]["dtype"] in _NUMERIC and n != depth_name}
    atomic_write_bytes(out / DEFAULT_DATA_PATH.format(chunk_index=0, file_index=0), _parquet_bytes(table))
    atomic_write_bytes(out / EPISODES_DIR / "chunk-000" / "file-000.parquet", _parquet_bytes(episodes))
    atomic_write_bytes(out / "meta" / "tasks.parquet", _parquet_bytes(tasks))
    atomic_write_json(out / "meta" / "stats.json", _stats(numeric))
    atomic_write_json(out / ARJ_META, {"format": ARJ_META_FORMAT, "version": ARJ_META_VERSION, **_demo_meta(demo),
                                       "episode_index": 0, "scan_frames": N})
    atomic_write_json(out / "meta" / "info.json", info)     # last: a dataset without info.json is unfinished
    return out
