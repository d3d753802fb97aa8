"""arj.sim physics: gripper tracking in free space, mug lift, drawer pull, button press, task checks.

Compiles ``gripper.step`` once per scene (mug, drawer, button), ``step_to_pose`` once (mug) and the batched step
once (mug); the drawer and button scenes are built with their test pose as the demo pose, so their start state is
``data0`` (no extra ``reset`` program). The persistent compilation cache makes later runs fast.
"""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from scipy.spatial.transform import Rotation

import arj.sim as sim
from arj import parallel

STEP = jax.jit(sim.step, static_argnums=0)
STEP_TO_POSE = jax.jit(sim.step_to_pose, static_argnums=0)


@pytest.fixture(scope="module")
def mug():
    return sim.make_scene("mug")


def _pose_err(A, B):
    """(position error m, rotation angle deg) between two 4x4 poses."""
    A, B = np.asarray(A, np.float64), np.asarray(B, np.float64)
    R = A[:3, :3].T @ B[:3, :3]
    ang = math.degrees(math.acos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))
    return float(np.linalg.norm(A[:3, 3] - B[:3, 3])), ang


def _goto(sc, d, T_goal, g, n_steps, v_max=0.2, w_max=1.0):
    """Servo the commanded target to ``T_goal`` with velocity actions (EE frame), then hold."""
    dt = sc.info.gripper.config.control_dt
    T_goal = np.asarray(T_goal, np.float64)
    for _ in range(n_steps):
        Tc = np.asarray(sim.fk(d.ctrl[:6]), np.float64)
        p = Tc[:3, :3].T @ (T_goal[:3, 3] - Tc[:3, 3])
        w = Rotation.from_matrix(Tc[:3, :3].T @ T_goal[:3, :3]).as_rotvec()
        v, w = p / dt, w / dt
        v *= min(1.0, v_max / max(np.linalg.norm(v), 1e-12))
        w *= min(1.0, w_max / max(np.linalg.norm(w), 1e-12))
        d = STEP(sc, d, jnp.asarray(np.concatenate([v, w, [g]]), jnp.float32))
    return d


def _world_to_ee_velocity(sc, d, v_world):
    R = np.asarray(sim.fk(d.ctrl[:6]))[:3, :3]
    return R.T @ np.asarray(v_world, np.float64)


