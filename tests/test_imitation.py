"""Align-and-repeat end to end on small configs: experts, demo recording, live alignment, replay and refusal
(the reach and oneshot studies' result layouts are checked with their baselines: tests/test_baselines.py)."""
import dataclasses

import jax
import numpy as np
import pytest

from arj import parallel, sim
from arj.geometry import se3_exp
from arj.imitation.experts import Segment, expert_actions, segments_to_actions
from arj.imitation.live import LiveConfig, align_and_repeat, record_demo

SMALL_CAM = sim.GripperConfig(width=128, height=72)
LIVE = LiveConfig(pixel_size=0.004)


def _integrate(T0, actions, dt):
    T = np.asarray(T0, np.float64)
    for a in actions:
        T = T @ np.asarray(se3_exp(a[:6] * dt), np.float64)
    return T


def test_segments_reach_their_goals_exactly():
    T0 = np.asarray(sim.facing_down(0.0, 0.0, 0.5, 0.0), np.float64)
    T1 = np.asarray(sim.facing_down(0.1, -0.05, 0.3, 0.6), np.float64)
    T2 = np.asarray(sim.facing_down(-0.02, 0.04, 0.2, -0.3), np.float64)
    acts = segments_to_actions(T0, [Segment(T1, 0.0), Segment(T2, 1.0, 1.0)], 0.05)
    assert acts.shape[1] == 7 and set(np.unique(acts[:, 6])) == {0.0, 1.0}
    n1 = int(np.sum(acts[:, 6] == 0.0))
    np.testing.assert_allclose(_integrate(T0, acts[:n1], 0.05), T1, atol=2e-5)
    np.testing.assert_allclose(_integrate(T0, acts, 0.05), T2, atol=2e-5)
    # the automatic duration keeps the speed limit of the default expert config (smooth-step peaks at 1.5x
    # the mean speed); the explicit 1 s segment is faster on purpose
    assert np.linalg.norm(acts[:n1, :3], axis=1).max() <= 0.15 * 1.01 + 1e-6
    assert np.linalg.norm(acts[n1:, :3], axis=1).max() > 0.15


def test_expert_rejects_wrong_object():
    info = sim.object_info("camera")
    with pytest.raises(ValueError, match="task"):
        expert_actions("mug", info, 0.025, np.eye(4), np.eye(4), 0.05)
    with pytest.raises(ValueError, match="task"):
        expert_actions("fly", info, 0.025, np.eye(4), np.eye(4), 0.05)


@pytest.fixture(scope="module")
def mug_reach():
    scene = sim.make_scene("mug", gripper=SMALL_CAM)
    demo, check = record_demo(scene, "reach", LIVE)
    return scene, demo, check


def test_reach_aligns_to_mm_and_deg(mug_reach):
    scene, demo, check = mug_reach
    assert check.success and check.pos_err_mm < 2.0
    # the poses and K of the two-device test's one-device run: its subprocess finds these programs compiled
    poses = sim.sample_live_poses(jax.random.PRNGKey(5), 3, "mug")
    r = align_and_repeat(scene, demo, poses, "reach", LIVE)
    assert not r.refused.any()
    # 4 mm cells and a 128 x 72 camera: still well under the thesis' errors
    assert r.pos_err_mm.max() < 3.0, r.pos_err_mm
    assert r.yaw_err_deg.max() < 1.5, r.yaw_err_deg
    true_yaw = np.degrees(np.asarray(poses)[:, 2])
    np.testing.assert_allclose(r.dyaw_deg, true_yaw, atol=1.5)


