"""Videos of the live phase (``video = true``; arj.experiments._video): the MP4 opens with OpenCV and holds the
expected frames and size, the map fills up during the exploration, the gripper moves during the replay, a
refused scene's column shows REFUSED and holds still, the replay's trajectory ends where the live phase's replay
did, and a study run with the video off writes no file and the same results as with it on. Small on purpose:
a 64 x 36 wrist camera, 4 mm cells, 2 scenes, one scene model for every run (so the programs compile once), and
the frames checked are those the study's own video run made (no second live phase and video)."""
import json

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arj import parallel, sim
from arj.config import ConfigError, load_config
from arj.experiments import _video
from arj.imitation.live import LiveConfig, replay_trajectory

CAM = sim.GripperConfig(width=64, height=36)
LIVE = LiveConfig(pixel_size=0.004)
STRIDE = _video.STRIDE   # the study's: every second control period of the move and the replay
# scene 0 acts; scene 1 sticks out of the map and is refused (as in tests/test_imitation.py)
POSES = np.array([[0.05, -0.04, 0.3], [0.27, 0.0, 0.2]], np.float32)


OVER = ["objects=['mug']", "scenes=2", "gripper.width=64", "gripper.height=36", "live.pixel_size=0.004",
        "explorer=scan", "baselines=[]", "figures=false"]


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """The reach study run twice on one scene model and the live poses POSES (video off, then on: the second run
    reuses the first's compiled programs); from the second, what its video was made of (the scene, demo and
    ``LiveResult`` given to ``live_video_frames``) and a copy of every frame it wrote."""
    from arj.experiments import reach

    scene = sim.make_scene("mug", gripper=CAM)

    def same_scene(name, gripper, distractors=0, target_copy=False):
        assert (name, gripper, distractors, target_copy) == ("mug", CAM, 0, False)
        return scene

    def same_poses(key, n, name, yaw_range_deg=(-45.0, 45.0)):
        assert (n, name) == (2, "mug")
        return jnp.asarray(POSES)

    made = {}
    video_frames = _video.live_video_frames

    def kept_frames(*args, **kwargs):   # live_video_frames, keeping its arguments and a copy of each frame
        vf = video_frames(*args, **kwargs)
        frames = []

        def tee():
            for f in vf.frames:
                frames.append(f.copy())
                yield f
        made.update(args=args, kwargs=kwargs, vf=vf, frames=frames)
        return vf._replace(frames=tee())

    d = tmp_path_factory.mktemp("video")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sim, "make_scene", same_scene)
        mp.setattr(sim, "sample_live_poses", same_poses)
        off = reach.run(load_config(reach.ReachConfig, None, OVER), d / "off", progress=False)
        mp.setattr(_video, "live_video_frames", kept_frames)
        on = reach.run(load_config(reach.ReachConfig, None, OVER + ["video=true", "video_scenes=2"]), d / "on",
                       progress=False)
    (scene_v, demo, r, task, cfg, scenes), kw = made["args"], made["kwargs"]
    assert (scene_v, task, cfg, tuple(scenes)) == (scene, "reach", LIVE, (0, 1))
    assert kw["stride"] == STRIDE and kw["distractor_poses"] is None and kw["walk"] is None
    np.testing.assert_array_equal(r.poses, POSES)
    assert not r.refused[0] and r.refused[1], r.refused
    return {"scene": scene, "demo": demo, "r": r, "vf": made["vf"], "frames": made["frames"], "off": off, "on": on,
            "dir": d}


def _col(frame, v, tile=_video.TILE):
    """Column v of a composed frame: (header, external, wrist, map) as arrays."""
    x0 = v * (tile[0] + _video.GAP)
    c = frame[:, x0:x0 + tile[0]].astype(np.int32)
    head = c.shape[0] - 3 * tile[1]
    t = tile[1]
    return c[:head], c[head:head + t], c[head + t:head + 2 * t], c[head + 2 * t:]


def _diff(a, b):
    return float(np.abs(a.astype(np.float64) - b.astype(np.float64)).mean())


def test_frames_count_size_and_content(live, tmp_path):
    demo, r, vf, frames = live["demo"], live["r"], live["vf"], live["frames"]
    # the timeline: one frame per fused frame of the longer exploration, then every STRIDE-th control period of
    # the move and the replay, the last state included
    E = int(r.frames_used.max())
    S = LIVE.move_steps + demo.actions.shape[0]
    n_replay = len(range(0, S + 1, STRIDE)) + (S % STRIDE != 0)
    assert vf.explore_frames == E and vf.count == E + n_replay == len(frames)
    np.testing.assert_array_equal(vf.frames_used, r.frames_used)
    W, H = vf.size
    assert W == 2 * _video.TILE[0] + _video.GAP and H > 3 * _video.TILE[1]
    assert all(f.shape == (H, W, 3) and f.dtype == np.uint8 for f in frames)

    # the map of the acting scene fills up during the exploration: later maps differ from the first, and the
    # number of seen (not dark grey) map pixels grows
    maps = [_col(f, 0)[3] for f in frames[:E]]
    grey = [(np.abs(m - 60).max(-1) == 0).sum() for m in maps]
    assert grey[-1] < grey[0] and _diff(maps[0], maps[E - 1]) > 5.0
    # ... and the gripper moves in the external view between the start of the move and the end of the replay
    assert _diff(_col(frames[E], 0)[1], _col(frames[-1], 0)[1]) > 1.0
    assert _diff(_col(frames[E], 0)[2], _col(frames[-1], 0)[2]) > 5.0   # the wrist camera sees the mug close up

    # the refused scene holds still from the refusal on (pixel for pixel), with REFUSED written in red on it
    held = [_col(f, 1) for f in frames[vf.refusal_frame:]]
    for c in held[1:]:
        for a, b in zip(c, held[0]):
            np.testing.assert_array_equal(a, b)

    def red(ext):
        return int(((ext[..., 2] > 180) & (ext[..., 1] < 90) & (ext[..., 0] < 90)).sum())   # BGR
    assert red(held[0][1]) > red(_col(frames[E - 1], 1)[1]) + 20

    # the MP4: OpenCV opens it and reads the same number of frames of the same size
    path = tmp_path / "v.mp4"
    n = _video.write_video(path, iter(frames), vf.size, fps=12, count=vf.count, progress=False)
    assert n == vf.count and path.stat().st_size > 1000
    assert not list(tmp_path.glob(".*tmp*"))          # the temporary file is gone
    cap = cv2.VideoCapture(str(path))
    assert cap.isOpened()
    assert int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) == W and int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == H
    decoded = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        decoded.append(f)
    cap.release()
    assert len(decoded) == vf.count
    # lossy, but close to what was written, and the refused column still (nearly) holds still
    assert max(_diff(a, b) for a, b in zip(decoded, frames)) < 12.0
    still = [_diff(_col(f, 1)[1], _col(decoded[E], 1)[1]) for f in decoded[E:]]
    moving = _diff(_col(decoded[E], 0)[1], _col(decoded[-1], 0)[1])
    assert max(still) < moving


