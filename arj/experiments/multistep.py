"""Multi-step tasks from one demonstration (issue 23; docs/multistep.md): ``arj run multistep``.

Per task (``arj.sim.multi.MULTI_TASKS``: ``mug_coaster`` -- pick the mug up, put it down on the coaster;
``drawer_button`` -- open the drawer, then press the button) one scene model, one multi-step demo (objects at
their demo poses; ``arj.imitation.segments.record_multi_demo``, saved as ``OUT/demo_<task>.npz``, arj.demo v2)
and ``scenes`` live scenes with every object placed independently (``arj.sim.multi.sample_multi_poses``, key
``fold_in(PRNGKey(seed), crc32(task))``). Two methods on the same scenes:

* ``ours`` (the study's row): each step aligned to its own object in the map re-fused after the previous step,
  then replayed (``align_and_repeat_steps``);
* ``single_alignment`` (the baseline, ``baselines``): one alignment at the start (step 0's object), the whole
  demo replayed -- what a single-step pipeline does.

``results.json``: per task the oneshot study's keys for ours (``successes``, ``failures``, ``refused``,
``scenes``), ``per_step`` (refused, alignment errors, scores per step), ``per_scene``, timings, and
``baselines.single_alignment`` with the same keys; ``table_multistep.txt`` the table; ``alignment_<task>.png``
one live scene's maps and alignments per step.
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from arj import sim
from arj.config import field, to_dict
from arj.experiments._alignrepeat import label_map_axes, pyplot_or_none, scatter_moved, split_keys, write_outputs
from arj.experiments._main import prepare_out_dir
from arj.geometry import cell_centers
from arj.imitation.demo import save_demo
from arj.imitation.live import LiveConfig
from arj.imitation.segments import align_and_repeat_steps, record_multi_demo
from arj.progress import Progress
from arj.sim import multi

__all__ = ["MultistepConfig", "run", "format_table", "plot_steps", "BASELINES"]

BASELINES = ("single_alignment",)
ROW_LABELS = {"single_alignment": "one alignment"}


@dataclasses.dataclass(frozen=True)
class MultistepConfig:
    """The multi-step study."""

    tasks: tuple[str, ...] = field(("mug_coaster", "drawer_button"), choices=tuple(multi.MULTI_TASKS),
                                   help="multi-step tasks (arj.sim.multi.MULTI_TASKS)")
    scenes: int = field(20, ge=1, help="live scenes per task, every object placed independently")
    seed: int = field(0, ge=0)
    yaw_range_deg: tuple[float, float] = (-45.0, 45.0)
    figures: bool = True
    baselines: tuple[str, ...] = field(BASELINES, choices=BASELINES, help="single_alignment: one alignment at the "
                                       "start, the whole demo replayed")
    placement: multi.MultiPlacementConfig = multi.MultiPlacementConfig()
    live: LiveConfig = LiveConfig(pixel_size=0.004, move_steps=100, search="map")
    gripper: sim.GripperConfig = sim.GripperConfig(width=160, height=90)

    def __post_init__(self):
        from arj.config import ConfigError

        if self.live.search == "window":
            raise ConfigError("live.search: 'window': expected 'map' or 'auto' (each step searches its object's "
                              "template over the whole map)")


def _counts(success, refused) -> dict:
    return {"successes": int(np.sum(success)), "failures": int(np.sum(~refused & ~success)),
            "refused": int(np.sum(refused)), "scenes": int(len(success))}


def format_table(per_task: dict) -> str:
    """S-F (refused) per task, one line per method measured in this run."""
    names = list(per_task)
    lines = ["Task                " + "".join(f"{n:>16s}" for n in names), "                    S-F (refused)"]

    def cell(t):
        return "" if t is None else "{}-{} ({})".format(t["successes"], t["failures"], t["refused"])

    lines.append(f"{'Ours (per step)':<20s}" + "".join(f"{cell(t):>16s}" for t in per_task.values()))
    rows = []
    for t in per_task.values():
        rows += [r for r in t.get("baselines", {}) if r not in rows]
    for r in rows:
        lines.append(f"{ROW_LABELS[r]:<20s}" + "".join(f"{cell(t.get('baselines', {}).get(r)):>16s}"
                                                       for t in per_task.values()))
    return "\n".join(lines)


def plot_steps(path: Path, name: str, demo, res, k: int = 0) -> Path | None:
    """Figure 5.2 per step for live scene ``k``: one row per step -- score against angle, the step's demo map with
    its object's mask, the live map before the step with that object carried by the estimated ``T``."""
    plt = pyplot_or_none()
    if plt is None:
        return None
    spec = demo.spec
    ext = (spec.x_min, spec.x_max, spec.y_min, spec.y_max)
    S = len(demo.segments)
    fig, ax = plt.subplots(S, 3, figsize=(13, 4 * S), squeeze=False)
    xc, yc = cell_centers(spec, numpy=True)
    for s, (sg, r) in enumerate(zip(demo.segments, res.steps)):
        a = ax[s]
        a[0].plot(r.angles_deg, r.scores[k], lw=1)
        a[0].axvline(float(r.dyaw_deg[k]), color="r", ls="--", label=f"estimate {float(r.dyaw_deg[k]):.1f} deg")
        true = float(np.degrees(r.poses[k, 2]))
        a[0].axvline(true, color="k", ls=":", label=f"true {true:.1f} deg")
        a[0].set_xlabel("yaw (deg)")
        a[0].set_ylabel("normalised correlation")
        state = "REFUSED" if r.refused[k] else f"{float(r.align_pos_err_mm[k]):.1f} mm, {float(r.align_yaw_err_deg[k]):.2f} deg"
        a[0].set_title(f"{name} step {s} ({sg.object}): {state}")
        a[0].legend(fontsize=8)
        a[1].imshow(sg.h_demo, origin="lower", extent=ext, cmap="viridis")
        rows, cols = np.nonzero(sg.mask)
        a[1].scatter(xc[cols][::5], yc[rows][::5], s=1, c="w", alpha=0.4)
        a[1].set_title(f"h_demo before step {s}, {sg.object} mask (white)")
        a[2].imshow(r.h_live[k], origin="lower", extent=ext, cmap="viridis")
        scatter_moved(a[2], r.T[k], xc[cols], yc[rows], 5, f"demo {sg.object} moved by T")
        a[2].set_title(f"h_live before step {s} (scene {k})")
        label_map_axes(a[1:])
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _per_scene(res) -> list:
    out = []
    for k in range(res.poses.shape[0]):
        out.append({"scene": k, "poses": [[float(v) for v in p] for p in res.poses[k]],
                    "success": bool(res.success[k]), "refused": bool(res.refused[k]),
                    "refused_at_step": int(res.refused_at[k]),
                    "baseline_success": bool(res.baseline_success[k]),
                    "align_pos_err_mm": [float(r.align_pos_err_mm[k]) for r in res.steps],
                    "align_yaw_err_deg": [float(r.align_yaw_err_deg[k]) for r in res.steps],
                    "score": [float(r.score[k]) for r in res.steps],
                    "peak_ratio": [float(r.peak_ratio[k]) for r in res.steps]})
    return out


