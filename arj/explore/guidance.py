"""Layer 3: guided exploration of live scenes (thesis 5.1.2, 5.2.3) and its baselines, batched over scenes.

Motion model: planar position control at a fixed scan height. The gripper faces down with yaw ``cfg.yaw``; each
step moves its TCP by at most ``step_size`` (1 cm) in the table plane, clipped to the workspace, and is
placed there KINEMATICALLY (``arj.sim.set_gripper_pose``: no physics -- at the scan height it touches
nothing), then the wrist camera's depth frame is rendered (``arj.sim.scan.render_views``, gripper geoms not
drawn) and fused into ``h_live`` (``arj.geometry.fuse_heightmap`` with the gripper box, over the demo's grid).

Policies (``ExploreConfig.policy``):

* ``"guided"`` (``guided_step``): the renderer imagines the full map from ``h_live`` coarsened to its grid;
  what is already seen is subtracted, leaving the expected unseen object cells (predicted height above
  ``pred_threshold`` and not seen); the direction from the camera's ground point to their centroid is
  pushed into a ring buffer of the last ``buffer`` estimates and the step goes along the buffer's mean
  (the thesis' cure for oscillation). A tiny weight ``fallback_weight`` on every unseen workspace cell
  keeps it moving toward unexplored space when nothing unseen is predicted. With ``goal="coverage"`` the
  estimate is instead the direction to the nearest camera position whose view would take in the most of that
  mass (``coverage_direction``: an exact nadir-camera footprint per cell height, ``view_footprint``), which
  moves only as far as the camera must: on Figure 5.4's scenes 16.6 steps against the centroid's 19.9.
* ``"random"``: a step of ``step_size`` in a uniformly random direction (``random_step``).
* ``"scripted"``: the camera's ground point walks, ``step_size`` per step, from its start to the midpoint of
  the workspace's -y edge, then diagonally through the midpoints of the +x, +y, -x edges and back
  (``scripted_path``).

``straight_line_oracle`` is a hindsight reference, not a policy: the best of several straight walks per scene.

``explore`` runs K scenes at once: ``jax.vmap`` over the scenes of the step function, the steps either one
``lax.scan`` (``use_scan``) or a Python loop (default; see ``_run``) over two jitted, vmapped halves of the
step: the policy's move, and the frame (render, fusion, V, stop rule) that every policy, budget and stop rule
shares as one compiled program; the loop state is a ``WalkCarry`` and each step's record a ``WalkFrame``. Frame 0 is the view from the start pose; each
step adds one frame. V(h_live) (``arj.geometry.object_area``) is recorded after every frame; with
``stop_at_target`` (an argument of ``explore``, not a knob of ``ExploreConfig``: the caller's stop rule) a
scene stops (no more moves or fusion) once V(h_live) >= (1 - ``area_tolerance``) V(h_demo), and the step
budget ends every scene.
"""
from __future__ import annotations

import dataclasses
import math
from functools import partial
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from arj.config import check_fields, field
from arj.geometry import (Heightmap, HeightmapSpec, cell_centers, empty_heightmap, fuse_heightmap, matmul,
                          object_area)
from arj.sim import gripper as _gr
from arj.sim.scene import on_model_device
from arj.sim.scan import SCAN_MAX_DEPTH, default_scan_height, render_views
from arj.explore.renderer import Renderer, RendererConfig, _apply, coarse_spec, coarsen

__all__ = ["POLICIES", "GOALS", "ExploreConfig", "ExploreResult", "GuidedState", "WalkCarry", "WalkFrame",
           "guided_direction", "guided_step", "ViewFootprint", "view_footprint", "in_view", "coverage_map",
           "coverage_direction", "OracleResult", "straight_line_oracle", "random_step", "scripted_path", "explore",
           "guided_explore", "guided_explorer", "camera_offset_xy"]

POLICIES = ("guided", "random", "scripted")
GOALS = ("centroid", "coverage")


@dataclasses.dataclass(frozen=True)
class ExploreConfig:
    """Exploration settings (frozen, validated on construction, hashable: a static jit argument). The studies
    nest it as their ``explore`` table (``guided.explore`` in the align-and-repeat studies).

    policy: one of ``POLICIES``; steps: step budget (moves; frames = steps + 1); step_size: m per move;
    height: TCP height (m) of the planar motion, 0 = ``arj.sim.scan.default_scan_height(scene)`` (0.52 m for
    the cabinet; TOML has no null, so 0 is the one spelling of "the scene's scan height");
    start_xy: TCP start (m); yaw: gripper yaw (rad); buffer: guided direction buffer length (estimates
    averaged); pred_threshold: predicted height (m) that counts as object; fallback_weight: weight of each
    unseen workspace cell relative to a predicted unseen object cell; distance_power: weights divided by
    distance ** distance_power (``guided_direction``); goal: ``"centroid"`` (the thesis: head for the centroid
    of the expected unseen object mass) or ``"coverage"`` (head for the nearest camera position whose view
    would take in the most of it, ``coverage_direction``); coverage_slack: a position counts as "most" when it
    sees >= (1 - coverage_slack) of the best position's mass; coverage_fov: the central fraction of the
    image a cell must fall in to count as seen by a candidate view (``view_footprint``); use_scan: run the
    steps as one ``lax.scan`` (else a Python loop over the jitted, vmapped move and frame -- same numbers,
    ~8x faster with the renderer on XLA:CPU). When to stop (``area_tolerance``, ``stop_at_target``) is the caller's:
    arguments of ``explore``, and in align-and-repeat ``arj.imitation.live.LiveConfig.area_tolerance``.
    """

    policy: str = field("guided", choices=POLICIES)
    steps: int = field(60, ge=0, help="step budget per run")
    step_size: float = field(0.01, gt=0.0, help="m per step (thesis: 1 cm)")
    height: float = field(0.0, ge=0.0, help="TCP height (m); 0 = default_scan_height")
    start_xy: tuple[float, float] = field((0.0, 0.0), help="TCP start (m)")
    yaw: float = field(0.0, help="gripper yaw (rad)")
    buffer: int = field(8, ge=1, help="guided: direction estimates averaged")
    pred_threshold: float = field(0.02, ge=0.0, help="m: predicted height that counts as object")
    fallback_weight: float = field(1e-3, ge=0.0, help="weight of an unseen workspace cell vs an unseen object cell")
    distance_power: float = field(0.0, ge=0.0, help="guided: weights / distance**p (0 = plain centroid)")
    goal: str = field("centroid", choices=GOALS,
                      help="guided: head for the unseen mass' centroid (thesis) or the nearest view that sees it")
    coverage_slack: float = field(0.0, ge=0.0, lt=1.0, help="coverage goal: views within this fraction of the best")
    coverage_fov: float = field(0.4, gt=0.0, le=1.0, help="coverage goal: central image fraction that counts as seen")
    use_scan: bool = field(False, help="run the steps as one lax.scan (same numbers)")

    def __post_init__(self):
        check_fields(self)


