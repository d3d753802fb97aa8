"""The bundled object set (arj.sim.assets, docs/objects.md): every ``gr:`` name resolves from the installed
gymnasium-robotics (in the ``dev`` extra, so this runs in CI) at its documented size; unknown names and a missing
asset package are refused with the install command; a rotationally symmetric bundled object gives the alignment
no yaw (refused) while the asymmetric mesh mug aligns; arj's mesh mug ``arj:mug`` carries invisible primitive grasp
geoms and is lifted by the mug task of Table 5.2 in aligned live scenes."""
import jax
import mujoco
import numpy as np
import pytest

from arj import sim
from arj.align import align
from arj.config import ConfigError
from arj.imitation.experts import expert_actions
from arj.imitation.live import LiveConfig, replay
from arj.sim import assets
from arj.sim import mesh_objects as mo
from arj.sim.catalog import is_object_name, object_label, task_of
from arj.sim.objects import BIT_GRASP, BIT_SUPPORT, BIT_TABLE, MUG_HANDLE_X, REACH_OBJECTS
from arj.sim.scene import check_object_names

LIVE = LiveConfig(pixel_size=0.004)
GR = [n for n in assets.BUNDLED_NAMES if n.startswith(assets.GR_PREFIX)]


def test_every_bundled_name_resolves_at_its_size():
    assert len(GR) >= 8 and sum(not assets.BUNDLED[n].symmetric for n in GR) > len(GR) / 2
    for n in assets.BUNDLED_NAMES:
        b, info = assets.BUNDLED[n], sim.object_info(n)
        assert info.name == n and is_object_name(n) and sim.mesh_objects.is_mesh_name(n)
        assert "/" not in object_label(n) and ":" not in object_label(n)
        hx, hy = info.half_extents
        assert abs(2 * max(hx, hy) - b.size) < 1e-3, (n, info.half_extents)
        assert 0.005 < info.height <= mo.MAX_HEIGHT and info.param("triangles") > 0
        assert info.kind == ("free" if n == assets.MUG_NAME else "mocap")
    # the reach study's name check accepts them over its yaw range; options apply as to a file
    assert check_object_names(GR, REACH_OBJECTS) == tuple(GR)
    small = sim.object_info("gr:kettle?size=0.15&kind=free")
    assert abs(2 * max(small.half_extents) - 0.15) < 1e-3 and small.kind == "free"
    assert mo.load_mesh("gr:kettle?size=0.15&kind=free").hull_faces.shape[0] > 0
    # the kettle is the package's model: its body mesh and the model's handle capsules, one mesh of parts
    assert mo.load_mesh("gr:kettle").source_triangles > 686


def test_unknown_names_and_a_missing_asset_package_are_refused(monkeypatch):
    with pytest.raises(mo.MeshFileError, match=r"bundled object 'gr:teapot': unknown; expected one of .*gr:kettle"):
        sim.object_info("gr:teapot")
    with pytest.raises(ConfigError, match=r"objects: bundled object 'gr:teapot'"):
        check_object_names(["gr:teapot"])
    with pytest.raises(mo.MeshFileError, match=r"arj:mug .*\['size'\] are not allowed"):
        sim.object_info("arj:mug?size=0.1")
    assert task_of("arj:mug") == "mug" and task_of("mug") == "mug" and task_of("gr:kettle") is None
    monkeypatch.setattr(assets, "PACKAGE", "arj_no_such_asset_package")
    with pytest.raises(mo.MeshFileError, match=r"'gr:kettle' needs the asset package gymnasium-robotics, which is "
                                               r"not installed: pip install -e '\.\[objects\]'"):
        sim.make_scene("gr:kettle")
    with pytest.raises(ConfigError, match=r"objects: .*gr:microwave.*pip install"):
        check_object_names(["gr:microwave"])
    sim.object_info("arj:mug")  # arj's own mesh mug needs no package


# one map shape and one crop window for every alignment here (the largest object's auto window is 104 cells):
# arj.align compiles once for the whole module
SPEC_PX, SPEC_MARGIN, WINDOW = 0.004, 0.02, 104


def _posed(scene, pose):
    """MuJoCo C data of the demo scene with the object at ``pose`` (x, y, yaw): host code, nothing to compile."""
    m, ids = scene.mj_model, scene.info.ids
    md = mujoco.MjData(m)
    md.qpos[:] = np.asarray(scene.data0.qpos, np.float64)
    md.mocap_pos[:] = np.asarray(scene.data0.mocap_pos, np.float64)
    md.mocap_quat[:] = np.asarray(scene.data0.mocap_quat, np.float64)
    x, y, yaw = (float(v) for v in pose)
    q = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    if ids.obj_qpos >= 0:
        md.qpos[ids.obj_qpos:ids.obj_qpos + 7] = [x, y, md.qpos[ids.obj_qpos + 2], *q]
    else:
        md.mocap_pos[ids.obj_mocap], md.mocap_quat[ids.obj_mocap] = [x, y, 0.0], q
    return md


