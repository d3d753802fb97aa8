"""arj.sim.camera against MuJoCo C's mj_multiRay on random scenes of planes, boxes, spheres, capsules and
ellipsoids (small images; one 320 x 180 case)."""
import numpy as np
import pytest

import jax.numpy as jnp
import mujoco
from mujoco import mjx

from arj.geometry import d435, depth_to_points, pose_from_xyzrpy, transform_points
from arj.sim import camera
from arj.sim.camera import render_depth, render_depth_scenes

TOL = 1e-4  # m, issue 3
TIE = 1e-5  # m: two surfaces this close along a ray count as tied (float32 and id packing resolve no finer)


# ----------------------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------------------
def exact_model(m):
    """Copy of ``m`` whose mj_multiRay tests every geom (``body_bvhadr = -1`` switches its body culling off),
    i.e. gives exactly ``mj_ray``'s answer. Stock mj_multiRay (MuJoCo 4.0.1) culls a body by its inertial-frame
    bounding box centred at ``bvh_aabb[:3] + xipos`` without rotating the offset by ``ximat``: for a body
    whose principal axes are turned (non-identity ``body_iquat``), such as arj's mug, it misses real hits."""
    m2 = m.__copy__()
    m2.body_bvhadr[:] = -1
    return m2


def c_render(m, d, T, intr, max_depth=10.0):
    """Reference: mj_multiRay per image. Returns z-depth float64[B, H, W] (0 = no hit), geom id int32, rays."""
    H, W = intr.height, intr.width
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    r = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones((H, W))], -1).reshape(-1, 3)
    B = T.shape[0]
    depth = np.zeros((B, H * W))
    gid = np.full((B, H * W), -1, np.int32)
    vecs = np.zeros((B, H * W, 3))
    for b in range(B):
        R = np.asarray(T[b, :3, :3], np.float64)
        o = np.asarray(T[b, :3, 3], np.float64)
        vec = r @ R.T  # camera-frame z component 1: distances along vec are z-depths
        vecs[b] = vec
        dist = np.zeros(H * W)
        ids = np.zeros(H * W, np.int32)
        mujoco.mj_multiRay(m, d, o, vec.reshape(-1).copy(), None, 1, -1, ids, dist, None, H * W, 1e10)
        hit = (dist >= 0) & (dist <= max_depth)
        depth[b] = np.where(hit, dist, 0.0)
        gid[b] = np.where(hit, ids, -1)
    return depth.reshape(B, H, W), gid.reshape(B, H, W), vecs.reshape(B, H, W, 3)


def random_scene_xml(rng, n=8, infinite_plane=False, types=("box", "sphere", "capsule", "ellipsoid")):
    plane = "0 0 0.1" if infinite_plane else f"{rng.uniform(0.2, 0.4):.4f} {rng.uniform(0.2, 0.4):.4f} 0.01"
    geoms = [f'<geom name="table" type="plane" size="{plane}" material="mat" rgba="0.8 0.8 0.8 1"/>']
    for i in range(n):
        t = types[rng.integers(len(types))]
        s = rng.uniform(0.01, 0.06, 3)
        pos = np.r_[rng.uniform(-0.2, 0.2, 2), rng.uniform(-0.02, 0.15)]
        eul = rng.uniform(-180, 180, 3)
        size = {"box": f"{s[0]:.4f} {s[1]:.4f} {s[2]:.4f}", "sphere": f"{s[0]:.4f}",
                "capsule": f"{s[0] / 2:.4f} {s[1]:.4f}", "ellipsoid": f"{s[0]:.4f} {s[1]:.4f} {s[2]:.4f}"}[t]
        col = " ".join(f"{c:.3f}" for c in rng.uniform(0.1, 1.0, 3))
        geoms.append(f'<geom name="g{i}" type="{t}" size="{size}" pos="{pos[0]:.4f} {pos[1]:.4f} {pos[2]:.4f}" '
                     f'euler="{eul[0]:.2f} {eul[1]:.2f} {eul[2]:.2f}" rgba="{col} 1"/>')
    return ('<mujoco><asset><material name="mat" rgba="0.6 0.6 0.6 1"/></asset><worldbody>'
            + "".join(geoms) + "</worldbody></mujoco>")