class ExploreResult(NamedTuple):
    """Outcome of ``explore`` for K scenes (JAX arrays, leading K; N = steps + 1 frames).

    h_live: ``Heightmap`` [K, rows, cols] over the demo grid when exploration stopped; frames_used: int32[K]
    frames fused (1 + moves made); v_trace: int32[K, N] V(h_live) after each frame (held after a stop);
    xy_trace: float32[K, N, 2] TCP (x, y) at each frame (m); seen_trace: float32[K, N] fraction of the
    workspace's cells seen; reached: bool[K] whether the stop target was reached; v_target: float32 the stop
    target (1 - area_tolerance) V(h_demo).
    """

    h_live: Heightmap
    frames_used: jax.Array
    v_trace: jax.Array
    xy_trace: jax.Array
    seen_trace: jax.Array
    reached: jax.Array
    v_target: jax.Array


class GuidedState(NamedTuple):
    """Direction buffer of the guided policy: ``buf`` float32[B, 2] unit directions (ring buffer), ``n`` int32
    estimates pushed so far."""

    buf: jax.Array
    n: jax.Array

    @classmethod
    def empty(cls, size: int) -> "GuidedState":
        return cls(jnp.zeros((int(size), 2), jnp.float32), jnp.int32(0))


class WalkCarry(NamedTuple):
    """The loop state of one scene's walk in ``explore`` (batched over K scenes by ``vmap``): ``xy`` float32[2]
    TCP (x, y) (m); ``hm`` the ``Heightmap`` h_live; ``guided`` the ``GuidedState``; ``done`` bool (stopped);
    ``used`` int32 frames fused; ``reached`` bool (the target was reached); ``key`` the random walk's key;
    ``v`` int32 V(h_live) now."""

    xy: jax.Array
    hm: Heightmap
    guided: GuidedState
    done: jax.Array
    used: jax.Array
    reached: jax.Array
    key: jax.Array
    v: jax.Array


class WalkFrame(NamedTuple):
    """What one step of ``explore``'s loop records: ``v`` int32 V(h_live) after the frame, ``xy`` float32[2]
    the TCP (m), ``seen`` float32 the fraction of the workspace's cells seen."""

    v: jax.Array
    xy: jax.Array
    seen: jax.Array


class _RendererStatic(NamedTuple):
    """The hashable (static) part of a ``Renderer`` the guided loop is compiled for."""

    cfg: RendererConfig
    shape: tuple
    factor: int
    z_scale: float


class _WalkFns(NamedTuple):
    """``_fns``' per-scene pure functions of one step, split where the policy ends: ``move(params, path, carry,
    t) -> (nxt float32[2], GuidedState)`` the policy's next TCP target (unclipped) and direction buffer (both
    held once the scene is done); ``advance(d, carry, nxt, target, stop) -> (WalkCarry, WalkFrame)`` the
    policy-free rest (clip, render, fuse, V, the stop rule); ``body(d, params, path, target, stop, carry, t)``
    the two composed."""

    move: Callable
    advance: Callable
    body: Callable


def _camera_pose(scene, yaw: float, height: float) -> np.ndarray:
    """float64[4, 4] world pose of the wrist camera, the TCP at (0, 0, ``height``) m facing down at ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, height], [0, 0, 0, 1.0]]) @ _gr.RX_PI
    return T @ scene.info.gripper.T_ee_cam_array()


def camera_offset_xy(scene, yaw: float = 0.0, height: float = 0.5) -> np.ndarray:
    """float64[2]: world (x, y) of the wrist camera minus the TCP's, gripper facing down at ``yaw`` (rad)."""
    return _camera_pose(scene, yaw, height)[:2, 3]


def _unseen_weights(pred, seen, inside, pred_threshold: float, fallback_weight: float):
    """``(obj bool[R, C], w float32[R, C])``: the unseen predicted object cells (``pred > pred_threshold``, not
    seen, inside the workspace) and the guidance weights (1 on those, ``fallback_weight`` more on every unseen
    workspace cell)."""
    unseen = (~seen) & inside
    obj = (pred > pred_threshold) & unseen
    return obj, obj.astype(jnp.float32) + fallback_weight * unseen.astype(jnp.float32)


