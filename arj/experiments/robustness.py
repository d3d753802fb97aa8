"""What real sensing costs align-and-repeat: Table 5.1 errors and Table 5.2 successes against D435 depth noise,
hand-eye calibration error and arm pose noise (the future work named in the conclusion of the thesis' Chapter 5,
"Align-and-Repeat": "real-world experiments that account for real sensor noise and erroneous camera
calibration").

Every setting is one ``arj.sim.calibration.SensingConfig``: the demo is recorded and the live scenes are
explored (scripted scan), fused and aligned through it -- the simulator renders with the true camera, the robot
fuses what the sensor returns at the poses and intrinsics it believes, by default with the noise-robust rules
(``live.fusion = "robust"``: the median over frames of per-frame cell means; ``live.level_table``: each frame's
believed pose levelled on the table it sees; ``live.border_open = 1``); ``live.fusion = "max"``,
``live.level_table = false``, ``live.border_open = 0`` is the exact-depth pipeline of ``reach`` / ``oneshot``.
Settings, one error source at a time
from the exact baseline (``settings()``):

* ``exact``: no noise, no error (the ``reach`` / ``oneshot`` pipeline with ``explorer = "scan"``);
* ``d435 xS``: the D435 model (``arj.sim.sensor``) with its random effects times S, for S in ``noise_scales``;
* ``hand-eye M mm / D deg``, constant (one error per robot: the same in the demo and every live scene) and
  per scene (re-drawn for every scene), for the pairs of ``hand_eye_mm`` / ``hand_eye_deg``;
* ``ee noise E mm``: per-frame arm position noise (``ee_noise_mm``, with ``ee_noise_deg`` = E / 2 deg per mm);
* ``target``: nominal D435 noise and a constant 2 mm / 1 deg hand-eye error together.

Outputs: ``results.json`` with ``settings`` (one entry per setting: its name and error values, ``objects``
holding the reach study's keys per object, ``tasks`` the one-shot study's keys per task), ``table.txt``, and
``robustness.png`` (mean reach error and task success rate against each error source). The numbers are for
the default camera and cells; ``docs/sensing.md`` says how to put one's own camera's measured noise and
calibration error into this config.
"""
from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from arj import sim
from arj.config import field, to_dict
from arj.experiments._alignrepeat import pyplot_or_none, reach_measure, run_object, split_keys, task_measure, \
    write_outputs
from arj.experiments._main import prepare_out_dir
from arj.imitation.live import LiveConfig, clear_exploration_programs
from arj.progress import Progress
from arj.sim.calibration import CalibrationConfig, SensingConfig
from arj.sim.sensor import D435Config

__all__ = ["RobustnessConfig", "Setting", "settings", "run", "format_table", "plot"]


@dataclasses.dataclass(frozen=True)
class RobustnessConfig:
    """The robustness study (defaults: Table 5.1's objects and Table 5.2's tasks at the studies' sizes)."""

    objects: tuple[str, ...] = field(("mug", "camera", "kettle", "shoe"),
                                     help="Table 5.1 reach objects: " + sim.OBJECT_NAME_HELP)
    tasks: tuple[str, ...] = field(("button", "mug", "drawer"), choices=sim.TASK_OBJECTS,
                                   help="Table 5.2 one-shot tasks")
    reach_scenes: int = field(25, ge=1, help="live scenes per reach object")
    task_scenes: int = field(20, ge=1, help="live scenes per task")
    seed: int = field(0, ge=0, help="seed of the live poses (the same poses in every setting)")
    yaw_range_deg: tuple[float, float] = (-45.0, 45.0)
    noise_scales: tuple[float, ...] = field((1.0, 2.0), ge=0.0, le=10.0, help="D435 settings: random effects x S")
    hand_eye_mm: tuple[float, ...] = field((1.0, 2.0, 5.0), ge=0.0, le=100.0, help="hand-eye translation errors")
    hand_eye_deg: tuple[float, ...] = field((0.5, 1.0, 2.0), ge=0.0, le=30.0,
                                            help="hand-eye rotation errors, paired with hand_eye_mm")
    ee_noise_mm: tuple[float, ...] = field((0.5, 1.0), ge=0.0, le=100.0, help="per-frame arm position noise std")
    per_scene_too: bool = field(True, help="also run each hand-eye error re-drawn per scene")
    target: bool = field(True, help="also run nominal D435 noise with a constant 2 mm / 1 deg hand-eye error")
    sensing_seed: int = field(0, ge=0, help="seed of the robot's errors and the sensor noise")
    d435: D435Config = D435Config()
    # noisy depth: median fusion of per-frame cell means, believed poses levelled on the table, and specks of
    # noise at the map border do not refuse a scene (docs/sensing.md measures each against the exact-depth rules)
    live: LiveConfig = LiveConfig(border_open=1, fusion="robust", level_table=True)
    gripper: sim.GripperConfig = sim.GripperConfig()
    figures: bool = True

    def __post_init__(self):
        sim.check_object_names(self.objects, sim.REACH_OBJECTS, yaw_range_deg=self.yaw_range_deg)
        if len(self.hand_eye_mm) != len(self.hand_eye_deg):
            raise ValueError(f"hand_eye_mm={self.hand_eye_mm} and hand_eye_deg={self.hand_eye_deg}: expected pairs "
                             "(the same number of values)")
        if not self.objects and not self.tasks:
            raise ValueError("objects=[] and tasks=[]: expected at least one reach object or task")


