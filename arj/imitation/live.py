"""Layer 3: align-and-repeat -- record a demonstration, then explore, align and replay in K live scenes at once.

Demonstration (thesis 5.1.1, ``record_demo``): the scripted planar scan of the demo scene (object at the
workspace centre, yaw 0) fuses into ``h_demo``; the scripted expert (``arj.imitation.experts``) turns the
object's true pose into the interaction, recorded as end-effector-frame velocities from the start pose
``X_demo_start`` (gripper facing down 0.5 m above the centre). The demo is replayed once in the demo scene as
a check of the expert.

Live phase (thesis 5.1.2, ``align_and_repeat``), batched over K scenes with ``jax.vmap``:

1. **Explore.** The wrist camera follows the explorer's poses (the scripted scan unless an ``explorer`` such
   as ``arj.explore.guided_explorer(renderer)`` is given) and each frame is fused into ``h_live``; exploration
   stops (later frames are not fused) once V(h_live) >= (1 - ``area_tolerance``) V(h_demo). The number of
   frames used is reported.
2. **Align.** ``arj.align.align_batch`` on the demo bank gives ``T`` with ``p_live = T @ p_demo`` (compiled
   ahead of time, then run once and timed: ``LiveResult.align_ms_per_scene``).
3. **Refuse or act.** A scene is *refused* (a reported, counted outcome; nothing is executed) when the
   alignment is invalid, its ``confidence`` is below ``min_confidence``, or the live object touches the
   border of the map (partly outside the workspace); with clutter (the map search, ``LiveConfig.search``,
   docs/clutter.md) also when a second placement matches within ``max_peak_ratio`` of the best (an identical
   object) or the best matches below ``min_match_score`` (the object is not there). Before refusing for low
   confidence (or, with the map search, for either of those) after a walk, the scene gets the scripted scan
   fused in and is aligned again (``LiveConfig.look_again``).
4. **Move and replay.** The position controller servos the end effector to ``T @ X_demo_start``
   (``move_steps`` control periods), then the recorded velocities are replayed open-loop, all in one
   ``lax.scan`` of ``arj.sim.gripper.step`` (one physics compile per scene model).
5. **Check.** The task's success on the simulator state, or for reaching the pose error against the true
   reference pose: success is ``reach_success`` (below ``REACH_POS_TOL_MM`` = 10 mm and ``REACH_YAW_TOL_DEG``
   = 5 deg).
"""
from __future__ import annotations

import dataclasses
import functools
import time
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from arj import parallel
from arj.align import XLA_CPU_OPTIONS, AlignBank, align_batch, component_mask, make_align_bank
from arj.config import check_fields, field
from arj.geometry import (HeightmapSpec, LevelConfig, RobustFusionConfig, empty_heightmap, empty_robust_heightmap,
                          fuse_heightmap, fuse_heightmap_robust, invert, level_camera_poses, matmul,
                          merge_heightmaps, merge_robust_heightmaps,
                          object_area, object_mask, se3_log, wrap_angle, yaw_of)
from arj.imitation.demo import Demo, make_demo
from arj.imitation.experts import ExpertConfig, expert_actions
from arj import sim
from arj.sim.calibration import DEMO_SCENE, SensingConfig, believed_intrinsics, sense_frames
from arj.sim.scan import SCAN_MAX_DEPTH, default_scan_poses, render_views, scan as scripted_scan

__all__ = ["LiveConfig", "LiveResult", "record_demo", "live_spec", "explore_scan", "clear_exploration_programs",
           "align_and_repeat",
           "replay", "ReplayTrajectory", "replay_trajectory", "check_outcome", "DemoCheck", "check_demo_period", "REACH_POS_TOL_MM", "REACH_YAW_TOL_DEG",
           "reach_success", "demo_object_mask", "scene_object_mask", "SEARCH_MODES", "OBJECT_MASKS"]

REACH_POS_TOL_MM = 10.0   # a reach succeeds below 1 cm of TCP position error ...
REACH_YAW_TOL_DEG = 5.0   # ... and 5 deg of finger-axis yaw error against the true reference pose
FUSIONS = ("max", "robust")   # LiveConfig.fusion
SEARCH_MODES = ("auto", "window", "map")   # LiveConfig.search
OBJECT_MASKS = ("component", "all")        # LiveConfig.object_mask


def reach_success(pos_err_mm, yaw_err_deg):
    """bool[...]: the reaching task's success rule, ``pos_err_mm < REACH_POS_TOL_MM`` (10 mm) and
    ``yaw_err_deg < REACH_YAW_TOL_DEG`` (5 deg), elementwise on arrays (NumPy or JAX) of the same shape."""
    return (pos_err_mm < REACH_POS_TOL_MM) & (yaw_err_deg < REACH_YAW_TOL_DEG)