def guided_direction(pred, seen, cam_xy, cspec: HeightmapSpec, inside, pred_threshold: float = 0.02,
                     fallback_weight: float = 1e-3, distance_power: float = 0.0):
    """Direction to the expected unseen object mass.

    Args:
      pred: float[R, C] the renderer's imagined full map (m) on grid ``cspec``; seen: bool[R, C] cells seen.
      cam_xy: float[2] the camera's ground point (m); inside: bool[R, C] cells inside the workspace.
    Returns ``(direction float32[2] unit vector or 0, mass float32)``: the unit vector from ``cam_xy`` to the
    centroid of the unseen predicted object cells (``pred > pred_threshold`` and not seen), each unseen
    workspace cell adding ``fallback_weight``, every weight divided by (distance / 0.1 m) ** ``distance_power``
    (0 = the plain centroid; > 0 favours the nearer unseen parts); ``mass`` = the number of unseen predicted
    object cells."""
    x, y = cell_centers(cspec)
    obj, w = _unseen_weights(pred, seen, inside, pred_threshold, fallback_weight)
    if distance_power:
        dist = jnp.sqrt((x[None, :] - cam_xy[0]) ** 2 + (y[:, None] - cam_xy[1]) ** 2)
        w = w / jnp.maximum(dist / 0.1, 0.05) ** distance_power
    sw = jnp.maximum(w.sum(), 1e-12)
    cx = (w * x[None, :]).sum() / sw
    cy = (w * y[:, None]).sum() / sw
    d = jnp.stack([cx, cy]) - cam_xy
    nd = jnp.linalg.norm(d)
    d = jnp.where((nd > 1e-6) & (w.sum() > 0), d / jnp.maximum(nd, 1e-12), 0.0)
    return d.astype(jnp.float32), obj.sum().astype(jnp.float32)


class ViewFootprint(NamedTuple):
    """Where the nadir wrist camera looks, for ``coverage_direction`` (numpy; built by ``view_footprint``).

    A: float32[2, 2] world (x, y) offset from the camera -> camera-frame (x, y); lo, hi: float32[2] the image's
    x/z and y/z bounds (pixel edges); cam_z: camera height above the table (m); q1: float32[Q1], q2: float32[Q2]
    the candidate camera positions, a grid in the camera-aligned frame (``A @ p``); reach_lo, reach_hi:
    float32[2] the box of camera ground points the TCP's workspace clip allows (m, world).
    A table point at (x, y, z) is in the view of a camera above ground point p iff lo <= A (xy - p) /
    (cam_z - z) <= hi (componentwise)."""

    A: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    cam_z: float
    q1: np.ndarray
    q2: np.ndarray
    reach_lo: np.ndarray
    reach_hi: np.ndarray


def view_footprint(scene, yaw: float, height: float, cspec: HeightmapSpec, fov_fraction: float = 1.0) -> ViewFootprint:
    """The wrist camera's ``ViewFootprint`` for the gripper facing down at ``yaw`` (rad) with its TCP ``height``
    (m) above the table, keeping the central ``fov_fraction`` of the image's extent about the principal point
    (1 = the whole image; less counts only cells seen from steeply above, which the object does not occlude);
    candidates on a grid of ``cspec.pixel_size`` (m) over the reachable ground points."""
    if not 0.0 < float(fov_fraction) <= 1.0:
        raise ValueError(f"fov_fraction={fov_fraction!r}: expected a fraction in (0, 1]")
    T = _camera_pose(scene, yaw, height)
    R, cam_z = T[:3, :3], float(T[2, 3])
    if not (abs(R[2, 2] + 1.0) < 1e-6 and cam_z > 0):
        raise ValueError(f"yaw={yaw!r}, height={height!r}: the coverage goal needs a camera looking straight down "
                         f"from above the table (camera z axis {R[:, 2].round(4).tolist()}, height {cam_z:.3f} m)")
    A = R[:2, :2].T
    it = scene.info.intrinsics
    lo = np.array([(-0.5 - it.cx) / it.fx, (-0.5 - it.cy) / it.fy])
    hi = np.array([(it.width - 0.5 - it.cx) / it.fx, (it.height - 0.5 - it.cy) / it.fy])
    lo, hi = lo * float(fov_fraction), hi * float(fov_fraction)
    off = T[:2, 3]  # camera ground point minus TCP (x, y): the TCP sits at the origin here
    x0, x1, y0, y1 = scene.info.bounds
    reach_lo, reach_hi = np.array([x0, y0]) + off, np.array([x1, y1]) + off
    corners = np.array([[a, b] for a in (reach_lo[0], reach_hi[0]) for b in (reach_lo[1], reach_hi[1])]) @ A.T
    px = float(cspec.pixel_size)
    q1 = np.arange(corners[:, 0].min(), corners[:, 0].max() + px / 2, px)
    q2 = np.arange(corners[:, 1].min(), corners[:, 1].max() + px / 2, px)
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
    return ViewFootprint(f32(A), f32(lo), f32(hi), cam_z, f32(q1), f32(q2), f32(reach_lo), f32(reach_hi))


def _view_axes(fp: ViewFootprint, cspec: HeightmapSpec, z):
    """Camera-aligned coordinates ``(a1, a2)`` float32[R, C] of the cell centres and their depth below the
    camera ``float32[R, C]`` (m) for cell heights ``z``."""
    x, y = cell_centers(cspec)
    X, Y = jnp.broadcast_to(x[None, :], cspec.shape), jnp.broadcast_to(y[:, None], cspec.shape)
    A = jnp.asarray(fp.A)
    a1 = A[0, 0] * X + A[0, 1] * Y
    a2 = A[1, 0] * X + A[1, 1] * Y
    return a1, a2, jnp.maximum(fp.cam_z - z, 1e-3)


