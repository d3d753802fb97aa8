"""Layer 3: multi-step align-and-repeat -- one demonstration of several steps, each aligned to its own object
(docs/multistep.md).

Demonstration (``record_multi_demo``): in the demo scene of a multi-step task (``arj.sim.multi``, every object at
its demo pose) the scripted expert (``arj.imitation.experts.multi_expert_plan``) performs the whole task once,
replayed with MJX physics from the start pose and recorded along the way (``replay_trajectory``). Before each
step the wrist camera scans the scene as it is at that moment -- before step 0 the untouched table, before step k
the state in which step k - 1 ended (the mug lifted, the drawer pulled out) -- and the scan is fused into that
step's map; the step's object is marked in it (``mask``: the cells whose height changes when that object is
taken out of the scene, i.e. the object's own geoms, as ``arj.imitation.live.scene_object_mask`` does for
distractors). The result is an ``arj.demo`` v2 file (``arj.imitation.demo.make_segment_demo``): per step its
object, scan, map, mask, start pose and rows of the whole velocity stream.

Live phase (``align_and_repeat_steps``), K scenes at once, every object placed independently: step k runs
``arj.imitation.live.align_and_repeat`` on the view of the step's object (``MultiScene.view``) from the state
where step k - 1 ended (``LiveResult.final``; step 0 from the start): the scripted scan re-fuses the map of the
changed scene (``live.search = "map"``: every frame fused), the step's template (its ``mask``) is searched over
the whole map -- the other objects compete only through their shape --, the refusal rules apply (a refused step
refuses the scene: it stops there, nothing more is executed), the end effector servos to ``T_k @ X_k`` and the
step's velocities are replayed open-loop with physics. The scan of step k begins at the scan waypoint nearest to
where the scenes' TCPs ended step k - 1 (their mean: one scan path serves the batch; with the map search every
frame is fused, so the order does not change the map). Success is the task's check on the final simulator state
(``arj.sim.multi.task_success``).

Baseline (``single_alignment``): what a single-step pipeline does with the same demo -- ONE alignment (step 0's,
the same as above) and the WHOLE recorded stream replayed from ``T_0 @ X_0`` (transits included), so every later
step is carried by the first object's motion: right only when the objects kept their demo placement relative to
each other.
"""
from __future__ import annotations

import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from arj import parallel, sim
from arj.geometry import DEFAULT_OBJECT_THRESHOLD, fuse_heightmap, matmul
from arj.imitation.demo import Demo, make_segment_demo, segment_demo
from arj.imitation.experts import ExpertConfig, multi_expert_actions, multi_expert_plan
from arj.imitation.live import LiveConfig, LiveResult, align_and_repeat, live_spec, replay, replay_trajectory
from arj.sim import multi as _multi
from arj.sim.scan import SCAN_MAX_DEPTH, render_views, scan_poses

__all__ = ["MultiResult", "multi_scan_poses", "record_multi_demo", "align_and_repeat_steps", "step_mask",
           "scan_starting_near", "MASK_TOL"]

MASK_TOL = 0.002   # m: a cell belongs to a step's object when taking the object out changes its height by more


class MultiResult(NamedTuple):
    """Outcomes of ``align_and_repeat_steps`` (NumPy, leading K unless said).

    poses: float32[K, n_objects, 3] true object poses; success: bool[K] (the task's check, False when refused);
    refused: bool[K]; refused_at: int[K] the first refused step (-1: none); steps: list of the steps'
    ``LiveResult`` (their ``success`` is the reach rule of the step's object, not the task's: unused);
    baseline_success, baseline_refused: bool[K] the single-alignment baseline (module docstring); final: the
    batched ``mjx.Data`` [K] at the end; live_s, baseline_s: wall times (s) of the stepwise live phase and of
    the baseline's replay."""

    poses: np.ndarray
    success: np.ndarray
    refused: np.ndarray
    refused_at: np.ndarray
    steps: list
    baseline_success: np.ndarray
    baseline_refused: np.ndarray
    final: object
    live_s: float
    baseline_s: float


def multi_scan_poses(ms, rows: int = 6, cols: int = 6):
    """float32[rows * cols, 4, 4] the scripted scan of a multi-step scene: ``arj.sim.default_scan_poses``' rule
    (facing down, yaw 0, a serpentine over 80 % of the workspace) at 0.3 m or 0.25 m above the tallest object."""
    height = max(0.3, max(v.info.object.height for v in ms.views) + 0.25)
    ws = ms.task.workspace
    return scan_poses(ws, height, rows, cols, extent=0.8 * ws, cam_offset=ms.scene.info.gripper.config.cam_offset)