@dataclasses.dataclass(frozen=True)
class LiveConfig:
    """Live-phase settings (frozen, validated on construction, hashable). The align-and-repeat studies nest
    it as their ``live`` table, so each field is the dotted key ``live.<field>``.

    area_tolerance: stop exploring at V(h_live) >= (1 - area_tolerance) V(h_demo) (the scripted scan, and the
      ``explorer``, which is called with it).
    min_confidence: refuse below this alignment confidence (above 1: refuse every scene).
    border_cells: refuse when object cells lie within this many cells of the map border; border_open: open the
      object mask by this many cells first (noisy depth leaves specks of "object" at the border: with D435
      noise every scene was refused by them while its alignment was within 1.4 mm; see docs/sensing.md).
    move_steps: control periods for the alignment move (pose servo); v_max (m/s), w_max (rad/s): its speeds.
    map_margin: m added around the workspace on each side of the heightmap (so an object inside the
      workspace never touches the map border).
    pixel_size: heightmap cell (m).
    look_again: when an ``explorer`` is given and a scene's alignment is valid but below ``min_confidence``,
      fuse the scripted scan into that scene's ``h_live`` and align it again before refusing (the walk stops
      on V(h_live), which can be reached before the object's small asymmetric parts -- the drawer's handles --
      are seen well enough to tell it from its flip).
    fusion: how depth frames become a heightmap, in the demo and in the live scenes alike: ``"max"`` (the
      thesis' rule, ``arj.geometry.fuse_heightmap``: each cell's highest point; right for exact depth) or
      ``"robust"`` (``arj.geometry.fuse_heightmap_robust`` with ``robust``: per frame the mean of a cell's
      points, over frames their median, despeckled -- for noisy depth such as a D435's; docs/sensing.md).
    robust: the ``arj.geometry.RobustFusionConfig`` of ``fusion = "robust"`` (the dotted keys ``live.robust.*``).
    level_table: before fusing, correct each frame's believed camera pose so that the table it sees is level
      at z = 0 (``arj.geometry.level_camera_poses``): removes the tilt of a hand-eye rotation error or of the
      arm's pose noise, in the demo and the live scenes (the yaw and horizontal parts of an error remain).
    search: how the live map is searched for the demo object (docs/clutter.md): ``"window"`` (the thesis'
      search: each live map is cropped around the centroid of ALL its object cells -- right when the object is
      alone on the table), ``"map"`` (the object's template, ``object_mask`` of ``h_demo``, is correlated with
      the whole live map over all yaws, so other objects compete only through their shape; refusal also by
      ``max_peak_ratio`` and ``min_match_score``), or ``"auto"``: ``"map"`` when ``align_and_repeat`` is given
      distractor poses with a distractor on the table or a demo mask, else ``"window"`` (so a scene without
      clutter is aligned exactly as before).
    object_mask: the object of interaction in ``h_demo`` for the map search when no ``demo_mask`` is given:
      ``"component"`` (the connected component of object cells under -- or nearest to -- the start pose
      ``X_demo_start``'s (x, y): click-free, for recordings too) or ``"all"`` (every object cell).
    max_peak_ratio: map search: refuse when the best placement at least half the object's radius away from the
      chosen one scores at least this fraction of it (two placements match alike: a second identical object).
      Above 1 never refuses for it; the ratio is ``LiveResult.peak_ratio``.
    min_match_score: map search: refuse when the chosen placement's score (the Pearson correlation of template
      and live map under the template's support, ``LiveResult.score``) is below this (the object is not there).
    devices: how many devices the K scenes are laid out over (``arj.parallel``: 1 = the default device, as
      before; 0 = every device ``jax.devices()`` lists, all hosts of a ``jax.distributed`` job; K = the first
      K). K is padded to a multiple of the device count by repeating the last scene, whose copies are dropped
      from the result.
    """

    area_tolerance: float = field(0.05, ge=0.0, lt=1.0)
    min_confidence: float = field(0.15, ge=0.0)
    border_cells: int = field(1, ge=0)
    border_open: int = field(0, ge=0, le=5, help="cells of morphological opening of the object mask before the "
                             "border test: 1 ignores specks of sensor noise 1-2 cells wide (0: the exact-depth rule)")
    move_steps: int = field(50, ge=1)
    v_max: float = field(0.2, gt=0.0, help="m/s, the alignment move's speed limit")
    w_max: float = field(1.0, gt=0.0, help="rad/s, the alignment move's turn-rate limit")
    map_margin: float = field(0.03, ge=0.0)
    pixel_size: float = field(0.002, gt=0.0, le=0.02)
    look_again: bool = field(True, help="unsure after the walk: fuse the scripted scan and align again")
    fusion: str = field("max", choices=FUSIONS, help="depth frames -> heightmap: 'max' (each cell's highest "
                        "point, for exact depth) or 'robust' (median of per-frame cell means, for noisy depth)")
    robust: RobustFusionConfig = RobustFusionConfig()
    level_table: bool = field(False, help="level each frame's believed camera pose on the table plane first")
    search: str = field("auto", choices=SEARCH_MODES, help="'window': crop the live map around all its object "
                        "cells (an object alone); 'map': search the demo object's template over the whole live "
                        "map (clutter); 'auto': 'map' when the live scenes hold distractors")
    object_mask: str = field("component", choices=OBJECT_MASKS, help="the object of interaction in h_demo (map "
                             "search): 'component' under the start pose, or 'all' object cells")
    max_peak_ratio: float = field(0.9, gt=0.0, help="map search: refuse when a placement elsewhere scores at least "
                                  "this fraction of the best (two alike objects); > 1 never")
    min_match_score: float = field(0.7, ge=-1.0, le=1.0, help="map search: refuse below this match score (the "
                                   "object is not there)")
    devices: int = field(1, ge=0, help="devices the live scenes are laid out over (jax.sharding): 1 = the "
                                       "default device, 0 = all")

    def __post_init__(self):
        check_fields(self)

    @property
    def robust_fusion(self) -> RobustFusionConfig | None:
        """The ``RobustFusionConfig`` the maps are fused with, or None for ``fusion = "max"``."""
        return self.robust if self.fusion == "robust" else None

    @property
    def level(self) -> LevelConfig | None:
        """The ``LevelConfig`` of ``level_table``, or None when the believed poses are used as they are."""
        return LevelConfig() if self.level_table else None


class DemoCheck(NamedTuple):
    """The expert replayed in the demo scene: ``success`` (task) or reach ``pos_err_mm`` / ``yaw_err_deg``."""

    success: bool
    pos_err_mm: float
    yaw_err_deg: float