def in_view(fp: ViewFootprint, cspec: HeightmapSpec, z, cam_xy):
    """bool[R, C]: the cells of ``cspec`` (heights ``z`` float[R, C], m) inside the view of the camera above
    ground point ``cam_xy`` float[2] (m); occlusion is ignored."""
    a1, a2, depth = _view_axes(fp, cspec, z)
    q = matmul(jnp.asarray(fp.A), cam_xy)
    u, v = (a1 - q[0]) / depth, (a2 - q[1]) / depth
    return (u >= fp.lo[0]) & (u <= fp.hi[0]) & (v >= fp.lo[1]) & (v <= fp.hi[1])


def coverage_map(weight, z, fp: ViewFootprint, cspec: HeightmapSpec):
    """float32[Q1, Q2]: for every candidate camera position of ``fp`` (its ``q1`` x ``q2`` grid), the sum of
    ``weight`` float[R, C] over the cells (heights ``z`` float[R, C], m) its view would take in. Exact for any
    yaw and per-cell height: the in-view test splits into one test per camera axis, so the map is one
    contraction ``sum_c I1[i, c] w[c] I2[j, c]`` (Q1 Q2 R C multiply-adds as a matrix product; no
    [Q1, Q2, R, C] array is formed)."""
    a1, a2, depth = _view_axes(fp, cspec, z)
    q1, q2 = jnp.asarray(fp.q1), jnp.asarray(fp.q2)
    u = (a1[None] - q1[:, None, None]) / depth[None]
    v = (a2[None] - q2[:, None, None]) / depth[None]
    I1 = ((u >= fp.lo[0]) & (u <= fp.hi[0])).astype(jnp.float32)
    I2 = ((v >= fp.lo[1]) & (v <= fp.hi[1])).astype(jnp.float32)
    return jnp.einsum("irc,rc,jrc->ij", I1, weight.astype(jnp.float32), I2)


def coverage_direction(pred, seen, cam_xy, cspec: HeightmapSpec, inside, fp: ViewFootprint,
                       pred_threshold: float = 0.02, fallback_weight: float = 1e-3, slack: float = 0.0):
    """Direction to the nearest camera position that would see most of the expected unseen object mass.

    The weights are those of ``guided_direction`` (unseen predicted object cells 1, other unseen workspace
    cells ``fallback_weight``) minus the cells already inside the current view (unseen there means occluded
    or mispredicted: moving closer does not reveal them). ``coverage_map`` scores every reachable candidate
    position; the goal is the candidate nearest ``cam_xy`` among those scoring >= (1 - ``slack``) of the best.
    Falls back to ``guided_direction`` when no candidate sees any weight or the goal is within half a cell.

    Args: as ``guided_direction``, plus ``fp`` the ``ViewFootprint`` (``view_footprint``); ``pred`` also gives
    the cell heights for the view test (table height 0 where nothing is predicted).
    Returns ``(direction float32[2] unit vector or 0, mass float32)``."""
    z = jnp.where(pred > pred_threshold, pred, 0.0)
    _, w = _unseen_weights(pred, seen, inside, pred_threshold, fallback_weight)
    w = w * (~in_view(fp, cspec, z, cam_xy)).astype(jnp.float32)
    cov = coverage_map(w, z, fp, cspec)
    q1, q2 = jnp.asarray(fp.q1), jnp.asarray(fp.q2)
    Q = jnp.stack(jnp.meshgrid(q1, q2, indexing="ij"), -1)            # [Q1, Q2, 2] camera-aligned
    P = matmul(Q, jnp.asarray(fp.A))                                        # world: p = A^T q (rows)
    ok = jnp.all((P >= fp.reach_lo - 1e-6) & (P <= fp.reach_hi + 1e-6), -1)
    cov = jnp.where(ok, cov, -1.0)
    best = cov.max()
    good = ok & (cov >= (1.0 - slack) * best) & (best > 0)
    dist = jnp.linalg.norm(P - cam_xy, axis=-1)
    k = jnp.argmin(jnp.where(good, dist, jnp.inf).ravel())
    d = P.reshape(-1, 2)[k] - cam_xy
    nd = jnp.linalg.norm(d)
    use = (best > 0) & (nd > 0.5 * cspec.pixel_size)
    d_fb, mass = guided_direction(pred, seen, cam_xy, cspec, inside, pred_threshold, fallback_weight)
    d = jnp.where(use, d / jnp.maximum(nd, 1e-12), d_fb)
    return d.astype(jnp.float32), mass


def guided_step(state: GuidedState, pred, seen, cam_xy, cspec: HeightmapSpec, inside, step_size: float = 0.01,
                pred_threshold: float = 0.02, fallback_weight: float = 1e-3, distance_power: float = 0.0,
                footprint: ViewFootprint | None = None, coverage_slack: float = 0.0):
    """One guided move: push the direction estimate into the buffer and step ``step_size`` (m) along the mean
    of the buffered directions (no move while that mean is ~0). The estimate is ``guided_direction`` (the
    thesis' centroid goal), or ``coverage_direction`` when ``footprint`` (a ``ViewFootprint``) is given.
    Returns ``(delta_xy float32[2] m, new_state, mass)``. Pure; vmappable. Arguments as ``guided_direction``."""
    if footprint is None:
        d, mass = guided_direction(pred, seen, cam_xy, cspec, inside, pred_threshold, fallback_weight,
                                   distance_power)
    else:
        d, mass = coverage_direction(pred, seen, cam_xy, cspec, inside, footprint, pred_threshold,
                                     fallback_weight, coverage_slack)
    B = state.buf.shape[0]
    buf = state.buf.at[state.n % B].set(d)
    n = state.n + 1
    filled = (jnp.arange(B) < jnp.minimum(n, B))[:, None]
    mean = jnp.where(filled, buf, 0.0).sum(0) / jnp.minimum(n, B)
    nm = jnp.linalg.norm(mean)
    delta = jnp.where(nm > 1e-6, mean / jnp.maximum(nm, 1e-12) * step_size, 0.0)
    return delta, GuidedState(buf, n), mass


