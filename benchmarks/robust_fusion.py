"""Benchmark: max-fusion against robust fusion (``arj.geometry.fuse_heightmap_robust``, with and without per-frame
table levelling, ``arj.geometry.level_camera_poses``) under the D435 model and a constant hand-eye error.

Two parts, every number from this run (docs/sensing.md describes the sensor model):

1. ``fusion``: the default demo scan of each object (36 views, the study's 320 x 180 camera unless ``--width`` /
   ``--height``), fused at ``--pixel`` over a 0.2 m square around the object, against the highest surface of a 7 x 7
   grid of MuJoCo rays per cell (``arj.sim.ortho_heightmap(supersample=7)``, the semantics of max-fusion) and
   against the centre ray of each cell (``supersample=1``, what a per-cell median votes for). Per setting
   (``exact`` depth, ``nominal`` = ``D435Config.nominal()``, ``nominal+hand_eye`` = nominal plus a constant
   ``--hand-eye-mm`` / ``--hand-eye-deg`` error through ``arj.sim.calibration.believed_cam_poses``) and method: the
   object cells (> 5 mm) against the truth's and against max-fusion of exact depth, the fraction of the true
   object cells within 2 mm, the false object cells, and the mean height of the bare table (mm).
2. ``align_and_repeat``: ``record_demo`` + ``align_and_repeat`` (reach, scripted scan explorer) on ``--scenes`` live
   poses per object, per setting and method: refusals, the alignment error of ``T @ X_demo_start`` against the
   truth (mm / deg, all scenes) and the final reach error after the physics replay (Table 5.1's measure, scenes
   not refused). For the hand-eye setting, ``unobservable_mm``: the part of the error no table can show --
   the hand-eye translation seen through the object's turn, ``(I - R) t``, plus the yaw of the calibration
   turning the map about the scan centre, ``w_z x t_object`` -- computed per scene from the drawn error.

Part 2 switches the pipeline's own knobs (``arj.imitation.live.LiveConfig``): "max" = ``fusion="max"`` (as the
reach / oneshot studies ship), "robust" = ``fusion="robust"`` with ``robust_config`` below, "robust+level" = that
and ``level_table=True`` (each frame's believed pose levelled on the table before fusing). Exact depth is not run
with levelling (nothing to level).

Prints one JSON object. Runtime on a 2-core CPU: about 10 min for the mug at the defaults (``--scenes 8``).
"""
from __future__ import annotations

import argparse
import json
import math
import time

import jax
import numpy as np

from arj import geometry as G
from arj import sim
from arj.imitation import live
from arj.sim.calibration import CalibrationConfig, SensingConfig, believed_cam_poses
from arj.sim.scan import SCAN_MAX_DEPTH
from arj.sim.sensor import D435Config, axial_rms, sense_depth

THRESHOLD = G.DEFAULT_OBJECT_THRESHOLD


def settings(args) -> dict:
    cal = CalibrationConfig(hand_eye_mm=args.hand_eye_mm, hand_eye_deg=args.hand_eye_deg)
    out = {"exact": None, "nominal": SensingConfig(d435=D435Config.nominal(), seed=args.seed),
           "nominal+hand_eye": SensingConfig(d435=D435Config.nominal(), calibration=cal, seed=args.seed)}
    if args.per_scene:
        out["nominal+hand_eye_per_scene"] = SensingConfig(
            d435=D435Config.nominal(), calibration=CalibrationConfig(hand_eye_mm=args.hand_eye_mm,
                                                                     hand_eye_deg=args.hand_eye_deg, per_scene=True),
            seed=args.seed)
    return out


def robust_config(scene, sensing) -> G.RobustFusionConfig:
    """The robust settings for this camera: defaults, with the sensor's noise floor when the model is on."""
    noise = 0.0 if sensing is None else float(axial_rms(1.0, scene.info.intrinsics.fx, sensing.d435))
    return G.RobustFusionConfig(noise_at_1m=noise)