class LiveResult(NamedTuple):
    """Per-scene outcomes of ``align_and_repeat`` (NumPy arrays with leading K unless said).

    poses: [K, 3] true live object poses (x, y, yaw); refused: bool [K]; success: bool [K] (False when refused;
    for reaching: ``reach_success``, the pose error below 1 cm / 5 deg); pos_err_mm, yaw_err_deg: [K] reach error of
    the final TCP pose against the true reference (all tasks; meaningful for reaching); align_pos_err_mm,
    align_yaw_err_deg: [K] error of ``T @ X_demo_start`` against the true target; frames_used: int [K];
    v_live: int [K] V(h_live) when exploration stopped; confidence, score, dyaw_deg: [K];
    T: [K, 4, 4]; scores: [K, A] and angles_deg [A] the score curves; h_live: [K, rows, cols];
    align_ms_per_scene: wall time of the batched alignment / K (ms; compiled ahead of time, run once);
    looked_again: bool [K] the scenes that were unsure after the explorer and got the scripted scan too (``LiveConfig.look_again``;
    their ``frames_used`` counts both, their ``v_live`` is V of the merged map); peak_ratio: float [K] the map
    search's second-placement score ratio (``arj.align.Alignment.peak_ratio``; 0 with the window search);
    search: ``"window"`` or ``"map"``, the search that ran; final: the batched ``mjx.Data`` [K] after the replay
    (a refused scene: the state it was given, nothing executed) -- where the next step of a multi-step task
    starts (``arj.imitation.segments``).
    """

    poses: np.ndarray
    refused: np.ndarray
    success: np.ndarray
    pos_err_mm: np.ndarray
    yaw_err_deg: np.ndarray
    align_pos_err_mm: np.ndarray
    align_yaw_err_deg: np.ndarray
    frames_used: np.ndarray
    v_live: np.ndarray
    confidence: np.ndarray
    score: np.ndarray
    dyaw_deg: np.ndarray
    T: np.ndarray
    scores: np.ndarray
    angles_deg: np.ndarray
    h_live: np.ndarray
    align_ms_per_scene: float
    looked_again: np.ndarray
    peak_ratio: np.ndarray = None
    search: str = "window"
    final: object = None


def live_spec(scene, cfg: LiveConfig = LiveConfig()) -> HeightmapSpec:
    """The heightmap grid of demo and live maps: the workspace plus ``cfg.map_margin`` on each side."""
    return sim.heightmap_spec(scene, cfg.pixel_size, cfg.map_margin)


def _pose_error(T, T_ref):
    """(mm, deg) between TCP poses: Euclidean position error and the finger-axis yaw difference."""
    pos = jnp.linalg.norm(T[..., :3, 3] - T_ref[..., :3, 3], axis=-1) * 1000.0
    return pos, jnp.degrees(jnp.abs(wrap_angle(yaw_of(T) - yaw_of(T_ref))))


# ----------------------------------------------------------------------------------------------------------
# physics: servo to the aligned start pose, then replay (one scan, one compile of mjx.step)
# ----------------------------------------------------------------------------------------------------------
def _servo_action(scene, d, T_target, g, v_max, w_max):
    dt = scene.info.gripper.config.control_dt
    Tc = sim.fk(d.ctrl[np.asarray(scene.info.ids.arm_act)])
    xi = se3_log(matmul(invert(Tc), T_target)) / dt
    v, w = xi[:3], xi[3:]
    v = v * jnp.minimum(1.0, v_max / jnp.maximum(jnp.linalg.norm(v), 1e-12))
    w = w * jnp.minimum(1.0, w_max / jnp.maximum(jnp.linalg.norm(w), 1e-12))
    return jnp.concatenate([v, w, jnp.reshape(g, (1,))])


@partial(jax.jit, static_argnums=0)
def _replay_batch(scene, model, data, T_target, actions, n_act, move_steps, v_max, w_max):
    # the model's arrays are an argument and the trip count a loop bound, not constants: scenes of one structure
    # (another workspace side, camera, demo length) share one compiled program (arj.sim.physics.replay_shapes)
    scene = sim.with_mjx_model(scene, model)
    g0 = actions[0, 6]   # padded rows are zeros: no actions -> fingers open

    def one(d, T):
        def body(k, d):
            servo = _servo_action(scene, d, T, g0, v_max, w_max)
            a = jnp.where(k < move_steps, servo, actions[jnp.clip(k - move_steps, 0, jnp.maximum(n_act - 1, 0))])
            return sim.step(scene, d, a)

        return jax.lax.fori_loop(0, move_steps + n_act, body, d)

    return jax.vmap(one)(data, T_target)


def replay(scene, data, T_start, actions, cfg: LiveConfig = LiveConfig()):
    """Servo the TCP of K scenes (batched ``data``) to ``T_start`` float[K, 4, 4] in ``cfg.move_steps``
    control periods, then replay ``actions`` float[T, 7] open-loop. Returns the batched final ``mjx.Data``.

    Runs as one compiled program per scene structure and padded size (``arj.sim.physics.replay_shapes``: at
    least 4 scenes, T padded to a multiple of 1024 rows that are never executed), so the demo check (K = 1),
    live batches of up to 4 scenes and demos of other lengths reuse one compile; the padded scenes are copies
    of the last one and are dropped."""
    actions = sim.check_action(actions)
    if actions.ndim != 2:
        raise ValueError(f"actions.shape={tuple(actions.shape)}: expected (T, 7)")
    T_start = jnp.asarray(T_start, jnp.float32)
    k, n_act = int(T_start.shape[0]), int(actions.shape[0])
    k_pad, t_pad = sim.replay_shapes(k, n_act, data)
    acts = jnp.zeros((t_pad, 7), jnp.float32).at[:n_act].set(actions)
    args = sim.on_model_device(scene, (sim.pad_scenes(data, k_pad), sim.pad_scenes(T_start, k_pad), acts,
                                       jnp.int32(n_act), jnp.int32(cfg.move_steps), jnp.float32(cfg.v_max),
                                       jnp.float32(cfg.w_max)))
    final = _replay_batch(scene, sim.model_for(scene, data), *args)
    return final if k_pad == k else parallel.head_rows(final, k)


