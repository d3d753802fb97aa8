"""Table 5.1: view-point alignment by reaching (thesis 5.2.2), the "Ours" row.

Per object (mug, camera, kettle, shoe): the demo scene has the object at the workspace centre and the gripper
facing down 0.5 m above it; the expert moves the gripper to a reference pose defined relative to the object.
In each of ``scenes`` live scenes (object x, y uniform inside the workspace, yaw uniform in
``yaw_range_deg``) align-and-repeat explores (``explorer``: by default the renderer-guided walk, with a
renderer trained from each demo map, settings in ``guided``; or the scripted scan), aligns ``h_live`` to ``h_demo``, servos to
``T @ X_demo_start`` and replays the recorded velocities with physics. The error is the final TCP pose against
the TRUE reference pose in the live scene: Euclidean position (mm) and yaw of the finger axis (deg); mean and
std over the scenes that were not refused.

``run(config, out_dir)`` writes ``results.json`` (per object ``pos_err_mm_mean``, ``pos_err_mm_std``,
``yaw_err_deg_mean``, ``yaw_err_deg_std``, ``refused``, ``scenes``, the per-scene records and timings), the
demos (``demo_<object>.npz``), ``table_5_1.txt`` and per object ``alignment_<object>.png`` (Figure 5.2). With
``video = true`` also ``video_<object>.mp4``, the first ``video_scenes`` live scenes side by side through
exploration, move and replay (``arj.experiments._video``; its record in the object's ``video``).

Clutter (``distractors``, ``clutter``; docs/clutter.md): ``distractors=4`` puts 4 distractors on every live
table (placed per scene by ``arj.sim.clutter.sample_clutter``, the object found by the map search);
``distractors=[0, 2, 4, 6]`` runs one row per object and count in one run, keyed ``"<object>+<count>"``.

Baselines (``config.baselines``, default all of BC-1, BC-50, BC-100 and C2F; ``arj.baselines``) run on the
rows without clutter, on the same live poses, demo and error measure; their metrics (same keys) go to
``results["objects"][name]["baselines"][row]``, their weights to ``bc_<object>.npz`` / ``c2f_<object>.npz``.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

from arj import sim
from arj.baselines.bc import BCSettings
from arj.baselines.c2f import C2FSettings
from arj.baselines.study import REACH_ROWS, reach_rows
from arj.config import field, to_dict
from arj.experiments._guided import GuidedConfig
from arj.experiments._main import prepare_out_dir
from arj.experiments._alignrepeat import (EXPLORERS, VIDEO_HELP, VIDEO_SCENES_HELP, check_distractors,
                                         check_video_scenes, reach_measure, run_rows, write_outputs)
from arj.imitation.live import LiveConfig

DISTRACTORS_HELP = ("distractors on every live table (arj.sim.clutter; 0: the thesis' table), or a list of counts "
                    "for one row each: [0, 2, 4, 6]")

__all__ = ["ReachConfig", "DemoConfig", "run", "THESIS_OURS", "THESIS_BASELINES", "ROW_LABELS", "format_table"]

# Table 5.1, "Ours": (pos mean, pos std, ori mean, ori std) in mm / deg
THESIS_OURS = {"mug": (0.9, 0.7, 1.1, 0.8), "camera": (0.9, 0.7, 0.9, 0.6), "kettle": (1.2, 0.9, 0.7, 0.5),
               "shoe": (1.0, 1.4, 0.5, 0.4)}
# Table 5.1 baseline rows as printed in the thesis text (None: the mug's BC-100 position mean is printed
# "12.2.5", unreadable)
THESIS_BASELINES = {
    "bc1": {"mug": (137.9, 87.2, 89.1, 46.1), "camera": (78.3, 68.4, 23.9, 20.6),
            "kettle": (146.1, 96.5, 232.3, 164.7), "shoe": (232.3, 164.7, 99.2, 46.1)},
    "bc50": {"mug": (129.5, 103.9, 107.9, 53.1), "camera": (22.8, 55.1, 3.5, 4.7), "kettle": (11.4, 21.4, 2.8, 2.0),
             "shoe": (20.1, 39.5, 9.1, 17.6)},
    "bc100": {"mug": (None, 17.5, 6.6, 8.6), "camera": (9.3, 13.4, 2.5, 4.7), "kettle": (48.9, 58.1, 58.1, 65.9),
              "shoe": (8.2, 11.8, 46.7, 74.6)},
    "c2f": {"mug": (10.1, 8.7, 6.3, 0.7), "camera": (13.1, 15.0, 2.2, 3.0), "kettle": (9.9, 12.9, 5.0, 8.1),
            "shoe": (11.8, 10.7, 4.0, 6.0)},
}
ROW_LABELS = {"bc1": "BC-1", "bc50": "BC-50", "bc100": "BC-100", "c2f": "C2F"}


@dataclasses.dataclass(frozen=True)
class ReachConfig:
    """Table 5.1 study."""

    objects: tuple[str, ...] = field(("mug", "camera", "kettle", "shoe"), help=sim.OBJECT_NAME_HELP)
    scenes: int = field(25, ge=1)
    seed: int = field(0, ge=0)
    yaw_range_deg: tuple[float, float] = (-45.0, 45.0)
    explorer: str = field("guided", choices=EXPLORERS, help="guided: the renderer-guided walk (settings in "
                                                            "[guided]); scan: the scripted scan")
    live: LiveConfig = LiveConfig()
    gripper: sim.GripperConfig = sim.GripperConfig()
    figures: bool = True
    video: bool = field(False, help=VIDEO_HELP)
    video_scenes: int = field(3, ge=1, help=VIDEO_SCENES_HELP)
    distractors: int | tuple[int, ...] = field(0, ge=0, le=sim.clutter.MAX_DISTRACTORS, help=DISTRACTORS_HELP)
    clutter: sim.ClutterConfig = sim.ClutterConfig()
    baselines: tuple[str, ...] = field(REACH_ROWS, choices=REACH_ROWS)
    bc: BCSettings = dataclasses.field(default_factory=BCSettings)
    c2f: C2FSettings = dataclasses.field(default_factory=C2FSettings)
    guided: GuidedConfig = GuidedConfig()

    def __post_init__(self):   # built-in names or mesh files (checked: readable, sane, fits the workspace)
        sim.check_object_names(self.objects, sim.REACH_OBJECTS, yaw_range_deg=self.yaw_range_deg)
        check_distractors(self.distractors)
        check_video_scenes(self.video, self.video_scenes, self.scenes)


def _cell(v, prec=1):
    return "?" if v is None or v != v else f"{v:.{prec}f}"


def _pair(m, s, prec):
    return f"{_cell(m, prec)}-{_cell(s, prec)}"


@dataclasses.dataclass(frozen=True)
class DemoConfig(ReachConfig):
    """``arj demo``, the main job: this study on the mug with 5 live scenes, "Ours" only (the learned baselines
    take far longer than the job's few minutes), exploring with the renderer-guided walk (the default
    ``explorer``), small enough for a fresh 2-core CPU machine. Any reach key can be overridden (``arj demo
    scenes=10 objects=['shoe']``)."""

    objects: tuple[str, ...] = field(("mug",), help=sim.OBJECT_NAME_HELP)
    scenes: int = field(5, ge=1)
    baselines: tuple[str, ...] = field((), choices=REACH_ROWS)


def format_table(per_object: dict) -> str:
    """Table 5.1 layout: mean-std of position (mm) and orientation (deg) errors per object, one line per
    method measured in this run ("(arj)", baselines from ``per_object[name]["baselines"]``) followed by the
    thesis' line for the same method."""
    names = list(per_object)
    head = "Method        " + "".join(f"{n:>26s}" for n in names)
    sub = "              " + "".join(f"{'pos[mm]':>13s}{'ori[deg]':>13s}" for _ in names)

    def ours_line(label, objs):
        cells = []
        for o in objs:
            if o is None:
                cells.append(" " * 26)
            else:
                cells.append(f"{_pair(o['pos_err_mm_mean'], o['pos_err_mm_std'], 2):>13s}"
                             f"{_pair(o['yaw_err_deg_mean'], o['yaw_err_deg_std'], 2):>13s}")
        return f"{label:<14s}" + "".join(cells)

    def thesis_line(label, table):
        cells = []
        for n in names:
            t = table.get(n)
            cells.append(" " * 26 if t is None else f"{_pair(t[0], t[1], 1):>13s}{_pair(t[2], t[3], 1):>13s}")
        return f"{label:<14s}" + "".join(cells)

    lines = [head, sub]
    rows = []
    for o in per_object.values():
        rows += [r for r in o.get("baselines", {}) if r not in rows]
    for r in [r for r in ROW_LABELS if r in rows]:
        lab = ROW_LABELS[r]
        lines.append(ours_line(f"{lab} (arj)", [o.get("baselines", {}).get(r) for o in per_object.values()]))
        lines.append(thesis_line(f"{lab} thesis", THESIS_BASELINES[r]))
    lines.append(ours_line("Ours (arj)", list(per_object.values())))
    lines.append(thesis_line("Ours thesis", THESIS_OURS))
    lines.append("refused       " + "".join(f"{o['refused']:>10d}/{o['scenes']:<15d}" for o in per_object.values()))
    return "\n".join(lines)


def run(config: ReachConfig, out_dir: str | Path | None = None, progress: bool = True) -> dict:
    """Run the reach study; returns (and writes to ``out_dir``) the results dict."""
    out = prepare_out_dir(config, out_dir)

    def baselines(scene, demo, poses, live):
        return reach_rows(scene, demo, poses, config.baselines, config.bc, config.c2f, live, out, progress)

    per_object = run_rows(config, config.objects, lambda name: "reach", "reach", out, progress, reach_measure,
                          baselines)
    table = format_table(per_object)
    results = {"study": "reach", "table": table, "objects": per_object, "thesis_ours": THESIS_OURS,
               "thesis_baselines": {r: THESIS_BASELINES[r] for r in config.baselines}, "config": to_dict(config)}
    return write_outputs(out, "table_5_1.txt", table, results, progress)


if __name__ == "__main__":  # python -m arj.experiments.reach [key=value ...]
    import sys

    from arj.cli import main

    sys.exit(main(["run", "reach", *sys.argv[1:]]))
