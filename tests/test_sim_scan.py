"""arj.sim.scan: scripted scan -> fused heightmap against the ground-truth orthographic render."""
import math

import jax.numpy as jnp
import numpy as np
import pytest

import arj.sim as sim
from arj import parallel
from arj.geometry import HeightmapSpec, cell_centers, object_area, object_mask


@pytest.fixture(scope="module")
def mug():
    return sim.make_scene("mug")


def _compare(h, gt):
    obj = gt > 0.005
    within = float((np.abs(h - gt)[obj] <= 0.002).mean())
    ratio = float(object_area(jnp.asarray(h))) / float(object_area(jnp.asarray(gt)))
    return within, ratio


def test_scan_poses_serpentine():
    T = np.asarray(sim.scan_poses(0.5, 0.3, 3, 4))
    assert T.shape == (12, 4, 4)
    np.testing.assert_allclose(T[:, 2, 3], 0.3, atol=1e-6)
    np.testing.assert_allclose(T[:, :3, 2], np.tile([0, 0, -1.0], (12, 1)), atol=1e-6)  # facing down
    steps = np.linalg.norm(np.diff(T[:, :2, 3], axis=0), axis=-1)
    assert np.all(steps < 0.5 / 3 + 1e-6)  # serpentine: neighbours only, no fly-back
    assert abs(T[:, 0, 3].max() - 0.5 * (0.5 - 0.5 / 4)) < 1e-6
    for bad, name in ((dict(n_rows=0), "n_rows"), (dict(height=-1.0), "height"), (dict(yaw=math.nan), "yaw"),
                      (dict(extent=math.inf), "extent"), (dict(cam_offset=(0.0, math.nan, 0.0)), "cam_offset")):
        with pytest.raises(ValueError, match=name):
            sim.scan_poses(0.5, **{"height": 0.3, "n_rows": 3, "n_cols": 3, **bad})


def test_heightmap_spec_of_a_scene(mug):
    spec = sim.heightmap_spec(mug)                  # 2 mm cells over the workspace bounds
    assert (spec.x_min, spec.x_max, spec.y_min, spec.y_max) == tuple(mug.info.bounds)
    assert spec.pixel_size == 0.002 and spec.shape == (250, 250)
    grown = sim.heightmap_spec(mug, 0.005, margin=0.03)
    assert grown.x_min == mug.info.bounds[0] - 0.03 and grown.y_max == mug.info.bounds[3] + 0.03
    assert grown.shape == (112, 112)
    for bad in (-0.01, math.nan):
        with pytest.raises(ValueError, match="margin"):
            sim.heightmap_spec(mug, 0.005, margin=bad)


def test_non_finite_poses_are_rejected_before_rendering_or_fusing(mug):
    T = np.array(sim.scan_poses(0.5, 0.3, 2, 2))
    T[2, 1, 3] = np.inf
    with pytest.raises(ValueError, match=r"T_world_ee\[2\] holds inf"):
        sim.render_views(mug, mug.data0, T)
    frames = sim.Scan(depth=jnp.zeros((2, 180, 320)), gray=jnp.zeros((2, 180, 320)),
                      T_world_cam=jnp.asarray(T[:2]).at[1, 0, 0].set(jnp.nan), T_world_ee=jnp.asarray(T[:2]))
    with pytest.raises(ValueError, match=r"T_world_cam\[1\] holds NaN"):
        sim.fuse_scan(mug, frames)
    with pytest.raises(ValueError, match="z_top"):
        sim.ortho_heightmap(mug, mug.data0, sim.heightmap_spec(mug, 0.05), z_top=math.nan)


def test_fused_mug_scan_matches_ortho_render(mug):
    frames = sim.scan(mug)
    assert frames.depth.shape == (36, 180, 320) and frames.T_world_cam.shape == (36, 4, 4)
    d = np.asarray(frames.depth)
    assert np.all(np.isfinite(d)) and (d > 0).mean() > 0.9
    spec = HeightmapSpec(x_min=-0.1, x_max=0.1, y_min=-0.1, y_max=0.1, pixel_size=0.002)
    hm = sim.fuse_scan(mug, frames, spec)
    h = np.asarray(hm.height)
    gt = sim.ortho_heightmap(mug, mug.data0, spec, supersample=7)  # highest surface in each cell
    within, ratio = _compare(h, gt)
    assert within >= 0.95, within
    assert abs(ratio - 1.0) <= 0.03, ratio
    assert np.asarray(hm.seen)[gt > 0.005].mean() > 0.99
    # centre rays only: edge cells differ by construction (max-fusion), the rest must agree
    gt1 = sim.ortho_heightmap(mug, mug.data0, spec)
    within1, ratio1 = _compare(h, gt1)
    assert within1 >= 0.9 and abs(ratio1 - 1.0) <= 0.1, (within1, ratio1)
    # the rim is 9 cm high, the inside bottom 8 mm
    assert abs(h.max() - 0.09) < 0.002 and abs(gt.max() - 0.09) < 1e-4


def test_live_scene_scan_moves_with_the_object(mug):
    pose = jnp.array([0.1, -0.08, math.radians(30.0)])
    live = sim.live_data(mug, pose[None])
    d = parallel.take_rows(live, 0)
    spec = sim.heightmap_spec(mug, pixel_size=0.002)
    h_live = np.asarray(sim.fuse_scan(mug, sim.scan(mug, d), spec).height)
    h_demo = np.asarray(sim.fuse_scan(mug, sim.scan(mug), spec).height)
    gt = sim.ortho_heightmap(mug, d, spec, supersample=3)
    obj_gt = gt > 0.005
    assert (np.abs(h_live - gt)[obj_gt] <= 0.002).mean() >= 0.93
    X, Y = np.meshgrid(*cell_centers(spec, numpy=True))
    rim = lambda h: (h > 0.08)  # noqa: E731  the mug's rim: a ring centred on the mug axis
    c_live = np.array([X[rim(h_live)].mean(), Y[rim(h_live)].mean()])
    c_demo = np.array([X[rim(h_demo)].mean(), Y[rim(h_demo)].mean()])
    np.testing.assert_allclose(c_live - c_demo, [0.1, -0.08], atol=0.003)
    assert abs(int(object_area(h_live)) - int(object_area(h_demo))) < 0.04 * int(object_area(h_demo))


def test_drawer_scan_covers_the_1m_workspace():
    sc = sim.make_scene("drawer")
    assert sim.default_scan_height(sc) > sc.info.object.height + 0.2
    frames = sim.scan(sc)
    hm = sim.fuse_scan(sc, frames, sim.heightmap_spec(sc, pixel_size=0.005))
    seen = np.asarray(hm.seen)
    h = np.asarray(hm.height)
    assert seen.mean() > 0.97
    assert abs(h.max() - sc.info.object.height) < 0.003
    mask = np.asarray(object_mask(h))
    hx, hy = sc.info.object.half_extents
    carcass = 0.36 * 0.30  # cabinet top; handles and their posts add a little
    assert carcass < mask.sum() * 0.005 ** 2 < 1.25 * carcass
