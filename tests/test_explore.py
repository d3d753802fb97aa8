"""arj.explore: renderer dataset, training, checkpoints, guidance and the batched exploration loop."""
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arj import explore as ex
from arj import parallel
from arj import sim
from arj.geometry import HeightmapSpec, fuse_heightmap, object_area
from arj.io import FileFormatError
from arj.sim.scan import SCAN_MAX_DEPTH, render_views


def _l_shape(n=40):
    """An asymmetric L-shaped object with two heights on an n x n map (m)."""
    h = np.zeros((n, n), np.float32)
    h[14:26, 12:20] = 0.20
    h[14:18, 20:28] = 0.10
    return h


# ----------------------------------------------------------------------------------------------------------
# dataset
# ----------------------------------------------------------------------------------------------------------
N_PAIRS = 240   # one dataset program for the dataset checks and the trained renderer


@pytest.fixture(scope="module")
def pairs():
    """The L-shape's pairs on a 32 x 32 map: checked below and the training set of ``trained``."""
    return ex.make_dataset(_l_shape(32), jax.random.PRNGKey(0), N_PAIRS)


def test_dataset_pairs_are_covered_subsets_of_rotated_placed_crops(pairs):
    h = _l_shape(32)
    d = pairs
    label, seen, part = np.asarray(d.label), np.asarray(d.seen), np.asarray(d.partial)
    assert label.shape == seen.shape == (N_PAIRS, 32, 32) and label.dtype == np.float32 and seen.dtype == bool
    # the input is the label where seen and nothing elsewhere
    assert np.array_equal(part[seen], label[seen]) and np.all(part[~seen] == 0)
    # labels hold only the demo's object heights, and about its area (nearest-cell rotation)
    assert set(np.unique(label)) <= {0.0, np.float32(0.10), np.float32(0.20)}
    area = (label > 0.005).sum((1, 2))
    v = int((h > 0.005).sum())
    assert np.all(np.abs(area - v) <= 0.15 * v), (area, v)
    # the object stays inside the map (placement), and the crops are rotated differently
    assert np.all(label[:, 0, :] == 0) and np.all(label[:, :, 0] == 0)
    assert len({int(a) for a in area}) > 1
    # the seen mask covers part of the object in most pairs and hides part of it in most pairs
    obj = label > 0.005
    some_seen = (obj & seen).any((1, 2)).mean()
    some_hidden = (obj & ~seen).any((1, 2)).mean()
    assert some_seen > 0.8 and some_hidden > 0.5, (some_seen, some_hidden)
    # deterministic per key, different for another key
    d2 = ex.make_dataset(h, jax.random.PRNGKey(0), N_PAIRS)
    d3 = ex.make_dataset(h, jax.random.PRNGKey(1), N_PAIRS)
    assert np.array_equal(np.asarray(d2.label), label) and np.array_equal(np.asarray(d2.seen), seen)
    assert not np.array_equal(np.asarray(d3.label), label)


def test_dataset_without_rotation_is_an_exact_shift_of_the_crop():
    h = _l_shape()
    cfg = ex.DatasetConfig(yaw_range_deg=(0.0, 0.0))
    d = ex.make_dataset(h, jax.random.PRNGKey(3), 16, cfg)
    rows, cols = np.nonzero(h > 0.005)
    crop = h[rows.min():rows.max() + 1, cols.min():cols.max() + 1]
    for lab in np.asarray(d.label):
        r, c = np.nonzero(lab > 0.005)
        got = lab[r.min():r.max() + 1, c.min():c.max() + 1]
        assert np.array_equal(got, crop)
        assert lab.sum() == pytest.approx(h.sum(), rel=1e-6)


def test_dataset_rejects_bad_input():
    with pytest.raises(ValueError, match="h_demo"):
        ex.make_dataset(np.zeros((20, 20), np.float32), jax.random.PRNGKey(0), 4)
    bad = _l_shape()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        ex.make_dataset(bad, jax.random.PRNGKey(0), 4)
    with pytest.raises(ValueError, match="n="):
        ex.make_dataset(_l_shape(), jax.random.PRNGKey(0), 0)
    with pytest.raises(ValueError, match="view_size"):
        ex.make_dataset(_l_shape(), jax.random.PRNGKey(0), 4, ex.DatasetConfig(view_size=(0.5, 0.2)))


