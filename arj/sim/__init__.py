"""Layer 2 simulation: MJX table-top scenes, batched depth renders, the floating gripper, task checks.

Modules: ``objects`` (MjSpec object builders + metadata), ``scene`` (scene construction, live-scene
sampling), ``gripper`` (gripper model, kinematic pose setter, velocity / pose-target control),
``physics`` (batched stepping helpers), ``clutter`` (distractor objects and their placement), ``multi``
(scenes of several interacting objects for multi-step tasks, ``from arj.sim import multi``), ``tasks``
(success checks), ``scan`` (scripted scan, ground-truth
orthographic render), ``camera`` (batched pure-JAX depth camera).

The first import, ``arj.sim._mjx``, imports MJX without the "Failed to import warp" / "Failed to import
mujoco_warp" lines it prints when the optional Warp backend is not installed (see that module).
"""
from arj.sim import _mjx  # noqa: F401  (first: imports mujoco.mjx quietly)
from arj.sim.objects import (EXTRA_OBJECTS, OBJECT_NAME_HELP, OBJECT_NAMES, REACH_OBJECTS, TASK_OBJECTS,
                             DistractorInfo, ObjectInfo)
from arj.sim.catalog import add_object, is_object_name, object_info, object_label
from arj.sim import mesh_objects  # noqa: F401  (objects from OBJ / STL / PLY files: docs/objects.md)
from arj.sim.gripper import (GripperConfig, GripperInfo, camera_pose, check_action, ee_pose, facing_down, fk, ik,
                             integrate_twists, move_to_pose, rollout, se3_exp, set_gripper_pose, step, step_to_pose)
from arj.sim.scene import (START_HEIGHT, Scene, SceneInfo, default_workspace, heightmap_spec, live_data,
                           make_scene, object_pose, object_T, render_mask, reset, sample_distractor_poses,
                           sample_live_poses, set_distractor_poses, set_object_pose, check_object_names,
                           check_distractor_poses, on_model_device)
from arj.sim.clutter import PARK, ClutterConfig, clutter_kinds, footprint_gap, is_parked, parked_poses, sample_clutter
from arj.sim.tasks import (ReachError, button_depression, button_pressed, drawer_opened, drawer_opening,
                           gripper_closed, mug_lifted,
                           reach_error, reach_reference, task_success)
from arj.sim.scan import (Scan, default_scan_height, default_scan_poses, fuse_scan, ortho_heightmap, render_views,
                          scan, scan_poses)
from arj.sim.camera import DepthRender, render_depth, render_depth_scenes
from arj.sim.physics import (ACTION_ROWS_MULTIPLE, MIN_SCENES, batched_move_to_pose, batched_rollout, batched_step,
                             make_batched_step, model_for, pad_scenes, replay_shapes, with_mjx_model)

__all__ = [
    "OBJECT_NAMES", "REACH_OBJECTS", "TASK_OBJECTS", "DistractorInfo", "ObjectInfo", "add_object", "object_info",
    "EXTRA_OBJECTS", "OBJECT_NAME_HELP", "check_object_names", "is_object_name", "object_label", "mesh_objects",
    "GripperConfig", "GripperInfo", "camera_pose", "check_action", "ee_pose", "facing_down", "fk", "ik",
    "integrate_twists",
    "move_to_pose", "rollout", "se3_exp", "set_gripper_pose", "step", "step_to_pose",
    "START_HEIGHT", "Scene", "SceneInfo", "default_workspace", "heightmap_spec", "live_data", "make_scene",
    "object_pose", "object_T", "render_mask", "reset", "sample_distractor_poses", "sample_live_poses",
    "set_distractor_poses", "set_object_pose",
    "check_distractor_poses", "on_model_device", "PARK", "ClutterConfig", "clutter_kinds", "footprint_gap", "is_parked", "parked_poses",
    "sample_clutter",
    "ReachError", "button_depression", "button_pressed", "drawer_opened", "drawer_opening", "gripper_closed",
    "mug_lifted",
    "reach_error", "reach_reference", "task_success",
    "Scan", "default_scan_height", "default_scan_poses", "fuse_scan", "ortho_heightmap", "render_views", "scan",
    "scan_poses",
    "DepthRender", "render_depth", "render_depth_scenes",
    "ACTION_ROWS_MULTIPLE", "MIN_SCENES", "batched_move_to_pose", "batched_rollout", "batched_step", "make_batched_step", "model_for", "pad_scenes",
    "replay_shapes", "with_mjx_model",
]
