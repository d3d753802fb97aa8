"""BC and C2F baselines on tiny configs: labels against the true poses, training, checkpoints, rollouts with the
replayed interaction, and the baseline rows of the reach / one-shot study tables."""
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arj import sim
from arj.geometry import apply_planar_offset, planar_offset
from arj.baselines import bc, c2f
from arj.baselines import common as C
from arj.config import load_config
from arj.imitation.live import LiveConfig, record_demo

CAM = sim.GripperConfig(width=128, height=72)
LIVE = LiveConfig(pixel_size=0.004)
TINY_NET = C.NetSettings(channels=(4, 8, 8, 8), fc=(16, 16, 16))
# One jitted step per call (cpu_unroll=1): each training program compiles one step, not a block of 8 unrolled
# ones (~3 s against ~26 s each); test_train_regressors covers the unrolled, masked blocks of the default.
TINY_TRAIN = C.TrainConfig(epochs=1, batch_size=8, min_steps=4, chunks=1, cpu_unroll=1)
TINY_BC = bc.BCSettings(horizon=2, rollout_steps=3, train=TINY_TRAIN, net=TINY_NET)
TINY_C2F = c2f.C2FSettings(samples=8, samples_star=12, frames_per_traj=2, train=TINY_TRAIN, net=TINY_NET)
# 12 C2F images = 6 approach + 6 last-inch: every wrist render of the mug below is a batch of 6 (one compiled
# render_observations), and every C2F training set has 12 rows (one compiled training step, the checkpoint
# test's too)
C2F_ROWS = 12


def _facing(key, n, z=0.5):
    return C.random_start_poses(key, n, 0.5, z, 1.0, 90.0)


def test_planar_offset_inverts_apply_offset_and_follows_ee_frame():
    T = _facing(jax.random.PRNGKey(0), 16)
    G = _facing(jax.random.PRNGKey(1), 16)
    off = planar_offset(T, G)
    np.testing.assert_allclose(np.asarray(apply_planar_offset(T, off)), np.asarray(G), atol=2e-6)
    # EE frame facing down at yaw 0: EE x = world +x, EE y = world -y; dyaw is the world CCW yaw
    T0 = sim.facing_down(0.0, 0.0, 0.5, 0.0)
    G0 = sim.facing_down(0.1, 0.05, 0.5, 0.3)
    np.testing.assert_allclose(np.asarray(planar_offset(T0, G0)), [0.1, -0.05, 0.3], atol=1e-6)


def test_expert_velocity_saturates_and_moves_towards_goal():
    T = sim.facing_down(0.0, 0.0, 0.5, 0.0)
    far = sim.facing_down(0.2, 0.0, 0.5, 0.5)
    v = np.asarray(bc.expert_velocity(T, far, 2.0, 0.15, 0.8))
    np.testing.assert_allclose(v[:2], [0.15, 0.0], atol=1e-6)        # speed limit along EE x
    assert v[2] == pytest.approx(-0.8)                                # world yaw up = negative EE w_yaw
    near = sim.facing_down(0.01, 0.0, 0.5, 0.0)
    np.testing.assert_allclose(np.asarray(bc.expert_velocity(T, near, 2.0, 0.15, 0.8)), [0.02, 0.0, 0.0], atol=1e-6)
    # integrating the expert converges to the goal
    Ts, _ = bc._expert_rollout(T[None], far[None], 0.05, 120, 2.0, 0.15, 0.8, 0.5)
    np.testing.assert_allclose(np.asarray(Ts[0, -1]), np.asarray(far), atol=2e-3)


def test_train_regressors_lowers_loss_on_its_own_rows():
    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    x = jax.random.uniform(k1, (96, 64, 64, 2))
    y = jnp.stack([x[..., 0].mean((1, 2)), x[..., 1].mean((1, 2)) * 2.0, x[:, :32, :, 0].mean((1, 2))], -1)
    y = (y - y.mean(0)) * 20.0
    # 123 steps in unrolled blocks of 2: the CPU path of the default config, its last block masked past the end
    cfg = C.TrainConfig(epochs=41, batch_size=16, min_steps=10, chunks=2, lr=3e-3, cpu_unroll=2)
    reg, info = C.train_regressors(k2, x, y, [48, 48], cfg, TINY_NET, offsets=[0, 48])
    assert np.all(info["loss_last"] < 0.5 * info["loss_first"]), info
    assert info["steps"].tolist() == [123, 123]
    # target normalisation comes from each member's own rows
    np.testing.assert_allclose(np.asarray(reg.y_mean[1]), np.asarray(y[48:].mean(0)), rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="counts"):
        C.train_regressors(k2, x, y, [97], cfg, TINY_NET)


