"""arj.sim.camera against MuJoCo C's mj_multiRay on random scenes of planes, boxes, spheres, capsules,
ellipsoids, cylinders and triangle meshes (small images; one 320 x 180 case)."""
import numpy as np
import pytest

import jax.numpy as jnp
import mujoco
from mujoco import mjx

from arj.geometry import d435, depth_to_points, pose_from_xyzrpy, transform_points
from arj.sim import camera
from arj.sim.camera import render_depth, render_depth_scenes
from arj.sim.meshes import icosphere, twisted_prism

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
                "capsule": f"{s[0] / 2:.4f} {s[1]:.4f}", "ellipsoid": f"{s[0]:.4f} {s[1]:.4f} {s[2]:.4f}",
                "cylinder": f"{s[0]:.4f} {s[1]:.4f}"}[t]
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
            if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
                dist.append(mujoco.mj_rayMesh(m, d, int(g), o, vecs[b, i, j]))
            else:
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


def _band_candidates(table, dd, T, intr, band_rows):
    """bool[B, H // band_rows, G]: arj.sim.camera's culling decision (geom may be hit in that band of rows)."""
    B, ids = T.shape[0], np.asarray(table.ids)
    xpos = jnp.broadcast_to(jnp.asarray(dd.geom_xpos, jnp.float32)[ids][None], (B, len(ids), 3))
    xmat = jnp.broadcast_to(jnp.asarray(dd.geom_xmat, jnp.float32).reshape(-1, 3, 3)[ids][None], (B, len(ids), 3, 3))
    p, M, _ = camera._params(table.types, table.size, xpos, xmat, jnp.asarray(T, jnp.float32))
    st = camera._Static(types=tuple(table.types), ids=tuple(int(i) for i in ids), fx=intr.fx, fy=intr.fy, cx=intr.cx,
                        cy=intr.cy, width=intr.width, height=intr.height, imgs_per_tile=1, rows_per_tile=1,
                        max_depth=2.0, with_rgb=False, shaded=False, ambient=0.3, band_rows=band_rows,
                        cull_margin=camera.CULL_MARGIN_PX)
    size = jnp.broadcast_to(jnp.asarray(table.size)[None], (B,) + tuple(table.size.shape))
    return np.asarray(camera._band_candidates(st, p, M, size))


