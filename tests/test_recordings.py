"""Demos in and out of recordings (arj.imitation.recordings, docs/recordings.md): a simulated demo exported as an
image folder, as ROS 2 bags (MCAP / sqlite3) and as a LeRobot v3.0 dataset, imported back, and replayed by
align_and_repeat in 3 live scenes; twists differentiated from EE poses; lens distortion undone; then bad
recordings, each refused with one error naming the file / topic / field. (LeRobot's own bad input, on a
small synthetic dataset: tests/test_recordings_lerobot.py.)"""
import dataclasses
import json
import shutil

import cv2
import jax
import numpy as np
import pytest
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from arj import sim
from arj.cli import main
from arj.imitation import recordings as R
from arj.imitation.demo import load_demo, make_demo, save_demo
from arj.imitation.live import LiveConfig, align_and_repeat, record_demo

CAM = sim.GripperConfig(width=128, height=72)
LIVE = LiveConfig(pixel_size=0.004)
TS = get_typestore(Stores.ROS2_HUMBLE)


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    scene = sim.make_scene("mug", gripper=CAM)
    demo, _ = record_demo(scene, "reach", LIVE)
    root = tmp_path_factory.mktemp("rec")
    paths = {"folder": R.export_folder(demo, root / "folder"),
             "mcap": R.export_rosbag(demo, root / "bag_mcap", storage="mcap"),
             "sqlite": R.export_rosbag(demo, root / "bag_sqlite", storage="sqlite3", depth_encoding="32FC1"),
             "lerobot": R.export_lerobot(demo, root / "lerobot")}
    return scene, demo, root, paths


def _mm(demo):
    """The demo with its depth rounded to whole millimetres (what a 16UC1 / 16-bit PNG holds), re-fused."""
    q = np.where(np.isfinite(demo.depths), np.round(demo.depths * 1000.0) / 1000.0, 0).astype(np.float32)
    return make_demo(demo.task, q, demo.T_world_cam, demo.intrinsics, demo.spec, demo.X_demo_start, demo.actions,
                     demo.control_dt, demo.gripper_box, demo.object_threshold)


def _assert_same_demo(a, b, name):
    """Every field of the Demo ``a`` equals ``b``'s exactly (arrays: dtype, shape and every value): the live phase,
    a deterministic function of them, then replays ``a`` exactly as it replays ``b``."""
    for field, x, y in zip(a._fields, a, b):
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            assert np.asarray(x).dtype == np.asarray(y).dtype, (name, field, np.asarray(x).dtype, np.asarray(y).dtype)
            np.testing.assert_array_equal(x, y, err_msg=f"{name}: {field}")
        else:
            assert x == y, (name, field, x, y)


def test_round_trip_replays_the_same(rec):
    scene, demo, root, paths = rec
    back = {"folder": R.import_folder(paths["folder"]), "mcap": R.import_rosbag(paths["mcap"]),
            "sqlite": R.import_rosbag(paths["sqlite"]), "lerobot": R.import_lerobot(paths["lerobot"])}
    mm = _mm(demo)
    for name, (d, rep) in back.items():
        assert rep == R.ImportReport(36, 36, 0, demo.actions.shape[0], demo.control_dt, rep.interaction_start), name
        # T_world_cam: float32 -> quaternion -> float32, exact; the depths: 32FC1 is lossless, 16UC1 / PNGs round
        # to the millimetre -- so the import is, field for field, the demo or its millimetre copy
        _assert_same_demo(d, demo if name == "sqlite" else mm, name)
    assert not np.array_equal(mm.depths, demo.depths)     # the two references differ: the comparison can fail
    # the re-imported file survives the .npz format too
    save_demo(root / "back.npz", back["mcap"][0])
    assert load_demo(root / "back.npz").v_demo == back["mcap"][0].v_demo

    poses = sim.sample_live_poses(jax.random.PRNGKey(3), 3, "mug")
    run = lambda d: align_and_repeat(scene, d, poses, "reach", LIVE)  # noqa: E731
    # the original and an imported 16-bit bag, replayed end to end (each other import is, field for field, one of
    # these two demos -- asserted above -- so it replays exactly as that one)
    r_orig, r_mm = run(demo), run(back["mcap"][0])
    assert not r_orig.refused.any() and np.array_equal(r_mm.refused, r_orig.refused)
    # millimetre rounding (16UC1 / PNG) is the only loss; at 4 mm cells and 128 x 72 it moves a few rim points
    # across cells, so it is bounded here, not within 0.05 deg
    assert np.abs(r_mm.pos_err_mm - r_orig.pos_err_mm).max() < 0.5
    assert np.abs(r_mm.yaw_err_deg - r_orig.yaw_err_deg).max() < 0.5


