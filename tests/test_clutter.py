"""Clutter (docs/clutter.md): distractors in live scenes, the object of interaction as a mask of h_demo, the map
search that finds it among other objects, and the two new refusals (an identical copy, a missing object).

Cheap on purpose: placement and alignment properties run on footprints and synthetic heightmaps (no MuJoCo
model); one module-scoped mug scene with 2 distractors (128 x 72 camera, 4 mm cells) serves the end-to-end test.
"""
import types

import jax
import mujoco
import numpy as np
import pytest

from arj import sim
from arj.align import align_batch, component_mask, make_align_bank
from arj.config import ConfigError, load_config
from arj.geometry import HeightmapSpec
from arj.imitation.live import LiveConfig, align_and_repeat, demo_object_mask, record_demo
from arj.sim.clutter import add_clutter, distractor_half_extents, footprint_gap

SMALL_CAM = sim.GripperConfig(width=128, height=72)
LIVE = LiveConfig(pixel_size=0.004)
SPEC = HeightmapSpec(x_min=-0.28, x_max=0.28, y_min=-0.28, y_max=0.28, pixel_size=0.004)   # live_spec of a mug


# ---------------------------------------------------------------------------------------------------------
# synthetic heightmaps: shapes in their own frame, rendered as the max over 3 x 3 points per cell (max fusion)
def _mug(px, py):   # the mug seen from above: 9 cm wall ring, 8 mm bottom, handle bar at +x
    r = np.hypot(px, py)
    h = np.where(r < 0.034, 0.008, 0.0)
    h = np.where((r >= 0.034) & (r < 0.04), 0.09, h)
    return np.where((px > 0.038) & (px < 0.072) & (np.abs(py) < 0.006), 0.072, h)


def _box(hx, hy, z):
    return lambda px, py: np.where((np.abs(px) < hx) & (np.abs(py) < hy), z, 0.0)


def _disk(r, z):
    return lambda px, py: np.where(np.hypot(px, py) < r, z, 0.0)


def _peg(px, py):
    return np.maximum(_box(0.05, 0.05, 0.01)(px, py), _box(0.015, 0.015, 0.09)(px, py))


def _render(items, spec=SPEC, ss=3):
    """float32[rows, cols] of ``items`` = [(shape, x, y, yaw), ...] (m, rad)."""
    off = (np.arange(ss) + 0.5) / ss - 0.5
    X = (spec.x_min + (np.arange(spec.cols)[:, None] + 0.5 + off) * spec.pixel_size).reshape(1, -1)
    Y = (spec.y_min + (np.arange(spec.rows)[:, None] + 0.5 + off) * spec.pixel_size).reshape(-1, 1)
    out = np.zeros((Y.shape[0], X.shape[1]))
    for fn, x, y, yaw in items:
        c, s = np.cos(yaw), np.sin(yaw)
        out = np.maximum(out, fn(c * (X - x) + s * (Y - y), -s * (X - x) + c * (Y - y)))
    return out.reshape(spec.rows, ss, spec.cols, ss).max(axis=(1, 3)).astype(np.float32)


# target poses of the synthetic live scenes 0-3 and 5 (scene 3 also holds a copy, scene 4 has no mug at all, scene
# 5 a box against the end of the handle, the mug's one asymmetric part)
TRUE = [(0.08, -0.06, 0.5), (-0.12, 0.10, -0.6), (0.0, 0.12, 2.5), (0.10, 0.10, 0.3), None, (-0.05, -0.1, 1.2)]


def _scenes():
    (x0, y0, a0), (x1, y1, a1), (x2, y2, a2), (x3, y3, a3), _, (x5, y5, a5) = TRUE
    return np.stack([
        # 2 distractors: a mug-sized block touching the mug's wall (-y side), a can
        _render([(_mug, x0, y0, a0), (_box(0.06, 0.035, 0.07), x0, y0 - 0.075, 0.0),
                 (_disk(0.033, 0.116), -0.1, 0.1, 0)]),
        # 4 distractors: block, can, box, peg
        _render([(_mug, x1, y1, a1), (_box(0.065, 0.04, 0.08), x1 + 0.16, y1, 0.7),
                 (_disk(0.033, 0.116), 0.1, -0.12, 0), (_box(0.03, 0.045, 0.05), -0.15, -0.12, 0.2),
                 (_peg, 0.15, 0.15, 0.4)]),
        # 3 distractors, one touching the wall opposite the handle
        _render([(_mug, x2, y2, a2), (_box(0.03, 0.03, 0.06), x2 - 0.07 * np.cos(a2), y2 - 0.07 * np.sin(a2), a2),
                 (_disk(0.033, 0.116), -0.15, -0.1, 0), (_peg, 0.12, -0.12, 1.0)]),
        # an identical copy of the mug, and a box
        _render([(_mug, x3, y3, a3), (_mug, -0.1, -0.12, -1.0), (_box(0.04, 0.04, 0.06), 0.15, -0.15, 0.3)]),
        # the mug is not there: only distractors
        _render([(_box(0.06, 0.035, 0.07), 0.05, 0.05, 0.2), (_disk(0.033, 0.116), -0.1, 0.1, 0),
                 (_peg, 0.1, -0.1, 0.5)]),
        # a box against the end of the handle: it hides where the handle stops
        _render([(_mug, x5, y5, a5), (_box(0.03, 0.03, 0.06), x5 + 0.102 * np.cos(a5), y5 + 0.102 * np.sin(a5), a5)]),
    ])