class Setting(NamedTuple):
    """One row of the study: ``name``, the ``source`` it varies (exact, d435, hand_eye, hand_eye_per_scene,
    ee_noise, target), its error values and its ``sensing`` (an ``arj.sim.calibration.SensingConfig``)."""

    name: str
    source: str
    d435_scale: float
    hand_eye_mm: float
    hand_eye_deg: float
    per_scene: bool
    ee_noise_mm: float
    ee_noise_deg: float
    sensing: SensingConfig

    def record(self) -> dict:
        """The JSON-ready error values."""
        return {k: v for k, v in self._asdict().items() if k != "sensing"}


def _setting(name, source, config: RobustnessConfig, d435_scale=0.0, hand_eye_mm=0.0, hand_eye_deg=0.0,
             per_scene=False, ee_noise_mm=0.0) -> Setting:
    """A ``Setting``: the D435 model at ``d435_scale`` x its random effects (0 = off), the hand-eye error, the
    arm noise (``ee_noise_deg`` = half the mm value, in deg), drawn from ``config.sensing_seed``."""
    d435 = dataclasses.replace(config.d435, enabled=d435_scale > 0, scale=float(d435_scale) or 1.0)
    cal = CalibrationConfig(hand_eye_mm=float(hand_eye_mm), hand_eye_deg=float(hand_eye_deg), per_scene=bool(per_scene),
                            ee_noise_mm=float(ee_noise_mm), ee_noise_deg=float(ee_noise_mm) / 2)
    return Setting(name, source, float(d435_scale), float(hand_eye_mm), float(hand_eye_deg), bool(per_scene),
                   float(ee_noise_mm), float(ee_noise_mm) / 2,
                   SensingConfig(d435=d435, calibration=cal, seed=config.sensing_seed))


def settings(config: RobustnessConfig) -> list[Setting]:
    """The study's settings, in order (see the module docstring)."""
    out = [_setting("exact", "exact", config)]
    out += [_setting(f"d435 x{s:g}", "d435", config, d435_scale=s) for s in config.noise_scales if s > 0]
    for mm, deg in zip(config.hand_eye_mm, config.hand_eye_deg):
        out.append(_setting(f"hand-eye {mm:g} mm / {deg:g} deg", "hand_eye", config, hand_eye_mm=mm,
                           hand_eye_deg=deg))
    if config.per_scene_too:
        for mm, deg in zip(config.hand_eye_mm, config.hand_eye_deg):
            out.append(_setting(f"hand-eye {mm:g} mm / {deg:g} deg per scene", "hand_eye_per_scene", config,
                               hand_eye_mm=mm, hand_eye_deg=deg, per_scene=True))
    out += [_setting(f"ee noise {e:g} mm", "ee_noise", config, ee_noise_mm=e) for e in config.ee_noise_mm if e > 0]
    if config.target:
        out.append(_setting("target: d435 x1 + hand-eye 2 mm / 1 deg", "target", config, d435_scale=1.0,
                           hand_eye_mm=2.0, hand_eye_deg=1.0))
    return out


def _cell(v, fmt):
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)


def format_table(rows: list[dict]) -> str:
    """One line per setting: reach pos / yaw mean error (refused) per object, S-F (refused) per task."""
    if not rows:
        return ""
    objs, tasks = list(rows[0]["objects"]), list(rows[0]["tasks"])
    head = f"{'setting':<44s}" + "".join(f"{o:>22s}" for o in objs) + "".join(f"{t:>14s}" for t in tasks)
    sub = f"{'':<44s}" + "".join(f"{'mm / deg (refused)':>22s}" for _ in objs) + "".join(f"{'S-F (ref.)':>14s}"
                                                                                       for _ in tasks)
    lines = [head, sub]
    for r in rows:
        cells = [f"{_cell(o['pos_err_mm_mean'], '.2f')} / {_cell(o['yaw_err_deg_mean'], '.2f')} ({o['refused']})"
                 for o in r["objects"].values()]
        cells_t = [f"{t['successes']}-{t['failures']} ({t['refused']})" for t in r["tasks"].values()]
        lines.append(f"{r['name']:<44s}" + "".join(f"{c:>22s}" for c in cells) + "".join(f"{c:>14s}" for c in cells_t))
    return "\n".join(lines)


