"""Shared pieces of the align-and-repeat studies (reach, oneshot): scene + demo per object, per-scene records,
the Figure 5.2 style plots, and the matplotlib guard (figures are skipped, with one warning, when matplotlib is
not installed: it is an optional extra, ``pip install arj[plot]``).

Clutter (docs/clutter.md): a study's ``distractors`` is one count or a list of counts (``distractors=[0, 2, 4,
6]``: one row per object and count in one run). Each object gets ONE scene model with the largest count (and
the copy of the target when ``clutter.target_copy``), ONE demo and ONE draw of live poses; each count's row
places that many distractors (``arj.sim.clutter.sample_clutter``, key ``fold_in(object key, 1 + count)``) and
parks the others. A row's key in the results is the object name when there is one count, else
``"<name>+<count>"``; every row has the same keys as without clutter plus ``object``, ``distractors``,
``search`` and ``peak_ratio_mean``."""
from __future__ import annotations

import sys
import time
import zlib
from pathlib import Path

import jax
import numpy as np

from arj import sim
from arj.geometry import cell_centers
from arj.imitation.demo import save_demo
from arj.imitation.live import LiveConfig, LiveResult, align_and_repeat, record_demo
from arj.progress import Progress

__all__ = ["EXPLORERS", "pyplot_or_none", "run_object", "run_rows", "scene_records", "plot_alignment",
           "write_outputs", "reach_measure", "task_measure", "prepare_object", "distractor_counts",
           "check_distractors", "check_video_scenes", "row_label", "VIDEO_HELP", "VIDEO_SCENES_HELP"]

EXPLORERS = ("scan", "guided")  # live.explorer: the scripted scan, or the renderer-guided walk
_warned = False


def pyplot_or_none():
    """``matplotlib.pyplot`` with the Agg backend, or None (one warning per process) when not installed."""
    global _warned
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        if not _warned:
            print("arj: matplotlib is not installed, figures skipped (pip install 'arj[plot]')", file=sys.stderr)
            _warned = True
        return None
    return plt


def _stats(x: np.ndarray) -> tuple[float, float]:
    return (float(np.mean(x)), float(np.std(x))) if x.size else (float("nan"), float("nan"))


def reach_measure(r: LiveResult) -> dict:
    """Table 5.1's numbers of one object: mean and std of the reach errors (mm, deg) over the scenes that were
    not refused (NaN when all were)."""
    acted = ~r.refused
    pm, ps = _stats(r.pos_err_mm[acted])
    ym, ys = _stats(r.yaw_err_deg[acted])
    return {"pos_err_mm_mean": pm, "pos_err_mm_std": ps, "yaw_err_deg_mean": ym, "yaw_err_deg_std": ys}


def task_measure(r: LiveResult) -> dict:
    """Table 5.2's numbers of one task: successes, failures (acted, not successful) and the mean alignment
    errors of the scenes that acted (None when none did)."""
    acted = ~r.refused
    return {"successes": int(np.sum(r.success)), "failures": int(np.sum(acted & ~r.success)),
            "align_pos_err_mm_mean": float(np.mean(r.align_pos_err_mm[acted])) if acted.any() else None,
            "align_yaw_err_deg_mean": float(np.mean(r.align_yaw_err_deg[acted])) if acted.any() else None}


def distractor_counts(distractors) -> tuple:
    """A study's ``distractors`` (an int or a tuple of ints) as a tuple of counts."""
    return tuple(distractors) if isinstance(distractors, tuple) else (int(distractors),)


def check_distractors(distractors, key: str = "distractors"):
    """``ConfigError`` naming ``key`` unless ``distractors`` is a count or a non-empty list of distinct counts
    (each 0..``arj.sim.clutter.MAX_DISTRACTORS``; ranges are checked by the config field)."""
    from arj.config import ConfigError

    counts = distractor_counts(distractors)
    if not counts or len(set(counts)) != len(counts):
        raise ConfigError(f"{key}: {list(counts)!r}: expected a count or a non-empty list of distinct counts "
                          "(e.g. [0, 2, 4, 6])")


VIDEO_HELP = ("write OUT/video_<object>.mp4 per row: the first video_scenes live scenes side by side (external "
              "view, wrist depth, h_live) through exploration, move and replay")
VIDEO_SCENES_HELP = "live scenes shown side by side in each video (1..scenes)"