@pytest.fixture(scope="module")
def synthetic():
    h_demo = _render([(_mug, 0.0, 0.0, 0.0)])
    bank = make_align_bank(h_demo, SPEC, mask=component_mask(h_demo, SPEC, (0.0, 0.0)))
    return h_demo, align_batch(bank, _scenes())


def _refused(al, cfg=LIVE):
    """The live phase's refusal rules of the map search on an Alignment batch."""
    return (~np.asarray(al.valid)) | (np.asarray(al.confidence) < cfg.min_confidence) \
        | (np.asarray(al.peak_ratio) >= cfg.max_peak_ratio) | (np.asarray(al.score) < cfg.min_match_score)


# ---------------------------------------------------------------------------------------------------------
# placement
def _clutter_info(n=6, copy=True, name="mug"):
    return types.SimpleNamespace(distractors=add_clutter(mujoco.MjSpec(), name, n, target_copy=copy),
                                 object=sim.object_info(name), workspace=sim.default_workspace(name))


def _np_gap(ca, ya, ha, cb, yb, hb):
    """NumPy separating-axis gap of two footprint rectangles (an independent copy of ``footprint_gap``)."""
    def ax(y):
        return np.stack([np.cos(y), np.sin(y)], -1), np.stack([-np.sin(y), np.cos(y)], -1)
    (a1, a2), (b1, b2) = ax(np.asarray(ya)), ax(np.asarray(yb))
    d = np.asarray(cb) - np.asarray(ca)
    ha, hb = np.asarray(ha), np.asarray(hb)
    gaps = []
    for u in (a1, a2, b1, b2):
        ra = ha[..., 0] * np.abs((a1 * u).sum(-1)) + ha[..., 1] * np.abs((a2 * u).sum(-1))
        rb = hb[..., 0] * np.abs((b1 * u).sum(-1)) + hb[..., 1] * np.abs((b2 * u).sum(-1))
        gaps.append(np.abs((d * u).sum(-1)) - ra - rb)
    return np.max(np.stack(gaps, -1), -1)


def test_footprint_gap_is_the_separating_axis_gap():
    h = np.array([0.02, 0.01])
    assert float(footprint_gap((0, 0), 0.0, h, (0.05, 0), 0.0, h)) == pytest.approx(0.01, abs=1e-7)
    assert float(footprint_gap((0, 0), 0.0, h, (0.03, 0), 0.0, h)) < 0                   # overlap
    # a square turned by 45 deg: its corner reaches sqrt(2) * 0.01 along x
    g = float(footprint_gap((0, 0), 0.0, np.array([0.01, 0.01]), (0.03, 0), np.pi / 4, np.array([0.01, 0.01])))
    assert g == pytest.approx(0.02 - 0.01 * np.sqrt(2), abs=1e-6)


