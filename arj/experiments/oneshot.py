"""Table 5.2: one-shot imitation of button, mug and drawer (thesis 5.2.4), the "Ours" row.

Per task the demo scene has the object at the workspace centre (0.5 m workspace; 1.0 m for the drawer), the
scripted expert performs the interaction once (recorded as end-effector velocities), and align-and-repeat runs
in ``scenes`` live scenes, exploring with ``explorer`` (default the renderer-guided walk, renderer trained on
each demo map; ``scan``: the scripted scan). Success criteria, on the simulator state at the end of the replay
(``arj.sim.tasks``):

* button: the button's slide depressed more than 8 mm (of 15 mm travel) with the gripper closed;
* mug: the mug's base more than 5 cm above the table;
* drawer: the bottom drawer's slide opened more than 15 cm.

A scene whose alignment is refused (low confidence, object at the map border) counts as ``refused``, neither
success nor failure. ``results.json`` holds per task ``successes``, ``failures``, ``refused``, ``scenes``, the
per-scene records and timings; ``table_5_2.txt`` the table; ``alignment_<task>.png`` Figures 5.2 / 5.6. With
``video = true`` also ``video_<task>.mp4``, the first ``video_scenes`` live scenes side by side through
exploration, move and replay (``arj.experiments._video``; its record in the task's ``video``).

Clutter (``distractors``, ``clutter``; docs/clutter.md): ``distractors=4`` puts 4 distractors on every live
table (visual only: the gripper passes through them); ``distractors=[0, 2, 4, 6]`` runs one row per task and
count in one run, keyed ``"<task>+<count>"``.

Baselines (``config.baselines``, default C2F (2,500 samples) and C2F* (5,000); ``arj.baselines.c2f``) run on
the rows without clutter, on the same live poses, demo and success checks; their metrics (same keys) go to
``results["tasks"][task]["baselines"][row]``, their weights to ``c2f_<task>.npz``.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

from arj import sim
from arj.baselines.c2f import C2FSettings
from arj.baselines.study import ONESHOT_ROWS, oneshot_rows
from arj.config import field, to_dict
from arj.experiments._main import prepare_out_dir
from arj.experiments._alignrepeat import (EXPLORERS, VIDEO_HELP, VIDEO_SCENES_HELP, check_distractors,
                                         check_video_scenes, run_rows, task_measure, write_outputs)
from arj.experiments._guided import GuidedConfig
from arj.imitation.live import LiveConfig

DISTRACTORS_HELP = ("distractors on every live table (arj.sim.clutter; 0: the thesis' table), or a list of counts "
                    "for one row each: [0, 2, 4, 6]")

__all__ = ["OneshotConfig", "run", "THESIS_OURS", "THESIS_BASELINES", "ROW_LABELS", "format_table"]

THESIS_OURS = {"button": (20, 0), "mug": (19, 1), "drawer": (20, 0)}  # Table 5.2 "Ours": (S, F) of 20
THESIS_BASELINES = {"c2f": {"button": (13, 7), "mug": (12, 8), "drawer": (11, 9)},
                    "c2f_star": {"button": (16, 4), "mug": (13, 7), "drawer": (13, 7)}}
ROW_LABELS = {"c2f": "C2F", "c2f_star": "C2F*"}


@dataclasses.dataclass(frozen=True)
class OneshotConfig:
    """Table 5.2 study."""

    tasks: tuple[str, ...] = field(("button", "mug", "drawer"), help="task objects: button, mug, drawer, or the "
                                   "bundled mesh mug arj:mug (docs/objects.md)")
    scenes: int = field(20, ge=1)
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
    baselines: tuple[str, ...] = field(ONESHOT_ROWS, choices=ONESHOT_ROWS)
    c2f: C2FSettings = dataclasses.field(default_factory=C2FSettings)
    guided: GuidedConfig = GuidedConfig()

    def __post_init__(self):
        from arj.config import ConfigError
        from arj.sim.catalog import task_of

        for t in self.tasks:
            if task_of(t) is None:
                raise ConfigError(f"tasks: {t!r}: expected one of {list(sim.TASK_OBJECTS)} or 'arj:mug' (the "
                                  "mesh mug, docs/objects.md)")
        if len(set(self.tasks)) != len(self.tasks):
            raise ConfigError(f"tasks: {list(self.tasks)}: a task is named twice")
        check_distractors(self.distractors)
        check_video_scenes(self.video, self.video_scenes, self.scenes)


def format_table(per_task: dict) -> str:
    """Table 5.2 layout: S-F per task (refused in brackets), one line per method measured in this run
    ("(arj)"; baselines from ``per_task[name]["baselines"]``) followed by the thesis' line for it."""
    names = list(per_task)
    head = "Task          " + "".join(f"{n:>14s}" for n in names)

    def ours_line(label, ts):
        cells = ["" if t is None else "{}-{} ({})".format(t["successes"], t["failures"], t["refused"]) for t in ts]
        return f"{label:<14s}" + "".join(f"{c:>14s}" for c in cells)

    def thesis_line(label, table):
        return f"{label:<14s}" + "".join("{:>14s}".format("{}-{}".format(*table[n]) if n in table else "")
                                         for n in names)

    lines = [head, "              S-F (refused)"]
    rows = []
    for t in per_task.values():
        rows += [r for r in t.get("baselines", {}) if r not in rows]
    for r in [r for r in ROW_LABELS if r in rows]:
        lines.append(ours_line(f"{ROW_LABELS[r]} (arj)", [t.get("baselines", {}).get(r) for t in per_task.values()]))
        lines.append(thesis_line(f"{ROW_LABELS[r]} thesis", THESIS_BASELINES[r]))
    lines.append(ours_line("Ours (arj)", list(per_task.values())))
    lines.append(thesis_line("Ours thesis", THESIS_OURS))
    return "\n".join(lines)


def run(config: OneshotConfig, out_dir: str | Path | None = None, progress: bool = True) -> dict:
    """Run the one-shot study; returns (and writes to ``out_dir``) the results dict."""
    out = prepare_out_dir(config, out_dir)

    def baselines(scene, demo, poses, live):
        return oneshot_rows(scene, demo, poses, config.baselines, config.c2f, live, out, progress)

    per_task = run_rows(config, config.tasks, lambda name: name, "oneshot", out, progress, task_measure, baselines)
    table = format_table(per_task)
    results = {"study": "oneshot", "table": table, "tasks": per_task, "thesis_ours": THESIS_OURS,
               "thesis_baselines": {r: THESIS_BASELINES[r] for r in config.baselines}, "config": to_dict(config)}
    return write_outputs(out, "table_5_2.txt", table, results, progress)


if __name__ == "__main__":  # python -m arj.experiments.oneshot [key=value ...]
    import sys

    from arj.cli import main

    sys.exit(main(["run", "oneshot", *sys.argv[1:]]))
