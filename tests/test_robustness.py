"""arj.sim.calibration (what the robot believes against the true camera), its plumbing through the live phase,
and the robustness study's layout on a tiny config."""
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arj import parallel, sim
from arj.config import ConfigError, load_config
from arj.geometry import Intrinsics, invert, matmul, se3_log
from arj.sim import calibration as cal
from arj.sim.sensor import D435Config

SMALL_CAM = sim.GripperConfig(width=128, height=72)


def _angle_deg(R):
    return math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) / 2.0))))


def test_hand_eye_error_has_the_stated_magnitudes_and_directions_from_the_key():
    E = np.asarray(cal.hand_eye_error(jax.random.PRNGKey(3), 2.0, 1.0))
    assert np.linalg.norm(E[:3, 3]) == pytest.approx(0.002, rel=1e-5)
    assert _angle_deg(E[:3, :3]) == pytest.approx(1.0, abs=1e-3)
    np.testing.assert_allclose(E[:3, :3] @ E[:3, :3].T, np.eye(3), atol=1e-6)
    E2 = np.asarray(cal.hand_eye_error(jax.random.PRNGKey(4), 2.0, 1.0))
    assert not np.allclose(E, E2)                                       # another robot, another direction
    np.testing.assert_array_equal(np.asarray(cal.hand_eye_error(jax.random.PRNGKey(3), 0.0, 0.0)), np.eye(4))


def test_believed_poses_constant_vs_per_scene_and_arm_noise():
    T = jnp.asarray(np.stack([np.eye(4)] * 400), jnp.float32).at[:, 2, 3].set(0.3)
    const = cal.CalibrationConfig(hand_eye_mm=2.0, hand_eye_deg=1.0)
    a, b = (np.asarray(cal.believed_cam_poses(T, const, 0, k)) for k in (0, cal.DEMO_SCENE))
    np.testing.assert_array_equal(a, b)                                 # one error per robot: demo = live
    off = np.asarray(matmul(invert(T[:1]), jnp.asarray(a[:1])))[0]      # right-multiplied: T^-1 T' = E
    assert np.linalg.norm(off[:3, 3]) == pytest.approx(0.002, rel=1e-4)
    per = dataclass_replace(const, per_scene=True)
    p0, p1 = (np.asarray(cal.believed_cam_poses(T, per, 0, k)) for k in (0, 1))
    assert not np.allclose(p0, p1)                                      # re-drawn per scene
    noisy = cal.CalibrationConfig(ee_noise_mm=1.0, ee_noise_deg=0.5)
    n = np.asarray(cal.believed_cam_poses(T, noisy, 0, 0))
    dt = (n[:, :3, 3] - np.asarray(T[:, :3, 3])) * 1000.0              # world-frame noise of each frame (mm)
    assert np.std(dt) == pytest.approx(1.0, rel=0.1) and abs(np.mean(dt)) < 0.1
    tw = np.asarray(se3_log(jnp.asarray(n)))[:, 3:]
    assert np.degrees(np.std(tw)) == pytest.approx(0.5, rel=0.1)
    assert not np.allclose(n[0], n[1])                                  # independent per frame
    exact = cal.CalibrationConfig()
    assert cal.believed_cam_poses(T, exact, 0, 0) is T or np.array_equal(cal.believed_cam_poses(T, exact, 0, 0), T)


def dataclass_replace(c, **kw):
    import dataclasses

    return dataclasses.replace(c, **kw)