def check_video_scenes(video: bool, video_scenes: int, scenes: int):
    """``ConfigError`` naming ``video_scenes`` when ``video`` is on and ``video_scenes`` is not in 1..``scenes``
    (``video_scenes >= 1`` is also the field's range, checked by the config loader)."""
    from arj.config import ConfigError

    if video and not 1 <= int(video_scenes) <= int(scenes):
        raise ConfigError(f"video_scenes: {video_scenes!r}: expected 1 to scenes={scenes} live scenes in each video")


def row_label(name: str, count: int, counts: tuple) -> str:
    """The results key of object ``name``'s row with ``count`` distractors: the name alone when the study runs
    one count, else ``"<name>+<count>"``."""
    return name if len(counts) == 1 else f"{name}+{count}"


def prepare_object(object_name: str, task: str, cfg: LiveConfig, gripper: sim.GripperConfig, out_dir: Path | None,
                   bar: Progress | None = None, guided=None, sensing=None, distractors: int = 0,
                   target_copy: bool = False, scene=None) -> dict:
    """Build the scene (with ``distractors`` clutter bodies and the copy of the target if ``target_copy``, all
    parked; or use ``scene``, a model built so before: a study running one object several times passes it, so
    its compiled programs are reused), record the demo (saved as ``OUT/demo_<object>.npz``) and, when
    ``guided``, train the renderer. Returns ``{"scene", "demo", "check", "explorer", "renderer_info",
    "demo_s", "walk"}`` (``walk``: None, or ``(renderer, arj.explore.ExploreConfig)`` of the guided walk, for
    the videos of ``arj.experiments._video``)."""
    t0 = time.perf_counter()
    if scene is None:
        scene = sim.make_scene(object_name, gripper=gripper, distractors=distractors, target_copy=target_copy)
    demo, check = record_demo(scene, task, cfg, sensing=sensing)
    if out_dir is not None:
        save_demo(Path(out_dir) / f"demo_{sim.object_label(object_name)}.npz", demo)
    explorer, renderer_info, walk = None, None, None
    if guided is not None:
        from arj.experiments._guided import guided_explorer_for

        ckpt = None if out_dir is None else Path(out_dir) / f"renderer_{sim.object_label(object_name)}.npz"
        show = bar is not None and bar.enabled
        explorer, renderer_info, renderer = guided_explorer_for(demo, guided, ckpt, progress=show,
                                                                with_renderer=True)
        walk = (renderer, guided.explore)
    return {"scene": scene, "demo": demo, "check": check, "explorer": explorer, "renderer_info": renderer_info,
            "demo_s": time.perf_counter() - t0, "walk": walk}


def _live_row(prep: dict, task: str, poses, cfg: LiveConfig, sensing, distractor_poses) -> tuple[LiveResult, dict]:
    t1 = time.perf_counter()
    result = align_and_repeat(prep["scene"], prep["demo"], poses, task, cfg, explorer=prep["explorer"],
                              sensing=sensing, distractor_poses=distractor_poses)
    t2 = time.perf_counter()
    demo = prep["demo"]
    timing = {"demo_s": prep["demo_s"], "live_s": t2 - t1, "align_ms_per_scene": result.align_ms_per_scene,
              "demo_check": prep["check"]._asdict(), "v_demo": int(demo.v_demo),
              "actions": int(demo.actions.shape[0])}
    if prep["renderer_info"] is not None:
        timing["renderer"] = prep["renderer_info"]
    return result, {"timing": timing, "demo": demo, "scene": prep["scene"]}


def run_object(object_name: str, task: str, n_scenes: int, key, cfg: LiveConfig, gripper: sim.GripperConfig,
               yaw_range_deg, out_dir: Path | None, bar: Progress | None = None, guided=None, sensing=None,
               scene=None) -> tuple[LiveResult, dict]:
    """``prepare_object`` (no clutter), then the live poses drawn from ``key`` and ``align_and_repeat`` on all of
    them in one batch. ``guided``: None (explore with the scripted scan) or the study's ``GuidedConfig`` (train
    the renderer on the demo map, saved as ``OUT/renderer_<object>.npz``, and explore with the guided walk).
    ``sensing``: an ``arj.sim.calibration.SensingConfig`` (sensor noise and calibration errors, in the demo and
    the live scenes; scripted scan only) or None. ``scene``: as ``prepare_object``. Returns ``(result,
    extra)``: ``extra["timing"]`` (JSON-ready, with the renderer's training record under ``"renderer"`` when
    guided), ``extra["demo"]``, ``extra["scene"]``."""
    prep = prepare_object(object_name, task, cfg, gripper, out_dir, bar, guided, sensing, scene=scene)
    poses = sim.sample_live_poses(key, n_scenes, object_name, yaw_range_deg=yaw_range_deg)
    out = _live_row(prep, task, poses, cfg, sensing, None)
    if bar is not None:
        bar.update(1, postfix=object_name)
    return out


