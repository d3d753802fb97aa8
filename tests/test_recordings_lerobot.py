"""LeRobot v3.0 datasets (arj.imitation.rec_lerobot, docs/recordings.md): the layout export_lerobot writes, what
read_lerobot reads back, feature mappings (a dict, a TOML file), twists from EE poses, and bad datasets, each
refused with one error naming the file / feature. A small synthetic demo: no simulation, nothing fused, well
under a second. The round trip of a simulated demo through align_and_repeat is in tests/test_recordings.py."""
import json
import shutil

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from arj.geometry import HeightmapSpec, Intrinsics
from arj.imitation import recordings as R
from arj.imitation.demo import Demo

N, S, H, W = 5, 8, 12, 16          # scan frames, interaction rows, image size
DATA = "data/chunk-000/file-000.parquet"


def _demo() -> Demo:
    rng = np.random.default_rng(1)
    depths = rng.uniform(0.3, 0.6, (N, H, W)).astype(np.float32)
    depths[:, 0, :3] = 0.0
    depths[1, 2, 2] = np.nan
    down = np.diag([1.0, -1.0, -1.0, 1.0])
    T = np.tile(down, (N, 1, 1))
    T[:, 0, 3], T[:, 2, 3] = np.linspace(-0.05, 0.05, N), 0.5
    T[:, :3, :3] = np.stack([np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]) @ down[:3, :3]
                             for a in np.linspace(0, 0.4, N)])
    X = down.copy()
    X[2, 3] = 0.4
    a = rng.uniform(-0.2, 0.2, (S, 7))
    a[:, 6] = np.arange(S) >= 4
    return Demo(task="reach", depths=depths, T_world_cam=T.astype(np.float32),
                intrinsics=Intrinsics(20.0, 21.0, 7.5, 5.5, W, H), spec=HeightmapSpec.square(0.3, pixel_size=0.01),
                h_demo=np.zeros((30, 30), np.float32), seen=np.zeros((30, 30), bool), v_demo=1,
                X_demo_start=X.astype(np.float32), actions=a.astype(np.float32), control_dt=0.05,
                gripper_box=np.array([[1, 1, 1], [-1, -1, -1]], np.float32), object_threshold=0.005)


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    demo = _demo()
    root = tmp_path_factory.mktemp("lerobot")
    return demo, R.export_lerobot(demo, root / "png"), R.export_lerobot(demo, root / "f32", depth_format="float32")


def _copy(ds, tmp_path, info=None, data=None, name="png"):
    """A copy of the PNG dataset, its info.json edited by ``info(doc)``, its data table by ``data(table)``."""
    dst = shutil.copytree(ds[1] if name == "png" else ds[2], tmp_path / "d")
    if info is not None:
        doc = json.loads((dst / "meta/info.json").read_text())
        info(doc)
        (dst / "meta/info.json").write_text(json.dumps(doc))
    if data is not None:
        pq.write_table(data(pq.read_table(dst / DATA)), dst / DATA)
    return dst


def _set(table, name, values, typ):
    return table.set_column(table.column_names.index(name), name, pa.array(values, typ))


def test_export_writes_the_v3_layout(ds):
    demo, root, _ = ds
    L = N + S + 1
    info = json.loads((root / "meta/info.json").read_text())
    assert (info["codebase_version"], info["fps"], info["total_episodes"], info["total_frames"]) == ("v3.0", 20, 1, L)
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] is None
    f = info["features"]
    assert f["observation.images.depth"] == {"dtype": "image", "shape": [H, W, 1],
                                             "names": ["height", "width", "channels"],
                                             "info": {"image.is_depth_map": True}}
    assert f["action"] == {"dtype": "float32", "shape": [7], "names": ["vx", "vy", "vz", "wx", "wy", "wz", "gripper"]}
    assert f["timestamp"] == {"dtype": "float32", "shape": [1], "names": None}
    data = pq.read_table(root / DATA)
    assert set(data.column_names) == set(f) and data.num_rows == L
    np.testing.assert_array_equal(data.column("timestamp").to_numpy(), (np.arange(L) / 20).astype(np.float32))
    cell = data.column("observation.images.depth")[2].as_py()
    img = cv2.imdecode(np.frombuffer(cell["bytes"], np.uint8), cv2.IMREAD_UNCHANGED)
    assert img.dtype == np.uint16 and img.shape == (H, W) and cell["path"] == "frame-000002.png"
    np.testing.assert_array_equal(img, np.round(demo.depths[2] * 1000).astype(np.uint16))
    ep = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert ep == [{"episode_index": 0, "tasks": ["reach"], "length": L, "data/chunk_index": 0, "data/file_index": 0,
                   "dataset_from_index": 0, "dataset_to_index": L, "meta/episodes/chunk_index": 0,
                   "meta/episodes/file_index": 0}]
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert tasks.to_pylist() == [{"task_index": 0, "task": "reach"}]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]    # LeRobot: task as index
    stats = json.loads((root / "meta/stats.json").read_text())
    assert set(stats) == set(f) - {"observation.images.depth"}
    assert stats["action"]["max"][6] == 1.0 and stats["action"]["count"] == [L]
    meta = json.loads((root / R.ARJ_META).read_text())
    assert (meta["format"], meta["scan_frames"], meta["task"]) == ("arj.lerobot.demo", N, "reach")
    assert meta["control_dt"] == 0.05