def random_step(key, step_size: float = 0.01):
    """float32[2]: a move of ``step_size`` (m) in a direction uniform on the circle, from ``key``."""
    a = jax.random.uniform(key, (), jnp.float32, -math.pi, math.pi)
    return step_size * jnp.stack([jnp.cos(a), jnp.sin(a)])


def scripted_path(start_xy, bounds, steps: int, step_size: float = 0.01) -> np.ndarray:
    """float32[steps + 1, 2]: points ``step_size`` (m) apart along the polyline from ``start_xy`` to the
    midpoints of the workspace edges -y, +x, +y, -x and back to -y (a diamond of diagonals), repeated as
    needed; ``bounds`` = (x_min, x_max, y_min, y_max) m. Entry 0 is ``start_xy``."""
    x0, x1, y0, y1 = (float(b) for b in bounds)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    mids = [(cx, y0), (x1, cy), (cx, y1), (x0, cy)]
    need = steps * step_size
    pts = [tuple(float(v) for v in start_xy)]
    length = 0.0
    k = 0
    while length < need + 1e-9:
        nxt = mids[k % 4]
        length += math.dist(pts[-1], nxt)
        pts.append(nxt)
        k += 1
        if k > 4 and length == 0.0:
            break
    pts = np.asarray(pts, np.float64)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.minimum(np.arange(steps + 1) * step_size, cum[-1])
    out = np.stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])], -1)
    return out.astype(np.float32)


def _inside(spec: HeightmapSpec, bounds) -> np.ndarray:
    """bool[rows, cols]: cells of ``spec`` whose centre lies inside ``bounds`` (x_min, x_max, y_min, y_max) m."""
    x0, x1, y0, y1 = bounds
    x, y = cell_centers(spec, numpy=True)
    return (x[None, :] >= x0) & (x[None, :] <= x1) & (y[:, None] >= y0) & (y[:, None] <= y1)


def _fns(scene, cfg, spec, cspec, r_static, threshold) -> _WalkFns:
    """The per-scene pure functions of the exploration loop (``_WalkFns``); ``r_static`` a ``_RendererStatic``
    (guided) or None. The stop rule (the target V and whether a scene stops there) is traced, not static."""
    height = float(cfg.height)
    intr = scene.info.intrinsics
    box = jnp.asarray(scene.info.gripper.gripper_box_array())
    x0, x1, y0, y1 = scene.info.bounds
    off = jnp.asarray(camera_offset_xy(scene, cfg.yaw, height), jnp.float32)
    # workspace cells of the live grid and of the renderer grid
    in_fine = jnp.asarray(_inside(spec, scene.info.bounds))
    in_coarse = jnp.asarray(_inside(cspec, scene.info.bounds))
    n_ws = jnp.maximum(in_fine.sum(), 1)
    lo, hi = jnp.array([x0, y0], jnp.float32), jnp.array([x1, y1], jnp.float32)
    coverage = cfg.policy == "guided" and cfg.goal == "coverage"
    fp = view_footprint(scene, cfg.yaw, height, cspec, cfg.coverage_fov) if coverage else None

    def look(d, xy, hm):
        T = _gr.facing_down(xy[0], xy[1], height, cfg.yaw)
        fr = render_views(scene, d, T[None])
        return fuse_heightmap(fr.depth, intr, fr.T_world_cam, spec, gripper_box=box, max_depth=SCAN_MAX_DEPTH,
                              prior=hm)

    def seen_frac(hm):
        return ((hm.seen & in_fine).sum() / n_ws).astype(jnp.float32)

    def move(params, path, c: WalkCarry, t):
        xy, hm, gs = c.xy, c.hm, c.guided
        if cfg.policy == "guided":
            zc = r_static.z_scale
            ch = coarsen(hm.height, hm.seen, r_static.factor)
            pred = jnp.maximum(_apply(params, ch.height, ch.seen, zc, r_static.cfg), 0.0) * zc
            delta, gs2, _ = guided_step(gs, pred, ch.seen, xy + off, cspec, in_coarse, cfg.step_size,
                                        cfg.pred_threshold, cfg.fallback_weight, cfg.distance_power, fp,
                                        cfg.coverage_slack)
            nxt = xy + delta
        elif cfg.policy == "random":
            gs2 = gs
            nxt = xy + random_step(jax.random.fold_in(c.key, t), cfg.step_size)
        else:
            gs2 = gs
            nxt = path[t] - off
        return nxt, jax.tree_util.tree_map(lambda a, b: jnp.where(c.done, a, b), gs, gs2)

    def advance(d, c: WalkCarry, nxt, target, stop):
        xy, hm, done, used, reached = c.xy, c.hm, c.done, c.used, c.reached
        nxt = jnp.clip(nxt, lo, hi)
        new = look(d, nxt, hm)
        keep = lambda a, b: jnp.where(done, a, b)  # noqa: E731
        hm = jax.tree_util.tree_map(keep, hm, new)
        xy = keep(xy, nxt)
        used = used + (~done).astype(jnp.int32)
        v = object_area(hm.height, threshold)
        reached = reached | (v >= target)
        done = done | (stop & (v >= target))
        carry = c._replace(xy=xy, hm=hm, done=done, used=used, reached=reached, v=v)
        return carry, WalkFrame(v=v, xy=xy, seen=seen_frac(hm))

    def body(d, params, path, target, stop, c: WalkCarry, t):
        nxt, gs = move(params, path, c, t)
        return advance(d, c._replace(guided=gs), nxt, target, stop)

    return _WalkFns(move=move, advance=advance, body=body)