def test_velocity_commands_tracked_in_free_space(mug):
    d = mug.data0
    T = np.asarray(sim.ee_pose(mug, d), np.float64)
    dt = mug.info.gripper.config.control_dt
    worst = (0.0, 0.0)
    for twist in ([0.05, -0.03, 0.02, 0.0, 0.0, 0.4], [-0.04, 0.06, -0.05, 0.2, -0.15, 0.0],
                  [0.0, 0.0, 0.08, 0.0, 0.0, -0.8]):
        X = np.zeros((4, 4))
        v, w = np.asarray(twist[:3]), np.asarray(twist[3:])
        X[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
        X[:3, 3] = v
        for _ in range(8):
            d = STEP(mug, d, jnp.asarray(twist + [0.0], jnp.float32))
            T = T @ scipy.linalg.expm(X * dt)
            e = _pose_err(sim.ee_pose(mug, d), T)
            worst = (max(worst[0], e[0]), max(worst[1], e[1]))
    assert worst[0] <= 1e-3 and worst[1] <= 0.5, worst
    moved = _pose_err(sim.ee_pose(mug, mug.data0), T)
    assert moved[0] > 0.02 and moved[1] > 5  # it really moved


def test_pose_target_mode_reaches_target(mug):
    d = mug.data0
    T_goal = np.array(sim.facing_down(0.12, -0.08, 0.35, 0.7))
    T_goal[:3, :3] = T_goal[:3, :3] @ Rotation.from_euler("xy", [0.1, -0.08]).as_matrix()
    dt = mug.info.gripper.config.control_dt
    prev = np.asarray(sim.ee_pose(mug, d))
    for _ in range(30):
        d = STEP_TO_POSE(mug, d, jnp.asarray(T_goal, jnp.float32), 0.0)
        cur = np.asarray(sim.ee_pose(mug, d))
        assert np.abs(cur[:3, 3] - prev[:3, 3]).max() <= 0.2 * dt * 1.2 + 1e-4  # speed limit (+ servo lag)
        prev = cur
    e = _pose_err(sim.ee_pose(mug, d), T_goal)
    assert e[0] <= 1e-3 and e[1] <= 0.5, e
    with pytest.raises(ValueError, match="T_target"):
        sim.step_to_pose(mug, d, jnp.eye(3))


def test_malformed_actions_raise(mug):
    d = mug.data0
    for bad in (jnp.zeros(6), jnp.zeros((2, 7)), jnp.array([0, 0, 0, 0, 0, 0, jnp.nan]),
                jnp.array([0, 0, 0, 0, 0, 0, 1.5]), jnp.array([jnp.inf, 0, 0, 0, 0, 0, 0])):
        with pytest.raises(ValueError, match="action"):
            sim.step(mug, d, bad)
    with pytest.raises(ValueError, match="actions"):
        sim.rollout(mug, d, jnp.zeros(7))
    with pytest.raises(ValueError, match="action"):
        sim.batched_step(mug, d, jnp.zeros((3, 5)))


def _approach(sc, d, frame, g, lift=0.1, z_extra=0.0):
    """Above the frame at a travel height, then down to it (z_extra above the frame's point)."""
    T = np.asarray(sim.object_T(sc, d)) @ sc.info.object.ee_pose(frame)
    T[2, 3] += z_extra
    high = T.copy()
    high[2, 3] = max(T[2, 3] + lift, sc.info.object.height + 0.05)
    d = _goto(sc, d, high, g, 45)
    d = _goto(sc, d, T, g, 40)
    return d, T


def test_mug_lifted_by_its_handle(mug):
    pose = jnp.array([0.06, -0.05, 0.5])
    d0 = sim.reset(mug, pose)
    d, T = _approach(mug, d0, "grasp", 0.0)
    assert _pose_err(sim.ee_pose(mug, d), T)[0] < 2e-3
    assert not bool(sim.task_success(mug, d))
    lift = jnp.asarray(np.concatenate([_world_to_ee_velocity(mug, d, [0, 0, 0.1]), [0, 0, 0]]), jnp.float32)
    # control: lifting with the gripper open leaves the mug on the table
    d_open = d
    for _ in range(10):
        d_open = STEP(mug, d_open, jnp.concatenate([lift[:6], jnp.zeros(1)]))
    assert float(sim.object_T(mug, d_open)[2, 3]) < 0.01
    # squeeze, then lift 7.5 cm
    for _ in range(6):
        d = STEP(mug, d, jnp.array([0, 0, 0, 0, 0, 0, 1.0]))
    z_mug0, z_ee0 = float(sim.object_T(mug, d)[2, 3]), float(sim.ee_pose(mug, d)[2, 3])
    for _ in range(15):
        d = STEP(mug, d, jnp.concatenate([lift[:6], jnp.ones(1)]))
    for _ in range(4):
        d = STEP(mug, d, jnp.array([0, 0, 0, 0, 0, 0, 1.0]))
    dz_mug = float(sim.object_T(mug, d)[2, 3]) - z_mug0
    dz_ee = float(sim.ee_pose(mug, d)[2, 3]) - z_ee0
    assert dz_ee > 0.07
    assert dz_mug > 0.85 * dz_ee, (dz_mug, dz_ee)
    assert bool(sim.mug_lifted(mug, d)) and bool(sim.task_success(mug, d))


def test_drawer_opened_by_pulling_its_handle():
    pose = (0.1, 0.05, 0.3)
    sc = sim.make_scene("drawer", pose=pose)
    d = sc.data0
    d, T = _approach(sc, d, "handle0", 0.0)
    for _ in range(6):
        d = STEP(sc, d, jnp.array([0, 0, 0, 0, 0, 0, 1.0]))
    assert float(sim.drawer_opening(sc, d, 0)) < 0.005 and not bool(sim.task_success(sc, d))
    pull_world = np.asarray(sim.object_T(sc, d))[:3, :3] @ np.array([0.0, -1.0, 0.0]) * 0.1
    pull = jnp.asarray(np.concatenate([_world_to_ee_velocity(sc, d, pull_world), [0, 0, 0, 1.0]]), jnp.float32)
    for _ in range(40):  # 0.2 m
        d = STEP(sc, d, pull)
    opening = [float(sim.drawer_opening(sc, d, k)) for k in range(3)]
    assert opening[0] > 0.17, opening
    assert max(opening[1:]) < 0.01, opening
    np.testing.assert_allclose(np.asarray(sim.object_pose(sc, d)), np.asarray(pose), atol=1e-5)  # root held
    assert bool(sim.drawer_opened(sc, d)) and bool(sim.task_success(sc, d))


def test_button_depressed_by_pushing_down():
    sc = sim.make_scene("button", pose=(-0.08, 0.1, -0.6))
    d = sc.data0
    tip = sc.info.gripper.tip_offset
    d, T = _approach(sc, d, "press", 1.0, z_extra=tip + 0.002)   # closed finger tips just above the cap
    assert float(sim.tasks.button_depression(sc, d)) < 0.001
    assert bool(sim.gripper_closed(sc, d)) and not bool(sim.task_success(sc, d))
    down = jnp.asarray(np.concatenate([_world_to_ee_velocity(sc, d, [0, 0, -0.03]), [0, 0, 0, 1.0]]), jnp.float32)
    for _ in range(10):  # 15 mm down
        d = STEP(sc, d, down)
    depth = float(sim.tasks.button_depression(sc, d))
    assert depth > sc.info.object.param("press_threshold"), depth
    assert bool(sim.button_pressed(sc, d)) and bool(sim.task_success(sc, d))
    # the spring pushes it back when the gripper retreats
    for _ in range(10):
        d = STEP(sc, d, jnp.concatenate([-down[:6], jnp.ones(1)]))
    assert float(sim.tasks.button_depression(sc, d)) < 0.002


def test_batched_step_matches_single_scene_steps(mug):
    poses = sim.sample_live_poses(jax.random.PRNGKey(3), 2, "mug")
    data = sim.live_data(mug, poses)
    acts = jnp.array([[0.05, 0.0, 0.02, 0.0, 0.0, 0.3, 0.0], [-0.02, 0.04, 0.0, 0.1, 0.0, -0.2, 1.0]])
    out = data
    for _ in range(3):
        out = sim.batched_step(mug, out, acts)
    for k in range(2):
        d = parallel.take_rows(data, k)
        for _ in range(3):
            d = STEP(mug, d, acts[k])
        np.testing.assert_allclose(np.asarray(out.qpos[k]), np.asarray(d.qpos), atol=2e-5)
    assert np.abs(np.asarray(out.qpos[0] - out.qpos[1])).max() > 0.01  # the scenes differ