def random_cameras(rng, B):
    """Cameras 0.25-0.7 m above the table looking roughly down (OpenCV z = -world z), tilted up to ~25 deg."""
    x, y = rng.uniform(-0.1, 0.1, (2, B))
    z = rng.uniform(0.25, 0.7, B)
    roll = np.pi + rng.uniform(-0.45, 0.45, B)
    pitch = rng.uniform(-0.45, 0.45, B)
    yaw = rng.uniform(-np.pi, np.pi, B)
    return np.asarray(pose_from_xyzrpy(x, y, z, roll, pitch, yaw), np.float64)


def build(xml):
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return m, d, mjx.put_model(m), mjx.put_data(m, d)


def check_against_c(m, d, out, cd, cg, vecs, T):
    dep = np.asarray(out.depth, np.float64)
    gid = np.asarray(out.geom_id)
    hit_c, hit_j = cd > 0, dep > 0
    assert np.all((gid >= 0) == hit_j)
    assert np.all(np.isfinite(dep))
    hit_mismatch = np.mean(hit_c != hit_j)
    agree = np.mean((hit_c == hit_j) & (np.abs(cd - dep) <= TOL))
    assert hit_mismatch <= 1e-3, hit_mismatch
    assert agree >= 0.999, agree
    # geom ids: wherever they differ, the two surfaces must be tied along that ray in C's own arithmetic
    for b, i, j in zip(*np.nonzero(hit_c & hit_j & (gid != cg))):
        o = np.asarray(T[b, :3, 3], np.float64)
        dist = []
        for g in (gid[b, i, j], cg[b, i, j]):
            dist.append(mujoco.mju_rayGeom(d.geom_xpos[g], d.geom_xmat[g], m.geom_size[g], o, vecs[b, i, j],
                                           m.geom_type[g]))
        assert dist[0] >= 0 and abs(dist[0] - dist[1]) <= TIE, (b, i, j, dist)
    return hit_mismatch, agree


# ----------------------------------------------------------------------------------------------------------
# agreement with MuJoCo C
# ----------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(6))
def test_random_scenes_match_mj_multiray(seed):
    rng = np.random.default_rng(seed)
    m, d, mm, dd = build(random_scene_xml(rng, n=int(rng.integers(4, 12)), infinite_plane=seed % 3 == 0))
    intr = d435(64, 36)
    T = random_cameras(rng, 4)
    out = render_depth(mm, dd, T, intr, max_depth=2.0, chunk=64 * 12)
    cd, cg, vecs = c_render(m, d, T, intr, max_depth=2.0)
    assert np.mean(cd > 0) > 0.3  # the scene is in view
    assert len(np.unique(cg)) >= 3
    check_against_c(m, d, out, cd, cg, vecs, T)


def test_full_resolution_scene_matches_mj_multiray():
    rng = np.random.default_rng(100)
    m, d, mm, dd = build(random_scene_xml(rng, n=25))
    intr = d435(320, 180)
    T = random_cameras(rng, 2)
    out = render_depth(mm, dd, T, intr)
    cd, cg, vecs = c_render(m, d, T, intr)
    check_against_c(m, d, out, cd, cg, vecs, T)
    assert out.depth.shape == (2, 180, 320) and out.depth.dtype == jnp.float32
    assert out.geom_id.dtype == jnp.int32


def test_camera_inside_geoms_and_close_up_match_c():
    """From inside a sphere / box / capsule C returns the exit point; very close views stress silhouettes."""
    xml = ('<mujoco><asset><material name="mat"/></asset><worldbody>'
           '<geom type="plane" size="0 0 0.1" material="mat"/>'
           '<geom type="sphere" size="0.05" pos="0 0 0.4"/>'
           '<geom type="box" size="0.05 0.04 0.03" pos="0.3 0 0.4" euler="10 20 30"/>'
           '<geom type="capsule" size="0.03 0.06" pos="-0.3 0 0.4" euler="40 0 10"/>'
           '<geom type="sphere" size="0.02" pos="0 0.3 0.1"/>'
           '</worldbody></mujoco>')
    m, d, mm, dd = build(xml)
    intr = d435(64, 36)
    T = np.asarray(pose_from_xyzrpy([0.0, 0.3, -0.3, 0.0], [0.0, 0.0, 0.0, 0.3], [0.4, 0.4, 0.4, 0.17],
                                    [np.pi, 0.3, 2.0, np.pi], [0.1, 0.2, 0.5, 0.0], [0.0, 0.5, 1.0, 0.0]))
    out = render_depth(mm, dd, T, intr)
    cd, cg, vecs = c_render(m, d, T, intr)
    check_against_c(m, d, out, cd, cg, vecs, T)
    # every view from inside sees its enclosing geom on every pixel
    for b, g in ((0, 1), (1, 2), (2, 3)):
        assert np.all(np.asarray(out.geom_id[b]) == g)