_STATIC = ("spec", "cspec", "r_static", "threshold")


class _LookCarry(NamedTuple):
    """The fields of ``WalkCarry`` the policy-free ``advance`` reads and writes (the ``GuidedState`` and the key
    stay out, so its program does not depend on the policy's buffer)."""

    xy: jax.Array
    hm: Heightmap
    done: jax.Array
    used: jax.Array
    reached: jax.Array
    v: jax.Array


@partial(jax.jit, static_argnums=(0, 6), static_argnames=("spec", "threshold"))
def _look_batch(scene, data, carry: _LookCarry, nxt, target, stop, cfg, *, spec, threshold):
    """Every policy's frame (and frame 0): the render, fusion and stop rule of ``_fns``' ``advance`` for K
    scenes, one compiled program per scene, grid, height and yaw (``cfg`` is ``_look_cfg``'s)."""
    adv = _fns(scene, cfg, spec, spec, None, threshold).advance
    return jax.vmap(lambda d, c, n: adv(d, c, n, target, stop))(data, carry, nxt)


@partial(jax.jit, static_argnums=(0, 4), static_argnames=("spec", "cspec", "r_static"))
def _move_batch(scene, params, path, carry, cfg, t, *, spec, cspec, r_static):
    """The policy's move of ``_fns`` for K scenes (``cfg`` is ``_program_cfg``'s)."""
    move = _fns(scene, cfg, spec, cspec, r_static, None).move
    return jax.vmap(lambda c: move(params, path, c, t))(carry)


@partial(jax.jit, static_argnums=(0, 7), static_argnames=_STATIC)
def _scan_batch(scene, data, params, path, target, stop, carry, cfg, *, spec, cspec, r_static, threshold):
    body = _fns(scene, cfg, spec, cspec, r_static, threshold).body

    def one(d, c):
        return jax.lax.scan(lambda cc, t: body(d, params, path, target, stop, cc, t), c,
                            jnp.arange(1, cfg.steps + 1))

    return jax.vmap(one)(data, carry)


_GUIDED_ONLY = dict(pred_threshold=0.0, fallback_weight=0.0, distance_power=0.0, goal="centroid",
                    coverage_slack=0.0, coverage_fov=1.0)


def _program_cfg(cfg: ExploreConfig) -> ExploreConfig:
    """``cfg`` as the compiled step reads it (it is a static argument): the fields the policy's step does not
    read set to fixed values -- the step budget unless ``use_scan`` (the Python loop counts the steps), the
    guided walk's own knobs for the random and scripted walks, the step size for the scripted walk (its path
    is computed outside) -- so runs whose steps are the same code (the scripted walk and the line oracle, two
    budgets) share one compiled program."""
    c = cfg if cfg.use_scan else dataclasses.replace(cfg, steps=0)
    if cfg.policy != "guided":
        c = dataclasses.replace(c, **_GUIDED_ONLY)
    if cfg.policy == "scripted":
        c = dataclasses.replace(c, step_size=ExploreConfig.step_size)
    return c


def _look_cfg(cfg: ExploreConfig) -> ExploreConfig:
    """``cfg`` as ``_look_batch`` reads it: only the TCP height and yaw; every policy, budget, buffer and stop
    rule shares one compiled render-and-fuse program."""
    return ExploreConfig(policy="scripted", height=cfg.height, yaw=cfg.yaw, **_GUIDED_ONLY)


def _run(scene, data, params, path, keys, cfg, v_demo, *, spec, cspec, r_static, threshold, tol, stop):
    """Frame 0 then ``cfg.steps`` moves: one ``lax.scan`` (``cfg.use_scan``) or a Python loop over the jitted,
    vmapped move of the policy and the jitted, vmapped frame shared by all policies (the default: XLA:CPU
    runs the renderer's convolutions inside a while loop ~8x slower). Both give the same numbers. The stop
    rule ``(tol, stop)`` enters the programs as traced values (target V, flag)."""
    static = dict(spec=spec, cspec=cspec, r_static=r_static, threshold=threshold)
    K = keys.shape[0]
    target = (1.0 - tol) * v_demo
    stop_ = jnp.bool_(stop)
    lcfg = _look_cfg(cfg)
    # frame 0: the shared frame program from an empty map, not yet done, nothing fused
    start = jnp.broadcast_to(jnp.asarray(cfg.start_xy, jnp.float32), (K, 2))
    hm0 = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (K,) + a.shape), empty_heightmap(spec))
    zeros_k = jnp.zeros(K, jnp.int32)
    lc = _LookCarry(xy=start, hm=hm0, done=jnp.zeros(K, bool), used=zeros_k, reached=jnp.zeros(K, bool), v=zeros_k)
    gs0 = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (K,) + a.shape), GuidedState.empty(cfg.buffer))
    # committed like the later steps' inputs (else each program lowers twice: arj.sim.on_model_device)
    data, lc, start, gs0, keys = on_model_device(scene, (data, lc, start, gs0, keys))
    lc, f0 = _look_batch(scene, data, lc, start, target, stop_, lcfg, spec=spec, threshold=threshold)
    carry = WalkCarry(guided=gs0, key=keys, **lc._asdict())
    if cfg.steps == 0:
        vs = jnp.zeros((K, 0), jnp.int32)
        xys = jnp.zeros((K, 0, 2), jnp.float32)
        ss = jnp.zeros((K, 0), jnp.float32)
    elif cfg.use_scan:
        carry, frames = _scan_batch(scene, data, params, path, target, stop_, carry, _program_cfg(cfg), **static)
        vs, xys, ss = frames.v, frames.xy, frames.seen
    else:
        outs, pcfg = [], _program_cfg(cfg)
        for t in range(1, cfg.steps + 1):
            nxt, gs = _move_batch(scene, params, path, carry, pcfg, jnp.int32(t), spec=spec, cspec=cspec,
                                  r_static=r_static)
            lc = _LookCarry(*(getattr(carry, n) for n in _LookCarry._fields))
            lc, o = _look_batch(scene, data, lc, nxt, target, stop_, lcfg, spec=spec, threshold=threshold)
            carry = carry._replace(guided=gs, **lc._asdict())
            outs.append(o)
        vs, xys, ss = (jnp.stack([getattr(o, n) for o in outs], 1) for n in WalkFrame._fields)
    v_trace = jnp.concatenate([f0.v[:, None], vs], 1)
    xy_trace = jnp.concatenate([f0.xy[:, None], xys], 1)
    seen_trace = jnp.concatenate([f0.seen[:, None], ss], 1)
    return ExploreResult(carry.hm, carry.used, v_trace, xy_trace, seen_trace, carry.reached, jnp.float32(target))