def test_one_compiled_replay_serves_other_workspaces_cameras_batches_and_lengths(mug_reach):
    """The replay's program takes the model's arrays as inputs and pads K / T (arj.sim.physics.replay_shapes):
    a mug scene of another workspace side and camera, K = 1 or 3, 7 or 20 actions lowers to the same program
    (the persistent compilation cache then serves it), and the padding changes no scene's result."""
    import jax.numpy as jnp

    from arj.imitation import live

    scene, demo, _ = mug_reach
    other = sim.make_scene("mug", 0.45, gripper=sim.GripperConfig(width=48, height=27))
    assert other.mjx_model.geom_size.tolist() != scene.mjx_model.geom_size.tolist()   # a different table

    def hlo(sc, k, t):
        kp, tp = sim.replay_shapes(k, t)
        d = sim.live_data(sc, jnp.zeros((kp, 3), jnp.float32))
        T = jnp.broadcast_to(jnp.eye(4, dtype=jnp.float32), (kp, 4, 4))
        return live._replay_batch.lower(sc, sc.mjx_model, d, T, jnp.zeros((tp, 7), jnp.float32), jnp.int32(t),
                                        jnp.int32(20), jnp.float32(0.2), jnp.float32(1.0)).as_text()

    assert sim.replay_shapes(1, 7) == sim.replay_shapes(3, 900) == (4, sim.ACTION_ROWS_MULTIPLE) == (4, 1024)
    assert sim.replay_shapes(5, 1025) == (5, 2048)
    for bad in ((0, 5), (2, -1), (2.5, 5), (True, 5)):
        with pytest.raises(ValueError, match="expected an integer"):
            sim.replay_shapes(*bad)
    with pytest.raises(ValueError, match="n=2"):
        sim.pad_scenes(jnp.zeros((3, 2)), 2)
    assert hlo(scene, 3, 20) == hlo(other, 1, 7)
    # padded and unpadded batches agree scene by scene
    poses = np.array([[0.02, -0.03, 0.2], [-0.05, 0.04, -0.4], [0.0, 0.06, 1.0]], np.float32)
    data = sim.live_data(scene, jnp.asarray(poses))
    T0 = jax.vmap(lambda d: sim.ee_pose(scene, d))(data)
    acts = jnp.asarray(demo.actions[:9])
    three = live.replay(scene, data, T0, acts, LIVE)
    one = live.replay(scene, parallel.take_rows(data, [1]), T0[1:2], acts, LIVE)
    assert three.qpos.shape[0] == 3 and one.qpos.shape[0] == 1
    np.testing.assert_allclose(np.asarray(one.qpos[0]), np.asarray(three.qpos[1]), atol=1e-6)


def test_refuses_object_outside_workspace(mug_reach):
    scene, demo, _ = mug_reach
    poses = np.array([[0.0, 0.0, 0.3], [0.27, 0.0, 0.2]], np.float32)  # second one sticks out of the map
    r = align_and_repeat(scene, demo, poses, "reach", LIVE)
    assert not r.refused[0] and r.refused[1]
    assert not r.success[1]


def test_guided_explorer_drives_align_and_repeat(mug_reach):
    """The renderer-guided walk as the live phase's explorer: it stops once V(h_live) reaches the demo's (within
    area_tolerance), after fewer frames than its budget, and the alignment is as good as after the scan."""
    from arj.explore import ExploreConfig, RendererConfig, fit_renderer, guided_explorer

    scene, demo, _ = mug_reach
    renderer, _, _, _ = fit_renderer(demo.h_demo, demo.seen, 5, jax.random.PRNGKey(0), 64,
                                     RendererConfig(widths=(8, 8), groups=4, steps=10, batch_size=8, eval_every=5),
                                     progress=False)
    # 4 mm cells: one-sided live views see ~94-96 % of the scanned demo's object cells, so stop at 90 % here
    explorer = guided_explorer(renderer, ExploreConfig(steps=30, step_size=0.02))
    live = dataclasses.replace(LIVE, area_tolerance=0.1)
    poses = np.array([[0.15, -0.12, 0.4], [-0.1, 0.1, -0.3]], np.float32)
    r = align_and_repeat(scene, demo, poses, "reach", live, explorer=explorer)
    assert not r.refused.any()
    assert (r.frames_used < 31).all() and (r.v_live >= 0.9 * demo.v_demo).all(), (r.frames_used, r.v_live)
    assert r.pos_err_mm.max() < 3.0 and r.yaw_err_deg.max() < 1.5, (r.pos_err_mm, r.yaw_err_deg)
    assert not r.looked_again.any()
    # unsure after the walk (every valid scene is, below a confidence bar of 1.01): the scripted scan is fused
    # into h_live and the scene aligned again; look_again=False refuses straight away
    n_scan = sim.default_scan_poses(scene).shape[0]
    unsure = align_and_repeat(scene, demo, poses, "reach", dataclasses.replace(live, min_confidence=1.01), explorer=explorer)
    assert unsure.looked_again.all() and unsure.refused.all()
    assert (unsure.frames_used > r.frames_used).all() and (unsure.frames_used <= r.frames_used + n_scan).all()
    assert (unsure.v_live >= r.v_live).all()
    blunt = align_and_repeat(scene, demo, poses, "reach", dataclasses.replace(live, min_confidence=1.01, look_again=False),
                             explorer=explorer)
    assert not blunt.looked_again.any() and blunt.refused.all()
    assert np.array_equal(blunt.frames_used, r.frames_used)
    with pytest.raises(ValueError, match="explore_poses"):
        align_and_repeat(scene, demo, poses, "reach", LIVE, explore_poses=np.eye(4)[None], explorer=explorer)