# ----------------------------------------------------------------------------------------------------------
# renderer: training and checkpoints
# ----------------------------------------------------------------------------------------------------------
SMALL = ex.RendererConfig(widths=(8, 16, 16), steps=120, batch_size=8, eval_every=40, lr=3e-3, eval_batch=32)


@pytest.fixture(scope="module")
def trained(pairs):
    r, log = ex.train_renderer(pairs, jax.random.PRNGKey(1), SMALL, progress=False)
    return r, log, pairs


def test_training_lowers_the_validation_loss(trained):
    r, log, data = trained
    assert log.steps[0] == 0 and log.steps[-1] == SMALL.steps
    assert log.n_val == 24 and log.n_train == 216
    assert log.val_loss[-1] < 0.5 * log.val_loss[0], log.val_loss
    # and beats returning the partial input itself (it imagines unseen object cells)
    assert log.val_loss[-1] < log.val_loss_identity, (log.val_loss, log.val_loss_identity)
    pred = np.asarray(ex.predict(r, data.partial[-4:], data.seen[-4:]))
    assert pred.shape == (4, 32, 32) and np.all(pred >= 0) and np.all(np.isfinite(pred))


def test_training_stops_at_the_target_loss(trained):
    _, log, data = trained
    target = float(log.val_loss[1]) * 1.001  # reached after the first block of the same run
    cfg = dataclasses.replace(SMALL, target_val_loss=target)
    _, log2 = ex.train_renderer(data, jax.random.PRNGKey(1), cfg, progress=False)
    assert log2.reached_target and log2.steps[-1] == SMALL.eval_every
    assert log2.val_loss[-1] == pytest.approx(log.val_loss[1], rel=1e-4)


def test_checkpoint_round_trip_and_errors(trained, tmp_path):
    r, _, data = trained
    path = ex.save_renderer(tmp_path / "r.npz", r, {"note": "test"})
    back = ex.load_renderer(path, SMALL, (32, 32))
    assert back.shape == (32, 32) and back.z_scale == r.z_scale and back.cfg.arch() == SMALL.arch()
    p0 = np.asarray(ex.predict(r, data.partial[:4], data.seen[:4]))      # 4 pairs: the program of the test above
    p1 = np.asarray(ex.predict(back, data.partial[:4], data.seen[:4]))
    assert np.array_equal(p0, p1)
    assert not list(tmp_path.glob(".*tmp"))  # atomic write left no temporary file
    # another architecture or grid
    with pytest.raises(FileFormatError, match="architecture"):
        ex.load_renderer(path, dataclasses.replace(SMALL, widths=(8, 16, 32)))
    with pytest.raises(FileFormatError, match="grid"):
        ex.load_renderer(path, SMALL, (64, 64))
    # corrupted bytes, truncation, a foreign file, a missing file
    raw = bytearray(path.read_bytes())
    bad = tmp_path / "bad.npz"
    mid = len(raw) // 2
    raw[mid:mid + 64] = bytes(64)
    bad.write_bytes(bytes(raw))
    with pytest.raises(FileFormatError):
        ex.load_renderer(bad)
    (tmp_path / "trunc.npz").write_bytes(path.read_bytes()[:1000])
    with pytest.raises(FileFormatError, match="corrupted|truncated"):
        ex.load_renderer(tmp_path / "trunc.npz")
    from arj.io import save_arrays
    save_arrays(tmp_path / "other.npz", {"a": np.zeros(3)}, fmt="arj.demo", version=1)
    with pytest.raises(FileFormatError, match="format"):
        ex.load_renderer(tmp_path / "other.npz")
    with pytest.raises(FileNotFoundError):
        ex.load_renderer(tmp_path / "missing.npz")