@pytest.mark.parametrize("name", ["png", "f32"])
def test_read_back_the_streams(ds, name):
    demo, png, f32 = ds
    rec = R.read_lerobot(png if name == "png" else f32)
    t = (np.arange(N + S + 1) / 20).astype(np.float32).astype(np.float64)
    d = np.where(np.isfinite(demo.depths), demo.depths, 0)
    want = (np.round(d * 1000) / 1000).astype(np.float32) if name == "png" else d   # PNG: mm; float32: exact
    np.testing.assert_array_equal(rec.depths, want)
    np.testing.assert_array_equal(rec.frame_t, t[:N])
    np.testing.assert_array_equal(rec.T_world_cam.astype(np.float32), demo.T_world_cam)   # via float64 quaternions
    assert rec.intrinsics == demo.intrinsics
    np.testing.assert_array_equal(rec.twist_t, t[N:N + S])
    np.testing.assert_array_equal(rec.twists, demo.actions[:, :6])
    np.testing.assert_array_equal(rec.grip, demo.actions[:, 6])
    np.testing.assert_array_equal(rec.ee_t, t[N:])
    np.testing.assert_allclose(rec.T_world_ee, R.integrate_twists(demo.X_demo_start, demo.actions, 0.05), atol=1e-12)
    assert (rec.meta["interaction_start"], rec.meta["task"], rec.meta["control_dt"]) == (t[N], "reach", 0.05)
    # differentiating the EE pose feature gives the twists back (the import's twist='poses')
    assert np.abs(R.twists_from_poses(rec.T_world_ee, 0.05) - demo.actions[:, :6]).max() < 1e-5
    # the interaction start given instead of stored: only the depth of the rows before it is decoded
    assert R.read_lerobot(png, interaction_start=0.12).frame_t.tolist() == t[:3].tolist()


def test_a_mapping_file_names_other_features(ds, tmp_path):
    """A robot's own feature names and layouts: a 4x4 matrix EE pose, a quaternion stored w first, the twist and
    gripper in a 'cmd' feature, the intrinsics as numbers -- mapped by a TOML file, read to the same streams."""
    demo = ds[0]
    ee = R.integrate_twists(demo.X_demo_start, demo.actions, 0.05)
    wxyz = ["x", "y", "z", "qw", "qx", "qy", "qz"]

    def info(doc):
        f = doc["features"]
        f["cmd"] = f.pop("action")
        f["tcp"] = {"dtype": "float64", "shape": [4, 4], "names": None}
        del f["observation.ee_pose"], f["observation.camera_intrinsics"]
        f["observation.camera_pose"]["names"] = wxyz

    def data(t):
        cam = np.array(t.column("observation.camera_pose").to_pylist())[:, [0, 1, 2, 6, 3, 4, 5]]
        mats = np.concatenate([np.full((N, 4, 4), np.nan), ee]).tolist()
        t = t.drop_columns(["observation.ee_pose", "observation.camera_intrinsics"])
        t = t.rename_columns(["cmd" if c == "action" else c for c in t.column_names])
        t = _set(t, "observation.camera_pose", cam.tolist(), pa.list_(pa.float64(), 7))
        return t.append_column("tcp", pa.array(mats, pa.list_(pa.list_(pa.float64()))))

    root = _copy(ds, tmp_path, info, data)
    (tmp_path / "map.toml").write_text('# my robot\ntwist = "cmd[0:6]"\ngripper = "cmd[6]"\nee_pose = "tcp"\n'
                                       'intrinsics = [20.0, 21.0, 7.5, 5.5]\n')
    rec = R.read_lerobot(root, mapping=tmp_path / "map.toml")
    np.testing.assert_array_equal(rec.twists, demo.actions[:, :6])
    np.testing.assert_array_equal(rec.T_world_ee, ee)
    np.testing.assert_array_equal(rec.T_world_cam.astype(np.float32), demo.T_world_cam)
    assert rec.intrinsics == demo.intrinsics
    # no velocity feature: the twists come from the poses (recording_to_demo's twist='poses')
    (tmp_path / "map.toml").write_text('twist = ""\ngripper = "cmd[6]"\nee_pose = "tcp"\n'
                                       'intrinsics = [20, 21, 7.5, 5.5]\n')
    assert R.read_lerobot(root, mapping=tmp_path / "map.toml").twists.shape == (0, 6)
    # without the mapping the dataset is refused, naming what is missing
    with pytest.raises(R.RecordingError, match=r"missing feature 'observation.ee_pose' \(mapping key 'ee_pose'\)"):
        R.read_lerobot(root)
    (tmp_path / "map.toml").write_text('twist = "cmd[0:6]"\ndepht = "x"\n')
    with pytest.raises(R.RecordingError, match=r"map.toml: unknown key\(s\) \['depht'\]"):
        R.read_lerobot(root, mapping=tmp_path / "map.toml")