# The button one-shot (Table 5.2's first task, 2 live scenes) is checked with the oneshot study's run in
# tests/test_baselines.py::test_oneshot_study_has_c2f_rows, together with a replay from the unaligned start.


def test_scene_keys_depend_on_the_name_not_the_list():
    from arj.experiments._alignrepeat import split_keys

    full = split_keys(0, ("mug", "camera", "kettle", "shoe"))
    alone = split_keys(0, ("kettle",))
    swapped = split_keys(0, ("shoe", "kettle"))
    assert np.array_equal(full["kettle"], alone["kettle"]) and np.array_equal(full["kettle"], swapped["kettle"])
    assert not np.array_equal(full["mug"], full["camera"])
    assert not np.array_equal(full["mug"], split_keys(1, ("mug",))["mug"])


# The reach study's results layout (keys, per-scene records, files) is checked with its baseline rows in
# tests/test_baselines.py::test_reach_study_has_baseline_rows: one run of the study for both.


_SHARDED_SCRIPT = r'''
import dataclasses
import sys
import jax
import numpy as np
from arj import sim
from arj.jaxcache import enable_compilation_cache
from arj.imitation.demo import load_demo
from arj.imitation.live import LiveConfig, align_and_repeat

enable_compilation_cache()
assert jax.device_count() == 2, jax.devices()
scene = sim.make_scene("mug", gripper=sim.GripperConfig(width=128, height=72))   # as SMALL_CAM
live = LiveConfig(pixel_size=0.004, devices=0)
demo = load_demo(sys.argv[2])                    # the mug_reach fixture's demo
poses = np.load(sys.argv[3], allow_pickle=False)  # 3 scenes: padded to 4 over 2 devices
two = align_and_repeat(scene, demo, poses, "reach", live)
np.savez(sys.argv[1], **{k: v for k, v in two._asdict().items() if isinstance(v, np.ndarray)})
'''


def test_live_scenes_over_two_devices_match_one(tmp_path, mug_reach):
    """``LiveConfig.devices=0`` lays the K live scenes over every device (2 forced CPU devices in a subprocess;
    K = 3 is padded to 4): the explored maps and the alignments equal those of one device (this process)
    exactly; the replayed pose errors agree to float32 physics noise (changing K alone on one device moves them
    by ~0.02 mm)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from arj.imitation.demo import save_demo

    scene, demo, _ = mug_reach
    poses = np.asarray(sim.sample_live_poses(jax.random.PRNGKey(5), 3, "mug"))
    root = Path(__file__).resolve().parent.parent
    script = tmp_path / "sharded.py"
    script.write_text(_SHARDED_SCRIPT)
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(root),
               XLA_FLAGS="--xla_force_host_platform_device_count=2")
    out, demo_path, poses_path = tmp_path / "r.npz", tmp_path / "demo.npz", tmp_path / "poses.npy"
    save_demo(demo_path, demo)
    np.save(poses_path, poses)
    proc = subprocess.Popen([sys.executable, str(script), str(out), str(demo_path), str(poses_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    one = align_and_repeat(scene, demo, poses, "reach", LIVE)   # one device, while the subprocess compiles
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err[-3000:]
    two = np.load(out, allow_pickle=False)
    assert two["poses"].shape == (3, 3) and two["h_live"].shape == np.shape(one.h_live)
    np.testing.assert_array_equal(two["h_live"], one.h_live)
    np.testing.assert_array_equal(two["T"], one.T)
    np.testing.assert_array_equal(two["refused"], one.refused)
    np.testing.assert_allclose(two["pos_err_mm"], one.pos_err_mm, atol=0.1)
    np.testing.assert_allclose(two["yaw_err_deg"], one.yaw_err_deg, atol=0.05)
    assert np.max(one.pos_err_mm) < 5.0


def test_live_devices_rejects_bad_counts():
    scene = demo = None  # the arguments are checked before the scene or the demo is used
    poses = np.zeros((1, 3), np.float32)
    with pytest.raises(ValueError, match="devices"):
        align_and_repeat(scene, demo, poses, "reach", dataclasses.replace(LIVE, devices=-1))
    with pytest.raises(ValueError, match="devices"):
        align_and_repeat(scene, demo, poses, "reach", dataclasses.replace(LIVE, devices=jax.device_count() + 1))
    with pytest.raises(ValueError, match="poses.shape"):
        align_and_repeat(scene, demo, np.zeros((2, 2), np.float32), "reach", LIVE)
