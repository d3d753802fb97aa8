"""arj.sim objects, scenes, live-scene sampling and the kinematic gripper pose setter (no physics compile)."""
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import scipy.linalg
import scipy.spatial.transform

import arj.sim as sim
from arj.geometry import HeightmapSpec, d435
from arj.sim.objects import BIT_FINGER, BIT_GRASP, BIT_SUPPORT, BIT_TABLE

ALLOWED_TYPES = {int(mujoco.mjtGeom.mjGEOM_PLANE), int(mujoco.mjtGeom.mjGEOM_BOX), int(mujoco.mjtGeom.mjGEOM_CAPSULE),
                 int(mujoco.mjtGeom.mjGEOM_SPHERE)}


@pytest.fixture(scope="module")
def scenes():
    return {name: sim.make_scene(name) for name in sim.OBJECT_NAMES}


def _geom_xy_extent(m, d, g):
    """Half extent of geom g's top-down projection about its centre, world x and y (m)."""
    t, size, R = int(m.geom_type[g]), m.geom_size[g], d.geom_xmat[g].reshape(3, 3)
    if t == mujoco.mjtGeom.mjGEOM_BOX:
        return np.abs(R[:2, :]) @ size
    if t == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return np.abs(R[:2, 2]) * size[1] + size[0]
    return np.full(2, size[0])


def test_every_object_builds_with_supported_geoms_and_materials(scenes):
    for name, sc in scenes.items():
        m = sc.mj_model
        assert m.nmat >= 1, name
        assert set(np.unique(m.geom_type).tolist()) <= ALLOWED_TYPES, name
        assert np.all(m.geom_matid >= 0), f"{name}: every geom has a material"
        obj = set(sc.info.ids.object_geoms)
        assert len(obj) >= 2, name
        # contacts only between the intended groups (and so only MJX-supported type pairs)
        for g1, g2 in zip(*np.nonzero(np.ones((m.ngeom, m.ngeom)))):
            if g1 >= g2:
                continue
            c = (m.geom_contype[g1] & m.geom_conaffinity[g2]) | (m.geom_contype[g2] & m.geom_conaffinity[g1])
            if c:
                bits = {int(m.geom_contype[g1]), int(m.geom_contype[g2])}
                allowed = ({BIT_TABLE, BIT_FINGER}, {BIT_TABLE, BIT_SUPPORT}, {BIT_FINGER, BIT_GRASP})
                assert bits in allowed, (name, bits)


def test_mug_has_staves_bottom_and_capsule_handle(scenes):
    m = scenes["mug"].mj_model
    ids = scenes["mug"].info.ids.object_geoms
    types = m.geom_type[list(ids)]
    staves = [g for g in ids if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX and m.geom_size[g][2] > 0.03]
    assert len(staves) >= 12
    handle = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "obj_handle")
    assert m.geom_type[handle] == mujoco.mjtGeom.mjGEOM_CAPSULE
    assert (types == mujoco.mjtGeom.mjGEOM_CAPSULE).sum() >= 1
    assert scenes["mug"].info.object.kind == "free"


def test_footprint_contains_every_object_geom(scenes):
    for name, sc in scenes.items():
        m = sc.mj_model
        d = mujoco.MjData(m)
        d.qpos[:] = np.asarray(sc.data0.qpos)
        if m.nmocap:
            d.mocap_pos[:] = np.asarray(sc.data0.mocap_pos)
            d.mocap_quat[:] = np.asarray(sc.data0.mocap_quat)
        mujoco.mj_kinematics(m, d)
        hx, hy = sc.info.object.half_extents
        top = 0.0
        for g in sc.info.ids.object_geoms:
            ext = _geom_xy_extent(m, d, g)
            x, y, z = d.geom_xpos[g]
            assert abs(x) + ext[0] <= hx + 1e-6 and abs(y) + ext[1] <= hy + 1e-6, (name, m.geom(g).name)
            assert math.hypot(abs(x) + ext[0], abs(y) + ext[1]) <= sc.info.object.radius + 0.02, name
            top = max(top, z)
        assert top < sc.info.object.height + 1e-6, name


def test_reach_objects_differ_and_have_no_rotational_symmetry(scenes):
    spec = HeightmapSpec(x_min=-0.16, x_max=0.16, y_min=-0.16, y_max=0.16, pixel_size=0.004)
    maps = {n: sim.ortho_heightmap(scenes[n], scenes[n].data0, spec) for n in sim.REACH_OBJECTS}
    for n, h in maps.items():
        mask = h > 0.005
        assert mask.sum() > 100, n
        for k in (1, 2, 3):  # 90, 180, 270 deg: the object's footprint must change
            rot = np.rot90(mask, k)
            assert (rot ^ mask).sum() > 0.1 * mask.sum(), (n, k)
    names = list(maps)
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            a, b = maps[names[i]] > 0.005, maps[names[j]] > 0.005
            assert (a ^ b).sum() > 0.2 * max(a.sum(), b.sum()), (names[i], names[j])