def test_culling_culls_and_changes_no_bit(monkeypatch):
    """render_geoms' culling (a band of rows casts only the geoms whose screen rectangle reaches it), on a
    cluttered scene at tilted poses, close up, and with a geom reaching behind the cameras, in both tile layouts
    (bands = row tiles, or 3 bands per row tile; whole-image tiles of bands sorted by their candidates; slot
    groups in loops or in conditionals):

    * equals, bit for bit, the same caster culling nothing (an infinite rectangle margin);
    * equals the unculled caster (``cull=False``, other XLA kernels) to float32 rounding, ids exactly;
    * culls most (band, geom) pairs, and every pixel's hit geom is a candidate of its row; that check fails
      with rectangles 2 px too tight (so it catches a bound that is too tight)."""
    rng = np.random.default_rng(11)
    xml = random_scene_xml(rng, n=18, types=("box", "sphere", "capsule", "ellipsoid", "cylinder"))
    xml = xml.replace("</worldbody>", '<geom name="pole" type="box" size="0.01 0.012 0.6" pos="0.06 0.02 0.3" '
                                      'euler="5 8 0"/><geom name="above" type="capsule" size="0.02 0.05" '
                                      'pos="0 0 0.9"/></worldbody>')  # pole: reaches above every camera; above: over
    m, d, mm, dd = build(xml)
    intr = d435(64, 36)
    close_up = np.asarray(pose_from_xyzrpy([0.05], [0.0], [0.12], [np.pi + 0.3], [0.2], [0.7]))
    T = np.concatenate([random_cameras(rng, 5), close_up])
    for chunk, bands in ((64 * 6, (None, 2)), (None, (None, "cond"))):
        with monkeypatch.context() as mp:
            mp.setattr(camera, "CULL_MARGIN_PX", float("inf"))
            every = render_depth(mm, dd, T, intr, max_depth=2.0, chunk=chunk)
        ref = render_depth(mm, dd, T, intr, max_depth=2.0, chunk=chunk, cull=False)
        np.testing.assert_allclose(np.asarray(every.depth), np.asarray(ref.depth), rtol=0, atol=2e-6)
        np.testing.assert_array_equal(np.asarray(every.geom_id), np.asarray(ref.geom_id))
        for band_rows in bands:  # "cond": default bands, slot groups in lax.cond chains (cull_cond)
            kw = dict(cull_cond=True) if band_rows == "cond" else dict(band_rows=band_rows)
            out = render_depth(mm, dd, T, intr, max_depth=2.0, chunk=chunk, **kw)
            for a, b in zip(out[:3], every[:3]):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.mean(np.asarray(ref.geom_id) >= 0) > 0.5 and len(np.unique(np.asarray(ref.geom_id))) >= 8
    one = render_depth(mm, dd, T[-1:], intr, max_depth=2.0, band_rows=4)  # tiles of 18 rows: bands of 3, sorted
    np.testing.assert_allclose(np.asarray(one.depth), np.asarray(ref.depth[-1:]), rtol=0, atol=2e-6)
    assert np.mean(np.asarray(one.geom_id) == np.asarray(ref.geom_id[-1:])) >= 0.999
    table = camera.geom_table(mm)
    cand = _band_candidates(table, dd, T, intr, 1)  # one band per row
    assert cand.mean() < 0.5, cand.mean()  # culling happens
    pole = list(table.ids).index(m.geom("pole").id)
    assert cand[..., pole].all()  # a geom reaching behind the camera is never culled
    assert not cand[..., list(table.ids).index(m.geom("above").id)].any()  # one wholly behind it always is
    local = np.searchsorted(table.ids, np.asarray(ref.geom_id))  # table index of each pixel's hit geom
    b, v, u = np.nonzero(np.asarray(ref.geom_id) >= 0)
    assert cand[b, v, local[b, v, u]].all()  # conservative: the geom seen at a pixel is a candidate of its row
    monkeypatch.setattr(camera, "CULL_MARGIN_PX", -2.0)
    tight = _band_candidates(table, dd, T, intr, 1)
    assert not tight[b, v, local[b, v, u]].all()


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
    xml = ('<mujoco><asset><material name="mat"/><hfield name="hf" nrow="3" ncol="3" size="0.1 0.1 0.02 0.01"/>'
           '</asset><worldbody><geom type="plane" size="1 1 1" material="mat"/>'
           '<geom name="bumps" type="hfield" hfield="hf" pos="0 0 0.05"/></worldbody></mujoco>')
    m, d, mm, dd = build(xml)
    intr = d435(16, 9)
    T = np.asarray(pose_from_xyzrpy(0.0, 0.0, 0.5, np.pi, 0.0, 0.0))[None]
    with pytest.raises(ValueError, match="bumps.*hfield"):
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


# ----------------------------------------------------------------------------------------------------------
# cylinders
# ----------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(2))
def test_tilted_cylinders_match_mj_multiray(seed):
    """Cylinders (side and both caps) at random tilts among the other primitives, agreeing with C per pixel."""
    rng = np.random.default_rng(50 + seed)
    m, d, mm, dd = build(random_scene_xml(rng, n=12, types=("cylinder", "cylinder", "box", "sphere")))
    assert np.sum(m.geom_type == mujoco.mjtGeom.mjGEOM_CYLINDER) >= 4
    intr = d435(96, 54)
    T = random_cameras(rng, 4)
    out = render_depth(mm, dd, T, intr, max_depth=2.0)
    cd, cg, vecs = c_render(m, d, T, intr, max_depth=2.0)
    cyl = np.isin(cg, np.nonzero(m.geom_type == mujoco.mjtGeom.mjGEOM_CYLINDER)[0])
    assert np.mean(cyl) > 0.03  # cylinders are in view
    check_against_c(m, d, out, cd, cg, vecs, T)