def test_coarsen_is_block_max_and_any():
    h = np.arange(30, dtype=np.float32).reshape(5, 6) / 100
    s = np.zeros((5, 6), bool)
    s[4, 5] = True
    c = ex.coarsen(h, s, 2)
    assert c.height.shape == (3, 3)
    assert float(c.height[0, 0]) == pytest.approx(h[:2, :2].max())
    assert float(c.height[2, 2]) == pytest.approx(h[4, 4:6].max())
    assert bool(c.seen[2, 2]) and int(c.seen.sum()) == 1
    spec = HeightmapSpec(x_min=-0.5, x_max=0.5, y_min=-0.5, y_max=0.5, pixel_size=0.005)
    assert ex.coarse_spec(spec, 4).shape == (50, 50)


# ----------------------------------------------------------------------------------------------------------
# guidance
# ----------------------------------------------------------------------------------------------------------
def _grid():
    return HeightmapSpec(x_min=-0.5, x_max=0.5, y_min=-0.5, y_max=0.5, pixel_size=0.02)  # 50 x 50


def test_guided_step_moves_toward_the_unseen_object_mass():
    spec = _grid()
    pred = np.zeros(spec.shape, np.float32)
    seen = np.zeros(spec.shape, bool)
    seen[15:35, 15:35] = True             # the camera has seen the middle
    pred[20:30, 18:24] = 0.2              # an object part already seen (must not pull)
    pred[23:27, 40:46] = 0.2              # unseen object mass at +x, y ~ 0
    inside = np.ones(spec.shape, bool)
    gs = ex.GuidedState.empty(4)
    delta, gs, mass = ex.guided_step(gs, pred, seen, jnp.zeros(2), spec, inside, 0.01)
    d = np.asarray(delta)
    assert np.linalg.norm(d) == pytest.approx(0.01, rel=1e-5)
    assert d[0] == pytest.approx(0.01, abs=2e-4) and abs(d[1]) < 2e-4
    assert float(mass) == 4 * 6
    # the buffer averages with earlier estimates: an earlier "+y" estimate bends the step to the diagonal
    gs2 = ex.GuidedState(jnp.zeros((4, 2)).at[0].set(jnp.array([0.0, 1.0])), jnp.int32(1))
    delta2, gs2, _ = ex.guided_step(gs2, pred, seen, jnp.zeros(2), spec, inside, 0.01)
    assert np.allclose(np.asarray(delta2), 0.01 * np.array([1, 1]) / math.sqrt(2), atol=3e-4)
    assert int(gs2.n) == 2
    # the ring buffer forgets: after 4 more "+x" estimates only +x remains
    for _ in range(4):
        delta2, gs2, _ = ex.guided_step(gs2, pred, seen, jnp.zeros(2), spec, inside, 0.01)
    assert np.allclose(np.asarray(delta2), [0.01, 0.0], atol=3e-4)
    # nothing unseen predicted: drift toward the unseen part of the workspace (here the +y half)
    seen2 = np.zeros(spec.shape, bool)
    seen2[:25] = True
    d3, _ = ex.guided_direction(np.zeros(spec.shape, np.float32), seen2, jnp.zeros(2), spec, inside)
    assert np.allclose(np.asarray(d3), [0.0, 1.0], atol=1e-3)
    # distance_power > 0 favours the nearer unseen part: a small blob at +x 0.15 m vs a big one at -x 0.4 m
    two = np.zeros(spec.shape, np.float32)
    two[24:26, 32:34] = 0.2
    two[22:26, 3:8] = 0.2
    plain, _ = ex.guided_direction(two, np.zeros(spec.shape, bool), jnp.zeros(2), spec, inside)
    near, _ = ex.guided_direction(two, np.zeros(spec.shape, bool), jnp.zeros(2), spec, inside, distance_power=4.0)
    assert float(plain[0]) < -0.9 and float(near[0]) > 0.9