def test_render_depth_scenes_matches_c_per_scene():
    xml = ('<mujoco><asset><material name="mat"/></asset><worldbody>'
           '<geom type="plane" size="0.5 0.5 0.1" material="mat"/>'
           '<body name="obj"><freejoint/><geom type="box" size="0.05 0.03 0.02"/>'
           '<geom type="capsule" size="0.01 0.04" pos="0.06 0 0" euler="90 0 0"/></body>'
           '</worldbody></mujoco>')
    m = mujoco.MjModel.from_xml_string(xml)
    rng = np.random.default_rng(3)
    datas, xpos, xmat = [], [], []
    for b in range(3):
        d = mujoco.MjData(m)
        d.qpos[:3] = np.r_[rng.uniform(-0.1, 0.1, 2), 0.05]
        q = rng.normal(size=4)
        d.qpos[3:] = q / np.linalg.norm(q)
        mujoco.mj_forward(m, d)
        datas.append(d)
        xpos.append(d.geom_xpos.copy())
        xmat.append(d.geom_xmat.reshape(-1, 3, 3).copy())

    class Batched:  # stands in for a vmapped mjx.Data
        geom_xpos = jnp.asarray(np.stack(xpos))
        geom_xmat = jnp.asarray(np.stack(xmat))

    intr = d435(48, 32)
    T = random_cameras(rng, 3)
    out = render_depth_scenes(mjx.put_model(m), Batched, T, intr)
    for b, d in enumerate(datas):
        cd, cg, vecs = c_render(m, d, T[b:b + 1], intr)
        one = camera.DepthRender(out.depth[b:b + 1], out.geom_id[b:b + 1], out.gray[b:b + 1], None)
        check_against_c(m, d, one, cd, cg, vecs, T[b:b + 1])
    # scenes differ, so the renders differ
    assert not np.allclose(np.asarray(out.depth[0]), np.asarray(out.depth[1]))


# ----------------------------------------------------------------------------------------------------------
# masks, shading, tiling, geometry round trip, errors
# ----------------------------------------------------------------------------------------------------------
def _two_box_scene():
    xml = ('<mujoco><asset><material name="mat" rgba="0 0 1 1"/></asset><worldbody>'
           '<geom type="plane" size="1 1 0.1" material="mat" group="1"/>'
           '<geom name="red" type="box" size="0.05 0.05 0.05" pos="0 0 0.05" rgba="1 0 0 1"/>'
           '<geom name="ghost" type="sphere" size="0.2" pos="0 0 0" rgba="1 1 1 0"/>'
           '</worldbody></mujoco>')
    return build(xml)


def test_geom_mask_geomgroup_and_invisible_geoms():
    m, d, mm, dd = _two_box_scene()
    intr = d435(40, 30)
    T = np.asarray(pose_from_xyzrpy(0.0, 0.0, 0.5, np.pi, 0.0, 0.0))[None]
    full = render_depth(mm, dd, T, intr)
    ids = set(np.unique(np.asarray(full.geom_id)).tolist())
    assert ids == {0, 1}  # alpha-0 sphere is invisible to rays, as in C
    no_box = render_depth(mm, dd, T, intr, geom_mask=np.array([True, False, True]))
    assert set(np.unique(np.asarray(no_box.geom_id)).tolist()) == {0}
    no_table = render_depth(mm, dd, T, intr, geomgroup=[1, 0, 1, 1, 1, 1])
    assert set(np.unique(np.asarray(no_table.geom_id)).tolist()) == {-1, 1}
    assert np.all((np.asarray(no_table.depth) == 0) == (np.asarray(no_table.geom_id) == -1))
    np.testing.assert_allclose(np.asarray(no_box.depth)[0, 15, 20], 0.5, atol=1e-5)