def test_interaction_frames_and_params():
    mug = sim.object_info("mug")
    x, y, z, yaw = mug.frame("grasp")
    assert abs(x - 0.066) < 1e-9 and 0.02 < z < 0.08
    T = mug.ee_pose("grasp")
    np.testing.assert_allclose(T[:3, 2], [0, 0, -1], atol=1e-12)          # facing down
    np.testing.assert_allclose(T[:3, 0], [math.cos(yaw), math.sin(yaw), 0], atol=1e-12)
    assert sim.object_info("drawer").param("open_threshold") == 0.15
    assert sim.object_info("button").param("press_threshold") > 0
    assert len(sim.object_info("drawer").joints) == 3
    with pytest.raises(ValueError, match="frame"):
        mug.frame("nope")
    with pytest.raises(ValueError, match="param"):
        mug.param("nope")


def test_bad_object_name_and_workspace_raise():
    with pytest.raises(ValueError, match="object_name"):
        sim.make_scene("teapot")
    with pytest.raises(ValueError, match="object_name"):
        sim.sample_live_poses(jax.random.PRNGKey(0), 3, "teapot")
    with pytest.raises(ValueError, match="too small"):
        sim.make_scene("drawer", 0.4)
    with pytest.raises(ValueError, match="too small"):
        sim.sample_live_poses(jax.random.PRNGKey(0), 3, "drawer", workspace=0.5)
    with pytest.raises(ValueError, match="workspace"):
        sim.make_scene("mug", -1.0)
    with pytest.raises(ValueError, match="pose"):
        sim.make_scene("mug", 0.5, pose=(0.24, 0.0, 0.0))
    with pytest.raises(ValueError, match="n="):
        sim.sample_live_poses(jax.random.PRNGKey(0), 0, "mug")


@pytest.mark.parametrize("name", ["mug", "drawer", "shoe"])
def test_live_poses_deterministic_inside_workspace(name):
    key = jax.random.PRNGKey(7)
    a = np.asarray(sim.sample_live_poses(key, 200, name))
    b = np.asarray(sim.sample_live_poses(key, 200, name))
    c = np.asarray(sim.sample_live_poses(jax.random.PRNGKey(8), 200, name))
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 0.01
    info = sim.object_info(name)
    w = sim.default_workspace(name)
    assert np.all(np.abs(np.degrees(a[:, 2])) <= 45.0 + 1e-4)
    assert np.degrees(a[:, 2]).max() > 30 and np.degrees(a[:, 2]).min() < -30
    hx, hy = info.half_extents
    for x, y, yaw in a:  # the turned footprint rectangle's corners stay inside
        c_, s_ = math.cos(yaw), math.sin(yaw)
        for sx in (-1, 1):
            for sy in (-1, 1):
                px = x + c_ * sx * hx - s_ * sy * hy
                py = y + s_ * sx * hx + c_ * sy * hy
                assert abs(px) <= w / 2 + 1e-5 and abs(py) <= w / 2 + 1e-5
    # positions spread over the allowed range
    assert np.abs(a[:, 0]).max() > 0.5 * (w / 2 - info.radius)
    d = np.asarray(sim.sample_live_poses(key, 50, name, yaw_range_deg=(-10, 10), demo_yaw=1.0))
    assert np.all(np.abs(d[:, 2] - 1.0) <= math.radians(10) + 1e-5)


def test_live_data_poses_objects_in_one_model():
    for name in ("mug", "drawer", "camera"):
        sc = sim.make_scene(name)
        poses = sim.sample_live_poses(jax.random.PRNGKey(1), 4, name)
        data = sim.live_data(sc, poses)
        got = np.asarray(jax.vmap(lambda d: sim.object_pose(sc, d))(data))
        np.testing.assert_allclose(got[:, :2], np.asarray(poses)[:, :2], atol=1e-5)
        np.testing.assert_allclose(np.cos(got[:, 2] - np.asarray(poses)[:, 2]), 1.0, atol=1e-6)
        # the object's geoms moved with it (kinematics ran), the demo scene is at the centre
        g = sc.info.ids.object_geoms[0]
        assert np.abs(np.asarray(data.geom_xpos[:, g, :2]) - np.asarray(sc.data0.geom_xpos[g, :2])).max() > 1e-3
        np.testing.assert_allclose(np.asarray(sim.object_pose(sc, sc.data0)), 0.0, atol=1e-6)
        if name == "drawer":  # children of the root (drawers) follow the root
            b = mujoco.mj_name2id(sc.mj_model, mujoco.mjtObj.mjOBJ_BODY, "obj_drawer0")
            rel = np.asarray(data.xpos[:, b] - data.xpos[:, sc.info.ids.obj_body])
            np.testing.assert_allclose(np.linalg.norm(rel, axis=-1), np.linalg.norm(sc.data0.xpos[b]), atol=1e-5)