def _normalize(scene, cfg: ExploreConfig) -> ExploreConfig:
    """``cfg`` (validated and canonical by construction) with the scan height filled in where it is 0."""
    if not isinstance(cfg, ExploreConfig):
        raise TypeError(f"cfg={cfg!r}: expected an ExploreConfig")
    if cfg.height == 0.0:
        cfg = dataclasses.replace(cfg, height=float(default_scan_height(scene)))
    return cfg


def _stop_rule(area_tolerance, stop_at_target) -> tuple[float, bool]:
    """``(tol, stop)`` checked: ``area_tolerance`` a fraction in [0, 1), ``stop_at_target`` a bool."""
    if isinstance(area_tolerance, bool) or not isinstance(area_tolerance, (int, float, np.floating)) \
            or not 0.0 <= float(area_tolerance) < 1.0:
        raise ValueError(f"area_tolerance={area_tolerance!r}: expected a fraction in [0, 1)")
    if not isinstance(stop_at_target, (bool, np.bool_)):
        raise ValueError(f"stop_at_target={stop_at_target!r}: expected True or False")
    return float(area_tolerance), bool(stop_at_target)


def _batch_size(data) -> int:
    """K of batched ``mjx.Data``; ValueError for unbatched data."""
    K = int(data.qpos.shape[0]) if data.qpos.ndim == 2 else 0
    if K < 1:
        raise ValueError(f"data.qpos.shape={tuple(data.qpos.shape)}: expected batched live scenes (K, nq)")
    return K


def explore(scene, data, spec: HeightmapSpec, v_demo, cfg: ExploreConfig = ExploreConfig(),
            renderer: Renderer | None = None, key=None, threshold: float | None = None, *,
            area_tolerance: float = 0.05, stop_at_target: bool = True) -> ExploreResult:
    """Explore K live scenes at once with policy ``cfg.policy`` (see the module docstring).

    Args:
      scene: the ``arj.sim`` scene; data: batched ``mjx.Data`` [K] (``arj.sim.live_data``).
      spec: the live heightmap grid (the demo's, e.g. ``demo.spec``); v_demo: V(h_demo) (cells of ``spec``).
      cfg: ``ExploreConfig``; renderer: the trained ``Renderer`` (needed by "guided"; its grid is ``spec``
        coarsened by ``renderer.factor``, and its ``shape`` must be that grid's); key: PRNG key of the random
        walk (one per scene is split from it); threshold: object height threshold (m) of V, default the
        geometry default.
      area_tolerance: the target is V(h_live) >= (1 - area_tolerance) V(h_demo) (``ExploreResult.reached``);
      stop_at_target: stop each scene there (False: always walk the whole budget, e.g. for full curves).
    Returns ``ExploreResult``.
    """
    from arj.geometry import DEFAULT_OBJECT_THRESHOLD

    cfg = _normalize(scene, cfg)
    tol, stop = _stop_rule(area_tolerance, stop_at_target)
    K = _batch_size(data)
    if not float(v_demo) > 0:
        raise ValueError(f"v_demo={v_demo!r}: expected a positive V(h_demo) in cells")
    if cfg.policy == "guided":
        if renderer is None:
            raise ValueError("renderer=None: the guided policy needs a trained Renderer")
        f = int(renderer.factor)
        cspec = coarse_spec(spec, f)
        if tuple(renderer.shape) != cspec.shape:
            raise ValueError(f"renderer.shape={tuple(renderer.shape)}: expected {cspec.shape}, the live grid "
                             f"{spec.shape} coarsened by renderer.factor={f}")
        params = renderer.params
        r_static = _RendererStatic(renderer.cfg, tuple(renderer.shape), f, float(renderer.z_scale))
    else:
        params = None
        r_static = None
        cspec = spec
    off = camera_offset_xy(scene, cfg.yaw, cfg.height)
    path = jnp.asarray(scripted_path(np.asarray(cfg.start_xy) + off, scene.info.bounds, cfg.steps, cfg.step_size))
    key = jax.random.PRNGKey(0) if key is None else key
    keys = jax.random.split(key, K)
    thr = DEFAULT_OBJECT_THRESHOLD if threshold is None else float(threshold)
    return _run(scene, data, params, path, keys, cfg, jnp.float32(v_demo), spec=spec, cspec=cspec,
                r_static=r_static, threshold=thr, tol=tol, stop=stop)