def test_episode_selection(ds, tmp_path):
    """Two episodes in one data file (the v3 layout: offsets in meta/episodes): each is read alone."""
    demo = ds[0]
    L = N + S + 1

    def data(t):
        t2 = _set(t, "episode_index", np.ones(L, np.int64), pa.int64())
        t2 = _set(t2, "index", np.arange(L, 2 * L), pa.int64())
        act = np.array(t.column("action").to_pylist(), np.float32)
        act[:, 6] = 1.0 - act[:, 6]                      # episode 1 closes the gripper the other way round
        return pa.concat_tables([t, _set(t2, "action", act.tolist(), pa.list_(pa.float32(), 7))])

    root = _copy(ds, tmp_path, lambda d: d.update(total_episodes=2, total_frames=2 * L), data)
    ep = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    ep.append({**ep[0], "episode_index": 1, "dataset_from_index": L, "dataset_to_index": 2 * L})
    pq.write_table(pa.Table.from_pylist(ep), root / "meta/episodes/chunk-000/file-000.parquet")
    r0, r1 = R.read_lerobot(root), R.read_lerobot(root, episode=1, scan_frames=N)
    np.testing.assert_array_equal(r0.grip, demo.actions[:, 6])
    np.testing.assert_array_equal(r1.grip, 1.0 - demo.actions[:, 6])
    np.testing.assert_array_equal(r1.depths, r0.depths)
    with pytest.raises(R.RecordingError, match=r"episode 1: no interaction start"):   # arj_demo.json is episode 0's
        R.read_lerobot(root, episode=1)
    ep[1]["dataset_from_index"] = L + 1
    pq.write_table(pa.Table.from_pylist(ep), root / "meta/episodes/chunk-000/file-000.parquet")
    with pytest.raises(R.RecordingError, match=r"episode 1's rows have index \[14, 15, 16\].*expected 15..28"):
        R.read_lerobot(root, episode=1, scan_frames=N)


def _png8(t):
    cells = t.column("observation.images.depth").to_pylist()
    cells[1]["bytes"] = cv2.imencode(".png", np.full((H, W), 40, np.uint8))[1].tobytes()
    return _set(t, "observation.images.depth", cells, t.schema.field("observation.images.depth").type)


def _backwards(t):
    ts = t.column("timestamp").to_numpy().copy()
    ts[4] = ts[2]
    return _set(t, "timestamp", ts, pa.float32())


def _bad_quat(t):
    cam = t.column("observation.camera_pose").to_pylist()
    cam[0][3:] = [0.0, 0.0, 0.0, 2.0]
    return _set(t, "observation.camera_pose", cam, pa.list_(pa.float64(), 7))


def _feature(key, **kv):
    return lambda doc: doc["features"][key].update(kv)