def test_believed_intrinsics_and_config_validation():
    intr = Intrinsics(100.0, 90.0, 63.5, 35.5, 128, 72)
    b = cal.believed_intrinsics(intr, cal.CalibrationConfig(fx_rel_error=0.01, principal_offset_px=(1.5, -2.0)))
    assert (b.fx, b.fy, b.cx, b.cy, b.width, b.height) == pytest.approx((101.0, 90.9, 65.0, 33.5, 128, 72))
    assert cal.believed_intrinsics(intr, cal.CalibrationConfig()) == intr
    with pytest.raises(ConfigError, match="hand_eye_mm"):
        cal.CalibrationConfig(hand_eye_mm=-1.0)
    with pytest.raises(ValueError, match="principal_offset_px"):
        cal.CalibrationConfig(principal_offset_px=(float("nan"), 0.0))
    assert cal.SensingConfig().exact and cal.SensingConfig(d435=D435Config(enabled=True, scale=0.0)).exact
    assert not cal.SensingConfig(d435=D435Config.nominal()).exact
    assert not cal.SensingConfig(calibration=cal.CalibrationConfig(ee_noise_mm=0.1)).exact


@pytest.fixture(scope="module")
def mug():
    from arj.imitation.live import LiveConfig

    return sim.make_scene("mug", gripper=SMALL_CAM), LiveConfig(pixel_size=0.004)


def test_sensing_reaches_the_demo_and_the_live_frames(mug):
    """The zero-error sensing gives today's demo exactly; a hand-eye error moves the recorded camera poses of
    the demo by exactly that error; the live phase refuses sensing with a guided explorer."""
    from arj.imitation.live import align_and_repeat, record_demo

    scene, live = mug
    demo, _ = record_demo(scene, "reach", live)
    same, _ = record_demo(scene, "reach", live, sensing=cal.SensingConfig(d435=D435Config(enabled=True, scale=0.0)))
    np.testing.assert_array_equal(same.h_demo, demo.h_demo)
    he = cal.SensingConfig(calibration=cal.CalibrationConfig(hand_eye_mm=5.0, hand_eye_deg=0.0))
    moved, _ = record_demo(scene, "reach", live, sensing=he)
    d = np.linalg.norm(moved.T_world_cam[:, :3, 3] - demo.T_world_cam[:, :3, 3], axis=-1)
    np.testing.assert_allclose(d, 0.005, rtol=1e-3)
    np.testing.assert_array_equal(moved.depths, demo.depths)            # the sensor itself is exact here
    with pytest.raises(ValueError, match="explorer"):
        align_and_repeat(scene, demo, np.zeros((1, 3), np.float32), "reach", live,
                         explorer=lambda *a: None, sensing=he)


def test_robustness_study_layout(tmp_path):
    from arj.experiments import robustness

    cfg = load_config(robustness.RobustnessConfig, None, [
        "objects=['mug']", "tasks=[]", "reach_scenes=2", "gripper.width=128", "gripper.height=72",
        "live.pixel_size=0.004", "noise_scales=[]", "hand_eye_mm=[5.0]", "hand_eye_deg=[0.0]", "ee_noise_mm=[]",
        "per_scene_too=true", "target=false", "figures=true"])
    names = [s.name for s in robustness.settings(cfg)]
    assert names == ["exact", "hand-eye 5 mm / 0 deg", "hand-eye 5 mm / 0 deg per scene"]
    res = robustness.run(cfg, tmp_path, progress=False)
    data = json.loads((tmp_path / "results.json").read_text())
    assert [r["name"] for r in data["settings"]] == names and (tmp_path / "robustness.png").stat().st_size > 1000
    exact, const, per = data["settings"]
    for r in data["settings"]:
        m = r["objects"]["mug"]
        assert m["scenes"] == 2 and {"pos_err_mm_mean", "yaw_err_deg_mean", "refused"} <= set(m)
    # the same live poses in every setting; the exact row is the plain pipeline (sub-mm on these scenes)
    assert exact["objects"]["mug"]["pos_err_mm_mean"] < 3.0
    # a constant 5 mm hand-eye translation shifts demo and live maps alike: it cancels except for the pivot of the
    # object's turn, |(I - R(yaw)) t| <= 2 sin(|yaw| / 2) x 5 mm per scene (docs/sensing.md, "What cancels");
    # one re-drawn per scene does not cancel
    from arj.experiments._alignrepeat import split_keys

    yaws = np.asarray(sim.sample_live_poses(split_keys(cfg.seed, cfg.objects)["mug"], 2, "mug",
                                            yaw_range_deg=cfg.yaw_range_deg))[:, 2]
    pivot_mm = float(np.mean(2 * np.sin(np.abs(yaws) / 2) * 5.0))
    assert const["objects"]["mug"]["pos_err_mm_mean"] < exact["objects"]["mug"]["pos_err_mm_mean"] + pivot_mm + 0.3
    assert per["objects"]["mug"]["pos_err_mm_mean"] > const["objects"]["mug"]["pos_err_mm_mean"] + 1.0
    assert "hand-eye 5 mm / 0 deg per scene" in res["table"]
    with pytest.raises(ValueError, match="pairs"):
        load_config(robustness.RobustnessConfig, None, ["hand_eye_mm=[1.0, 2.0]", "hand_eye_deg=[1.0]"])