def test_gray_and_rgb_shading():
    m, d, mm, dd = _two_box_scene()
    intr = d435(40, 30)
    T = np.asarray(pose_from_xyzrpy(0.0, 0.0, 0.5, np.pi, 0.0, 0.0))[None]
    flat = render_depth(mm, dd, T, intr, with_rgb=True)
    gid, gray, rgb = np.asarray(flat.geom_id[0]), np.asarray(flat.gray[0]), np.asarray(flat.rgb[0])
    np.testing.assert_allclose(rgb[gid == 1], np.broadcast_to([1, 0, 0], rgb[gid == 1].shape), atol=1e-6)
    np.testing.assert_allclose(rgb[gid == 0], np.broadcast_to([0, 0, 1], rgb[gid == 0].shape), atol=1e-6)
    np.testing.assert_allclose(gray[gid == 1], 0.299, atol=1e-6)
    assert np.all(gray[gid == -1] == 0) and np.all(rgb[gid == -1] == 0)
    # Lambert: light straight down lights the box top and the table fully, a grazing light dims them
    lit = render_depth(mm, dd, T, intr, light=(0.0, 0.0, -1.0), ambient=0.2)
    np.testing.assert_allclose(np.asarray(lit.gray[0])[gid == 1], 0.299, atol=1e-5)
    side = render_depth(mm, dd, T, intr, light=(1.0, 0.0, -1.0), ambient=0.2)
    np.testing.assert_allclose(np.asarray(side.gray[0])[gid == 1], 0.299 * (0.2 + 0.8 * np.sqrt(0.5)), atol=1e-5)
    assert np.all((np.asarray(side.gray) >= 0) & (np.asarray(side.gray) <= 1))


def test_tiling_does_not_change_the_result():
    rng = np.random.default_rng(7)
    m, d, mm, dd = build(random_scene_xml(rng, n=6))
    intr = d435(40, 24)
    T = random_cameras(rng, 4)
    outs = [render_depth(mm, dd, T, intr, chunk=c) for c in (40, 40 * 6, 40 * 24 * 2, 10 ** 6)]
    assert np.mean(np.asarray(outs[0].geom_id) >= 0) > 0.3
    for o in outs[1:]:  # tile shapes change XLA's vectorisation, hence float32 rounding, not the geometry
        np.testing.assert_allclose(np.asarray(o.depth), np.asarray(outs[0].depth), rtol=0, atol=2e-6)
        assert np.mean(np.asarray(o.geom_id) == np.asarray(outs[0].geom_id)) >= 0.999


def test_default_chunk_follows_the_backend():
    """chunk=None is the backend's tile size (8192 rays on CPU, 2**22 on GPU); an explicit chunk is kept."""
    import jax
    want = camera.DEFAULT_CHUNK if jax.default_backend() == "cpu" else camera.GPU_CHUNK
    assert camera.default_chunk() == want and camera.default_chunk(123) == 123
    rng = np.random.default_rng(3)
    m, d, mm, dd = build(random_scene_xml(rng, n=4))
    T = random_cameras(rng, 2)
    a, b = render_depth(mm, dd, T, d435(32, 20)), render_depth(mm, dd, T, d435(32, 20), chunk=want)
    np.testing.assert_array_equal(np.asarray(a.depth), np.asarray(b.depth))


def test_depth_back_projects_onto_the_table():
    """z-depth convention: arj.geometry.depth_to_points of table pixels lands on z = 0 in the world."""
    xml = '<mujoco><asset><material name="mat"/></asset><worldbody><geom type="plane" size="0 0 1" material="mat"/></worldbody></mujoco>'
    m, d, mm, dd = build(xml)
    intr = d435(32, 18)
    T = np.asarray(pose_from_xyzrpy(0.05, -0.02, 0.4, np.pi + 0.3, 0.2, 0.7))
    out = render_depth(mm, dd, T[None], intr)
    pts, valid = depth_to_points(out.depth[0], intr)
    assert bool(valid.all())
    world = np.asarray(transform_points(jnp.asarray(T, jnp.float32), pts.reshape(-1, 3)))
    np.testing.assert_allclose(world[:, 2], 0.0, atol=2e-6)
    # the plane is one-sided, as in C: from below it is not seen
    T_below = np.asarray(pose_from_xyzrpy(0.0, 0.0, -0.4, 0.0, 0.0, 0.0))[None]
    assert np.all(np.asarray(render_depth(mm, dd, T_below, intr).geom_id) == -1)


def test_max_depth_cuts_far_hits():
    m, d, mm, dd = _two_box_scene()
    intr = d435(40, 30)
    T = np.asarray(pose_from_xyzrpy(0.0, 0.0, 0.5, np.pi, 0.0, 0.0))[None]
    out = render_depth(mm, dd, T, intr, max_depth=0.47)
    gid = np.asarray(out.geom_id[0])
    assert set(np.unique(gid).tolist()) == {-1, 1}  # the table (0.5 m) is beyond the range; the box top is not
    assert np.all(np.asarray(out.depth[0])[gid == -1] == 0)