def _per_step(demo, res) -> list:
    out = []
    for sg, r in zip(demo.segments, res.steps):
        acted = ~r.refused
        out.append({"object": sg.object, "refused": int(r.refused.sum()),
                    "align_pos_err_mm_mean": float(np.mean(r.align_pos_err_mm[acted])) if acted.any() else None,
                    "align_yaw_err_deg_mean": float(np.mean(r.align_yaw_err_deg[acted])) if acted.any() else None,
                    "score_min": float(np.min(r.score)), "peak_ratio_max": float(np.max(r.peak_ratio)),
                    "align_ms_per_scene": float(r.align_ms_per_scene), "action_rows": int(sg.steps)})
    return out


def run(config: MultistepConfig, out_dir: str | Path | None = None, progress: bool = True) -> dict:
    """Run the multi-step study; returns (and writes to ``out_dir``) the results dict."""
    out = prepare_out_dir(config, out_dir)
    keys = split_keys(config.seed, config.tasks)
    per_task = {}
    with Progress(total=len(config.tasks), desc="multistep", enabled=progress) as bar:
        for name in config.tasks:
            t0 = time.perf_counter()
            ms = multi.make_multi_scene(name, gripper=config.gripper)
            demo, _ = record_multi_demo(ms, config.live)
            if out is not None:
                save_demo(out / f"demo_{name}.npz", demo)
            demo_s = time.perf_counter() - t0
            poses, gap = multi.sample_multi_poses(keys[name], config.scenes, ms, config.yaw_range_deg,
                                                  config.placement)
            res = align_and_repeat_steps(ms, demo, poses, config.live, baseline=bool(config.baselines))
            row = {**_counts(res.success, res.refused), "task": name, "steps": len(demo.segments),
                   "objects": list(ms.task.objects), "per_step": _per_step(demo, res),
                   "min_gap_m": float(np.min(np.asarray(gap))), "demo_s": demo_s, "live_s": res.live_s,
                   "actions": int(demo.actions.shape[0]), "per_scene": _per_scene(res)}
            if config.baselines:
                row["baselines"] = {"single_alignment": {**_counts(res.baseline_success, res.baseline_refused),
                                                         "live_s": res.baseline_s}}
            if out is not None and config.figures:
                plot_steps(out / f"alignment_{name}.png", name, demo, res, 0)
            row["wall_s"] = time.perf_counter() - t0
            per_task[name] = row
            bar.update(1, postfix=name)
    table = format_table(per_task)
    results = {"study": "multistep", "table": table, "tasks": per_task, "config": to_dict(config)}
    return write_outputs(out, "table_multistep.txt", table, results, progress)


if __name__ == "__main__":  # python -m arj.experiments.multistep [key=value ...]
    import sys

    from arj.cli import main

    sys.exit(main(["run", "multistep", *sys.argv[1:]]))