def test_clutter_is_placed_without_overlap_inside_the_workspace():
    info = _clutter_info()
    K, clearance = 48, 0.01
    poses = sim.sample_live_poses(jax.random.PRNGKey(0), K, "mug")
    dp = np.asarray(sim.sample_clutter(jax.random.PRNGKey(1), info, poses, copy=True, clearance=clearance))
    assert dp.shape == (K, 7, 3)
    np.testing.assert_array_equal(dp, sim.sample_clutter(jax.random.PRNGKey(1), info, poses, copy=True))
    placed = ~np.asarray(sim.is_parked(dp))
    assert placed.mean() > 0.95, placed.mean(0)
    halves = np.array([distractor_half_extents(d) for d in info.distractors])
    c, s = np.abs(np.cos(dp[..., 2])), np.abs(np.sin(dp[..., 2]))
    ex, ey = c * halves[:, 0] + s * halves[:, 1], s * halves[:, 0] + c * halves[:, 1]
    half_ws = info.workspace / 2 + 1e-6
    inside = (np.abs(dp[..., 0]) + ex <= half_ws) & (np.abs(dp[..., 1]) + ey <= half_ws)
    assert inside[placed].all()
    pair = _np_gap(dp[:, :, None, :2], dp[:, :, None, 2], halves[:, None], dp[:, None, :, :2], dp[:, None, :, 2],
                   halves[None])                                                  # [K, N, N]
    both = placed[:, :, None] & placed[:, None, :] & ~np.eye(7, dtype=bool)
    assert pair[both].min() >= clearance - 1e-6
    g = _np_gap(np.asarray(poses)[:, None, :2], np.asarray(poses)[:, None, 2], np.asarray(info.object.half_extents),
                dp[..., :2], dp[..., 2], halves)
    np.testing.assert_allclose(g, footprint_gap(np.asarray(poses)[:, None, :2], np.asarray(poses)[:, None, 2],
                                                np.asarray(info.object.half_extents), dp[..., :2], dp[..., 2], halves),
                               atol=1e-5)
    touching = np.zeros(7, bool)
    touching[:2] = True          # round(0.25 * 6) = 2: the first two non-copy distractors abut the target
    assert np.all(np.abs(g[placed & touching[None]]) < 1e-4)
    assert np.all(g[placed & ~touching[None]] >= clearance - 1e-6)
    # fewer active distractors: the others parked; no copy asked: the copy parked
    few = np.asarray(sim.sample_clutter(jax.random.PRNGKey(1), info, poses, 2))
    assert np.asarray(sim.is_parked(few))[:, 2:].all()
    with pytest.raises(ValueError, match="active=7"):
        sim.sample_clutter(jax.random.PRNGKey(1), info, poses, 7)
    with pytest.raises(ValueError, match="copy=True"):
        sim.sample_clutter(jax.random.PRNGKey(1), _clutter_info(2, copy=False), poses, copy=True)


def test_clutter_kinds_and_bad_counts():
    kinds = sim.clutter_kinds("mug", 6)
    assert kinds == ("block", "can", "box", "block", "peg", "box") and "mug" not in sim.clutter_kinds("mug", 12)
    info = _clutter_info(3, copy=True)
    assert [d.shape for d in info.distractors] == ["clutter:block", "clutter:can", "clutter:box", "clutter:copy"]
    assert info.distractors[-1].size[:2] == sim.object_info("mug").half_extents    # the copy has the target's
    with pytest.raises(ValueError, match="distractors=13"):
        sim.make_scene("mug", distractors=13)
    with pytest.raises(ConfigError, match="distractors"):
        from arj.experiments.reach import ReachConfig

        load_config(ReachConfig, None, ["distractors=[2, 2]"])


# ---------------------------------------------------------------------------------------------------------
# the object's mask, the map search and the refusals, on synthetic maps
def test_component_mask_picks_the_object_under_the_start_pose():
    alone = _render([(_mug, 0.0, 0.0, 0.3)])
    h = _render([(_mug, 0.0, 0.0, 0.3), (_box(0.04, 0.03, 0.05), 0.15, 0.1, 0.0), (_disk(0.033, 0.116), -0.15, 0, 0)])
    m = np.asarray(component_mask(h, SPEC, (0.0, 0.0)))
    np.testing.assert_array_equal(m, alone > 0.005)
    # off the object: the nearest object cell's component (the can's, at x = -0.15)
    can = np.asarray(component_mask(h, SPEC, (-0.22, 0.0)))
    np.testing.assert_array_equal(can, _render([(_disk(0.033, 0.116), -0.15, 0, 0)]) > 0.005)
    assert not np.asarray(component_mask(np.zeros(SPEC.shape, np.float32), SPEC, (0.0, 0.0))).any()
    with pytest.raises(ValueError, match="xy="):
        component_mask(h, SPEC, (0.0, np.nan))


def test_map_search_finds_the_mug_among_distractors(synthetic):
    _, al = synthetic
    for k, (x, y, yaw) in enumerate(TRUE[:3]):
        err_mm = 1000 * np.hypot(float(al.dx[k]) - x, float(al.dy[k]) - y)
        err_deg = abs((float(al.dyaw_deg[k]) - np.degrees(yaw) + 180) % 360 - 180)
        assert err_mm < 2.0 and err_deg < 1.5, (k, err_mm, err_deg)
    assert not _refused(al)[:3].any(), (al.score, al.confidence, al.peak_ratio)
    # a distractor against the handle's end: right, or refused -- never a wrong guess acted on
    x, y, yaw = TRUE[5]
    err_deg = abs((float(al.dyaw_deg[5]) - np.degrees(yaw) + 180) % 360 - 180)
    assert _refused(al)[5] or err_deg < 1.5, (float(al.dyaw_deg[5]), float(al.confidence[5]))