def run_rows(config, names, task_of, desc: str, out: Path | None, progress: bool, measure, baselines) -> dict:
    """The loop both align-and-repeat studies share: for each object or task name, one scene model and demo
    (``prepare_object``) and one draw of live poses (keys by name, ``split_keys``); then for each count of
    ``config.distractors`` the live phase with that many distractors placed (see the module docstring) and
    one JSON-ready row: the study's own numbers ``measure(result) -> dict``, the fields both studies report
    (refused, scenes, frames used, alignment time, timing, explorer, per-scene records, and the clutter fields
    ``object``, ``distractors``, ``search``, ``peak_ratio_mean``), the Figure 5.2 plot when ``config.figures``,
    and, when ``config.baselines``, for the rows without clutter (0 distractors, no copy of the target),
    ``row["baselines"] = baselines(scene, demo, poses, live_cfg)`` -- the baselines on the same live poses,
    demo and checks as the "Ours" row (they render their own, uncluttered, views). ``config`` is a reach or
    oneshot study config; ``task_of(name)`` the task run on that name. With ``config.video`` (and ``out``),
    each row also gets an MP4 of its first ``config.video_scenes`` live scenes, ``OUT/video_<tag>.mp4``
    (``arj.experiments._video.write_live_video``, tag as the alignment plot's), recorded in ``row["video"]``.
    Returns ``{row label: row}`` (labels: ``row_label``) in the order of ``names``, then counts."""
    keys = split_keys(config.seed, names)
    live = config.live
    guided = config.guided if config.explorer == "guided" else None
    counts = distractor_counts(config.distractors)
    clutter = config.clutter
    if config.baselines and progress and (clutter.target_copy or 0 not in counts):
        print("arj: the baselines run on the rows without clutter only (distractors 0, no target copy): none here",
              file=sys.stderr)
    rows = {}
    with Progress(total=len(names) * len(counts), desc=desc, enabled=progress) as bar:
        for name in names:
            task = task_of(name)
            prep = prepare_object(name, task, live, config.gripper, out, bar, guided, None, max(counts),
                                  clutter.target_copy)
            scene = prep["scene"]
            poses = sim.sample_live_poses(keys[name], config.scenes, name, yaw_range_deg=config.yaw_range_deg)
            for n in counts:
                clean = n == 0 and not clutter.target_copy
                dp = None
                if scene.info.distractors and not clean:
                    dp = sim.sample_clutter(jax.random.fold_in(keys[name], 1 + n), scene, poses, n,
                                            copy=clutter.target_copy, clearance=clutter.clearance,
                                            touching=clutter.touching, tries=clutter.tries)
                r, extra = _live_row(prep, task, poses, live, None, dp)
                bar.update(1, postfix=row_label(name, n, counts))
                label = row_label(name, n, counts)
                placed = np.zeros(len(poses), int) if dp is None else np.asarray(~sim.is_parked(dp)).sum(1)
                rows[label] = {**measure(r), "refused": int(r.refused.sum()), "scenes": int(r.poses.shape[0]),
                               "frames_used_mean": float(np.mean(r.frames_used)),
                               "align_ms_per_scene": r.align_ms_per_scene, **extra["timing"],
                               "explorer": config.explorer, "object": name, "distractors": int(n),
                               "target_copy": bool(clutter.target_copy), "search": r.search,
                               "peak_ratio_mean": float(np.mean(r.peak_ratio)),
                               "per_scene": scene_records(r, placed)}
                tag = sim.object_label(name) + ("" if len(counts) == 1 else f"_{n}d")
                if out is not None and config.figures:
                    plot_alignment(out / f"alignment_{tag}.png", label, extra["demo"], r, 0)
                if out is not None and config.video:
                    from arj.experiments._video import video_scene_indices, write_live_video

                    rows[label]["video"] = write_live_video(
                        out / f"video_{tag}.mp4", scene, extra["demo"], r, task, live,
                        video_scene_indices(config.video_scenes, config.scenes), distractor_poses=dp,
                        walk=prep["walk"], progress=progress, desc=f"video {label}")
                if config.baselines and clean:
                    rows[label]["baselines"] = baselines(scene, extra["demo"], r.poses, live)
    return rows


