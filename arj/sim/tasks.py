"""Task success checks on the simulator state (pure functions of ``mjx.Data`` + the scene; vmappable).

Criteria (thesis 5.2.2, 5.2.4; docs/simulation.md):

* reach (mug, camera, kettle, shoe): the TCP pose against the object's reference pose
  ``T_world_obj @ T_obj_ee("reach")`` computed from the TRUE object pose in ``data``: position error
  (Euclidean, mm) and yaw error (absolute angle between the finger-opening axes projected on the table,
  deg, wrapped to [0, 180]).
* button: the press joint depressed by more than ``press_threshold`` (8 mm of its 15 mm travel) while
  the gripper is closed (finger command g > 0.5 and both fingers within 5 mm of closed).
* mug: the mug's base (its root frame, at the bottom) more than ``lift_height`` (5 cm) above the table.
* drawer: the bottom drawer's slide opened by more than ``open_threshold`` (15 cm).
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from arj.geometry import matmul, wrap_angle, yaw_of
from arj.sim import gripper as _gr
from arj.sim import scene as _sc

__all__ = ["ReachError", "reach_reference", "reach_error", "button_pressed", "gripper_closed", "mug_lifted",
           "drawer_opening", "drawer_opened", "button_depression", "task_success", "TASKS"]

TASKS = ("button", "mug", "drawer")


class ReachError(NamedTuple):
    """Reach error: ``pos_err_mm`` (float32, Euclidean TCP position error in mm) and ``yaw_err_deg``
    (float32, absolute yaw error in degrees, in [0, 180])."""

    pos_err_mm: object
    yaw_err_deg: object


def reach_reference(scene, data, frame: str = "reach"):
    """float32[4, 4] reference ``T_world_ee`` of interaction ``frame`` for the object as posed in ``data``."""
    return matmul(_sc.object_T(scene, data), jnp.asarray(scene.info.object.ee_pose(frame), jnp.float32))


def reach_error(scene, data, T_world_ee=None, frame: str = "reach") -> ReachError:
    """Error of the gripper pose (``T_world_ee`` float[4, 4], default the TCP pose in ``data``) against the
    reference pose of ``frame``. Returns ``ReachError`` (mm, deg)."""
    T = _gr.ee_pose(scene, data) if T_world_ee is None else jnp.asarray(T_world_ee, jnp.float32)
    R = reach_reference(scene, data, frame)
    pos = jnp.linalg.norm(T[..., :3, 3] - R[:3, 3], axis=-1) * 1000.0
    d = wrap_angle(yaw_of(T) - yaw_of(R))
    return ReachError(pos, jnp.degrees(jnp.abs(d)))


def _require(scene, name):
    from arj.sim.catalog import task_of  # a bundled stand-in (arj:mug) is its task object

    if task_of(scene.info.object.name) != name:
        raise ValueError(f"scene object {scene.info.object.name!r}: this check needs a {name!r} scene")


def gripper_closed(scene, data, tol: float = 0.005):
    """bool: finger command closed (g > 0.5, read from the finger targets) and both fingers within ``tol``
    m of fully closed."""
    ids, gi = scene.info.ids, scene.info.gripper
    target = data.ctrl[np.asarray(ids.finger_act)]
    mid = 0.5 * (gi.finger_open + gi.finger_closed)
    q = data.qpos[np.asarray(ids.finger_qpos)]
    return jnp.all(target < mid) & jnp.all(q < tol)


def button_depression(scene, data):
    """float32: how far the button cap is pushed in (m, >= 0 when pressed)."""
    _require(scene, "button")
    return -data.qpos[scene.info.ids.obj_joint_qpos[0]]


def button_pressed(scene, data):
    """bool: button depressed past ``press_threshold`` with the gripper closed."""
    thr = scene.info.object.param("press_threshold")
    return (button_depression(scene, data) > thr) & gripper_closed(scene, data)


def mug_lifted(scene, data, height: float | None = None):
    """bool: the mug's base is more than ``height`` m (default ``lift_height`` = 0.05) above the table."""
    _require(scene, "mug")
    h = scene.info.object.param("lift_height") if height is None else float(height)
    return _sc.object_T(scene, data)[2, 3] > h


def drawer_opening(scene, data, drawer: int = 0):
    """float32: opening (m) of drawer ``drawer`` (0 bottom, 1 middle, 2 top)."""
    _require(scene, "drawer")
    if drawer not in (0, 1, 2):
        raise ValueError(f"drawer={drawer!r}: expected 0 (bottom), 1 (middle) or 2 (top)")
    return data.qpos[scene.info.ids.obj_joint_qpos[drawer]]


def drawer_opened(scene, data, drawer: int = 0, threshold: float | None = None):
    """bool: drawer ``drawer`` (default the bottom one) opened by more than ``threshold`` m (default
    ``open_threshold`` = 0.15)."""
    thr = scene.info.object.param("open_threshold") if threshold is None else float(threshold)
    return drawer_opening(scene, data, drawer) > thr


def task_success(scene, data):
    """bool: the success criterion of the scene's task (``TASKS``: button, mug, drawer)."""
    from arj.sim.catalog import task_of

    name = task_of(scene.info.object.name) or scene.info.object.name
    if name == "button":
        return button_pressed(scene, data)
    if name == "mug":
        return mug_lifted(scene, data)
    if name == "drawer":
        return drawer_opened(scene, data)
    raise ValueError(f"scene object {name!r}: expected a task scene, one of {TASKS} (reach objects: reach_error)")