@pytest.mark.parametrize("case, info, data, opts, err, pattern", [
    ("no_info", None, None, {}, FileNotFoundError, r"meta/info.json: missing"),
    ("version", lambda d: d.update(codebase_version="v2.1"), None, {}, R.RecordingError,
     r"info.json: codebase_version 'v2.1': expected 'v3.0'"),
    ("no_feature", lambda d: d["features"].pop("observation.ee_pose"), None, {}, R.RecordingError,
     r"info.json: missing feature 'observation.ee_pose' \(mapping key 'ee_pose'\); the dataset has \["),
    ("pose_shape", _feature("observation.camera_pose", shape=[6]), None, {}, R.RecordingError,
     r"feature 'observation.camera_pose' \(camera_pose\) has shape \[6\]: expected \[7\]"),
    ("twist_width", None, None, {"mapping": {"twist": "action[0:5]"}}, R.RecordingError,
     r"feature 'action' \(twist\) has shape \[7\] sliced \[0:5\]: expected 6 values per row"),
    ("data_shape", _feature("action", shape=[8], names=["vx", "vy", "vz", "wx", "wy", "wz", "gripper", "x"]), None, {},
     R.RecordingError, r"file-000.parquet: feature 'action' \(gripper\): a row has 7 values at level 0: "
                       r"expected shape \[8\]"),
    ("names", _feature("action", names=["j1", "j2", "j3", "j4", "j5", "j6", "gripper"]), None, {}, R.RecordingError,
     r"feature 'action' names \['j1', .*\] for the default mapping twist = 'action\[0:6\]'"),
    ("episode", None, None, {"episode": 2}, R.RecordingError,
     r"episode 2 out of range: meta/episodes lists 1 episode\(s\) \(indices 0..0"),
    ("timestamps", None, _backwards, {}, R.RecordingError,
     r"file-000.parquet: feature 'timestamp' \(episode 0\): timestamps do not increase \(message 4"),
    ("video", _feature("observation.images.depth", dtype="video", shape=[H, W, 3],
                       info={"video.codec": "av1", "video.pix_fmt": "yuv420p", "video.is_depth_map": True}), None, {},
     R.RecordingError, r"feature 'observation.images.depth' \(depth\) is a video \(video.codec 'av1', video.pix_fmt "
                       r"'yuv420p'\): depth in a lossy video cannot be read back in millimetres \(an 8-bit video"),
    ("png8", None, _png8, {}, R.RecordingError,
     r"feature 'observation.images.depth' \(depth\) row 1: uint8\[12, 16\] image: expected a single-channel "
     r"16-bit PNG"),
    ("bad_quat", None, _bad_quat, {}, R.RecordingError,
     r"feature 'observation.camera_pose' \(camera_pose\) row 0: .*expected finite values and a unit quaternion"),
    ("escape", lambda d: d.update(data_path="../outside/{chunk_index}.parquet"), None, {}, R.RecordingError,
     r"path '../outside/0.parquet' leaves the dataset folder"),
    ("no_start", None, None, {"_no_meta": True}, R.RecordingError,
     r"episode 0: no interaction start: pass interaction_start= .* or scan_frames="),
    ("scan_frames", None, None, {"scan_frames": N + S + 1, "_no_meta": True}, R.RecordingError,
     r"scan_frames=14: expected 1..13 rows \(episode 0 has 14\)"),
    ("corrupt", None, None, {"_truncate": True}, R.RecordingError,
     r"data/chunk-000/file-000.parquet: not a readable parquet file \(ArrowInvalid"),
    ("mapping_key", None, None, {"mapping": {"dept": "x"}}, R.RecordingError, r"mapping: unknown key\(s\) \['dept'\]"),
    ("topic", None, None, {"mapping": {"twist": ""}, "twist": "topic"}, R.RecordingError,
     r"twist='topic' but the mapping names no velocity feature"),
])
def test_lerobot_refuses(ds, tmp_path, case, info, data, opts, err, pattern):
    root = _copy(ds, tmp_path, info, data)
    opts = dict(opts)
    if case == "no_info":
        (root / "meta/info.json").unlink()
    if opts.pop("_no_meta", False):
        (root / R.ARJ_META).unlink()
    if opts.pop("_truncate", False):
        (root / DATA).write_bytes((root / DATA).read_bytes()[:500])
    with pytest.raises(err, match=pattern):
        R.read_lerobot(root, **opts)


def test_twists_from_poses_inverts_integrate_twists():
    rng = np.random.default_rng(2)
    tw = np.concatenate([rng.uniform(-0.3, 0.3, (50, 3)), rng.uniform(-2.0, 2.0, (50, 3))], axis=1)
    X = np.eye(4)
    X[:3, 3] = [0.1, -0.2, 0.5]
    P = R.integrate_twists(X, tw, 0.05)
    assert P.shape == (51, 4, 4)
    assert np.abs(R.twists_from_poses(P, 0.05) - tw).max() < 2e-5            # float32 se3_log
    assert np.abs(R.twists_from_poses(P, 0.1) - tw).max() > 0.1              # a wrong period is told apart
    with pytest.raises(R.RecordingError, match=r"turns 114.6 deg between poses 0 and 1 \(0.05 s apart\)"):
        R.twists_from_poses(R.integrate_twists(X, [[0, 0, 0, 0, 0, 40.0]], 0.05), 0.05)