def scan_starting_near(T_world_ee, xy):
    """The scan ``T_world_ee`` float[N, 4, 4] turned cyclically so that it begins at the waypoint whose TCP is
    nearest to ``xy`` float[2] (m): the same frames, one path from where the gripper is."""
    T = np.asarray(T_world_ee)
    d = np.linalg.norm(T[:, :2, 3] - np.asarray(xy, np.float64)[None], axis=1)
    return np.roll(T, -int(np.argmin(d)), axis=0)


def step_mask(view, data, T_world_ee, spec, h, threshold: float) -> np.ndarray:
    """bool[rows, cols]: the cells of map ``h`` float[rows, cols] (fused from the scan ``T_world_ee`` of state
    ``data``) that belong to ``view``'s object: above ``threshold`` and changed by more than ``MASK_TOL`` when the
    object is taken out of the scene (parked at ``arj.sim.PARK``, beyond the camera's range)."""
    gone = sim.set_object_pose(view, data, jnp.asarray([sim.PARK, sim.PARK, 0.0], jnp.float32))
    fr = render_views(view, gone, T_world_ee)
    hm = fuse_heightmap(fr.depth, view.info.intrinsics, fr.T_world_cam, spec,
                        gripper_box=view.info.gripper.gripper_box_array(), max_depth=SCAN_MAX_DEPTH)
    h = np.asarray(h)
    return (h > threshold) & (np.abs(h - np.asarray(hm.height)) > MASK_TOL)


def record_multi_demo(ms, cfg: LiveConfig = LiveConfig(), expert: ExpertConfig = ExpertConfig(),
                      T_world_ee=None) -> tuple[Demo, bool]:
    """Record the multi-step demonstration of ``ms``'s task (module docstring). ``T_world_ee``: float[N, 4, 4]
    scan poses (default ``multi_scan_poses(ms)``). Returns ``(demo, success)``: the v2 ``Demo`` and the task's
    check after the recorded replay in the demo scene. Raises ValueError when the expert fails in its own demo
    scene (a broken expert, not a result)."""
    scan = multi_scan_poses(ms) if T_world_ee is None else jnp.asarray(T_world_ee, jnp.float32)
    v0, d0 = ms.scene, ms.scene.data0
    X0 = np.asarray(sim.ee_pose(v0, d0), np.float64)
    infos = {v.info.object.name: v.info.object for v in ms.views}
    T_obj = {v.info.object.name: np.asarray(sim.object_T(v, d0), np.float64) for v in ms.views}
    plan = multi_expert_plan(ms.task.name, infos, T_obj, v0.info.gripper.tip_offset, X0, expert)
    dt = v0.info.gripper.config.control_dt
    actions, begins, steps = multi_expert_actions(plan, dt, expert)
    final, traj = replay_trajectory(v0, parallel.add_batch_axis(d0), jnp.asarray(X0, jnp.float32)[None], actions, cfg)
    last = parallel.take_rows(final, 0)
    ok = bool(np.asarray(_multi.task_success(ms, last)))
    if not ok:
        at = np.round(np.asarray(_multi.object_poses(ms, last)), 4).tolist()
        z = [round(float(sim.object_T(v, last)[2, 3]), 4) for v in ms.views]
        raise ValueError(f"the scripted {ms.task.name!r} expert fails in its own demo scene (objects "
                         f"{list(ms.task.objects)} end at (x, y, yaw) {at}, z {z})")
    spec = live_spec(v0, cfg)
    box = v0.info.gripper.gripper_box_array()
    segs = []
    for k, (name, X, _) in enumerate(plan):
        if k == 0:
            d = d0
        else:   # the state where step k - 1 ended (the servo's move_steps periods come first in the replay)
            s = int(cfg.move_steps) + begins[k - 1] + steps[k - 1]
            d = _multi.multi_demo_data(ms, traj.qpos[0, s], traj.mocap_pos[0, s], traj.mocap_quat[0, s])
        view = ms.view(name)
        fr = render_views(view, d, scan)
        hm = fuse_heightmap(fr.depth, view.info.intrinsics, fr.T_world_cam, spec, gripper_box=box,
                            max_depth=SCAN_MAX_DEPTH)
        mask = step_mask(view, d, scan, spec, hm.height, DEFAULT_OBJECT_THRESHOLD)
        segs.append({"object": name, "depths": np.asarray(fr.depth), "T_world_cam": np.asarray(fr.T_world_cam),
                     "X_start": np.asarray(X, np.float32), "begin": begins[k], "steps": steps[k], "mask": mask})
    demo = make_segment_demo(ms.task.name, segs, v0.info.intrinsics, spec, actions, dt, gripper_box=box)
    return demo, ok