def test_random_step_and_scripted_path():
    keys = jax.random.split(jax.random.PRNGKey(0), 400)
    steps = np.asarray(jax.vmap(lambda k: ex.random_step(k, 0.01))(keys))
    assert np.allclose(np.linalg.norm(steps, axis=1), 0.01, atol=1e-7)
    ang = np.arctan2(steps[:, 1], steps[:, 0])
    assert np.histogram(ang, bins=4, range=(-np.pi, np.pi))[0].min() > 60  # all directions
    bounds = (-0.5, 0.5, -0.5, 0.5)
    p = ex.scripted_path((0.0, 0.05), bounds, 320, 0.01)
    assert p.shape == (321, 2) and np.allclose(p[0], [0.0, 0.05])
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    assert np.all(seg <= 0.01 + 1e-6) and np.median(seg) == pytest.approx(0.01, rel=1e-4)
    assert np.all(np.abs(p) <= 0.5 + 1e-6)
    # visits the edge midpoints -y, +x, +y, -x in that order, along diagonals between them
    mids = np.array([[0, -0.5], [0.5, 0], [0, 0.5], [-0.5, 0]])
    first = [int(np.argmin(np.linalg.norm(p - m, axis=1))) for m in mids]
    assert all(np.linalg.norm(p[i] - m) < 0.006 for i, m in zip(first, mids))
    assert first == sorted(first)
    between = p[first[0]:first[1]]
    assert np.allclose(np.abs(between[:, 0]) + np.abs(between[:, 1]), 0.5, atol=1e-5)


# ----------------------------------------------------------------------------------------------------------
# the batched exploration loop on the drawer cabinet
# ----------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def drawer():
    scene = sim.make_scene("drawer", gripper=sim.GripperConfig(width=48, height=27))
    spec = sim.heightmap_spec(scene, pixel_size=0.02)
    frames = sim.scan(scene)
    h = sim.fuse_scan(scene, frames, spec)
    v_demo = int(object_area(h.height))
    poses = jnp.array([[0.25, 0.2, 0.3], [-0.2, -0.25, -0.4]], jnp.float32)
    return scene, spec, v_demo, sim.live_data(scene, poses)


def test_exploration_loop_traces_and_stop(drawer):
    scene, spec, v_demo, data = drawer
    cfg = ex.ExploreConfig(policy="scripted", steps=8)
    full = ex.explore(scene, data, spec, v_demo, cfg, stop_at_target=False)
    v = np.asarray(full.v_trace)
    assert v.shape == (2, 9) and np.all(np.diff(v, axis=1) >= 0)       # fusion never loses object cells
    assert np.array_equal(np.asarray(full.frames_used), [9, 9])
    xy = np.asarray(full.xy_trace)
    assert np.all(np.linalg.norm(np.diff(xy, axis=1), axis=-1) <= 0.01 + 1e-6)
    assert np.all(np.diff(np.asarray(full.seen_trace), axis=1) >= 0)
    # frame 0 is the view from the start pose, fused on its own
    T = sim.facing_down(0.0, 0.0, sim.default_scan_height(scene), 0.0)[None]
    d0 = parallel.take_rows(data, 0)
    fr = render_views(scene, d0, T)
    hm = fuse_heightmap(fr.depth, scene.info.intrinsics, fr.T_world_cam, spec,
                        gripper_box=scene.info.gripper.gripper_box_array(), max_depth=SCAN_MAX_DEPTH)
    assert int(object_area(hm.height)) == v[0, 0]
    # stop at the tolerance: target = V after frame 3 of scene 0
    tol = 1.0 - v[0, 3] / v_demo + 1e-6
    stop = ex.explore(scene, data, spec, v_demo, cfg, area_tolerance=tol)
    vs, used = np.asarray(stop.v_trace), np.asarray(stop.frames_used)
    first = int(np.argmax(v[0] >= v[0, 3]))
    assert used[0] == first + 1 and bool(stop.reached[0])
    assert np.all(vs[0, first:] == v[0, first])                        # held after the stop
    xs = np.asarray(stop.xy_trace)[0]
    assert np.allclose(xs[first:], xs[first])                          # and the gripper stays
    assert int(object_area(stop.h_live.height[0])) == v[0, first]