class OracleResult(NamedTuple):
    """``straight_line_oracle``'s outcome for K scenes: ``result`` the ``ExploreResult`` of each scene's best
    heading (as if that walk had been chosen); ``heading`` float32[K] that heading (rad, world); ``steps``
    int32[K] its moves to the target (-1: no heading reaches it within the budget)."""

    result: ExploreResult
    heading: jax.Array
    steps: jax.Array


@jax.jit
def _pick_runs(runs, pick):
    """Per scene k the walk ``pick[k]`` of ``runs`` (a list of D ``ExploreResult`` of K scenes): one program for
    every array of the results (leaves without a scene axis come from the first walk)."""
    K = pick.shape[0]
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *runs)
    return jax.tree_util.tree_map(lambda a: a[pick, jnp.arange(K)] if a.ndim >= 2 else a[0], stacked)


def straight_line_oracle(scene, data, spec: HeightmapSpec, v_demo, cfg: ExploreConfig = ExploreConfig(),
                         n_directions: int = 16, threshold: float | None = None, *, area_tolerance: float = 0.05,
                         stop_at_target: bool = True) -> OracleResult:
    """A hindsight reference for the walks: from ``cfg.start_xy``, walk ``cfg.steps`` moves of ``cfg.step_size``
    in a straight line along each of ``n_directions`` headings (evenly spaced, 0 = +x), fusing a frame per
    move as ``explore`` does, and keep for every scene the heading that first reaches (1 - ``area_tolerance``)
    V(h_demo) (or, when none does, the one ending highest). It knows the answer, so no policy that must find
    the object should beat it by much; its steps show how far a walk is from the fastest straight one.

    Args as ``explore`` (``cfg.policy`` is ignored). Cost: ``n_directions`` walks of K scenes. Returns
    ``OracleResult``."""
    from arj.geometry import DEFAULT_OBJECT_THRESHOLD

    if int(n_directions) < 1:
        raise ValueError(f"n_directions={n_directions!r}: expected >= 1 headings")
    cfg = _normalize(scene, dataclasses.replace(cfg, policy="scripted"))
    tol, stop = _stop_rule(area_tolerance, stop_at_target)
    K = _batch_size(data)
    thr = DEFAULT_OBJECT_THRESHOLD if threshold is None else float(threshold)
    off = camera_offset_xy(scene, cfg.yaw, cfg.height)
    keys = jax.random.split(jax.random.PRNGKey(0), K)
    target = (1.0 - tol) * float(v_demo)
    runs, first = [], []
    for k in range(int(n_directions)):
        a = 2.0 * math.pi * k / int(n_directions)
        path = (np.asarray(cfg.start_xy) + off)[None] + cfg.step_size * np.arange(cfg.steps + 1)[:, None] \
            * np.array([[math.cos(a), math.sin(a)]])
        r = _run(scene, data, None, jnp.asarray(path, jnp.float32), keys, cfg, jnp.float32(v_demo), spec=spec,
                 cspec=spec, r_static=None, threshold=thr, tol=tol, stop=stop)
        runs.append(r)
        hit = np.asarray(r.v_trace) >= target
        first.append(np.where(hit.any(1), hit.argmax(1), np.iinfo(np.int32).max))
    first = np.stack(first)                                               # [D, K]
    v_end = np.stack([np.asarray(r.v_trace)[:, -1] for r in runs])        # [D, K]
    reached = (first < np.iinfo(np.int32).max).any(0)
    best = np.where(reached, first.argmin(0), v_end.argmax(0))            # [K]
    chosen = _pick_runs(runs, np.asarray(best, np.int32))
    steps = np.where(reached, first[best, np.arange(K)], -1).astype(np.int32)
    heading = (2.0 * math.pi * best / int(n_directions)).astype(np.float32)
    return OracleResult(chosen, jnp.asarray(heading), jnp.asarray(steps))


def guided_explore(scene, data, demo, renderer: Renderer, cfg: ExploreConfig = ExploreConfig(),
                   area_tolerance: float = 0.05):
    """Drop-in for ``arj.imitation.live.explore_scan``: guided exploration of K live scenes (batched ``data``)
    until V(h_live) >= (1 - ``area_tolerance``) V(h_demo) or ``cfg.steps`` moves. ``demo``: the
    ``arj.imitation.demo.Demo`` (its ``spec``, ``v_demo``, ``object_threshold``). Returns ``(Heightmap [K, rows,
    cols], frames_used int32[K], v_trace int32[K, steps + 1])``; ``explore`` gives the full ``ExploreResult``."""
    cfg = dataclasses.replace(cfg, policy="guided")
    r = explore(scene, data, demo.spec, demo.v_demo, cfg, renderer, threshold=demo.object_threshold,
                area_tolerance=area_tolerance, stop_at_target=True)
    return r.h_live, r.frames_used, r.v_trace


def guided_explorer(renderer: Renderer, cfg: ExploreConfig = ExploreConfig()):
    """The explorer callable ``explorer(scene, data, demo, area_tolerance) -> (Heightmap [K, ...], frames_used
    int32[K], v_trace int32[K, steps + 1])`` that ``arj.imitation.live.align_and_repeat(..., explorer=...)``
    takes (and calls with ``LiveConfig.area_tolerance``, the stop criterion): the guided walk of
    ``guided_explore`` with ``renderer`` and ``cfg``."""
    cfg = dataclasses.replace(cfg, policy="guided")

    def explorer(scene, data, demo, area_tolerance: float):
        return guided_explore(scene, data, demo, renderer, cfg, area_tolerance)

    return explorer