def test_camera_inside_and_above_cylinders_matches_c():
    """Inside a cylinder C returns the exit point (side or cap); above its cap, within its radius, the cap."""
    xml = ('<mujoco><asset><material name="mat"/></asset><worldbody><geom type="plane" size="0 0 0.1" material="mat"/>'
           '<geom type="cylinder" size="0.05 0.08" pos="0 0 0.3" euler="20 30 0"/>'
           '<geom type="cylinder" size="0.1 0.02" pos="0.3 0 0.3" euler="0 80 10"/>'
           '<geom type="cylinder" size="0.04 0.03" pos="0 0.3 0.1"/></worldbody></mujoco>')
    m, d, mm, dd = build(xml)
    intr = d435(64, 36)
    T = np.asarray(pose_from_xyzrpy([0.0, 0.01, 0.3, 0.0, 0.0], [0.0, 0.02, 0.0, 0.3, 0.3],
                                    [0.3, 0.36, 0.3, 0.2, 0.2], [np.pi, 0.3, 2.0, np.pi, 0.0],
                                    [0.1, 0.2, 0.5, 0.0, 0.0], [0.0, 0.5, 1.0, 0.0, 0.0]))
    out = render_depth(mm, dd, T, intr)
    cd, cg, vecs = c_render(m, d, T, intr)
    check_against_c(m, d, out, cd, cg, vecs, T)
    for b, g in ((0, 1), (1, 1), (2, 2)):  # from inside, every pixel sees the enclosing cylinder
        assert np.all(np.asarray(out.geom_id[b]) == g)
    assert np.mean(np.asarray(out.geom_id[3]) == 3) > 0.05  # above the cap: the cap, at depth 0.2 - 0.13
    np.testing.assert_allclose(np.asarray(out.depth[3])[18, 32], 0.07, atol=1e-5)
    assert np.all(np.asarray(out.geom_id[4]) == -1)  # looking up: nothing
    # Lambert normals: light straight down lights the upright cylinder's cap fully and its side not at all
    lit = render_depth(mm, dd, np.asarray(pose_from_xyzrpy(0.09, 0.3, 0.2, np.pi, 0.0, 0.0))[None], intr,
                       light=(0.0, 0.0, -1.0), ambient=0.25)  # beside its axis: cap and side in view
    gid, dep, gray = np.asarray(lit.geom_id[0]), np.asarray(lit.depth[0]), np.asarray(lit.gray[0])
    cap, side = (gid == 3) & (np.abs(dep - 0.07) < 1e-6), (gid == 3) & (dep > 0.071)
    assert cap.sum() > 20 and side.sum() > 20
    np.testing.assert_allclose(gray[cap], 0.5, atol=1e-5)  # default geom colour: grey 0.5
    np.testing.assert_allclose(gray[side], 0.5 * 0.25, atol=1e-5)


# ----------------------------------------------------------------------------------------------------------
# triangle meshes
# ----------------------------------------------------------------------------------------------------------
def box_mesh(hx, hy, hz):
    """A box as a closed, outward-wound 12-triangle mesh."""
    v = np.array([(sx * hx, sy * hy, sz * hz) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    f = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1), (2, 3, 7), (2, 7, 6),
         (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3)]
    return v, np.array(f)


def look_at(eye, target=(0.0, 0.0, 0.0)):
    """float64[4, 4] camera -> world pose of an OpenCV camera at ``eye`` looking at ``target`` (image up ~ +z)."""
    eye = np.asarray(eye, float)
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], -1)
    T[:3, 3] = eye
    return T


def add_mesh(spec, name, vf, scale=1.0):
    v, f = vf
    spec.add_mesh(name=name, uservert=(np.asarray(v) * scale).reshape(-1).tolist(),
                  userface=np.asarray(f).reshape(-1).tolist())


def mesh_scene(free=False):
    """Table, four meshes at tilted poses (an icosphere, a twisted prism, a star prism, an open twisted tube;
    ~1,000 triangles), a box that cuts into the icosphere and a cylinder. ``free``: the icosphere's body has a
    free joint (its pose is state)."""
    spec = mujoco.MjSpec()
    spec.add_material(name="mat", rgba=[0.6, 0.6, 0.6, 1])
    spec.worldbody.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0.4, 0.4, 0.01], material="mat")
    add_mesh(spec, "ico", icosphere(2), 0.04)
    add_mesh(spec, "prism", twisted_prism(10, 8, 0.035, 0.1, 1.2))
    add_mesh(spec, "star", twisted_prism(12, 6, 0.05, 0.06, 0.6, star=0.5))
    add_mesh(spec, "tube", twisted_prism(8, 6, 0.03, 0.08, 0.8, caps=False))
    rng = np.random.default_rng(9)
    ids = {}
    for name, pos in (("ico", (0.05, 0.03, 0.06)), ("prism", (-0.07, 0.0, 0.06)), ("star", (0.0, -0.09, 0.05)),
                      ("tube", (0.03, 0.1, 0.08))):
        q = rng.normal(size=4)
        body = spec.worldbody.add_body(name=name, pos=list(pos), quat=list(q / np.linalg.norm(q)))
        if free and name == "ico":
            body.add_freejoint()
        body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=name, contype=0, conaffinity=0,
                      rgba=[*rng.uniform(0.2, 1.0, 3), 1])
        if name == "tube":  # an open surface has no volume: give its body an inertia
            body.mass, body.inertia = 0.1, [1e-4, 1e-4, 1e-4]
        ids[name] = body
    spec.worldbody.add_geom(name="cutter", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.02, 0.05, 0.015],
                            pos=[0.05, 0.03, 0.09], euler=[0.3, 0.2, 0.5], rgba=[1, 0, 0, 1])
    spec.worldbody.add_geom(name="can", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.025, 0.04],
                            pos=[-0.1, -0.1, 0.04], euler=[0.4, 0, 0], rgba=[0, 1, 0, 1])
    m = spec.compile()
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return m, d