class ReplayTrajectory(NamedTuple):
    """The simulator state of K scenes through ``replay_trajectory``, S = ``move_steps + T`` control periods
    (index 0: the state before the first period, index s: after period s): every ``mjx.Data`` field that
    places a body, so ``mjx.kinematics`` on a ``data`` with these fields restores each step's geom poses (for
    rendering). JAX arrays with leading K.

    qpos: float32[K, S + 1, nq] joint positions (the gripper's joints and fingers, a free-jointed object,
    planar object roots, the object's own joints); mocap_pos: float32[K, S + 1, nmocap, 3] (m) and
    mocap_quat: float32[K, S + 1, nmocap, 4] (w, x, y, z) the mocap bodies (single-body objects, distractors);
    ctrl: float32[K, S + 1, nu] the actuator targets (the commanded gripper pose ``arj.sim.fk(ctrl[:6])``).
    """

    qpos: jax.Array
    mocap_pos: jax.Array
    mocap_quat: jax.Array
    ctrl: jax.Array


@partial(jax.jit, static_argnums=(0, 4))
def _replay_trajectory_batch(scene, data, T_target, actions, move_steps, v_max, w_max):
    # the same servo + replay as _replay_batch (one lax.scan of sim.step), recording the state after each period;
    # a separate program, so replay / align_and_repeat compile and run exactly as without it
    g0 = actions[0, 6] if actions.shape[0] else jnp.float32(0.0)
    n_act = actions.shape[0]

    def rec(d):
        return ReplayTrajectory(d.qpos, d.mocap_pos, d.mocap_quat, d.ctrl)

    def one(d, T):
        def body(d, k):
            servo = _servo_action(scene, d, T, g0, v_max, w_max)
            a = jnp.where(k < move_steps, servo, actions[jnp.clip(k - move_steps, 0, max(n_act - 1, 0))])
            d = sim.step(scene, d, a)
            return d, rec(d)

        first = rec(d)
        d, traj = jax.lax.scan(body, d, jnp.arange(move_steps + n_act))
        traj = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b], 0), first, traj)
        return d, traj

    return jax.vmap(one)(data, T_target)


def replay_trajectory(scene, data, T_start, actions, cfg: LiveConfig = LiveConfig()):
    """``replay`` that also records the way: servo the TCP of K scenes (batched ``data``) to ``T_start``
    float[K, 4, 4] in ``cfg.move_steps`` control periods, then replay ``actions`` float[T, 7] open-loop, in one
    ``lax.scan`` of ``arj.sim.step``. Returns ``(final, trajectory)``: the batched final ``mjx.Data`` (the
    state ``replay`` returns, up to float32 noise of a different batch) and a ``ReplayTrajectory`` of S + 1 =
    ``move_steps + T + 1`` states per scene (for the videos of the live phase; ``replay`` and
    ``align_and_repeat`` do not use it, so their compiled programs are unchanged)."""
    actions = sim.check_action(actions)
    if actions.ndim != 2:
        raise ValueError(f"actions.shape={tuple(actions.shape)}: expected (T, 7)")
    T_start = jnp.asarray(T_start, jnp.float32)
    K = int(data.qpos.shape[0]) if data.qpos.ndim == 2 else 0
    if K < 1 or T_start.shape != (K, 4, 4):
        raise ValueError(f"T_start.shape={tuple(T_start.shape)}, data.qpos.shape={tuple(data.qpos.shape)}: "
                         "expected batched scenes (K, nq) and one start pose (K, 4, 4) per scene")
    data, T_start, actions, v_max, w_max = sim.on_model_device(
        scene, (data, T_start, actions, jnp.float32(cfg.v_max), jnp.float32(cfg.w_max)))
    return _replay_trajectory_batch(scene, data, T_start, actions, int(cfg.move_steps), v_max, w_max)


def check_demo_period(scene, demo: Demo) -> None:
    """Refuse (ValueError) a demo whose ``control_dt`` differs from the scene's control period (relative
    1e-6): its action rows are replayed one per scene period, so a 0.1 s log in a 0.05 s scene would replay
    half the motion. arj does not resample a log; record it (or set the gripper's ``control_dt``) at the
    scene's period."""
    dt_scene = float(scene.info.gripper.config.control_dt)
    dt_demo = float(demo.control_dt)
    if not abs(dt_demo - dt_scene) <= 1e-6 * dt_scene:
        raise ValueError(f"demo.control_dt={dt_demo!r} s differs from the scene's control period {dt_scene!r} s: "
                         "refused (arj replays one action row per control period and does not resample); "
                         "record the demo at the scene's period")


def _task_of(scene, task: str):
    return "reach" if task == "reach" else scene.info.object.name