def test_replay_trajectory_ends_where_the_live_replay_did(live):
    scene, demo, r = live["scene"], live["demo"], live["r"]
    data = sim.live_data(scene, POSES)
    T_start = np.asarray(r.T) @ np.asarray(demo.X_demo_start, np.float32)
    T_start[1] = np.asarray(sim.ee_pose(scene, parallel.take_rows(data, 1)))   # refused: stays
    final, traj = replay_trajectory(scene, data, T_start, demo.actions, LIVE)
    S = LIVE.move_steps + demo.actions.shape[0]
    assert traj.qpos.shape == (2, S + 1, scene.mj_model.nq) and traj.mocap_pos.shape[:2] == (2, S + 1)
    np.testing.assert_array_equal(np.asarray(traj.qpos[:, 0]), np.asarray(data.qpos))
    np.testing.assert_array_equal(np.asarray(traj.qpos[:, -1]), np.asarray(final.qpos))
    err = jax.jit(jax.vmap(lambda d: sim.reach_error(scene, d)))(final)   # one program, not ~30 eager ops
    np.testing.assert_allclose(np.asarray(err.pos_err_mm)[0], r.pos_err_mm[0], atol=0.05)
    with pytest.raises(ValueError, match="T_start"):
        replay_trajectory(scene, data, T_start[:1], demo.actions, LIVE)


def test_bad_video_settings_name_the_key(live):
    from arj.experiments.reach import ReachConfig

    with pytest.raises(ConfigError, match="video_scenes"):
        load_config(ReachConfig, None, ["video=true", "scenes=2", "video_scenes=3"])
    with pytest.raises(ConfigError, match="video_scenes"):
        load_config(ReachConfig, None, ["video=true", "video_scenes=0"])
    assert load_config(ReachConfig, None, ["scenes=2"]).video_scenes == 3     # video off: not checked
    with pytest.raises(ValueError, match="video_scenes"):
        _video.video_scene_indices(4, 3)
    scene, demo, r = live["scene"], live["demo"], live["r"]
    with pytest.raises(ValueError, match="scenes"):
        _video.live_video_frames(scene, demo, r, "reach", LIVE, (0, 2))
    with pytest.raises(ValueError, match="tile"):
        _video.live_video_frames(scene, demo, r, "reach", LIVE, (0,), tile=(63, 36))


def _strip_times(x):
    if isinstance(x, dict):
        return {k: _strip_times(v) for k, v in x.items()
                if not (k.endswith("_s") or k.endswith("_ms_per_scene") or k == "video")}
    if isinstance(x, list):
        return [_strip_times(v) for v in x]
    return x


def test_study_video_on_and_off(live):
    from arj.experiments import reach

    off, on, d = live["off"], live["on"], live["dir"]
    assert not list((d / "off").glob("*.mp4")) and "video" not in off["objects"]["mug"]
    row = on["objects"]["mug"]
    rec = row["video"]
    path = d / "on" / rec["file"]
    assert rec["file"] == "video_mug.mp4" and path.stat().st_size == rec["bytes"] and rec["scenes"] == [0, 1]
    # its frames: the longer exploration of the two scenes, then every second control period of the move and
    # the replay (default stride), the last one included
    E = max(s["frames_used"] for s in row["per_scene"])
    S = reach.ReachConfig().live.move_steps + row["actions"]
    assert rec["explore_frames"] == E and rec["frames"] == E + len(range(0, S + 1, 2)) + (S % 2)
    cap = cv2.VideoCapture(str(path))
    assert cap.isOpened() and int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == rec["frames"]
    assert (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))) == \
        (rec["width"], rec["height"]) == (2 * _video.TILE[0] + _video.GAP, live["vf"].size[1])
    cap.release()
    assert json.loads((d / "on" / "results.json").read_text())["objects"]["mug"]["video"] == rec
    # the results are those of the run without the video (timings aside; the configs differ by the two keys)
    a, b = dict(off), dict(on)
    ca, cb = a.pop("config"), b.pop("config")
    a, b = _strip_times(a), _strip_times(b)
    assert a == b
    assert {k: v for k, v in cb.items() if ca.get(k) != v} == {"video": True, "video_scenes": 2}
