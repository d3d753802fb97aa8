"""Layer 3: scripted experts standing in for kinesthetic teaching.

An expert knows the object's TRUE pose in the demo scene and produces the interaction pi_inter of the thesis
(Section 5.1.1): end-effector-frame velocities plus a gripper command at the control period. Only these
velocities reach the live phase, never the pose.

An expert is a list of ``Segment`` goals (TCP pose, gripper command, duration); ``segments_to_actions``
turns it into actions by interpolating the pose along each segment (position on a straight line, rotation on
the geodesic, a smooth-step time profile that starts and ends at rest) and differentiating consecutive poses
into the body twist ``se3_log(T_k^-1 T_k+1) / dt``. The gripper's controller integrates exactly that twist
(``arj.sim.gripper.step``), so replaying the actions from the start pose retraces the path.

Interactions (frames and parameters from ``arj.sim.objects``; TCP is 2.5 cm above the finger tips):

* ``reach``: from the start pose to the object's reference pose (frame ``reach``), then rest.
* ``button``: close the gripper, go above the button, lower the closed finger tips onto the cap and push
  ``press_depth`` (12 mm of the 15 mm travel) down, hold.
* ``mug``: open, above the handle, down to the grasp frame, squeeze, lift ``lift`` (12 cm), hold.
* ``drawer``: open, above the bottom drawer's handle, down to it, squeeze, pull ``pull`` (20 cm) along
  the drawer's axis, hold.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from arj.geometry import se3_exp, se3_log

__all__ = ["Segment", "segments_to_actions", "expert_segments", "expert_actions", "EXPERT_TASKS", "ExpertConfig",
           "MULTI_EXPERT_TASKS", "multi_expert_plan", "multi_expert_actions"]

EXPERT_TASKS = ("reach", "button", "mug", "drawer")


class Segment(NamedTuple):
    """Move the TCP to ``T_goal`` float[4, 4] (world) with gripper command ``g`` in [0, 1] over ``duration_s``
    seconds (``None``: from the distance at ``ExpertConfig``'s speeds)."""

    T_goal: np.ndarray
    g: float
    duration_s: float | None = None


class ExpertConfig(NamedTuple):
    """Speeds (m/s, rad/s), the minimum segment time (s) and task distances (m)."""

    v_max: float = 0.15
    w_max: float = 0.8
    min_duration_s: float = 0.5
    squeeze_s: float = 0.5
    hold_s: float = 0.5
    travel_clearance: float = 0.10
    press_depth: float = 0.012
    lift: float = 0.12
    pull: float = 0.20


def _rot_angle(R):
    return math.acos(max(-1.0, min(1.0, (np.trace(R) - 1.0) / 2.0)))


def _duration(T_a, T_b, cfg: ExpertConfig) -> float:
    dist = float(np.linalg.norm(T_b[:3, 3] - T_a[:3, 3]))
    ang = _rot_angle(T_a[:3, :3].T @ T_b[:3, :3])
    # smooth-step peaks at 1.5x the mean speed
    return max(cfg.min_duration_s, 1.5 * dist / cfg.v_max, 1.5 * ang / cfg.w_max)


_LOG_ROWS = 256   # se3_log runs on whole blocks of this many poses


def _batched_log(T) -> np.ndarray:
    """float64[n, 6] ``se3_log`` of the poses ``T`` float[n, 4, 4], computed on ``T`` padded with identities to a
    multiple of ``_LOG_ROWS`` rows: the same values (each row is computed on its own), and segments of any length
    share one set of eager JAX ops instead of compiling them for every new n."""
    n = T.shape[0]
    pad = np.broadcast_to(np.eye(4), (-n % _LOG_ROWS, 4, 4))
    return np.asarray(se3_log(np.concatenate([T, pad])), np.float64)[:n]


def segments_to_actions(T_start, segments, control_dt: float, cfg: ExpertConfig = ExpertConfig()) -> np.ndarray:
    """float32[T, 7] actions ``[v (m/s), w (rad/s), g]`` in the EE frame that drive the TCP from ``T_start``
    float[4, 4] through ``segments``, one row per control period ``control_dt`` (s)."""
    if not (control_dt > 0):
        raise ValueError(f"control_dt={control_dt!r}: expected a positive period in seconds")
    T = np.asarray(T_start, np.float64)
    rows = []
    for k, seg in enumerate(segments):
        Tg = np.asarray(seg.T_goal, np.float64)
        if Tg.shape != (4, 4) or not np.all(np.isfinite(Tg)):
            raise ValueError(f"segments[{k}].T_goal: expected a finite 4x4 pose")
        if not 0.0 <= seg.g <= 1.0:
            raise ValueError(f"segments[{k}].g={seg.g!r}: expected a gripper command in [0, 1]")
        dur = seg.duration_s if seg.duration_s is not None else _duration(T, Tg, cfg)
        n = max(1, int(round(dur / control_dt)))
        rel = np.asarray(se3_log(np.linalg.inv(T) @ Tg), np.float64)  # full relative twist (body frame)
        # rotation on the geodesic, position on the straight line, both with the same smooth-step profile
        s = np.arange(n + 1) / n
        s = s * s * (3.0 - 2.0 * s)
        poses = []
        for sk in s:
            P = np.asarray(se3_exp(np.concatenate([np.zeros(3), sk * rel[3:]])), np.float64)
            P = T @ P
            P[:3, 3] = (1.0 - sk) * T[:3, 3] + sk * Tg[:3, 3]
            poses.append(P)
        poses = np.stack(poses)
        inc = np.linalg.inv(poses[:-1]) @ poses[1:]
        xi = _batched_log(inc) / control_dt
        rows.append(np.concatenate([xi, np.full((n, 1), seg.g)], axis=1))
        T = poses[-1]
    return np.concatenate(rows, 0).astype(np.float32) if rows else np.zeros((0, 7), np.float32)


def _at(T_world_obj, obj, frame, dz=0.0):
    T = np.asarray(T_world_obj, np.float64) @ obj.ee_pose(frame)
    T = T.copy()
    T[2, 3] += dz
    return T


def _above(T, z):
    T = T.copy()
    T[2, 3] = z
    return T


def expert_segments(task: str, object_info, tip_offset: float, T_world_obj, T_start,
                    cfg: ExpertConfig = ExpertConfig()) -> list[Segment]:
    """The scripted interaction of ``task`` for an object (``arj.sim.objects.ObjectInfo``) at the TRUE pose
    ``T_world_obj`` float[4, 4], starting at TCP pose ``T_start``. ``tip_offset``: finger tips below the TCP
    along the approach axis (m)."""
    from arj.sim.catalog import task_of  # the bundled mesh mug "arj:mug" runs the mug task

    task = task if task in EXPERT_TASKS else (task_of(task) or task)
    if task not in EXPERT_TASKS:
        raise ValueError(f"task={task!r}: expected one of {EXPERT_TASKS}")
    obj = object_info
    hold = lambda T, g: Segment(T, g, cfg.hold_s)  # noqa: E731
    if task == "reach":
        T_ref = _at(T_world_obj, obj, "reach")
        return [Segment(T_ref, 0.0), hold(T_ref, 0.0)]
    travel_z = obj.height + cfg.travel_clearance + tip_offset
    if task == "button":
        if obj.name != "button":
            raise ValueError(f"task 'button' needs the button object, got {obj.name!r}")
        touch = _at(T_world_obj, obj, "press", dz=tip_offset + 0.002)
        pushed = _at(T_world_obj, obj, "press", dz=tip_offset - cfg.press_depth)
        return [Segment(T_start, 1.0, cfg.squeeze_s), Segment(_above(touch, travel_z), 1.0), Segment(touch, 1.0),
                Segment(pushed, 1.0), hold(pushed, 1.0)]
    if task == "mug":
        if task_of(obj.name) != "mug":
            raise ValueError(f"task 'mug' needs the mug object, got {obj.name!r}")
        grasp = _at(T_world_obj, obj, "grasp")
        lifted = grasp.copy()
        lifted[2, 3] += cfg.lift
        return [Segment(_above(grasp, travel_z), 0.0), Segment(grasp, 0.0), Segment(grasp, 1.0, cfg.squeeze_s),
                Segment(lifted, 1.0), hold(lifted, 1.0)]
    if obj.name != "drawer":
        raise ValueError(f"task 'drawer' needs the drawer object, got {obj.name!r}")
    grasp = _at(T_world_obj, obj, "handle0")
    axis_obj = np.array([obj.param("pull_axis_x"), obj.param("pull_axis_y"), 0.0])
    axis = np.asarray(T_world_obj, np.float64)[:3, :3] @ axis_obj
    pulled = grasp.copy()
    pulled[:3, 3] += cfg.pull * axis
    return [Segment(_above(grasp, travel_z), 0.0), Segment(grasp, 0.0), Segment(grasp, 1.0, cfg.squeeze_s),
            Segment(pulled, 1.0), hold(pulled, 1.0)]


def expert_actions(task: str, object_info, tip_offset: float, T_world_obj, T_start, control_dt: float,
                   cfg: ExpertConfig = ExpertConfig()) -> np.ndarray:
    """float32[T, 7] EE-frame actions of ``task`` (see ``expert_segments``) at period ``control_dt`` (s)."""
    return segments_to_actions(T_start, expert_segments(task, object_info, tip_offset, T_world_obj, T_start, cfg),
                               control_dt, cfg)


MULTI_EXPERT_TASKS = ("mug_coaster", "drawer_button")
PLACE_DROP = 0.003   # m: the mug is let go this far above the coaster's mat


def _lift(T, dz):
    T = np.array(T, np.float64, copy=True)
    T[2, 3] += dz
    return T


def multi_expert_plan(task: str, infos: dict, T_world_obj: dict, tip_offset: float, T_start,
                      cfg: ExpertConfig = ExpertConfig()) -> list:
    """The scripted interaction of multi-step task ``task`` (``MULTI_EXPERT_TASKS``; ``arj.sim.multi``) as a list
    of ``(object name, X_start float64[4, 4], [Segment, ...])`` per step, for objects ``infos`` (name ->
    ``ObjectInfo``) at the TRUE poses ``T_world_obj`` (name -> float[4, 4]), starting at TCP pose ``T_start``.
    Step k's goals start at its ``X_start``; the demonstrator's transit from the end of step k - 1 to ``X_start``
    of step k is the straight move ``segments_to_actions`` makes towards it (step 0 starts at ``T_start``):

    * ``mug_coaster``: (mug) the ``mug`` expert: over the handle, down, squeeze, lift 12 cm; (coaster) from above
      the spot where the mug's centre is over the mat's centre at the carry height: settle, lower the mug to
      ``PLACE_DROP`` above the mat, open, rise 10 cm, hold.
    * ``drawer_button``: (drawer) the ``drawer`` expert (pull the bottom drawer 20 cm), then open and rise to the
      travel height above the cabinet; (button) from above the button's cap at that height: close, down onto
      the cap, push, hold."""
    if task not in MULTI_EXPERT_TASKS:
        raise ValueError(f"task={task!r}: expected one of {MULTI_EXPERT_TASKS}")
    T_start = np.asarray(T_start, np.float64)
    hold = lambda T, g: Segment(T, g, cfg.hold_s)  # noqa: E731
    if task == "mug_coaster":
        mug, coaster = infos["mug"], infos["coaster"]
        s1 = expert_segments("mug", mug, tip_offset, T_world_obj["mug"], T_start, cfg)
        carry_z = float(s1[-1].T_goal[2, 3])
        T_mug = np.asarray(T_world_obj["coaster"], np.float64) @ coaster.ee_pose("place") @ np.diag([1.0, -1, -1, 1])
        T_mug = _lift(T_mug, PLACE_DROP)                      # the mug's frame over the mat (z up, yaw of the mat)
        put = T_mug @ mug.ee_pose("grasp")
        X2 = _above(put, carry_z)
        s2 = [hold(X2, 1.0), Segment(put, 1.0), Segment(put, 0.0, cfg.squeeze_s), Segment(_lift(put, 0.10), 0.0),
              hold(_lift(put, 0.10), 0.0)]
        return [("mug", T_start, s1), ("coaster", X2, s2)]
    drawer, button = infos["drawer"], infos["button"]
    s1 = expert_segments("drawer", drawer, tip_offset, T_world_obj["drawer"], T_start, cfg)
    pulled = s1[-1].T_goal
    travel = drawer.height + cfg.travel_clearance + tip_offset
    s1 = s1 + [Segment(pulled, 0.0, cfg.squeeze_s), Segment(_above(pulled, travel), 0.0)]
    Tb = np.asarray(T_world_obj["button"], np.float64)
    touch = _at(Tb, button, "press", dz=tip_offset + 0.002)
    pushed = _at(Tb, button, "press", dz=tip_offset - cfg.press_depth)
    X2 = _above(touch, travel)
    s2 = [Segment(X2, 1.0, cfg.squeeze_s), Segment(touch, 1.0), Segment(pushed, 1.0), hold(pushed, 1.0)]
    return [("drawer", T_start, s1), ("button", X2, s2)]


def multi_expert_actions(plan: list, control_dt: float, cfg: ExpertConfig = ExpertConfig()):
    """The whole action stream of a ``multi_expert_plan``: ``(actions float32[T, 7], begins [S], steps [S])``
    with step k's rows ``actions[begins[k]:begins[k] + steps[k]]``; the rows in between are the transits (a
    straight move, gripper command of the step that ends, to the next step's ``X_start``)."""
    rows, begins, steps = [], [], []
    T = np.asarray(plan[0][1], np.float64)
    n = 0
    for k, (_, X, goals) in enumerate(plan):
        if k > 0:
            g = float(plan[k - 1][2][-1].g)
            tr = segments_to_actions(T, [Segment(np.asarray(X, np.float64), g)], control_dt, cfg)
            rows.append(tr)
            n += tr.shape[0]
        a = segments_to_actions(np.asarray(X, np.float64), goals, control_dt, cfg)
        begins.append(n)
        steps.append(a.shape[0])
        rows.append(a)
        n += a.shape[0]
        T = np.asarray(goals[-1].T_goal, np.float64)
    return np.concatenate(rows, 0).astype(np.float32), begins, steps