def test_identical_copy_and_missing_object_are_refused(synthetic):
    _, al = synthetic
    assert float(al.peak_ratio[3]) >= LIVE.max_peak_ratio and _refused(al)[3]         # two alike placements
    assert float(al.score[4]) < LIVE.min_match_score and _refused(al)[4]              # the mug is not there
    assert float(np.max(al.peak_ratio[:3])) < 0.7        # other shapes are no rivals (the default refuses at 0.9)


def test_window_search_is_unchanged_without_a_mask():
    """Without a mask the bank is the window search, numerically the same as before clutter existed (these
    numbers were produced by the code before the map search was added, on this machine)."""
    h_demo = _render([(_mug, 0, 0, 0)])
    bank = make_align_bank(h_demo, SPEC)
    assert bank.search is None
    al = align_batch(bank, np.stack([_render([(_mug, 0.05, -0.03, 0.4)]), _render([(_mug, -0.1, 0.08, -0.7)])]))
    np.testing.assert_allclose(al.dx, PIN["dx"], rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(al.dy, PIN["dy"], rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(al.dyaw_deg, PIN["dyaw_deg"], rtol=1e-6)
    np.testing.assert_allclose(al.score, PIN["score"], rtol=1e-6)
    np.testing.assert_allclose(al.confidence, PIN["confidence"], rtol=1e-5)
    np.testing.assert_array_equal(al.peak_ratio, 0.0)


PIN = {"dx": [0.0499643050134182, -0.09999848902225494], "dy": [-0.03005916252732277, 0.0800093337893486],
       "dyaw_deg": [22.91595458984375, -40.21723937988281], "score": [0.9954284429550171, 0.997040331363678],
       "confidence": [0.900134801864624, 0.9662311673164368]}


# ---------------------------------------------------------------------------------------------------------
# end to end in MuJoCo / MJX
@pytest.fixture(scope="module")
def cluttered_mug():
    scene = sim.make_scene("mug", gripper=SMALL_CAM, distractors=2)
    demo, check = record_demo(scene, "reach", LIVE)
    return scene, demo, check


def test_parked_distractors_are_invisible(cluttered_mug):
    scene, demo, check = cluttered_mug
    assert check.success
    ids = [mujoco.mj_name2id(scene.mj_model, mujoco.mjtObj.mjOBJ_BODY, d.body) for d in scene.info.distractors]
    assert np.all(np.abs(np.asarray(scene.data0.xpos)[ids, :2]) >= sim.PARK - 1e-3)   # > 10 m, the camera's range
    # the demo map holds the mug alone: one component, every object cell
    np.testing.assert_array_equal(demo_object_mask(demo), demo.h_demo > demo.object_threshold)


def test_align_and_repeat_among_two_distractors(cluttered_mug):
    scene, demo, _ = cluttered_mug
    poses = sim.sample_live_poses(jax.random.PRNGKey(3), 2, "mug")
    dp = sim.sample_clutter(jax.random.PRNGKey(4), scene, poses)
    assert not np.asarray(sim.is_parked(dp)).any()
    data = sim.live_data(scene, poses, dp)          # MJX state: the mocap bodies are where they were put
    ids = [mujoco.mj_name2id(scene.mj_model, mujoco.mjtObj.mjOBJ_BODY, d.body) for d in scene.info.distractors]
    np.testing.assert_allclose(np.asarray(data.xpos)[:, ids, :2], np.asarray(dp)[..., :2], atol=1e-6)
    r = align_and_repeat(scene, demo, poses, "reach", LIVE, distractor_poses=dp)
    assert r.search == "map" and not r.refused.any() and r.success.all()
    assert r.pos_err_mm.max() < 3.0 and r.yaw_err_deg.max() < 1.5, (r.pos_err_mm, r.yaw_err_deg)
    assert (r.peak_ratio < LIVE.max_peak_ratio).all() and (r.score > LIVE.min_match_score).all()
    assert (r.frames_used == 36).all()                        # the whole scan: V(h_live) counts the clutter too
    assert (r.v_live > 1.3 * demo.v_demo).all()               # the camera sees the distractors
    with pytest.raises(ValueError, match="distractor_poses.shape"):
        align_and_repeat(scene, demo, poses, "reach", LIVE, distractor_poses=np.zeros((2, 3, 3)))