def test_meshes_match_mj_ray():
    """Four tilted meshes (closed, star-shaped and open), a box cutting into one and a cylinder: depth and geom
    id agree with MuJoCo C's exact ray casting, from far, close up and inside; the nearest hit merges meshes
    and primitives. From inside a closed mesh (no culling there) every pixel sees its inside (or the box cutting
    into it); inside the open tube the camera sees its wall and, along its axis, what lies beyond."""
    m, d = mesh_scene()
    mm, dd = mjx.put_model(m), mjx.put_data(m, d)
    table = camera.geom_table(mm)
    assert table.mesh.n_triangles == int(m.mesh_facenum.sum()) >= 700
    assert table.mesh.cull == (1.0, 1.0, 1.0, 0.0)  # three closed meshes, the open tube is never culled
    rng = np.random.default_rng(21)
    T = np.tile(np.eye(4), (9, 1, 1))
    T[:6] = random_cameras(rng, 6)
    T[3:6, :3, 3] = np.c_[rng.uniform(-0.05, 0.05, (3, 2)), rng.uniform(0.12, 0.2, 3)]  # close-ups
    ico, tube, cutter = (mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in ("ico", "tube", "cutter"))
    R_tube = d.geom_xmat[tube].reshape(3, 3)
    T[6, :3, :3] = np.asarray(pose_from_xyzrpy(0, 0, 0, np.pi + 0.3, 0.2, 0.1))[:3, :3]  # in the icosphere
    T[6, :3, 3] = d.geom_xpos[ico] + [0.005, -0.003, 0.002]
    T[7, :3, :3] = R_tube  # along the tube's axis (its geom z), from 1 cm inside one end
    T[7, :3, 3] = d.geom_xpos[tube] - 0.03 * R_tube[:, 2]
    T[8, :3, :3] = R_tube[:, [1, 2, 0]]  # across it
    T[8, :3, 3] = d.geom_xpos[tube]
    intr = d435(96, 54)
    out = render_depth(mm, dd, T, intr)
    cd, cg, vecs = c_render(exact_model(m), d, T, intr)
    mesh_ids = np.nonzero(m.geom_type == mujoco.mjtGeom.mjGEOM_MESH)[0]
    assert np.mean(np.isin(cg[:6], mesh_ids)) > 0.15  # the meshes are in view
    assert set(mesh_ids.tolist()) | {5, 6} <= set(np.unique(cg).tolist())
    check_against_c(m, d, out, cd, cg, vecs, T)
    gid = np.asarray(out.geom_id)
    assert np.all(np.isin(gid[6], (ico, cutter))) and np.mean(gid[6] == ico) > 0.5
    assert 0.1 < np.mean(gid[7] == tube) < 0.9 and np.all(gid[8] == tube)
    # the checker rejects a render whose mesh pixels are off by 1 mm
    bad = np.asarray(out.depth).copy()
    bad[np.isin(gid, mesh_ids)] += 1e-3
    with pytest.raises(AssertionError):
        check_against_c(m, d, camera.DepthRender(jnp.asarray(bad), out.geom_id, out.gray, None), cd, cg, vecs, T)