def _pad_rows(actions: np.ndarray, n: int) -> np.ndarray:
    """``actions`` [T, 7] followed by rows that hold still (zero twist, the last gripper command) up to n rows:
    every step replays the same number of rows, so the replay compiles once per task."""
    a = np.asarray(actions, np.float32)
    if a.shape[0] >= n:
        return a
    pad = np.zeros((n - a.shape[0], 7), np.float32)
    pad[:, 6] = a[-1, 6]
    return np.concatenate([a, pad])


def align_and_repeat_steps(ms, demo: Demo, poses, cfg: LiveConfig = LiveConfig(), T_world_ee=None,
                           baseline: bool = True) -> MultiResult:
    """The multi-step live phase in K scenes at once (module docstring).

    Args:
      ms: the ``arj.sim.multi.MultiScene`` the demo was recorded in.
      demo: a multi-step ``Demo`` (``demo.segments``; its objects must be ``ms``'s).
      poses: float[K, n_objects, 3] live object poses (x, y, yaw; m, m, rad), e.g. ``sample_multi_poses`` --
        to build the scenes and score them, never seen by the method.
      cfg: the live settings (``cfg.search`` must not be ``"window"``: the steps use the map search).
      T_world_ee: float[N, 4, 4] scan poses (default ``multi_scan_poses(ms)``).
      baseline: also run the single-alignment baseline.
    Returns a ``MultiResult``. ValueError for a demo without segments, objects not in the scene, bad poses."""
    if not demo.segments:
        raise ValueError(f"demo {demo.task!r} has no segments: expected a multi-step demo (arj.demo v2)")
    for sg in demo.segments:
        if sg.object not in ms.task.objects:
            raise ValueError(f"demo segment object {sg.object!r} is not in the scene's objects {list(ms.task.objects)}")
    if cfg.search == "window":
        raise ValueError("live.search='window': the steps of a multi-step task need the map search ('map' or 'auto')")
    poses = np.asarray(_multi.check_multi_poses(ms.task, poses, np.shape(poses)[0] if np.ndim(poses) == 3 else None))
    K = poses.shape[0]
    scan = np.asarray(multi_scan_poses(ms) if T_world_ee is None else T_world_ee, np.float32)
    t0 = time.perf_counter()
    data0 = _multi.multi_live_data(ms, poses)
    data = data0
    n_rows = max(sg.steps for sg in demo.segments)
    refused = np.zeros(K, bool)
    refused_at = np.full(K, -1, int)
    steps: list[LiveResult] = []
    end_xy = np.asarray(sim.ee_pose(ms.scene, ms.scene.data0))[:2, 3]
    for k, sg in enumerate(demo.segments):
        view = ms.view(sg.object)
        i = ms.task.objects.index(sg.object)
        dk = segment_demo(demo, k)
        dk = dk._replace(actions=_pad_rows(dk.actions, n_rows))
        r = align_and_repeat(view, dk, poses[:, i], "reach", cfg, explore_poses=scan_starting_near(scan, end_xy),
                             demo_mask=sg.mask, data=data)
        steps.append(r)
        new = r.refused & ~refused
        refused_at[new] = k
        data = parallel.where_rows(~refused, data, r.final)   # an earlier refusal: the scene stopped there
        refused = refused | r.refused
        ee = np.asarray(jax.vmap(lambda d: sim.ee_pose(view, d))(data))[:, :2, 3]
        end_xy = ee.mean(0)
    success = np.asarray(_multi.task_success(ms, data)) & ~refused
    live_s = time.perf_counter() - t0
    b_ok = np.zeros(K, bool)
    b_ref = steps[0].refused.copy()
    b_s = 0.0
    if baseline:
        t1 = time.perf_counter()
        X0 = jnp.asarray(demo.X_demo_start, jnp.float32)
        T_start = matmul(jnp.asarray(steps[0].T), X0)
        own = jax.vmap(lambda d: sim.ee_pose(ms.scene, d))(data0)
        T_start = jnp.where(jnp.asarray(b_ref)[:, None, None], own, T_start)
        fin = replay(ms.scene, data0, T_start, demo.actions, cfg)
        b_ok = np.asarray(_multi.task_success(ms, fin)) & ~b_ref
        b_s = time.perf_counter() - t1
    return MultiResult(poses=poses, success=success, refused=refused, refused_at=refused_at, steps=steps,
                       baseline_success=b_ok, baseline_refused=b_ref, final=data, live_s=live_s, baseline_s=b_s)