# ------------------------------------------------------------------------------------------------ bad folders

def _folder_copy(rec, tmp_path, edit=None):
    dst = shutil.copytree(rec[3]["folder"], tmp_path / "f")
    if edit is not None:
        doc = json.loads((dst / "recording.json").read_text())
        edit(doc, dst)
        (dst / "recording.json").write_text(json.dumps(doc))
    return dst


def test_folder_bad_input(rec, tmp_path):
    with pytest.raises(FileNotFoundError, match="recording.json"):
        R.import_folder(tmp_path)
    f = _folder_copy(rec, tmp_path, lambda d, _: d["interaction"][5].update(t=d["interaction"][3]["t"]))
    with pytest.raises(R.RecordingError, match=r"recording.json: twists: timestamps do not increase"):
        R.import_folder(f)


@pytest.mark.parametrize("case, pattern", [
    ("unit_m", r"depth: median depth reading .* m with depth unit 'm'.*millimetres read as metres"),
    ("png8", r"000003.png: uint8.*expected a single-channel 16-bit PNG"),
    ("no_spec", r"no heightmap spec: pass spec="),
    ("twist5", r"interaction\[2\].twist: .*expected 6 numbers"),
    ("early", r"empty scan segment: no depth frame before the interaction start"),
])
def test_folder_refuses(rec, tmp_path, case, pattern):
    def edit(doc, root):
        if case == "unit_m":
            doc["depth_unit"] = "m"
        elif case == "png8":
            cv2.imwrite(str(root / "depth/000003.png"), np.zeros((72, 128), np.uint8))
        elif case == "no_spec":
            del doc["spec"]
        elif case == "twist5":
            doc["interaction"][2]["twist"] = [0.0] * 5
        elif case == "early":
            for r in doc["interaction"]:
                r["t"] -= 10.0
            doc["ee_poses"][0]["t"] -= 10.0
    with pytest.raises(R.RecordingError, match=pattern):
        R.import_folder(_folder_copy(rec, tmp_path, edit))


def test_folder_drops_unposed_frames_and_splits(rec, tmp_path):
    f = _folder_copy(rec, tmp_path, lambda d, _: d["frames"][4].update(T_world_cam=None))
    demo, rep = R.import_folder(f)
    assert (rep.frames, rep.scan_frames, rep.dropped) == (36, 35, 1) and demo.depths.shape[0] == 35
    np.testing.assert_array_equal(demo.T_world_cam[4], rec[1].T_world_cam[5])
    demo, rep = R.import_folder(f, scan_frames=10)
    assert (rep.scan_frames, rep.dropped) == (9, 1)


# ---------------------------------------------------------------------------------------------------- bad bags

def _rewrite(src, dst, fn):
    """Copy bag ``src`` to ``dst`` (MCAP), each message through ``fn(topic, msg, t) -> [(topic, msg, t), ...]``."""
    with Reader(src) as r, Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {}
        for c, t, raw in r.messages():
            for topic, msg, t2 in fn(c.topic, TS.deserialize_cdr(raw, c.msgtype), t):
                if topic not in conns:
                    conns[topic] = w.add_connection(topic, msg.__msgtype__, typestore=TS)
                w.write(conns[topic], t2, TS.serialize_cdr(msg, msg.__msgtype__))
    return dst