def test_unsupported_geoms_and_bad_arguments_raise():
    xml = ('<mujoco><asset><material name="mat"/></asset><worldbody><geom type="plane" size="1 1 1" material="mat"/>'
           '<geom name="can" type="cylinder" size="0.03 0.05" pos="0 0 0.05"/></worldbody></mujoco>')
    m, d, mm, dd = build(xml)
    intr = d435(16, 9)
    T = np.asarray(pose_from_xyzrpy(0.0, 0.0, 0.5, np.pi, 0.0, 0.0))[None]
    with pytest.raises(ValueError, match="can.*cylinder"):
        render_depth(mm, dd, T, intr)
    ok = render_depth(mm, dd, T, intr, geom_mask=np.array([True, False]))  # masked out: fine
    assert np.all(np.asarray(ok.geom_id) == 0)
    with pytest.raises(ValueError, match="T_world_cam"):
        render_depth(mm, dd, T[0], intr)
    with pytest.raises(ValueError, match="geom_mask"):
        render_depth(mm, dd, T, intr, geom_mask=np.array([True]))
    with pytest.raises(ValueError, match="intrinsics"):
        render_depth(mm, dd, T, (1.0, 1.0, 0.0, 0.0, 4, 4))
    with pytest.raises(ValueError, match="max_depth"):
        render_depth(mm, dd, T, intr, max_depth=0.0, geom_mask=np.array([True, False]))
    with pytest.raises(ValueError, match="light"):
        render_depth(mm, dd, T, intr, light=(0.0, 0.0, 0.0), geom_mask=np.array([True, False]))


def test_render_depth_under_jit_and_vmap_of_poses():
    """render_depth traces inside a caller's jit (data and poses traced) and gives the eager result."""
    import jax

    rng = np.random.default_rng(11)
    m, d, mm, dd = build(random_scene_xml(rng, n=5))
    intr = d435(32, 18)
    T = random_cameras(rng, 2)
    eager = render_depth(mm, dd, T, intr)
    jitted = jax.jit(lambda data, T: render_depth(mm, data, T, intr).depth)(dd, jnp.asarray(T, jnp.float32))
    np.testing.assert_allclose(np.asarray(jitted), np.asarray(eager.depth), atol=2e-6)
    assert np.mean(np.asarray(eager.depth) > 0) > 0.3


def test_rotated_inertia_body_matches_exact_c():
    """A free body whose inertial frame is rotated (an asymmetric mug: staves + handle): arj agrees with C's
    exact ray casting (mj_ray / mj_multiRay without body culling) on every pixel."""
    staves = "".join(
        f'<geom type="box" size="0.003 0.0085 0.045" pos="{0.037 * np.cos(a):.5f} {0.037 * np.sin(a):.5f} 0.045" '
        f'euler="0 0 {np.degrees(a):.3f}"/>' for a in np.linspace(0, 2 * np.pi, 16, endpoint=False))
    xml = ('<mujoco><asset><material name="mat"/></asset><worldbody>'
           '<geom type="plane" size="0.5 0.5 0.01" material="mat"/>'
           f'<body name="mug"><freejoint/>{staves}'
           '<geom type="box" size="0.024 0.024 0.004" pos="0 0 0.004"/>'
           '<geom type="capsule" size="0.006" fromto="0.066 0 0.022 0.066 0 0.072"/>'
           '<geom type="capsule" size="0.006" fromto="0.038 0 0.072 0.066 0 0.072"/></body>'
           '</worldbody></mujoco>')
    m, d, mm, dd = build(xml)
    assert not np.allclose(m.body_iquat[1], [1, 0, 0, 0])  # the case stock mj_multiRay culls wrongly
    intr = d435(96, 54)
    rng = np.random.default_rng(5)
    T = random_cameras(rng, 6)
    T[:, :3, 3] = np.c_[rng.uniform(-0.05, 0.05, (6, 2)), rng.uniform(0.15, 0.3, 6)]  # close to the mug
    out = render_depth(mm, dd, T, intr)
    cd, cg, vecs = c_render(exact_model(m), d, T, intr)
    assert np.mean(cg >= 1) > 0.05  # the mug is in view
    check_against_c(m, d, out, cd, cg, vecs, T)
    np.testing.assert_allclose(np.asarray(out.depth), cd, atol=TOL)