def test_guided_and_random_loops(drawer):
    scene, spec, v_demo, data = drawer
    r = ex.init_renderer(jax.random.PRNGKey(0), ex.coarse_spec(spec, 2).shape, SMALL, 0.27, factor=2)
    cfg = ex.ExploreConfig(policy="guided", steps=4, buffer=2)
    g = ex.explore(scene, data, spec, v_demo, cfg, r, stop_at_target=False)
    gs = ex.explore(scene, data, spec, v_demo, dataclasses.replace(cfg, use_scan=True), r, stop_at_target=False)
    assert np.array_equal(np.asarray(g.v_trace), np.asarray(gs.v_trace))   # scan and step loop agree
    assert np.allclose(np.asarray(g.xy_trace), np.asarray(gs.xy_trace), atol=1e-6)
    steps = np.linalg.norm(np.diff(np.asarray(g.xy_trace), axis=1), axis=-1)
    assert np.all(steps <= 0.01 + 1e-6) and np.all(np.diff(np.asarray(g.v_trace), axis=1) >= 0)
    # the lead's drop-in contract
    from arj.imitation.demo import make_demo
    fr = sim.scan(scene)
    demo = make_demo("drawer", np.asarray(fr.depth), np.asarray(fr.T_world_cam), scene.info.intrinsics, spec,
                     np.eye(4), np.zeros((0, 7)), 0.05, gripper_box=scene.info.gripper.gripper_box_array())
    hm, used, vt = ex.guided_explore(scene, data, demo, r, cfg)
    assert hm.height.shape == (2,) + spec.shape and used.shape == (2,) and vt.shape == (2, 5)
    rw = ex.explore(scene, data, spec, v_demo, dataclasses.replace(cfg, policy="random"), key=jax.random.PRNGKey(5))
    st = np.linalg.norm(np.diff(np.asarray(rw.xy_trace), axis=1), axis=-1)
    assert np.allclose(st, 0.01, atol=1e-5)                              # fixed step, away from the walls
    with pytest.raises(ValueError, match="renderer"):
        ex.explore(scene, data, spec, v_demo, cfg)
    with pytest.raises(ValueError, match="policy"):
        ex.explore(scene, data, spec, v_demo, dataclasses.replace(cfg, policy="spiral"))


def test_view_footprint_matches_the_rendered_view(drawer):
    scene, _, _, data = drawer
    spec = sim.heightmap_spec(scene, pixel_size=0.04)      # cells larger than the 48 x 27 camera's pixels
    h = sim.default_scan_height(scene)
    d0 = parallel.take_rows(data, 0)
    for yaw, tcp in ((0.0, (0.0, 0.0)), (0.6, (-0.1, 0.05))):
        fp = ex.view_footprint(scene, yaw, h, spec)
        fr = render_views(scene, d0, sim.facing_down(tcp[0], tcp[1], h, yaw)[None])
        hm = fuse_heightmap(fr.depth, scene.info.intrinsics, fr.T_world_cam, spec,
                            gripper_box=scene.info.gripper.gripper_box_array(), max_depth=SCAN_MAX_DEPTH)
        cam = jnp.asarray(np.asarray(tcp) + ex.camera_offset_xy(scene, yaw, h), jnp.float32)
        view = np.asarray(ex.in_view(fp, spec, hm.height, cam))
        seen = np.asarray(hm.seen)
        # every cell the frame saw is in the predicted view but for boundary cells (centre just outside)
        assert (seen & ~view).sum() <= 0.12 * seen.sum()
        # and most of the predicted view was seen (the rest: the cabinet's occlusion shadow)
        assert (view & seen).sum() >= 0.75 * view.sum()
        # the central fraction: a sub-view of about fov^2 of the table area
        half = np.asarray(ex.in_view(ex.view_footprint(scene, yaw, h, spec, 0.5), spec, jnp.zeros(spec.shape), cam))
        full = np.asarray(ex.in_view(fp, spec, jnp.zeros(spec.shape), cam))
        assert not (half & ~full).any() and 0.15 < half.sum() / full.sum() < 0.4
    with pytest.raises(ValueError, match="fov_fraction"):
        ex.view_footprint(scene, 0.0, h, spec, 0.0)