# ----------------------------------------------------------------------------------------------------------
# part 1: fusion quality of the demo scan
# ----------------------------------------------------------------------------------------------------------
def fusion_part(scene, args) -> dict:
    spec = G.HeightmapSpec(x_min=-0.1, x_max=0.1, y_min=-0.1, y_max=0.1, pixel_size=args.pixel)
    highest = sim.ortho_heightmap(scene, scene.data0, spec, supersample=7)
    centre = sim.ortho_heightmap(scene, scene.data0, spec, supersample=1)
    frames = sim.scan(scene)
    intr, box = scene.info.intrinsics, scene.info.gripper.gripper_box_array()
    exact_max = G.fuse_heightmap(frames.depth, intr, frames.T_world_cam, spec, gripper_box=box,
                                 max_depth=SCAN_MAX_DEPTH)
    exact_cells = int(np.sum(np.asarray(exact_max.height) > THRESHOLD))
    out = {"spec": [spec.x_min, spec.x_max, spec.y_min, spec.y_max, spec.pixel_size],
           "true_cells_highest": int(np.sum(highest > THRESHOLD)), "true_cells_centre": int(np.sum(centre > THRESHOLD)),
           "exact_max_cells": exact_cells, "settings": {}}
    for name, sensing in settings(args).items():
        if sensing is not None and sensing.calibration.per_scene:
            continue
        depth, T = frames.depth, frames.T_world_cam
        if sensing is not None:
            depth = sense_depth(jax.random.key(args.seed), depth, intr, sensing.d435).depth
            T = believed_cam_poses(T, sensing.calibration, sensing.seed, 0)
        rc = robust_config(scene, sensing)
        T_lev = G.level_camera_poses(depth, intr, T, gripper_box=box, max_depth=SCAN_MAX_DEPTH)
        rows = {}
        for method, h in (
                ("max", G.fuse_heightmap(depth, intr, T, spec, gripper_box=box, max_depth=SCAN_MAX_DEPTH).height),
                ("max+level", G.fuse_heightmap(depth, intr, T_lev, spec, gripper_box=box,
                                               max_depth=SCAN_MAX_DEPTH).height),
                ("robust", G.fuse_heightmap_robust(depth, intr, T, spec, gripper_box=box, max_depth=SCAN_MAX_DEPTH,
                                                   config=rc).height),
                ("robust+level", G.fuse_heightmap_robust(depth, intr, T_lev, spec, gripper_box=box,
                                                         max_depth=SCAN_MAX_DEPTH, config=rc).height)):
            h = np.asarray(h)
            m = h > THRESHOLD
            row = {"object_cells": int(m.sum()), "cells_vs_exact_max": round(float(m.sum() / exact_cells), 4)}
            for tname, t in (("highest", highest), ("centre", centre)):
                tm = t > THRESHOLD
                row[f"within_2mm_{tname}"] = round(float(np.mean(np.abs(h - t)[tm] < 0.002)), 4)
                row[f"false_cells_{tname}"] = int(np.sum(m & ~tm))
            row["table_mean_mm"] = round(float(h[(highest == 0) & (centre == 0)].mean() * 1000), 3)
            rows[method] = row
        out["settings"][name] = rows
    out["fuse_ms_36_frames"] = _fuse_times(frames, intr, box, scene, args)
    return out


def _fuse_times(frames, intr, box, scene, args) -> dict:
    """Wall time (ms, compiled, best of 3) of fusing the 36-frame scan over the live map, max vs robust."""
    spec = live.live_spec(scene, live.LiveConfig(pixel_size=args.pixel))
    rc = G.RobustFusionConfig()
    calls = {"max": lambda: G.fuse_heightmap(frames.depth, intr, frames.T_world_cam, spec, gripper_box=box,
                                             max_depth=SCAN_MAX_DEPTH).height,
             "robust": lambda: G.fuse_heightmap_robust(frames.depth, intr, frames.T_world_cam, spec, gripper_box=box,
                                                       max_depth=SCAN_MAX_DEPTH, config=rc).height,
             "level": lambda: G.level_camera_poses(frames.depth, intr, frames.T_world_cam, gripper_box=box,
                                                   max_depth=SCAN_MAX_DEPTH)}
    out = {}
    for name, f in calls.items():
        jax.block_until_ready(f())
        best = math.inf
        for _ in range(3):
            t0 = time.perf_counter()
            jax.block_until_ready(f())
            best = min(best, time.perf_counter() - t0)
        out[name] = round(best * 1000, 1)
    return out


# ----------------------------------------------------------------------------------------------------------
# part 2: align-and-repeat with the fusion switched
# ----------------------------------------------------------------------------------------------------------
def live_config(method: str, rc: G.RobustFusionConfig, pixel: float) -> live.LiveConfig:
    """The live settings of a method: "max" (as shipped), "robust", "robust+level"."""
    return live.LiveConfig(pixel_size=pixel, fusion="robust" if method.startswith("robust") else "max", robust=rc,
                           level_table=method.endswith("+level"))