def record_demo(scene, task: str, cfg: LiveConfig = LiveConfig(), expert: ExpertConfig = ExpertConfig(),
                scan_poses=None, sensing: SensingConfig | None = None,
                distractor_poses=None) -> tuple[Demo, DemoCheck]:
    """Record the demonstration of ``task`` ("reach" or the scene's task object) in the demo scene.

    ``sensing``: what the robot records of the rendered scan (``arj.sim.calibration.SensingConfig``: D435 depth
    noise, believed camera poses and intrinsics, drawn for ``DEMO_SCENE``); None = exactly what is rendered.
    ``distractor_poses``: None (the thesis' demo: the object alone) or float[N, 3] poses (x, y, yaw) of the
    scene's N distractors in the demo scene (``arj.sim.clutter``; then give ``align_and_repeat`` a demo mask,
    e.g. ``scene_object_mask``, or rely on ``LiveConfig.object_mask``).
    Returns ``(demo, check)``: the ``Demo`` (scan, ``h_demo`` over ``live_spec``, ``X_demo_start``, the
    expert's actions) and the expert replayed from ``X_demo_start`` in the demo scene with physics.
    Raises ValueError when the expert fails in its own demo scene (a broken expert, not a result)."""
    if task != "reach" and task != scene.info.object.name:
        raise ValueError(f"task={task!r}: expected 'reach' or the scene's object {scene.info.object.name!r}")
    spec = live_spec(scene, cfg)
    d0 = scene.data0
    if distractor_poses is not None:
        dp = sim.check_distractor_poses(scene, jnp.asarray(distractor_poses, jnp.float32)[None], 1)
        d0 = parallel.take_rows(sim.live_data(scene, jnp.asarray(scene.info.demo_pose, jnp.float32)[None], dp), 0)
    frames = scripted_scan(scene, d0, T_world_ee=scan_poses)
    depth, T_cam, intr = frames.depth, frames.T_world_cam, scene.info.intrinsics
    if sensing is not None and not sensing.exact:
        depth, T_cam, intr = sense_frames(sensing, depth, frames.gray, T_cam, intr, DEMO_SCENE)
    box = scene.info.gripper.gripper_box_array()
    if cfg.level is not None:
        T_cam = level_camera_poses(depth, intr, T_cam, gripper_box=box, max_depth=SCAN_MAX_DEPTH, config=cfg.level)
    X_start = np.asarray(sim.ee_pose(scene, d0), np.float64)
    T_obj = np.asarray(sim.object_T(scene, d0), np.float64)
    dt = scene.info.gripper.config.control_dt
    actions = expert_actions(task, scene.info.object, scene.info.gripper.tip_offset, T_obj, X_start, dt, expert)
    demo = make_demo(_task_of(scene, task), np.asarray(depth), np.asarray(T_cam), intr, spec, X_start, actions, dt,
                     gripper_box=box, fusion=cfg.robust_fusion)
    check = _check_outcome(scene, task, parallel.add_batch_axis(d0), X_start[None], actions, cfg)
    out = DemoCheck(bool(check[0][0]), float(check[1][0]), float(check[2][0]))
    if not out.success:
        raise ValueError(f"the scripted {task!r} expert fails in its own demo scene "
                         f"(pos err {out.pos_err_mm:.1f} mm, yaw err {out.yaw_err_deg:.1f} deg)")
    return demo, out


def _check_outcome(scene, task, data, T_start, actions, cfg, with_final: bool = False):
    """Replay from T_start in each scene; returns (success[K], pos_err_mm[K], yaw_err_deg[K]) as NumPy, and the
    batched final ``mjx.Data`` too when ``with_final``."""
    final = replay(scene, data, T_start, actions, cfg)
    T_ee = jax.vmap(lambda d: sim.ee_pose(scene, d))(final)
    T_ref = jax.vmap(lambda d: sim.reach_reference(scene, d))(final)
    pos, yaw = _pose_error(T_ee, T_ref)
    if task == "reach":
        ok = reach_success(pos, yaw)
    else:
        ok = jax.vmap(lambda d: sim.task_success(scene, d))(final)
    if with_final:
        return np.asarray(ok), np.asarray(pos), np.asarray(yaw), final
    return np.asarray(ok), np.asarray(pos), np.asarray(yaw)


def check_outcome(scene, task: str, data, T_start, actions, cfg: LiveConfig = LiveConfig()):
    """The live phase's outcome check (also what the learned baselines are scored by): servo the TCP of K
    scenes (batched ``data``) to ``T_start`` float[K, 4, 4], replay ``actions`` float[T, 7] with physics
    (``replay``) and score the final states -- ``task == "reach"``: success when the reach error is within
    tolerance (``reach_success``), else the task's own check (``arj.sim.task_success``). Returns NumPy
    ``(success bool[K], pos_err_mm float32[K], yaw_err_deg float32[K])``: the final TCP pose against the true
    reach reference (mm, deg; every task)."""
    return _check_outcome(scene, task, data, T_start, actions, cfg)


@partial(jax.jit, static_argnums=(0, 3, 6, 7, 8, 9))
def _explore_batch(scene, data, T_world_ee, spec, v_demo, area_tolerance, threshold, sensing, fusion, level):
    frames = jax.vmap(lambda d: render_views(scene, d, T_world_ee))(data)
    intr = scene.info.intrinsics
    depths, T_cams = frames.depth, frames.T_world_cam
    if sensing is not None:   # what the robot records: sensor noise, believed poses (scene k's own draws)
        K = depths.shape[0]
        depths, T_cams = jax.vmap(lambda d, g, t, k: sense_frames(sensing, d, g, t, intr, k)[:2])(
            depths, frames.gray, T_cams, jnp.arange(K, dtype=jnp.uint32))
        intr = believed_intrinsics(intr, sensing.calibration)
    box = jnp.asarray(scene.info.gripper.gripper_box_array())
    if level is not None:     # LiveConfig.level_table: each frame's believed pose levelled on the table it sees
        T_cams = jax.vmap(lambda d, t: level_camera_poses(d, intr, t, gripper_box=box, max_depth=SCAN_MAX_DEPTH,
                                                          config=level))(depths, T_cams)
    target = (1.0 - area_tolerance) * v_demo
    if fusion is None:
        empty = empty_heightmap(spec)

        def fuse(depth, T, hm):
            return fuse_heightmap(depth[None], intr, T[None], spec, gripper_box=box, max_depth=SCAN_MAX_DEPTH,
                                  prior=hm)
    else:
        empty = empty_robust_heightmap(spec, fusion)

        def fuse(depth, T, hm):
            return fuse_heightmap_robust(depth[None], intr, T[None], spec, gripper_box=box,
                                         max_depth=SCAN_MAX_DEPTH, prior=hm, config=fusion)

    def one(depths, T_cam):
        def body(carry, x):
            hm, done, used = carry
            depth, T = x
            new = fuse(depth, T, hm)
            hm = jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), hm, new)
            used = used + (~done).astype(jnp.int32)
            v = object_area(hm.height, threshold)
            done = done | (v >= target)
            return (hm, done, used), v

        (hm, done, used), v_trace = jax.lax.scan(body, (empty, jnp.bool_(False), jnp.int32(0)), (depths, T_cam))
        return hm, used, v_trace

    return jax.vmap(one)(depths, T_cams)