def test_coverage_map_equals_brute_force(drawer):
    scene = drawer[0]
    spec = HeightmapSpec(x_min=-0.5, x_max=0.5, y_min=-0.5, y_max=0.5, pixel_size=0.1)   # 10 x 10
    fp = ex.view_footprint(scene, 0.3, 0.4, spec, 0.6)
    rng = np.random.default_rng(0)
    w = rng.random(spec.shape).astype(np.float32)
    z = np.where(rng.random(spec.shape) < 0.3, 0.25, 0.0).astype(np.float32)
    cov = np.asarray(ex.coverage_map(jnp.asarray(w), jnp.asarray(z), fp, spec))
    assert cov.shape == (len(fp.q1), len(fp.q2))
    brute = np.zeros_like(cov)
    for i, a in enumerate(fp.q1):
        for j, b in enumerate(fp.q2):
            p = fp.A.T @ np.array([a, b], np.float32)
            brute[i, j] = (w * np.asarray(ex.in_view(fp, spec, jnp.asarray(z), jnp.asarray(p)))).sum()
    assert np.allclose(cov, brute, atol=1e-4) and cov.max() > 0


def test_coverage_goal_heads_for_the_nearest_view_of_the_unseen_mass(drawer):
    scene = drawer[0]
    spec = _grid()
    h = sim.default_scan_height(scene)
    fp = ex.view_footprint(scene, 0.0, h, spec, 0.4)
    inside = np.ones(spec.shape, bool)
    seen = np.zeros(spec.shape, bool)
    seen[15:35, 15:35] = True
    pred = np.zeros(spec.shape, np.float32)
    pred[43:47, 28:32] = 0.2                    # unseen mass at (0.1, 0.4) m: x is already inside the view
    cam = jnp.zeros(2)
    d_cov, mass = ex.coverage_direction(pred, seen, cam, spec, inside, fp, fallback_weight=0.0)
    d_cen, _ = ex.guided_direction(pred, seen, cam, spec, inside, fallback_weight=0.0)
    assert float(mass) == 16
    assert float(d_cov[1]) > 0.97 and float(d_cen[0]) > 0.2      # straight up vs diagonal toward the centroid
    step, _, _ = ex.guided_step(ex.GuidedState.empty(2), pred, seen, cam, spec, inside, 0.01, 0.02, 0.0, 0.0, fp)
    assert np.allclose(np.asarray(step), 0.01 * np.asarray(d_cov), atol=1e-6)
    # unseen mass already inside the current view (occluded) does not attract; the centroid rule takes over
    seen2 = np.ones(spec.shape, bool)
    seen2[24:26, 27:29] = False
    pred2 = np.zeros(spec.shape, np.float32)
    pred2[24:26, 27:29] = 0.2
    d2, _ = ex.coverage_direction(pred2, seen2, cam, spec, inside, fp, fallback_weight=0.0)
    d2c, _ = ex.guided_direction(pred2, seen2, cam, spec, inside, fallback_weight=0.0)
    assert np.allclose(np.asarray(d2), np.asarray(d2c)) and float(d2[0]) > 0.9