def scene_records(r: LiveResult, placed=None) -> list[dict]:
    """One JSON-ready dict per live scene (``placed``: int[K] distractors on the table per scene, or None)."""
    out = []
    for k in range(r.poses.shape[0]):
        x, y, yaw = (float(v) for v in r.poses[k])
        out.append({"scene": k, "x": x, "y": y, "yaw_deg": float(np.degrees(yaw)), "refused": bool(r.refused[k]),
                    "success": bool(r.success[k]), "pos_err_mm": float(r.pos_err_mm[k]),
                    "yaw_err_deg": float(r.yaw_err_deg[k]), "align_pos_err_mm": float(r.align_pos_err_mm[k]),
                    "align_yaw_err_deg": float(r.align_yaw_err_deg[k]), "frames_used": int(r.frames_used[k]),
                    "v_live": int(r.v_live[k]), "confidence": float(r.confidence[k]), "score": float(r.score[k]),
                    "dyaw_deg": float(r.dyaw_deg[k]), "looked_again": bool(r.looked_again[k]),
                    "peak_ratio": float(r.peak_ratio[k]),
                    "distractors_placed": 0 if placed is None else int(placed[k])})
    return out


def scatter_moved(ax, T, px, py, every: int, label: str):
    """On the map axes ``ax``: every ``every``-th demo object cell centre (``px``, ``py`` float[N], m) moved by
    the 4 x 4 world alignment ``T`` (red dots: where the alignment puts the demo object in the live map)."""
    qx = T[0, 0] * px + T[0, 1] * py + T[0, 3]
    qy = T[1, 0] * px + T[1, 1] * py + T[1, 3]
    ax.scatter(qx[::every], qy[::every], s=1, c="r", alpha=0.5, label=label)
    ax.legend(fontsize=8, loc="upper right")


def label_map_axes(axes):
    """x / y labels (m) on each map axes of ``axes``."""
    for a in axes:
        a.set_xlabel("x (m)")
        a.set_ylabel("y (m)")


def plot_alignment(path: Path, name: str, demo, r: LiveResult, k: int = 0) -> Path | None:
    """Figure 5.2 for scene ``k``: score against angle, the demo map, the live map, and the demo object's
    outline carried by the estimated ``T`` drawn on the live map."""
    plt = pyplot_or_none()
    if plt is None:
        return None
    spec = demo.spec
    ext = (spec.x_min, spec.x_max, spec.y_min, spec.y_max)
    fig, ax = plt.subplots(1, 3, figsize=(13, 4))
    ax[0].plot(r.angles_deg, r.scores[k], lw=1)
    ax[0].axvline(float(r.dyaw_deg[k]), color="r", ls="--", label=f"estimate {float(r.dyaw_deg[k]):.1f} deg")
    true = float(np.degrees(r.poses[k, 2]))
    ax[0].axvline(true, color="k", ls=":", label=f"true {true:.1f} deg")
    ax[0].set_xlabel("yaw (deg)")
    ax[0].set_ylabel("normalised correlation")
    ax[0].set_title(f"{name}: score vs angle (conf {float(r.confidence[k]):.2f})")
    ax[0].legend(fontsize=8)
    ax[1].imshow(demo.h_demo, origin="lower", extent=ext, cmap="viridis")
    ax[1].set_title("h_demo")
    ax[2].imshow(r.h_live[k], origin="lower", extent=ext, cmap="viridis")
    mask = demo.h_demo > demo.object_threshold
    rows, cols = np.nonzero(mask)
    xc, yc = cell_centers(spec, numpy=True)
    scatter_moved(ax[2], r.T[k], xc[cols], yc[rows], 7, "demo object moved by T")
    ax[2].set_title(f"h_live (scene {k}), dyaw {float(r.dyaw_deg[k]):.1f} deg")
    label_map_axes(ax[1:])
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def split_keys(seed: int, names) -> dict:
    """One PRNG key per name: ``fold_in(PRNGKey(seed), crc32(name))``. A name's key depends on the seed and
    the name only, never on which other names run or their order, so a study run on one object alone draws
    the same live scenes as that object's row of the full run."""
    base = jax.random.PRNGKey(seed)
    return {n: jax.random.fold_in(base, zlib.crc32(str(n).encode()) & 0x7FFFFFFF) for n in names}


def write_outputs(out: Path | None, table_file: str, table: str, results: dict, progress: bool) -> dict:
    """Write ``OUT/<table_file>`` and ``OUT/results.json`` (atomically, when ``out`` is given), print the table
    when ``progress``; returns ``results``."""
    from arj.io import atomic_write_json, atomic_write_text

    if out is not None:
        atomic_write_text(out / table_file, table + "\n")
        atomic_write_json(out / "results.json", results)
    if progress:
        print(table)
    return results