def clear_exploration_programs() -> None:
    """Drop the compiled programs of ``explore_scan`` (one per scene, sensing, fusion and levelling setting): a
    study that runs many sensing settings calls it between them, so XLA:CPU's JIT does not run out of code
    memory; the physics and alignment programs stay compiled."""
    _explore_batch.clear_cache()


def explore_scan(scene, data, demo: Demo, T_world_ee=None, cfg: LiveConfig = LiveConfig(),
                 sensing: SensingConfig | None = None, stop: bool = True):
    """Scripted exploration of K live scenes (batched ``data``): fuse the scan's frames in order until V(h_live)
    reaches the demo's within ``cfg.area_tolerance``. ``T_world_ee``: [N, 4, 4] TCP poses (default the scene's
    scripted scan). ``sensing``: what the robot records of each rendered frame (scene k draws its own noise;
    ``arj.sim.calibration``), None = exact. ``cfg.fusion`` / ``cfg.level_table`` choose the fusion rule and the
    table levelling of the believed poses. Returns ``(Heightmap [K, rows, cols] -- a ``RobustHeightmap`` with
    ``fusion = "robust"``, the same ``height`` / ``seen`` fields --, frames_used int[K], v_trace int[K, N])``.
    ``stop=False`` fuses every frame (the map search: with clutter on the table V(h_live) no longer measures the
    object)."""
    if T_world_ee is None:
        T_world_ee = default_scan_poses(scene)
    T_world_ee = jnp.asarray(T_world_ee, jnp.float32)
    sensing = None if sensing is None or sensing.exact else sensing
    v_target = jnp.float32(demo.v_demo if stop else jnp.inf)
    data, T_world_ee, v_target, tol = sim.on_model_device(scene, (data, T_world_ee, v_target,
                                                                  jnp.float32(cfg.area_tolerance)))
    return _explore_batch(scene, data, T_world_ee, demo.spec, v_target, tol, float(demo.object_threshold), sensing,
                          cfg.robust_fusion, cfg.level)


def _open_mask(m, k: int):
    """Morphological opening of bool masks [..., R, C] by a (2k+1) x (2k+1) square: specks narrower than the
    square vanish, larger regions keep their shape. k = 0: ``m`` itself."""
    if k <= 0:
        return m
    w = (1,) * (m.ndim - 2) + (2 * k + 1, 2 * k + 1)
    er = jax.lax.reduce_window(m, True, jax.lax.bitwise_and, w, (1,) * m.ndim, "SAME")
    return jax.lax.reduce_window(er, False, jax.lax.bitwise_or, w, (1,) * m.ndim, "SAME")


def _touches_border(h, threshold, cells, open_cells: int = 0):
    m = _open_mask(object_mask(h, threshold), int(open_cells))
    inner = jnp.zeros_like(m).at[..., cells:-cells, cells:-cells].set(True) if cells > 0 else jnp.ones_like(m)
    return jnp.any(m & ~inner, axis=(-2, -1))


def _unsure(al, cfg: LiveConfig, map_search: bool):
    """bool[K]: the alignments refused on their own numbers -- confidence below ``min_confidence`` and, for the
    map search, a second placement within ``max_peak_ratio`` or a match score below ``min_match_score``."""
    bad = al.confidence < cfg.min_confidence
    if map_search:
        bad = bad | (al.peak_ratio >= cfg.max_peak_ratio) | (al.score < cfg.min_match_score)
    return bad


def _look_again(scene, data, demo, abank, cfg: LiveConfig, walked: bool, hm, al, used, v_live, sensing=None):
    """``LiveConfig.look_again``: for the valid scenes whose alignment after a walk (``walked``) is unsure
    (``_unsure``: below ``min_confidence``; with the map search also the two refusal rules of clutter), fuse the
    scripted scan into ``hm`` and align again. Returns ``(hm, al, used, v_live, looked_again bool[K])`` with
    only those scenes changed."""
    map_search = abank.search is not None
    again = np.asarray(al.valid & _unsure(al, cfg, map_search))
    if not (cfg.look_again and walked and again.any()):
        return hm, al, used, v_live, np.zeros(again.shape, bool)
    hm_scan, used_scan, _ = explore_scan(scene, data, demo, None, cfg, sensing, stop=not map_search)
    merged = (merge_heightmaps(hm, hm_scan) if cfg.robust_fusion is None
              else merge_robust_heightmaps(hm, hm_scan, cfg.robust_fusion))
    al2 = align_batch(abank, merged.height)
    pick = jnp.asarray(again)

    def sel(a, b):
        return jnp.where(pick.reshape((-1,) + (1,) * (jnp.ndim(a) - 1)), b, a)

    hm = jax.tree_util.tree_map(sel, hm, merged)
    al = jax.tree_util.tree_map(sel, al, al2)
    used = jnp.where(pick, used + used_scan, used)
    v_live = jnp.where(pick, object_area(merged.height, demo.object_threshold), v_live)
    return hm, al, used, v_live, again


@functools.lru_cache(maxsize=None)
def _align_jit(backend: str):
    """``align_batch`` under a top-level ``jax.jit`` (with ``arj.align.XLA_CPU_OPTIONS`` on the CPU, as
    ``align_batch`` compiles itself), for ahead-of-time compilation."""
    return jax.jit(align_batch, compiler_options=XLA_CPU_OPTIONS if backend == "cpu" else None)


def _timed_align(abank: AlignBank, h_lives):
    """``(align_batch(abank, h_lives), seconds)``: the batched alignment run once, and its wall time without
    compilation -- it is compiled ahead of time (``.lower(...).compile()``, cached by JAX), then executed and
    timed."""
    compiled = _align_jit(jax.default_backend()).lower(abank, h_lives).compile()
    t0 = time.perf_counter()
    al = compiled(abank, h_lives)
    jax.block_until_ready(al.T)
    return al, time.perf_counter() - t0