def test_live_fusion_and_levelling_reach_the_demo_and_the_live_maps(mug):
    """``live.fusion = "robust"`` fuses the demo scan and each live scene's used frames with
    ``fuse_heightmap_robust`` (the same map as fusing those frames directly), ``level_table`` levels the
    believed poses (here off by a 2 mm / 1 deg hand-eye error) first; the guided walk refuses both."""
    from arj.geometry import RobustFusionConfig, fuse_heightmap_robust, level_camera_poses
    from arj.imitation.live import LiveConfig, align_and_repeat, explore_scan, record_demo
    from arj.sim.scan import SCAN_MAX_DEPTH, scan

    scene, live = mug
    rob = dataclass_replace(live, fusion="robust", level_table=True)
    assert rob.robust_fusion == RobustFusionConfig() and LiveConfig().robust_fusion is None and LiveConfig().level is None
    with pytest.raises(ConfigError, match="fusion"):
        LiveConfig(fusion="median")
    robot = cal.SensingConfig(calibration=cal.CalibrationConfig(hand_eye_mm=2.0, hand_eye_deg=1.0))
    box, intr = scene.info.gripper.gripper_box_array(), scene.info.intrinsics

    def believed_levelled(frames, k, n=None):
        n = frames.depth.shape[0] if n is None else n
        d, T, _ = cal.sense_frames(robot, frames.depth[:n], frames.gray[:n], frames.T_world_cam[:n], intr, k)
        return d, T, level_camera_poses(d, intr, T, gripper_box=box, max_depth=SCAN_MAX_DEPTH)

    demo, _ = record_demo(scene, "reach", rob, sensing=robot)
    depth, T_bel, T_lev = believed_levelled(scan(scene, scene.data0), cal.DEMO_SCENE)
    tilt = [_angle_deg(R) for R in np.asarray(matmul(invert(T_bel), T_lev))[:, :3, :3]]
    assert min(tilt) > 0.5                                           # levelling took out most of the 1 deg
    np.testing.assert_allclose(demo.T_world_cam, np.asarray(T_lev), atol=1e-6)
    direct = fuse_heightmap_robust(depth, intr, T_lev, demo.spec, gripper_box=box)
    np.testing.assert_array_equal(demo.h_demo, np.asarray(direct.height))
    data = sim.live_data(scene, jnp.asarray([[0.02, -0.01, 0.3]], jnp.float32))
    hm, used, _ = explore_scan(scene, data, demo, cfg=rob, sensing=robot)
    live_frames = scan(scene, parallel.take_rows(data, 0))
    d, _, T = believed_levelled(live_frames, 0, int(used[0]))
    want = fuse_heightmap_robust(d, intr, T, demo.spec, gripper_box=box, max_depth=SCAN_MAX_DEPTH)
    np.testing.assert_allclose(np.asarray(hm.height[0]), np.asarray(want.height), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(hm.count[0]), np.asarray(want.count))
    with pytest.raises(ValueError, match="fusion"):
        align_and_repeat(scene, demo, np.zeros((1, 3), np.float32), "reach", rob, explorer=lambda *a: None)