def test_checkpoint_round_trip(tmp_path):
    x = jax.random.uniform(jax.random.PRNGKey(3), (C2F_ROWS, 64, 64, 2))
    y = jax.random.normal(jax.random.PRNGKey(4), (C2F_ROWS, 3))
    reg, _ = C.train_regressors(jax.random.PRNGKey(5), x, y, [C2F_ROWS, 6], TINY_TRAIN, TINY_NET)
    path = C.save_regressor(tmp_path / "ck.npz", reg, {"rows": ["a", "b"]})
    back, meta = C.load_regressor(path, C.regressor_template(TINY_NET, 2))
    assert meta["rows"] == ["a", "b"]
    for a, b in zip(jax.tree_util.tree_leaves(reg), jax.tree_util.tree_leaves(back)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    p0 = C.predict(C.member(reg, 1), x[:4], TINY_NET)
    p1 = C.predict(C.member(back, 1), x[:4], TINY_NET)
    np.testing.assert_array_equal(np.asarray(p0), np.asarray(p1))
    with pytest.raises(ValueError):  # another architecture
        C.load_regressor(path, C.regressor_template(C.NetSettings(channels=(4, 8, 8, 16), fc=(16, 16, 16)), 2))


@pytest.fixture(scope="module")
def mug():
    scene = sim.make_scene("mug", gripper=CAM)
    demo, _ = record_demo(scene, "reach", LIVE)
    return scene, demo


def test_data_labels_match_true_poses_and_true_bottleneck_reaches_reference(mug):
    scene, demo = mug
    X = demo.X_demo_start
    d = c2f.collect(scene, jax.random.PRNGKey(7), C2F_ROWS, X, TINY_C2F)
    assert d.approach_obs.shape == (6, 64, 64, 2) and d.last_obs.shape == (6, 64, 64, 2)
    for T, y, obj in ((d.approach_T, d.approach_y, d.approach_obj), (d.last_T, d.last_y, d.last_obj)):
        np.testing.assert_allclose(np.asarray(apply_planar_offset(T, y)), np.asarray(C.bottleneck_poses(scene, obj, X)),
                                   atol=1e-5)
    assert np.abs(np.asarray(d.last_y[:, :2])).max() <= TINY_C2F.last_inch_xy + 1e-6
    assert np.isfinite(np.asarray(d.approach_obs)).all() and float(d.approach_obs[..., 1].max()) > 0.1
    b = bc.collect(scene, jax.random.PRNGKey(8), 3, X, TINY_BC)   # 3 x 2 periods: a batch of 6 renders
    goal = jnp.repeat(C.bottleneck_poses(scene, b.obj_poses, X), TINY_BC.horizon, 0)
    np.testing.assert_allclose(np.asarray(b.vel), np.asarray(bc.expert_velocity(b.T_world_ee, goal, 2.0, 0.15, 0.8)),
                               atol=1e-5)
    # starting the recorded interaction at the true bottleneck reaches the true reference pose
    poses = sim.sample_live_poses(jax.random.PRNGKey(9), 2, "mug")
    out = C.replay_outcome(scene, poses, C.bottleneck_poses(scene, poses, X), demo.actions, "reach", X, LIVE)
    assert out.success.all() and out.pos_err_mm.max() < 1.5 and out.start_pos_err_mm.max() < 1e-3
    # ... and from the unaligned demo start pose it does not
    out = C.replay_outcome(scene, poses, np.repeat(X[None], 2, 0), demo.actions, "reach", X, LIVE)
    assert out.pos_err_mm.min() > 20.0


def test_reach_study_has_baseline_rows(tmp_path):
    from arj.experiments import reach

    cfg = load_config(reach.ReachConfig, None, [
        "objects=['mug']", "scenes=2", "gripper.width=128", "gripper.height=72", "live.pixel_size=0.004",
        "explorer=scan",
        "figures=false"])
    cfg = dataclasses.replace(cfg, bc=TINY_BC, c2f=dataclasses.replace(TINY_C2F, samples=C2F_ROWS))
    res = reach.run(cfg, tmp_path, progress=False)
    saved = json.loads((tmp_path / "results.json").read_text())
    o = saved["objects"]["mug"]
    assert set(o["baselines"]) == {"bc1", "bc50", "bc100", "c2f"}
    for row, m in o["baselines"].items():
        for k in ("pos_err_mm_mean", "pos_err_mm_std", "yaw_err_deg_mean", "yaw_err_deg_std", "refused", "scenes"):
            assert k in m, (row, k)
        assert m["scenes"] == 2 and len(m["per_scene"]) == 2 and np.isfinite(m["pos_err_mm_mean"])
        # the row's numbers are its scenes' numbers (per-scene errors measured against the true reach reference)
        per = m["per_scene"]
        assert m["pos_err_mm_mean"] == pytest.approx(np.mean([r["pos_err_mm"] for r in per]), rel=1e-6)
        assert m["yaw_err_deg_mean"] == pytest.approx(np.mean([r["yaw_err_deg"] for r in per]), rel=1e-6)
        assert m["start_pos_err_mm_mean"] == pytest.approx(np.mean([r["start_pos_err_mm"] for r in per]), rel=1e-6)
    assert o["baselines"]["bc100"]["trajectories"] == 100 and o["baselines"]["bc1"]["samples"] == TINY_BC.horizon
    # the "Ours" row: its layout and numbers, unchanged by the baselines beside it
    for k in ("pos_err_mm_mean", "pos_err_mm_std", "yaw_err_deg_mean", "yaw_err_deg_std", "refused", "scenes"):
        assert k in o
    assert o["scenes"] == 2 and len(o["per_scene"]) == 2
    assert o["pos_err_mm_mean"] < 3.0
    assert res["objects"]["mug"]["refused"] == o["refused"] and (tmp_path / "demo_mug.npz").exists()
    table = (tmp_path / "table_5_1.txt").read_text()
    for line in ("BC-1 (arj)", "BC-1 thesis", "BC-100 (arj)", "C2F (arj)", "C2F thesis", "Ours (arj)"):
        assert line in table
    assert "10.1-8.7" in table  # the thesis' C2F mug cell
    assert (tmp_path / "bc_mug.npz").exists() and (tmp_path / "c2f_mug.npz").exists()
    back, meta = C.load_regressor(tmp_path / "bc_mug.npz", C.regressor_template(TINY_NET, 3))
    assert meta["rows"] == ["bc1", "bc50", "bc100"]
    assert res["table"] == saved["table"]


def test_oneshot_study_has_c2f_rows(tmp_path):
    from arj.experiments import oneshot

    cfg = load_config(oneshot.OneshotConfig, None, [
        "tasks=['button']", "scenes=2", "gripper.width=128", "gripper.height=72", "live.pixel_size=0.004",
        "explorer=scan",
        "figures=false"])
    cfg = dataclasses.replace(cfg, c2f=TINY_C2F)
    oneshot.run(cfg, tmp_path, progress=False)
    saved = json.loads((tmp_path / "results.json").read_text())
    t = saved["tasks"]["button"]
    # Ours: the button pressed in both live scenes, after the expert pressed it in its own demo scene
    assert t["successes"] == 2 and t["refused"] == 0 and t["demo_check"]["success"], t
    # ... and a replay from an unaligned start (the demo's own start pose) misses the shifted button
    from arj.imitation.demo import load_demo
    from arj.imitation.live import check_outcome

    scene = sim.make_scene("button", gripper=cfg.gripper)
    demo = load_demo(tmp_path / "demo_button.npz")
    poses = np.array([[r["x"], r["y"], np.radians(r["yaw_deg"])] for r in t["per_scene"]], np.float32)
    ok, _, _ = check_outcome(scene, "button", sim.live_data(scene, poses), np.repeat(demo.X_demo_start[None], 2, 0),
                             demo.actions, cfg.live)
    assert not ok.any()
    assert set(t["baselines"]) == {"c2f", "c2f_star"}
    for row, m in t["baselines"].items():
        assert m["successes"] + m["failures"] + m["refused"] == m["scenes"] == 2
        assert len(m["per_scene"]) == 2
    assert t["baselines"]["c2f"]["samples"] == 8 and t["baselines"]["c2f_star"]["samples"] == 12
    table = saved["table"]
    for s in ("C2F (arj)", "C2F thesis", "C2F* (arj)", "C2F* thesis", "13-7", "16-4"):
        assert s in table