def _layout(poses: np.ndarray, devices: int):
    """``(put, poses)``: on one device the identity and ``poses`` padded to at least
    ``arj.sim.physics.MIN_SCENES`` scenes (copies of the last: one compiled live phase serves every K up to
    that, as one replay serves the demo check); on several, ``poses`` padded to a multiple of the device count
    and ``put`` laying a batched pytree's leading axis over those devices."""
    if isinstance(devices, bool) or not isinstance(devices, (int, np.integer)) or devices < 0:
        raise ValueError(f"LiveConfig.devices={devices!r}: expected 0 (every device) or a device count >= 1")
    mesh = None if int(devices) == 1 else parallel.make_mesh(int(devices), "scenes")
    n = 1 if mesh is None else int(mesh.devices.size)
    if n == 1:
        return (lambda tree: tree), parallel.pad_leading(poses, sim.replay_shapes(poses.shape[0], 0)[0])
    return parallel.shard_leading(mesh), parallel.pad_leading(poses, parallel.padded_size(poses.shape[0], n))


def demo_object_mask(demo: Demo, rule: str = "component") -> np.ndarray:
    """bool[rows, cols] the object of interaction in ``demo.h_demo`` (``LiveConfig.object_mask``):
    ``"component"``, the connected component of object cells (above ``demo.object_threshold``) under -- or
    nearest to -- the start pose ``X_demo_start``'s (x, y) (``arj.align.component_mask``; click-free, so it
    serves recordings too; a distractor touching the object in the demo joins it), or ``"all"``, every
    object cell. ValueError for another ``rule``."""
    if rule not in OBJECT_MASKS:
        raise ValueError(f"rule={rule!r}: expected one of {list(OBJECT_MASKS)}")
    h = np.asarray(demo.h_demo, np.float32)
    if rule == "all":
        return h > demo.object_threshold
    xy = np.asarray(demo.X_demo_start, np.float64)[:2, 3]
    return np.asarray(component_mask(h, demo.spec, xy, demo.object_threshold))


def scene_object_mask(scene, demo: Demo, data=None, scan_poses=None) -> np.ndarray:
    """bool[rows, cols] the simulator's mask of the object of interaction in ``demo.h_demo``: the cells of
    ``demo.spec`` above ``demo.object_threshold`` both in ``h_demo`` and in the scripted scan of the demo scene
    ``data`` (default ``scene.data0``) re-rendered with every distractor parked -- the object's own geoms only.
    For ``align_and_repeat(demo_mask=...)`` when the demo scene holds distractors that touch the object."""
    d = scene.data0 if data is None else data
    nd = len(scene.info.distractors)
    d = sim.set_distractor_poses(scene, d, sim.parked_poses(1, nd)[0])   # render_views runs the kinematics
    frames = scripted_scan(scene, d, T_world_ee=scan_poses)
    hm = fuse_heightmap(frames.depth, scene.info.intrinsics, frames.T_world_cam, demo.spec,
                        gripper_box=scene.info.gripper.gripper_box_array(), max_depth=SCAN_MAX_DEPTH)
    thr = demo.object_threshold
    return (np.asarray(hm.height) > thr) & (np.asarray(demo.h_demo) > thr)


def _search_of(cfg: LiveConfig, abank, distractor_poses, demo_mask) -> str:
    if abank is not None:
        return "window" if abank.search is None else "map"
    if cfg.search != "auto":
        return cfg.search
    cluttered = distractor_poses is not None and bool(np.any(~np.asarray(sim.is_parked(distractor_poses))))
    return "map" if cluttered or demo_mask is not None else "window"


_NO_STOP = 2 ** 30   # V(h_demo) handed to an explorer that must use its whole budget (the map search)