def _align_live(scene, poses):
    """Exact top-down maps (MuJoCo C rays, 4 mm cells) of the demo scene and of the object at each of ``poses``,
    aligned: the list of ``Alignment``."""
    spec = sim.heightmap_spec(scene, SPEC_PX, SPEC_MARGIN)
    h_demo = sim.ortho_heightmap(scene, scene.data0, spec)
    out = []
    for pose in poses:
        a = align(h_demo, sim.ortho_heightmap(scene, _posed(scene, pose), spec), spec, window=WINDOW)
        assert bool(a.valid)
        out.append(a)
    return out


def test_symmetric_bundled_objects_give_no_yaw():
    poses = ([0.08, -0.05, 0.5], [-0.06, 0.07, -0.3])
    small = sim.GripperConfig(width=48, height=27)
    # round (burner plate) and 2-fold symmetric (the hood: a flat rectangle seen from above): the confidence
    # stays far below the live phase's min_confidence (0.15), so align-and-repeat refuses them (0.05 at most on
    # these 4 mm maps, 0.000 on 2 mm maps; the reach study's live scenes: docs/objects.md)
    for n in ("gr:burner", "gr:hood"):
        assert assets.BUNDLED[n].symmetric
        for a in _align_live(sim.make_scene(n, gripper=small), poses):
            assert float(a.confidence) < LIVE.min_confidence / 2, (n, float(a.confidence))
    # the asymmetric control on the same maps is the mesh mug below (confidence > 0.5, yaw within 1 deg)


@pytest.fixture(scope="module")
def mug_scene():
    return sim.make_scene(assets.MUG_NAME, gripper=sim.GripperConfig(width=48, height=27))


def test_mesh_mug_has_invisible_primitive_grasp_geoms(mug_scene):
    m, info = mug_scene.mj_model, mug_scene.info.object
    gid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
    vis, sup, bar = gid("obj_mesh"), gid("obj_support"), gid("obj_handle")
    assert m.geom_type[vis] == mujoco.mjtGeom.mjGEOM_MESH and m.geom_contype[vis] == 0
    assert m.geom_contype[sup] == BIT_SUPPORT and m.geom_conaffinity[sup] == BIT_TABLE
    assert m.geom_contype[bar] == BIT_GRASP and m.geom_type[bar] == mujoco.mjtGeom.mjGEOM_CAPSULE
    for g in (sup, bar):  # the camera sees only the mesh
        assert m.mat_rgba[m.geom_matid[g], 3] == 0.0
    # the handle capsule lies inside the mesh's handle tube, on the grasp frame
    gx, gy = info.frame("grasp")[:2]
    d = np.asarray(mug_scene.data0.geom_xpos)[bar]
    assert np.allclose(d[:2], [gx, gy], atol=1e-6)
    mm = mo.load_mesh(assets.MUG_NAME)
    assert abs(mm.vertices[:, 0].max() - (gx + 0.006)) < 1e-4 and abs(gx - mm.origin[0] - MUG_HANDLE_X) < 1e-9


def test_mesh_mug_is_lifted_after_aligning_live_scenes(mug_scene):
    """Align-and-repeat of the mug task on the mesh mug in 3 live scenes, with exact top-down maps in place of
    the wrist camera's exploration (the full live phase, 20 scenes: configs/oneshot_meshmug.toml): the
    demo's expert actions (the mug expert via task_of), replayed with MJX physics from T @ X_demo_start, lift the
    mug by its invisible handle capsules in every scene."""
    scene, info = mug_scene, mug_scene.info.object
    X_start = np.asarray(sim.ee_pose(scene, scene.data0), np.float64)
    T_obj = np.asarray(sim.object_T(scene, scene.data0), np.float64)
    actions = expert_actions(assets.MUG_NAME, info, scene.info.gripper.tip_offset, T_obj, X_start,
                             scene.info.gripper.config.control_dt)
    poses = np.asarray(sim.sample_live_poses(jax.random.PRNGKey(5), 3, assets.MUG_NAME))
    al = _align_live(scene, poses)
    assert min(float(a.confidence) for a in al) > 0.5
    np.testing.assert_allclose([float(a.dyaw_deg) for a in al], np.degrees(poses[:, 2]), atol=1.0)
    T_start = np.stack([np.asarray(a.T, np.float64) @ X_start for a in al])
    final = replay(scene, sim.live_data(scene, poses), T_start, actions, LIVE)
    ok = np.asarray(jax.vmap(lambda d: sim.task_success(scene, d))(final))
    assert ok.all(), ok
    lifted = np.asarray(jax.vmap(lambda d: sim.object_T(scene, d))(final))[:, 2, 3]
    assert (lifted > info.param("lift_height")).all() and (lifted < 0.3).all(), lifted