def _row(r, measure) -> dict:
    return {**measure(r), "refused": int(r.refused.sum()), "scenes": int(r.poses.shape[0]),
            "pos_err_mm": np.round(r.pos_err_mm, 4).tolist(), "yaw_err_deg": np.round(r.yaw_err_deg, 4).tolist(),
            "align_pos_err_mm": np.round(r.align_pos_err_mm, 4).tolist(),
            "confidence": np.round(r.confidence, 4).tolist(), "success": r.success.tolist(),
            "refused_scenes": r.refused.tolist()}


def run(config: RobustnessConfig, out_dir: str | Path | None = None, progress: bool = True) -> dict:
    """Run every setting on every object and task (one batched ``align_and_repeat`` call each, the same live
    poses in every setting); returns (and writes to ``out_dir``) the results dict."""
    out = prepare_out_dir(config, out_dir)
    rows, t0 = [], time.perf_counter()
    keys_o, keys_t = split_keys(config.seed, config.objects), split_keys(config.seed, config.tasks)
    todo = settings(config)
    scenes = {}   # one scene per object and task: every setting reuses its compiled physics and scan

    def scene_of(name):
        if name not in scenes:
            scenes[name] = sim.make_scene(name, gripper=config.gripper)
        return scenes[name]

    with Progress(total=len(todo) * (len(config.objects) + len(config.tasks)), desc="robustness",
                  enabled=progress) as bar:
        for st in todo:
            row = {**st.record(), "objects": {}, "tasks": {}}
            t1 = time.perf_counter()
            for name in config.objects:
                r, _ = run_object(name, "reach", config.reach_scenes, keys_o[name], config.live, config.gripper,
                                  config.yaw_range_deg, None, None, sensing=st.sensing, scene=scene_of(name))
                row["objects"][name] = _row(r, reach_measure)
                bar.update(1, postfix=f"{st.name}: {name}")
            for name in config.tasks:
                r, _ = run_object(name, name, config.task_scenes, keys_t[name], config.live, config.gripper,
                                  config.yaw_range_deg, None, None, sensing=st.sensing, scene=scene_of(name))
                row["tasks"][name] = _row(r, task_measure)
                bar.update(1, postfix=f"{st.name}: {name}")
            row["wall_s"] = time.perf_counter() - t1
            rows.append(row)
            # every setting compiles its own exploration (the sensing is static): drop those executables of the
            # last one, or XLA:CPU's JIT runs out of mappable code memory after a dozen settings (the physics,
            # the same in every setting, stays compiled)
            clear_exploration_programs()
    table = format_table(rows)
    results = {"study": "robustness", "table": table, "settings": rows, "config": to_dict(config),
               "wall_s": time.perf_counter() - t0}
    if out is not None and config.figures:
        results["figures"] = [str(p) for p in [plot(out / "robustness.png", rows)] if p is not None]
    return write_outputs(out, "table.txt", table, results, progress)


def plot(path: Path, rows: list[dict]) -> Path | None:
    """Mean reach position error (over objects, acted scenes) and task success rate (over tasks) against each
    error source; the exact baseline at 0 on every axis."""
    plt = pyplot_or_none()
    if plt is None:
        return None
    exact = next((r for r in rows if r["source"] == "exact"), None)

    def reach_err(r):
        v = [o["pos_err_mm_mean"] for o in r["objects"].values() if o["pos_err_mm_mean"] == o["pos_err_mm_mean"]]
        return float(np.mean(v)) if v else float("nan")

    def success(r):
        t = list(r["tasks"].values())
        return sum(x["successes"] for x in t) / max(sum(x["scenes"] for x in t), 1) if t else float("nan")

    panels = [("d435", "d435_scale", "D435 noise (x nominal)"), ("hand_eye", "hand_eye_mm", "hand-eye error (mm)"),
              ("ee_noise", "ee_noise_mm", "arm position noise std (mm)")]
    fig, ax = plt.subplots(2, 3, figsize=(13, 6.5))
    for j, (source, key, label) in enumerate(panels):
        for src, style, lab in ((source, "o-", "constant" if source == "hand_eye" else None),
                                *([("hand_eye_per_scene", "s--", "per scene")] if source == "hand_eye" else [])):
            pts = ([exact] if exact else []) + [r for r in rows if r["source"] == src]
            x = [r[key] for r in pts]
            ax[0, j].plot(x, [reach_err(r) for r in pts], style, label=lab)
            ax[1, j].plot(x, [success(r) for r in pts], style, label=lab)
        ax[0, j].set_ylabel("reach pos error (mm, mean)")
        ax[1, j].set_ylabel("task success rate")
        ax[1, j].set_ylim(-0.05, 1.05)
        for a in ax[:, j]:
            a.set_xlabel(label)
            if source == "hand_eye":
                a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


if __name__ == "__main__":  # python -m arj.experiments.robustness [key=value ...]
    import sys

    from arj.cli import main

    sys.exit(main(["run", "robustness", *sys.argv[1:]]))