def align_and_repeat(scene, demo: Demo, poses, task: str, cfg: LiveConfig = LiveConfig(),
                     abank: AlignBank | None = None, explore_poses=None, explorer=None,
                     sensing: SensingConfig | None = None, distractor_poses=None, demo_mask=None,
                     data=None) -> LiveResult:
    """The live phase in K scenes at once (see the module docstring).

    Args:
      scene: the ``arj.sim`` scene the demo was recorded in (one model for demo and live scenes).
      demo: the ``Demo`` (only its scan-derived map, start pose and actions are used; its ``control_dt`` must
        be the scene's control period, else ValueError -- see ``check_demo_period``).
      poses: float[K, 3] live object poses (x, y, yaw) -- used to build the scenes and to score them, never
        by the method.
      task: "reach" or the scene's task.
      abank: a prebuilt ``make_align_bank(demo.h_demo, demo.spec)`` (built here if None; a bank made with a
        ``mask`` runs the map search).
      explore_poses: [N, 4, 4] exploration TCP poses of the scripted scan (default the scene's scan).
      explorer: None (the scripted scan, ``explore_scan``) or a callable ``explorer(scene, data, demo,
        area_tolerance)`` with ``explore_scan``'s contract: stop each scene at V(h_live) >= (1 -
        ``area_tolerance``) V(h_demo) (it is called with ``cfg.area_tolerance``) and return ``(Heightmap [K,
        rows, cols], frames_used int[K], v_trace int[K, N])`` -- e.g. ``arj.explore.guided_explorer(renderer)``,
        the renderer-guided walk.
      sensing: what the robot records of the live frames (``arj.sim.calibration.SensingConfig``: D435 noise,
        hand-eye / intrinsics / arm errors; scene k draws its own noise); None = exactly what is rendered. The
        demo should be recorded with the same ``sensing`` (``record_demo``): one robot. Only with the scripted
        scan (``explorer=None``) for now.
      distractor_poses: None (the distractors stay parked) or float[K, N, 3] poses (x, y, yaw) of the scene's N
        distractors per live scene (``arj.sim.clutter.sample_clutter``) -- like ``poses``, only to build the
        scenes. With one on the table, ``cfg.search = "auto"`` runs the map search (docs/clutter.md): the
        template is ``demo_mask`` (or ``cfg.object_mask``) of ``h_demo``, the explorer uses its whole budget
        (V(h_live) no longer measures the object), and a scene is also refused when a second placement scores
        within ``cfg.max_peak_ratio`` of the best or the best scores below ``cfg.min_match_score``.
      demo_mask: None or bool[rows, cols] the object of interaction in ``h_demo`` (e.g. ``scene_object_mask``);
        given, the map search runs.
      data: None (each scene built from ``poses`` and ``distractor_poses``) or the batched ``mjx.Data`` [K] to
        start from -- e.g. ``LiveResult.final`` of the previous step of a multi-step task
        (``arj.imitation.segments``): explored, aligned and replayed as it is; ``poses`` then only label the
        result. Not with ``distractor_poses``.
    Returns a ``LiveResult``.
    """
    if explorer is not None and explore_poses is not None:
        raise ValueError("explore_poses and explorer are both given: expected at most one of them")
    sensing = None if sensing is None or sensing.exact else sensing
    if explorer is not None and sensing is not None:
        raise ValueError("sensing with an explorer: the sensor and calibration model runs on the scripted scan "
                         "only for now (explorer=None)")
    if explorer is not None and (cfg.fusion != "max" or cfg.level_table):
        raise ValueError(f"live.fusion={cfg.fusion!r}, live.level_table={cfg.level_table} with an explorer: robust "
                         "fusion and table levelling run on the scripted scan only for now (explorer=None; the "
                         "guided walk fuses with 'max')")
    poses = np.asarray(poses, np.float32)
    if poses.ndim != 2 or poses.shape[1] != 3 or poses.shape[0] < 1:
        raise ValueError(f"poses.shape={poses.shape}: expected (K, 3) live object poses (x, y, yaw), K >= 1")
    K = poses.shape[0]
    dp = None if distractor_poses is None else np.asarray(sim.check_distractor_poses(scene, distractor_poses, K))
    if demo_mask is not None:
        demo_mask = np.asarray(demo_mask)
        if demo_mask.shape != demo.spec.shape or demo_mask.dtype != bool:
            raise ValueError(f"demo_mask.shape={demo_mask.shape}, dtype={demo_mask.dtype}: expected "
                             f"bool{list(demo.spec.shape)} (the object of interaction in h_demo)")
    search = _search_of(cfg, abank, dp, demo_mask)
    put, poses = _layout(poses, cfg.devices)
    check_demo_period(scene, demo)
    if data is not None:
        if dp is not None:
            raise ValueError("data and distractor_poses are both given: expected at most one of them")
        if np.shape(data.qpos)[:1] != (K,):
            raise ValueError(f"data.qpos.shape={tuple(np.shape(data.qpos))}: expected ({K}, nq), one state per pose")
        data = put(sim.pad_scenes(data, poses.shape[0]))
    elif dp is None:
        data = put(sim.live_data(scene, jnp.asarray(poses)))
    else:
        data = put(sim.live_data(scene, jnp.asarray(poses), jnp.asarray(parallel.pad_leading(dp, poses.shape[0]))))
    if abank is None and search == "window":
        abank = make_align_bank(demo.h_demo, demo.spec, threshold=demo.object_threshold)
    elif abank is None:
        mask = demo_object_mask(demo, cfg.object_mask) if demo_mask is None else demo_mask
        abank = make_align_bank(demo.h_demo, demo.spec, threshold=demo.object_threshold, mask=mask)
    map_search = search == "map"
    if explorer is None:
        hm, used, v_trace = explore_scan(scene, data, demo, explore_poses, cfg, sensing, stop=not map_search)
    else:
        hm, used, v_trace = explorer(scene, data, demo._replace(v_demo=_NO_STOP) if map_search else demo,
                                     cfg.area_tolerance)
    al, align_s = _timed_align(abank, hm.height)
    align_ms = align_s * 1000.0 / K   # per scene asked for (padded scenes cost time too)
    v_live = v_trace[jnp.arange(poses.shape[0]), used - 1]
    hm, al, used, v_live, again = _look_again(scene, data, demo, abank, cfg, explorer is not None, hm, al, used,
                                              v_live, sensing)
    refused = (~al.valid) | _unsure(al, cfg, map_search) | _touches_border(hm.height, demo.object_threshold,
                                                                         cfg.border_cells, cfg.border_open)
    X = jnp.asarray(demo.X_demo_start, jnp.float32)
    T_start = matmul(al.T, X)
    # true target of the alignment: the true object motion applied to the demo start pose
    T_obj_demo = np.asarray(sim.object_T(scene, scene.data0))  # host copy: data may span devices
    T_true = matmul(jax.vmap(lambda d: sim.object_T(scene, d))(data), invert(T_obj_demo))
    a_pos, a_yaw = _pose_error(T_start, matmul(T_true, X))
    # refused scenes do not act: they get their own start pose as target and the outcome is masked
    T_start = jnp.where(refused[:, None, None], jax.vmap(lambda d: sim.ee_pose(scene, d))(data), T_start)
    ok, pos, yaw, final = _check_outcome(scene, task, data, T_start, demo.actions, cfg, with_final=True)
    refused = np.asarray(refused)
    final = parallel.where_rows(refused, final, data)   # a refused scene did not act: it keeps the state it was given

    def cut(a):  # host copy of the K real scenes (drops the padding of a multi-device layout)
        return np.asarray(a)[:K]

    return LiveResult(poses=cut(poses), refused=cut(refused), success=cut(ok & ~refused), pos_err_mm=cut(pos),
                      yaw_err_deg=cut(yaw), align_pos_err_mm=cut(a_pos), align_yaw_err_deg=cut(a_yaw),
                      frames_used=cut(used), v_live=cut(v_live), confidence=cut(al.confidence),
                      score=cut(al.score), dyaw_deg=cut(al.dyaw_deg), T=cut(al.T), scores=cut(al.scores),
                      angles_deg=np.asarray(al.angles_deg[0]), h_live=cut(hm.height),
                      align_ms_per_scene=float(align_ms), looked_again=cut(again), peak_ratio=cut(al.peak_ratio),
                      search=search, final=parallel.head_rows(final, K))