def test_straight_line_oracle(drawer):
    scene, spec, v_demo, data = drawer
    cfg = ex.ExploreConfig(policy="scripted", steps=6)
    o4 = ex.straight_line_oracle(scene, data, spec, v_demo, cfg, n_directions=4, area_tolerance=0.2,
                                stop_at_target=False)
    o2 = ex.straight_line_oracle(scene, data, spec, v_demo, cfg, n_directions=2, area_tolerance=0.2,
                                stop_at_target=False)
    v = np.asarray(o4.result.v_trace)
    assert v.shape == (2, 7) and np.all(np.diff(v, axis=1) >= 0)
    target = 0.8 * v_demo
    for k in range(2):
        s = int(o4.steps[k])
        if s >= 0:
            assert v[k, s] >= target and (s == 0 or v[k, s - 1] < target)
        xy = np.asarray(o4.result.xy_trace[k])
        h = float(o4.heading[k])
        step = np.array([math.cos(h), math.sin(h)]) * 0.01
        assert np.allclose(np.diff(xy, axis=0)[:3], step, atol=1e-5)     # a straight walk along its heading
        assert min(abs(h - a) for a in (0.0, math.pi / 2, math.pi, 3 * math.pi / 2)) < 1e-6
        # 4 headings include the 2: never slower
        if int(o2.steps[k]) >= 0:
            assert 0 <= s <= int(o2.steps[k])
    with pytest.raises(ValueError, match="n_directions"):
        ex.straight_line_oracle(scene, data, spec, v_demo, cfg, n_directions=0)


# ----------------------------------------------------------------------------------------------------------
# the Figure 5.4 study
# ----------------------------------------------------------------------------------------------------------
def test_steps_to_reach_and_policy_summary():
    from arj.experiments.exploration import steps_to_reach, summarize_policy

    v = np.array([[0.5, 0.9, 0.96, 0.97], [0.2, 0.3, 0.4, 0.5], [0.95, 0.95, 0.96, 0.99]])
    s = steps_to_reach(v, 0.95)
    assert s[0] == 2 and np.isnan(s[1]) and s[2] == 0
    seen = np.tile(np.linspace(0.1, 0.4, 4), (3, 1))
    r = summarize_policy(v, seen, 0.95, budget=3)
    assert r["reached"] == 2 and r["steps_mean"] == 1.0 and r["steps_censored_mean"] == pytest.approx(5 / 3)
    assert r["steps_per_run"] == [2, None, 0]
    assert r["seen_fraction_at_reach_mean"] == pytest.approx((0.3 + 0.1) / 2)
    assert r["seen_fraction_end_mean"] == pytest.approx(0.4)


def test_exploration_study_small(tmp_path):
    import json

    from arj.config import load_config
    from arj.experiments import exploration as study

    assert load_config(study.ExplorationConfig, "configs/exploration.toml") == study.ExplorationConfig()
    # the drawer fixture's camera, grid and K (their frame program is shared); 8 pairs, as the checkpoint run
    # draws for its figure (one dataset program)
    small = ["scenes=2", "gripper.width=48", "gripper.height=27", "pixel_size=0.02", "guided.factor=4",
             "guided.pairs=8", "guided.renderer.widths=[8,8]", "guided.explore.steps=3"]
    cfg = load_config(study.ExplorationConfig, None, small + [
        "guided.renderer.steps=4", "guided.renderer.eval_every=2", "oracle_directions=2"])
    res = study.run(cfg, tmp_path, progress=False)
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk["v_demo"] == res["v_demo"] > 0
    assert tuple(on_disk["policies"]) == study.STUDY_POLICIES
    for p in study.STUDY_POLICIES:
        r = on_disk["policies"][p]
        runs = np.asarray(r["v_frac_runs"])
        assert runs.shape == (2, 4) and np.all(np.diff(runs, axis=1) >= -1e-9)
        assert np.allclose(r["v_frac_mean"], runs.mean(0), atol=1e-3)
    for f in ("figure_5_4.png", "figure_5_3cd.png", "paths.png", "renderer.npz", "table_5_4.txt"):
        assert (tmp_path / f).stat().st_size > 0
    # the saved renderer is reused through renderer.checkpoint
    cfg2 = load_config(study.ExplorationConfig, None, small + [
        "figures=false", "policies=[\"guided\"]", f"guided.checkpoint=\"{tmp_path / 'renderer.npz'}\""])
    res2 = study.run(cfg2, None, progress=False)
    assert res2["policies"]["guided"]["v_frac_runs"] == res["policies"]["guided"]["v_frac_runs"]