def test_render_depth_scenes_with_meshes_under_jit():
    """Batched scenes (the icosphere's pose is state), one camera each, inside a caller's jit: each scene
    agrees with C; the geom table (and its triangles) is built once, outside."""
    import jax

    m, d0 = mesh_scene(free=True)
    rng = np.random.default_rng(4)
    datas, xpos, xmat = [], [], []
    for b in range(3):
        d = mujoco.MjData(m)
        d.qpos[:3] = np.r_[rng.uniform(-0.05, 0.05, 2), 0.07]
        q = rng.normal(size=4)
        d.qpos[3:7] = q / np.linalg.norm(q)
        mujoco.mj_forward(m, d)
        datas.append(d)
        xpos.append(d.geom_xpos.copy())
        xmat.append(d.geom_xmat.reshape(-1, 3, 3).copy())
    mm = mjx.put_model(m)
    table = camera.geom_table(mm)
    intr = d435(48, 32)
    T = random_cameras(rng, 3)
    T[:, :3, 3] = np.c_[rng.uniform(-0.03, 0.03, (3, 2)), rng.uniform(0.25, 0.35, 3)]
    render = jax.jit(lambda xp, xm, t: camera.render_geoms(table, xp, xm, t, intr))
    out = render(jnp.asarray(np.stack(xpos)), jnp.asarray(np.stack(xmat)), jnp.asarray(T, jnp.float32))
    ico = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "ico")
    for b, d in enumerate(datas):
        cd, cg, vecs = c_render(exact_model(m), d, T[b:b + 1], intr)
        assert np.mean(cg == ico) > 0.01
        one = camera.DepthRender(out.depth[b:b + 1], out.geom_id[b:b + 1], out.gray[b:b + 1], None)
        check_against_c(m, d, one, cd, cg, vecs, T[b:b + 1])
    assert not np.array_equal(np.asarray(out.geom_id[0] == ico), np.asarray(out.geom_id[1] == ico))


def test_mesh_box_renders_like_a_box_geom():
    """A box mesh and a box geom of the same size and pose give the same depth and, lit from any side, the
    same shading; a box mesh wound inside out is culled the other way and still renders the same."""
    spec = mujoco.MjSpec()
    v, f = box_mesh(0.04, 0.03, 0.02)
    spec.add_mesh(name="box", uservert=v.reshape(-1).tolist(), userface=f.reshape(-1).tolist())
    spec.add_mesh(name="xob", uservert=v.reshape(-1).tolist(), userface=f[:, ::-1].reshape(-1).tolist())
    for k, (t, mesh) in enumerate(((mujoco.mjtGeom.mjGEOM_BOX, ""), (mujoco.mjtGeom.mjGEOM_MESH, "box"),
                                   (mujoco.mjtGeom.mjGEOM_MESH, "xob"))):
        body = spec.worldbody.add_body(pos=[1.0 * k, 0, 0], euler=[0.3, 0.5, 0.2])  # 1 m apart: one in view
        body.add_geom(type=t, size=[0.04, 0.03, 0.02], meshname=mesh, rgba=[0.2, 0.7, 0.4, 1])
    m = spec.compile()
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    mm, dd = mjx.put_model(m), mjx.put_data(m, d)
    tab = camera.geom_table(mm)
    assert tab.types == (camera.BOX, camera.MESH, camera.MESH) and tab.mesh.cull in ((1.0, -1.0), (-1.0, 1.0))
    intr = d435(64, 48)
    T0 = np.stack([look_at((0.08, -0.05, 0.1)), look_at((-0.06, -0.07, -0.09))])
    outs = []
    for k in range(3):
        T = T0.copy()
        T[:, 0, 3] += 1.0 * k
        outs.append(render_depth(mm, dd, T, intr, light=(0.5, -0.3, -1.0), ambient=0.2, with_rgb=True))
    hit = np.asarray(outs[0].geom_id) == 0
    assert hit.mean() > 0.1
    for k in (1, 2):
        assert np.array_equal(np.asarray(outs[k].geom_id) == k, hit)
        np.testing.assert_allclose(np.asarray(outs[k].depth), np.asarray(outs[0].depth), atol=2e-6)
        np.testing.assert_allclose(np.asarray(outs[k].gray)[hit], np.asarray(outs[0].gray)[hit], atol=1e-5)
        np.testing.assert_allclose(np.asarray(outs[k].rgb)[hit], np.asarray(outs[0].rgb)[hit], atol=1e-5)
    assert len(np.unique(np.round(np.asarray(outs[0].gray)[hit], 4))) >= 3  # three faces, differently lit


def test_mesh_table_closedness():
    """The culling flag: +1 closed and outward, -1 closed and inward, 0 open or inconsistently wound."""
    from arj.sim.meshcast import _closed_orientation

    v, f = icosphere(1)
    assert _closed_orientation(v, f) == 1.0 and _closed_orientation(v, f[:, ::-1]) == -1.0
    assert _closed_orientation(v, f[1:]) == 0.0  # a hole
    flipped = f.copy()
    flipped[0] = flipped[0, ::-1]  # one triangle wound the other way
    assert _closed_orientation(v, flipped) == 0.0
    assert _closed_orientation(*twisted_prism(8, 4, 0.03, 0.08, 0.5, caps=False)) == 0.0