def unobservable_mm(scene, poses, sensing) -> list[float]:
    """Per scene, |(I - R) t_h + w_z e_z x t_obj| (mm): what a constant hand-eye error leaves after levelling."""
    T = np.asarray(sim.scan(scene).T_world_cam[:1])
    Tb = np.asarray(believed_cam_poses(T, sensing.calibration, sensing.seed, 0))
    E = np.linalg.inv(T[0].astype(np.float64)) @ Tb[0].astype(np.float64)
    t_w = T[0, :3, :3] @ E[:3, 3]
    w_c = np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]]) / 2
    w_z = float((T[0, :3, :3] @ w_c)[2])
    out = []
    for x, y, yaw in np.asarray(poses, np.float64):
        R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        e = (np.eye(2) - R) @ t_w[:2] + w_z * np.array([-y, x])
        out.append(round(float(np.linalg.norm(e) * 1000), 3))
    return out


def _stats(x) -> dict:
    x = np.asarray(x, np.float64)
    if not x.size:
        return {"mean": None, "max": None}
    return {"mean": round(float(x.mean()), 3), "max": round(float(x.max()), 3)}


def align_part(scene, name: str, args) -> dict:
    poses = np.asarray(sim.sample_live_poses(jax.random.PRNGKey(args.pose_seed), args.scenes, name))
    out = {"poses": np.round(poses, 4).tolist(), "settings": {}}
    for sname, sensing in settings(args).items():
        rows = {}
        for method in ("max", "robust") + (("robust+level",) if sensing is not None else ()):
            cfg = live_config(method, robust_config(scene, sensing), args.pixel)
            t0 = time.perf_counter()
            demo, _ = live.record_demo(scene, "reach", cfg, sensing=sensing)
            r = live.align_and_repeat(scene, demo, poses, "reach", cfg, sensing=sensing)
            live.clear_exploration_programs()
            ok = ~r.refused
            rows[method] = {"refused": int(r.refused.sum()), "scenes": int(len(poses)), "v_demo": int(demo.v_demo),
                            "align_pos_err_mm": _stats(r.align_pos_err_mm),
                            "align_yaw_err_deg": _stats(r.align_yaw_err_deg),
                            "pos_err_mm_mean": _stats(r.pos_err_mm[ok])["mean"],
                            "yaw_err_deg_mean": _stats(r.yaw_err_deg[ok])["mean"],
                            "align_pos_err_mm_per_scene": np.round(r.align_pos_err_mm, 3).tolist(),
                            "confidence_mean": round(float(np.mean(r.confidence)), 3),
                            "frames_used_mean": round(float(np.mean(r.frames_used)), 2),
                            "seconds": round(time.perf_counter() - t0, 1)}
        if sensing is not None and not sensing.calibration.exact and not sensing.calibration.per_scene:
            rows["unobservable_mm"] = unobservable_mm(scene, poses, sensing)
        out["settings"][sname] = rows
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--objects", default="mug", help="comma-separated reach objects (default mug)")
    p.add_argument("--scenes", type=int, default=8, help="live scenes per object")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=180)
    p.add_argument("--pixel", type=float, default=0.002, help="heightmap cell (m)")
    p.add_argument("--seed", type=int, default=0, help="the robot's seed: sensor noise and hand-eye error direction")
    p.add_argument("--pose-seed", type=int, default=3, help="PRNG key of the live poses")
    p.add_argument("--hand-eye-mm", type=float, default=2.0)
    p.add_argument("--hand-eye-deg", type=float, default=1.0)
    p.add_argument("--per-scene", action="store_true", help="also the hand-eye error re-drawn per scene")
    p.add_argument("--skip-align", action="store_true", help="part 1 only")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    result = {"benchmark": "robust_fusion", "camera": [args.width, args.height], "pixel_size_m": args.pixel,
              "seed": args.seed, "hand_eye": [args.hand_eye_mm, args.hand_eye_deg], "backend": jax.default_backend(),
              "robust_config": {k: getattr(G.RobustFusionConfig(), k)
                                for k in G.RobustFusionConfig.__dataclass_fields__}, "objects": {}}
    for name in args.objects.split(","):
        scene = sim.make_scene(name, gripper=sim.GripperConfig(width=args.width, height=args.height))
        entry = {"fusion": fusion_part(scene, args)}
        if not args.skip_align:
            entry["align_and_repeat"] = align_part(scene, name, args)
        result["objects"][name] = entry
    result["seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