def _tf(parent, child, T, stamp):
    T = np.asarray(T, np.float64)
    q = R._rot_to_quat(T[:3, :3])
    ty = TS.types
    return ty["tf2_msgs/msg/TFMessage"](transforms=[ty["geometry_msgs/msg/TransformStamped"](
        header=ty["std_msgs/msg/Header"](stamp=stamp, frame_id=parent), child_frame_id=child,
        transform=ty["geometry_msgs/msg/Transform"](
            translation=ty["geometry_msgs/msg/Vector3"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
            rotation=ty["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])))])


def test_bag_tf_chain_sync_and_drops(rec, tmp_path):
    _, demo, _, paths = rec
    c, s_ = np.cos(0.7), np.sin(0.7)
    T_wb = np.array([[c, -s_, 0, 0.1], [s_, c, 0, -0.2], [0, 0, 1, 0.05], [0, 0, 0, 1]])   # world -> base, static
    state = {"n": 0}

    def fn(topic, msg, t):
        x = msg.transforms[0] if topic == "/tf" else None
        if x is None or x.child_frame_id != "camera_depth_optical_frame":
            return [(topic, msg, t)]
        i = state["n"]
        state["n"] += 1
        if i == 3:
            return []                                  # no pose: dropped
        stamp, off = x.header.stamp, {5: 20_000_000, 6: 2_000_000}.get(i, 0)   # 20 ms: dropped, 2 ms: kept
        stamp = dataclasses.replace(stamp, nanosec=stamp.nanosec + off)
        tr, q = x.transform.translation, x.transform.rotation
        T_wc = R._pose((tr.x, tr.y, tr.z), (q.x, q.y, q.z, q.w), "test")
        out = [(topic, _tf("base", "camera_depth_optical_frame", np.linalg.inv(T_wb) @ T_wc, stamp), t)]
        if i == 0:
            out.append(("/tf_static", _tf("world", "base", T_wb, stamp), t))
        return out

    bag = _rewrite(paths["mcap"], tmp_path / "chain", fn)
    d, rep = R.import_rosbag(bag)
    assert (rep.frames, rep.scan_frames, rep.dropped) == (36, 34, 2)
    keep = [i for i in range(36) if i not in (3, 5)]
    np.testing.assert_allclose(d.T_world_cam, demo.T_world_cam[keep], atol=1e-6)
    assert np.abs(d.T_world_cam[0] - demo.T_world_cam[1]).max() > 1e-3   # the poses really differ frame to frame
    # the same bag without the static link: the chain camera -> base -> ? is broken
    broken = _rewrite(bag, tmp_path / "broken", lambda tp, m, t: [] if tp == "/tf_static" else [(tp, m, t)])
    with pytest.raises(R.RecordingError, match=r"broken tf chain camera_depth_optical_frame -> base -> \?"):
        R.import_rosbag(broken)


def _bad_bag(case):
    state = []

    def fn(topic, msg, t):
        if case == "rgb8" and topic == R.ROS_TOPICS["depth"]:
            msg = dataclasses.replace(msg, encoding="rgb8")
        if case == "mm_as_m" and topic == R.ROS_TOPICS["depth"]:   # a "metres" image holding millimetres
            mm = np.frombuffer(msg.data.tobytes(), "<u2").astype("<f4")
            msg = dataclasses.replace(msg, encoding="32FC1", step=4 * msg.width, data=mm.view(np.uint8).copy())
        if case == "distortion" and topic == R.ROS_TOPICS["info"]:
            msg = dataclasses.replace(msg, distortion_model="fov", d=np.array([0.1, 0, 0, 0, 0.0]))
        if case == "distortion_count" and topic == R.ROS_TOPICS["info"]:
            msg = dataclasses.replace(msg, d=np.array([0.1, 0, 0.0]))
        if case == "rectified" and topic == R.ROS_TOPICS["info"]:
            c, s_ = np.cos(0.1), np.sin(0.1)
            msg = dataclasses.replace(msg, d=np.array([0.1, 0, 0, 0, 0.0]),
                                      r=np.array([c, -s_, 0, s_, c, 0, 0, 0, 1.0]))
        if case == "no_twist" and topic == R.ROS_TOPICS["twist"]:
            return []
        if case == "no_ee_pose" and topic == "/tf" and msg.transforms[0].child_frame_id == R.ROS_FRAMES["ee"]:
            state.append(1)
            if len(state) == 10:
                return []                              # the EE pose at the start of interaction row 9
        if case == "twist_frame" and topic == R.ROS_TOPICS["twist"]:
            msg = dataclasses.replace(msg, header=dataclasses.replace(msg.header, frame_id="world"))
        if case == "backwards" and topic == R.ROS_TOPICS["twist"] and not state:
            state.append(1)
            msg = dataclasses.replace(msg, header=dataclasses.replace(
                msg.header, stamp=dataclasses.replace(msg.header.stamp, sec=msg.header.stamp.sec + 100)))
        if case == "gap" and topic == R.ROS_TOPICS["twist"] and 3.9e9 < (t % 10 ** 10) < 4.5e9:
            return []
        return [(topic, msg, t)]
    return fn


@pytest.mark.parametrize("case, pattern", [
    ("rgb8", r"topic '/camera/depth/image_rect_raw' message 0: unknown depth encoding 'rgb8'"),
    ("mm_as_m", r"topic '/camera/depth/image_rect_raw': median depth reading .* m with depth unit 'm \(32FC1\)'"),
    ("distortion", r"topic '/camera/depth/camera_info': distortion_model 'fov' with d = \[0.1.*undistorts "
                   r"\['equidistant', 'plumb_bob', 'rational_polynomial'\] only"),
    ("distortion_count", r"camera_info': distortion_model 'plumb_bob' with 3 coefficients .*expected 4 or 5"),
    ("rectified", r"camera_info': rectification rotation R = .*expected the identity"),
    ("no_twist", r"missing topic '/ee/twist' \(twist\)"),
    ("no_ee_pose", r"end-effector poses: no end-effector pose within 0.005 s of t = .* \(interaction row 9"),
    ("twist_frame", r"twist in frame 'world': expected the end-effector frame 'ee_link'"),
    ("backwards", r"twists: timestamps do not increase"),
    ("gap", r"twists: gap of 0.55 s before interaction row"),
])
def test_bag_refuses(rec, tmp_path, case, pattern):
    bag = _rewrite(rec[3]["mcap"], tmp_path / case, _bad_bag(case))
    opts = {"no_twist": {"twist": "topic"}, "no_ee_pose": {"twist": "poses"}}.get(case, {})
    with pytest.raises(R.RecordingError, match=pattern):
        R.import_rosbag(bag, **opts)


def test_twists_from_poses_without_a_twist_topic(rec, tmp_path):
    """A bag without the TwistStamped topic (an arm driver that publishes poses only) imports to the same
    actions: the body twists are differentiated from the world -> EE tf at the control period."""
    _, demo, _, paths = rec
    assert np.abs(demo.actions[:, :6]).max(axis=0)[[2, 5]].min() > 0.1   # it moves and turns: the check means something
    bag = R.export_rosbag(demo, tmp_path / "poses_only", twist_topic=False)
    d, rep = R.import_rosbag(bag)
    assert (rep.twist, rep.steps, rep.scan_frames, rep.dropped) == ("poses", demo.actions.shape[0], 36, 0)
    err = np.abs(d.actions - demo.actions).max(axis=0)
    assert err.max() < 1e-5, err                   # m/s, rad/s: float32 se3_log of the steps
    np.testing.assert_array_equal(d.X_demo_start, demo.X_demo_start)
    np.testing.assert_array_equal(d.h_demo, _mm(demo).h_demo)
    with pytest.raises(R.RecordingError, match=r"missing topic '/ee/twist' \(twist\)"):
        R.import_rosbag(bag, twist="topic")
    d2, rep2 = R.import_rosbag(paths["mcap"], twist="poses")     # the topic is there but poses are asked for
    assert rep2.twist == "poses" and np.abs(d2.actions - d.actions).max() == 0
    d3, rep3 = R.import_lerobot(paths["lerobot"], mapping={"twist": ""})   # a dataset without a velocity feature
    assert rep3.twist == "poses" and np.abs(d3.actions - demo.actions).max() < 1e-5
    # the comparison can fail: the world-frame twist (facing down, y and z flip) is told apart
    R_ee = demo.X_demo_start[:3, :3].astype(np.float64)
    world = np.concatenate([d.actions[:, :3] @ R_ee.T, d.actions[:, 3:6] @ R_ee.T, d.actions[:, 6:]], axis=1)
    assert np.abs(world - demo.actions).max() > 0.1


def test_lerobot_split_and_resample(rec):
    _, demo, _, paths = rec
    d, rep = R.import_lerobot(paths["lerobot"], scan_frames=20)
    assert (rep.frames, rep.scan_frames, rep.steps) == (36, 20, demo.actions.shape[0])
    np.testing.assert_array_equal(d.T_world_cam, demo.T_world_cam[:20])
    d, rep = R.import_lerobot(paths["lerobot"], control_dt=0.1)     # resampled: every other row, held
    assert (rep.steps, rep.control_dt, d.control_dt) == (41, 0.1, 0.1)
    np.testing.assert_array_equal(d.actions, demo.actions[list(range(0, 80, 2)) + [79]])


def test_bag_undistorts_a_distorted_depth_camera(rec, tmp_path):
    _, demo, _, paths = rec
    D = [-0.08, 0.02, 0.0, 0.0, 0.0]

    def lens(topic, msg, t):
        return [(topic, dataclasses.replace(msg, d=np.array(D)) if topic == R.ROS_TOPICS["info"] else msg, t)]
    bag = _rewrite(paths["mcap"], tmp_path / "distorted", lens)
    d, rep = R.import_rosbag(bag)
    mm = _mm(demo).depths
    want = R.undistort_depth(mm, demo.intrinsics.K, D, "plumb_bob")
    assert rep.scan_frames == 36 and d.intrinsics == demo.intrinsics
    np.testing.assert_array_equal(d.depths, want)
    assert (d.depths != mm).mean() > 0.01            # the lens model was applied, not ignored (mostly flat table)


@pytest.mark.parametrize("model, D", [
    ("plumb_bob", [-0.25, 0.08, 0.001, -0.002, 0.0]),
    ("rational_polynomial", [-0.2, 0.05, 0.001, 0.001, 0.0, 0.1, 0.02, 0.0]),
    ("equidistant", [0.05, -0.02, 0.01, 0.0]),
])
def test_undistort_depth_within_a_pixel(model, D):
    """A synthetic depth image (6-pixel blocks of random depth: edges everywhere), distorted through the lens
    model, is undistorted back: each pixel holds the value of the ideal image at most one pixel away, and no
    value is interpolated across an edge."""
    h, w = 72, 96
    K = np.array([[80.0, 0, 47.5], [0, 80.0, 35.5], [0, 0, 1]])
    ideal = np.repeat(np.repeat(np.random.default_rng(0).uniform(0.3, 0.9, (h // 6, w // 6)), 6, 0), 6, 1)
    ideal = ideal.astype(np.float32)
    # the real lens' pixel p sees what the pinhole camera K sees at undistort(p)
    uv = np.stack(np.meshgrid(np.arange(w), np.arange(h)), -1).reshape(-1, 1, 2).astype(np.float64)
    Dn = np.array(D)
    und = (cv2.fisheye.undistortPoints(uv, K, Dn[:, None], P=K) if model == "equidistant"
           else cv2.undistortPoints(uv, K, Dn, P=K)).reshape(h, w, 2)
    ui, vi = np.round(und[..., 0]).astype(int), np.round(und[..., 1]).astype(int)
    inside = (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    distorted = np.where(inside, ideal[vi.clip(0, h - 1), ui.clip(0, w - 1)], 0).astype(np.float32)
    back = R.undistort_depth(distorted[None], K, D, model)[0]

    pad = np.pad(ideal, 1, mode="edge")
    near = np.stack([pad[1 + dy:1 + dy + h, 1 + dx:1 + dx + w] for dy in (-1, 0, 1) for dx in (-1, 0, 1)])
    core = (slice(8, -8), slice(8, -8))
    assert np.any(near == back[None], axis=0)[core].all()
    assert not np.any(near == distorted[None], axis=0)[core].all()      # the distortion moves pixels further
    assert set(np.unique(back).tolist()) <= set(np.unique(ideal).tolist()) | {0.0}   # nearest, never blended
    with pytest.raises(R.RecordingError, match=r"distortion_model 'fov' with d = \[0.1\]: arj undistorts"):
        R.undistort_depth(distorted, K, [0.1], "fov")


def test_cli_import_export(rec, tmp_path, capsys):
    _, demo, root, paths = rec
    save_demo(tmp_path / "demo.npz", demo)
    assert main(["export", "rosbag", str(tmp_path / "demo.npz"), "--out", str(tmp_path / "bag")]) == 0
    assert main(["import", "rosbag", str(tmp_path / "bag"), "--out", str(tmp_path / "back.npz"),
                 "--scan-frames", "20"]) == 0
    out = capsys.readouterr().out
    assert "20 of 36 depth frames" in out and "0 dropped" in out
    assert load_demo(tmp_path / "back.npz").depths.shape[0] == 20
    assert main(["export", "lerobot", str(tmp_path / "demo.npz"), "--out", str(tmp_path / "lr")]) == 0
    assert main(["import", "lerobot", str(tmp_path / "lr"), "--out", str(tmp_path / "lr.npz")]) == 0
    assert "36 of 36 depth frames" in capsys.readouterr().out
    np.testing.assert_array_equal(load_demo(tmp_path / "lr.npz").actions, demo.actions)
    assert main(["import", "lerobot", str(tmp_path / "lr"), "--out", str(tmp_path / "lr2.npz"), "--episode", "0",
                 "--twist", "poses"]) == 0
    assert "twists from the poses" in capsys.readouterr().out
    np.testing.assert_allclose(load_demo(tmp_path / "lr2.npz").actions, demo.actions, atol=1e-4)
    assert main(["import", "lerobot", str(tmp_path / "lr"), "--out", str(tmp_path / "x.npz"), "--episode", "3"]) == 2
    assert "episode" in capsys.readouterr().err
    assert main(["import", "folder", str(tmp_path / "lr"), "--out", str(tmp_path / "x.npz"), "--twist", "poses"]) == 2
    assert "--twist" in capsys.readouterr().err and not (tmp_path / "x.npz").exists()
    assert main(["import", "folder", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x.npz")]) == 2
    assert "arj: error: " in capsys.readouterr().err and not (tmp_path / "x.npz").exists()


def test_cli_show_prints_a_run(tmp_path, capsys):
    run = tmp_path / "run"
    (run / "figs").mkdir(parents=True)
    (run / "results.json").write_text(json.dumps({"study": "not_a_study", "table": "method  err\nours    1.5"}))
    (run / "table_5_1.txt").write_text("T51 row")
    (run / "config.toml").write_text("scenes = 3\n")
    (run / "figs" / "curve.png").write_bytes(b"\x89PNG")
    assert main(["show", str(run)]) == 0
    out = capsys.readouterr().out
    for want in ("study not_a_study", "ours    1.5", "T51 row", "scenes = 3", str(run / "figs" / "curve.png")):
        assert want in out, (want, out)
    (run / "results.json").write_text("{not json")
    assert main(["show", str(run)]) == 2 and "results.json: not valid JSON" in capsys.readouterr().err
    assert main(["show", str(tmp_path / "none")]) == 2