def test_kinematic_pose_setter_and_camera(scenes):
    sc = scenes["kettle"]
    rng = np.random.default_rng(0)
    # jitted as the library runs it (one program, not ~200 eager ops of mjx.kinematics compiled one by one)
    set_pose = jax.jit(sim.set_gripper_pose, static_argnums=0)
    for _ in range(5):
        x, y, z = rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(0.1, 0.6)
        roll, pitch, yaw = rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-3, 3)
        T = np.eye(4)
        R = scipy.spatial.transform.Rotation.from_euler("xyz", [roll, pitch, yaw]).as_matrix()
        T[:3, :3] = R @ np.diag([1.0, -1.0, -1.0])
        T[:3, 3] = (x, y, z)
        d = set_pose(sc, sc.data0, jnp.asarray(T), 0.3)
        E = np.asarray(sim.ee_pose(sc, d))
        np.testing.assert_allclose(E, T, atol=2e-5)
        C = np.asarray(sim.camera_pose(sc, d))
        np.testing.assert_allclose(C[:3, 2], T[:3, 2], atol=1e-5)  # looks along the approach axis
        np.testing.assert_allclose(C, T @ sc.info.gripper.T_ee_cam_array(), atol=2e-5)
        q = np.asarray(sim.fk(d.ctrl[:6]))
        np.testing.assert_allclose(q, T, atol=2e-5)  # the targets were set too
    start = np.asarray(sim.ee_pose(sc, sc.data0))
    np.testing.assert_allclose(start[:3, 3], [0, 0, sim.START_HEIGHT], atol=1e-6)
    np.testing.assert_allclose(start[:3, 2], [0, 0, -1], atol=1e-6)
    with pytest.raises(ValueError, match="T_world_ee"):
        sim.set_gripper_pose(sc, sc.data0, jnp.eye(3))


def test_se3_exp_matches_matrix_exponential():
    rng = np.random.default_rng(1)
    for scale in (1e-6, 0.1, 1.0, 3.0):
        xi = rng.normal(size=6) * scale
        X = np.zeros((4, 4))
        v, w = xi[:3], xi[3:]
        X[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
        X[:3, 3] = v
        np.testing.assert_allclose(np.asarray(sim.se3_exp(jnp.asarray(xi))), scipy.linalg.expm(X), atol=3e-6)


def test_ik_fk_roundtrip_and_unwrap():
    q = jnp.array([0.1, -0.2, 0.3, 3.0, 0.2, -0.1])
    q2 = sim.ik(sim.fk(q), q)
    np.testing.assert_allclose(np.asarray(q2), np.asarray(q), atol=1e-5)
    q_ref = jnp.array([0.0, 0.0, 0.0, 3.1, 0.0, 0.0])
    q3 = sim.ik(sim.fk(jnp.array([0, 0, 0, -3.1, 0, 0.0])), q_ref)  # turns the short way, past pi
    assert abs(float(q3[3]) - (2 * math.pi - 3.1)) < 1e-5


def test_wrist_camera_sees_the_object_from_the_start_pose(scenes):
    sc = scenes["mug"]
    assert sc.info.intrinsics == d435(320, 180)
    r = sim.render_depth(sc.mjx_model, sc.data0, sim.camera_pose(sc, sc.data0)[None], sc.info.intrinsics,
                         geom_mask=sim.render_mask(sc))
    gid = np.asarray(r.geom_id[0])
    obj = np.isin(gid, sc.info.ids.object_geoms)
    assert obj.sum() > 200
    assert not np.isin(gid, sc.info.ids.gripper_geoms).any()
    depth = np.asarray(r.depth[0])
    cam_z = float(sim.camera_pose(sc, sc.data0)[2, 3])
    assert abs(depth[gid == sc.info.ids.table_geom].max() - cam_z) < 0.3  # table at camera height (oblique rays)
    assert abs(depth[obj].min() - (cam_z - 0.09)) < 0.01                  # mug rim 9 cm high


def test_distractors_are_per_scene_state():
    sc = sim.make_scene("peg", n_distractors=4, distractor_seed=3)
    assert len(sc.info.distractors) == 4
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    poses = jax.vmap(lambda k: sim.sample_distractor_poses(k, sc, jnp.zeros(3)))(keys)
    assert poses.shape == (3, 4, 3)
    p = np.asarray(poses)
    assert np.all(np.abs(p[..., :2]) <= sc.info.workspace / 2)
    r = np.array([d.radius for d in sc.info.distractors])
    assert np.all(np.linalg.norm(p[..., :2], axis=-1) > sc.info.object.radius + r)
    d = sim.set_distractor_poses(sc, sc.data0, poses[0])
    mid = np.asarray(sc.info.ids.distractor_mocap)
    np.testing.assert_allclose(np.asarray(d.mocap_pos[mid, :2]), p[0, :, :2], atol=1e-6)
    with pytest.raises(ValueError, match="poses.shape"):
        sim.set_distractor_poses(sc, sc.data0, poses[0, :2])
    ring = sim.make_scene("peg", gripper=sim.GripperConfig(ring=True))
    assert ring.mj_model.ngeom == sc.mj_model.ngeom - 4 + 4  # 4 ring boxes instead of 4 distractors
