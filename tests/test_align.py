"""arj.align: all-angle FFT yaw search, confidence, world-frame alignment of heightmaps, vmap, bad input."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from arj import geometry as G
from arj.align import (Alignment, YawEstimate, align, align_batch, align_with_bank, estimate_yaw,
                       estimate_yaw_with_bank, make_align_bank, make_demo_bank, rotate_image)

N = 64


def wrap_deg(a):
    return (np.asarray(a, np.float64) + 180.0) % 360.0 - 180.0


# ----------------------------------------------------------------------------------------------------------
# Shapes: heights (m) as functions of object-frame coordinates (any unit; x = column, y = row)
# ----------------------------------------------------------------------------------------------------------
def asym_shape(params):
    """An L-shaped block with a post (no rotational symmetry) plus extra random blocks ``params``:
    a list of (x0, y0, w, h, height)."""

    def f(x, y):
        h = np.zeros(np.broadcast(x, y).shape)
        h = np.where((x >= -15) & (x <= 6) & (y >= -12) & (y <= -5), 0.04, h)
        h = np.where((x >= -15) & (x <= -8) & (y >= -12) & (y <= 15), 0.06, h)
        h = np.where(np.hypot(x - 6, y - 9) <= 3.5, 0.03, h)
        for x0, y0, w, hh, z in params:
            h = np.where((x >= x0) & (x <= x0 + w) & (y >= y0) & (y <= y0 + hh), np.maximum(h, z), h)
        return h

    return f


def mug_shape(handle=True):
    def f(x, y):
        r = np.hypot(x, y)
        h = np.where(r <= 14, 0.01, 0.0)
        h = np.where((r <= 14) & (r >= 11), 0.09, h)
        if handle:
            hr = np.hypot(x - 15.5, y)
            h = np.where((hr <= 5) & (hr >= 3) & (x > 13), 0.07, h)
        return h

    return f


def disk_shape(x, y):
    return np.where(np.hypot(x, y) <= 16, 0.05, 0.0)


def render_crop(shape, n, angle_deg, shift=(0.0, 0.0), ss=3):
    """Crop [n, n]: ``shape`` rotated CCW by ``angle_deg`` about the crop centre, then shifted (cells); each
    cell is the mean of ss x ss samples (a point-sampled straight edge on the grid would hide sub-cell
    rotations from any method: turning an axis-aligned edge by 1 deg may change no sample at all)."""
    c = (n - 1) / 2.0
    sub = (np.arange(ss) + 0.5) / ss - 0.5
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float64)
    px = (xx - c - shift[0])[..., None, None] + sub[None, None, None, :]
    py = (yy - c - shift[1])[..., None, None] + sub[None, None, :, None]
    a = math.radians(angle_deg)
    h = shape(math.cos(a) * px + math.sin(a) * py, -math.sin(a) * px + math.cos(a) * py)
    return h.mean(axis=(-2, -1)).astype(np.float32)


def noisy(h, seed, sigma=0.001):
    return (h + np.random.default_rng(seed).normal(0.0, sigma, h.shape)).astype(np.float32)


# ----------------------------------------------------------------------------------------------------------
# Crops: estimate_yaw
# ----------------------------------------------------------------------------------------------------------
@settings(max_examples=12, deadline=None)
@given(angle=st.floats(-180.0, 180.0), sx=st.floats(-3.0, 3.0), sy=st.floats(-3.0, 3.0),
       blocks=st.lists(st.tuples(st.floats(-12, 8), st.floats(-12, 8), st.floats(2, 6), st.floats(2, 6),
                                 st.floats(0.01, 0.08)), max_size=2),
       base=st.floats(-180.0, 180.0), seed=st.integers(0, 2 ** 16))
def test_estimate_yaw_recovers_random_angles(angle, sx, sy, blocks, base, seed):
    shape = asym_shape(blocks)
    demo = noisy(render_crop(shape, N, base), seed)
    live = noisy(render_crop(shape, N, base + angle, (sx, sy)), seed + 1)
    est = estimate_yaw(demo, live)
    assert isinstance(est, YawEstimate)
    assert abs(wrap_deg(float(est.angle_deg) - angle)) < 1.0, (float(est.angle_deg), angle)
    np.testing.assert_allclose(np.asarray(est.shift_px), [sx, sy], atol=0.5)
    assert bool(est.valid) and 0.9 < float(est.score) <= 1.0 + 1e-6
    assert est.scores.shape == est.angles_deg.shape == (360,)
    assert 0.0 <= float(est.confidence) <= 1.0


@pytest.mark.parametrize("angle", [180.0, -180.0, 179.7, 90.0, -90.0, 0.0])
def test_estimate_yaw_special_angles(angle):
    shape = asym_shape([])
    demo = noisy(render_crop(shape, N, 20.0), 0)
    live = noisy(render_crop(shape, N, 20.0 + angle, (1.5, -0.5)), 1)
    est = estimate_yaw(demo, live)
    assert abs(wrap_deg(float(est.angle_deg) - angle)) < 0.5
    assert -180.0 <= float(est.angle_deg) < 180.0


def test_sign_convention_ccw_in_column_row_plane():
    """A bump at +x (column) turned by +90 deg lands at +y (row) and the search reports +90."""
    demo = np.zeros((N, N), np.float32)
    demo[28:36, 44:52] = 0.05          # bump right of centre (+x)
    demo[26:38, 26:38] = 0.02          # body
    live = np.asarray(rotate_image(jnp.asarray(demo), math.pi / 2))
    ys, xs = np.nonzero(live > 0.04)
    assert ys.mean() > 40 and abs(xs.mean() - 31.5) < 2   # moved to +y (larger row index)
    assert abs(float(estimate_yaw(demo, noisy(live, 3)).angle_deg) - 90.0) < 0.5


def test_confidence_low_for_symmetric_disk_high_for_asymmetric():
    disk_d = noisy(render_crop(disk_shape, N, 0.0), 0)
    disk_l = noisy(render_crop(disk_shape, N, 0.0, (1.3, -0.6)), 1)
    c_disk = float(estimate_yaw(disk_d, disk_l).confidence)
    shape = asym_shape([])
    c_asym = float(estimate_yaw(noisy(render_crop(shape, N, 10.0), 2),
                                noisy(render_crop(shape, N, 75.0, (1.0, 2.0)), 3)).confidence)
    mug_d = noisy(render_crop(mug_shape(True), N, 0.0), 4)
    c_mug = float(estimate_yaw(mug_d, noisy(render_crop(mug_shape(True), N, 40.0), 5)).confidence)
    c_hidden = float(estimate_yaw(mug_d, noisy(render_crop(mug_shape(False), N, 40.0), 6)).confidence)
    assert c_disk < 0.15 and c_hidden < 0.25
    assert c_asym > 0.3 and c_mug > 0.3
    assert c_asym > 3 * c_disk and c_mug > 2 * c_hidden


def test_partial_range_and_vmap_with_bank():
    shape = asym_shape([(4.0, -4.0, 5.0, 3.0, 0.05)])
    demo = noisy(render_crop(shape, N, 0.0), 0)
    angles = [-30.0, 12.5, 41.0]
    lives = np.stack([noisy(render_crop(shape, N, a, (0.5 * i, -0.3 * i)), 10 + i) for i, a in enumerate(angles)])
    bank = make_demo_bank(demo, n_angles=91, max_angle_deg=45.0)
    np.testing.assert_allclose(np.asarray(bank.angles_deg)[[0, -1]], [-45.0, 45.0])
    batched = jax.vmap(estimate_yaw_with_bank, in_axes=(None, 0))(bank, jnp.asarray(lives))
    assert batched.angle_deg.shape == (3,) and batched.scores.shape == (3, 91)
    np.testing.assert_allclose(np.asarray(batched.angle_deg), angles, atol=0.5)
    for i in range(3):
        single = estimate_yaw_with_bank(bank, lives[i])
        np.testing.assert_allclose(float(single.angle_deg), float(batched.angle_deg[i]), atol=1e-3)
        np.testing.assert_allclose(np.asarray(single.shift_px), np.asarray(batched.shift_px[i]), atol=1e-3)


def test_non_square_crops_and_tight_crops():
    shape = asym_shape([])
    demo = noisy(render_crop(shape, N, 0.0), 0)[10:54, 14:50]     # 44 x 36: the object nearly touches the edges
    live = noisy(render_crop(shape, N, 33.0), 1)[10:54, 14:50]
    est = estimate_yaw(demo, live)
    assert abs(float(est.angle_deg) - 33.0) < 1.0


def test_estimate_yaw_bad_input():
    good = noisy(render_crop(asym_shape([]), N, 0.0), 0)
    with pytest.raises(ValueError, match="same shape"):
        estimate_yaw(good, good[:-1])
    bad = good.copy()
    bad[3, 4] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        estimate_yaw(good, bad)
    with pytest.raises(ValueError, match="no object"):
        estimate_yaw(good, np.zeros_like(good))
    with pytest.raises(ValueError, match="no object"):
        estimate_yaw(np.zeros_like(good), good)
    with pytest.raises(ValueError, match="2-D"):
        estimate_yaw(good[None], good[None])
    with pytest.raises(ValueError, match="n_angles"):
        make_demo_bank(good, n_angles=3)
    with pytest.raises(ValueError, match="max_angle_deg"):
        make_demo_bank(good, max_angle_deg=200.0)
    bank = make_demo_bank(good)
    with pytest.raises(ValueError, match="live.shape"):
        estimate_yaw_with_bank(bank, good[:, :-2])
    # traced (vmap): no exception, an invalid flag and finite, zeroed outputs
    out = jax.vmap(estimate_yaw_with_bank, in_axes=(None, 0))(bank, jnp.stack([good, bad, 0 * good]))
    np.testing.assert_array_equal(np.asarray(out.valid), [True, False, False])
    assert np.all(np.isfinite(np.asarray(out.angle_deg))) and np.all(np.isfinite(np.asarray(out.scores)))
    np.testing.assert_array_equal(np.asarray(out.confidence)[1:], 0.0)


# ----------------------------------------------------------------------------------------------------------
# Whole maps: align in world coordinates
# ----------------------------------------------------------------------------------------------------------
SPEC = G.HeightmapSpec.square(0.4, 0.002)          # 200 x 200 cells of 2 mm


def world_shape(x, y):
    """Object frame in meters: the asymmetric block scaled to ~8 cm (0.0025 m per shape unit)."""
    return asym_shape([(2.0, -10.0, 5.0, 4.0, 0.05)])(x / 0.0025, y / 0.0025)


def render_map(x0, y0, yaw):
    """Heightmap of ``world_shape`` placed at world pose (x0, y0, yaw); point-sampled at cell centres."""
    xc, yc = (np.asarray(a, np.float64) for a in G.cell_centers(SPEC))
    X, Y = np.meshgrid(xc, yc)
    c, s = math.cos(yaw), math.sin(yaw)
    ox, oy = c * (X - x0) + s * (Y - y0), -s * (X - x0) + c * (Y - y0)
    return world_shape(ox, oy).astype(np.float32)


def true_T(demo_pose, live_pose):
    return np.asarray(G.planar_pose(*live_pose)) @ np.linalg.inv(np.asarray(G.planar_pose(*demo_pose)))


def check_alignment(al, demo_pose, live_pose, tol_m=1.0e-3, tol_deg=0.5):
    Tt = true_T(demo_pose, live_pose)
    T = np.asarray(al.T, np.float64)
    assert abs(wrap_deg(float(al.dyaw_deg) - math.degrees(live_pose[2] - demo_pose[2]))) < tol_deg
    np.testing.assert_allclose(T[:3, :3], Tt[:3, :3], atol=math.radians(tol_deg))
    np.testing.assert_allclose([float(al.dx), float(al.dy)], T[:2, 3], atol=1e-7)   # dx, dy ARE T's translation
    assert abs(T[2, 3]) < 1e-7
    # points fixed to the object map to where the object really is
    for p_obj in ([0.0, 0.0], [-0.03, -0.02], [0.02, 0.025]):
        c, s = math.cos(demo_pose[2]), math.sin(demo_pose[2])
        p_demo = np.array([demo_pose[0] + c * p_obj[0] - s * p_obj[1], demo_pose[1] + s * p_obj[0] + c * p_obj[1],
                           0.02, 1.0])
        np.testing.assert_allclose((T @ p_demo)[:3], (Tt @ p_demo)[:3], atol=tol_m)


@pytest.mark.parametrize("live_pose", [(0.05, -0.03, math.radians(30.0)), (-0.08, 0.06, math.radians(-135.0)),
                                       (0.03, 0.04, math.radians(180.0))])
def test_align_recovers_world_transform(live_pose):
    demo_pose = (0.01, -0.015, math.radians(8.0))
    h_demo = noisy(render_map(*demo_pose), 0, 0.0015)
    h_live = noisy(render_map(*live_pose), 1, 0.0015)
    al = align(h_demo, h_live, SPEC)
    assert isinstance(al, Alignment) and bool(al.valid)
    check_alignment(al, demo_pose, live_pose)
    assert float(al.confidence) > 0.3 and float(al.score) > 0.9


def test_align_sign_convention_in_world():
    """Live object turned +90 deg (CCW about +z) about the world origin: T maps +x to +y."""
    demo_pose, live_pose = (0.0, 0.0, 0.0), (0.0, 0.0, math.pi / 2)
    al = align(render_map(*demo_pose), render_map(*live_pose), SPEC)
    np.testing.assert_allclose(np.asarray(al.T)[:2, :2], [[0.0, -1.0], [1.0, 0.0]], atol=0.01)
    np.testing.assert_allclose([float(al.dx), float(al.dy)], [0.0, 0.0], atol=1e-3)
    al = align(render_map(0.0, 0.0, 0.0), render_map(0.1, 0.0, 0.0), SPEC)           # pure +x move
    np.testing.assert_allclose([float(al.dx), float(al.dy)], [0.1, 0.0], atol=1e-3)
    assert abs(float(al.dyaw_deg)) < 0.3


def test_align_vmap_and_jit():
    demo_pose = (0.0, 0.02, 0.4)
    live_poses = [(0.06, -0.05, 1.9), (-0.07, 0.03, -2.6), (0.02, 0.08, 0.1)]
    h_demo = noisy(render_map(*demo_pose), 0, 0.0015)
    h_lives = np.stack([noisy(render_map(*p), 10 + i, 0.0015) for i, p in enumerate(live_poses)])
    bank = make_align_bank(h_demo, SPEC)
    batched = align_batch(bank, h_lives)
    assert batched.T.shape == (3, 4, 4) and batched.scores.shape == (3, 360)
    via_vmap = jax.vmap(lambda h: align(h_demo, h, SPEC))(jnp.asarray(h_lives))
    via_jit = jax.jit(lambda h: align_with_bank(bank, h))(jnp.asarray(h_lives[1]))
    via_jit_align = jax.jit(lambda h: align(h_demo, h, SPEC))(jnp.asarray(h_lives[1]))
    np.testing.assert_allclose(np.asarray(via_jit_align.T), np.asarray(via_jit.T), atol=1e-4)
    for i, p in enumerate(live_poses):
        one = align_with_bank(bank, h_lives[i])
        check_alignment(one, demo_pose, p)
        np.testing.assert_allclose(np.asarray(batched.T[i]), np.asarray(one.T), atol=1e-4)
        np.testing.assert_allclose(np.asarray(via_vmap.T[i]), np.asarray(one.T), atol=1e-4)
    np.testing.assert_allclose(np.asarray(via_jit.T), np.asarray(batched.T[1]), atol=1e-4)


def test_align_bad_input():
    h = render_map(0.0, 0.0, 0.3)
    with pytest.raises(ValueError, match="spec.shape"):
        align(h, h[:-1], SPEC)
    with pytest.raises(ValueError, match="spec.shape"):
        align(h[:, :-1], h, SPEC)
    with pytest.raises(ValueError, match="no object"):
        align(np.zeros_like(h), h, SPEC)
    with pytest.raises(ValueError, match="no object"):
        align(h, np.zeros_like(h), SPEC)
    bad = h.copy()
    bad[10, 10] = np.inf
    with pytest.raises(ValueError, match="NaN"):
        align(h, bad, SPEC)
    with pytest.raises(ValueError, match="NaN"):
        align(bad, h, SPEC)
    with pytest.raises(ValueError, match="spec"):
        align(h, h, (200, 200))
    bank = make_align_bank(h, SPEC)
    with pytest.raises(ValueError, match="h_lives.shape"):
        align_batch(bank, h)
    out = align_batch(bank, np.stack([h, np.zeros_like(h), np.where(np.isinf(bad), np.nan, bad)]))
    np.testing.assert_array_equal(np.asarray(out.valid), [True, False, False])
    np.testing.assert_allclose(np.asarray(out.T[1:]), np.broadcast_to(np.eye(4), (2, 4, 4)), atol=1e-7)
    assert np.all(np.isfinite(np.asarray(out.T))) and np.all(np.asarray(out.confidence[1:]) == 0.0)
