"""The study registry: study name -> (module, config class), shared by ``arj.cli`` and ``arj.sweep`` (which
both import it from here, so neither imports the other)."""
from __future__ import annotations

import importlib
import importlib.util

__all__ = ["STUDIES", "DEMO_STUDY", "UserError", "available", "study_module"]


class UserError(ValueError):
    """An error in what the user asked for; printed as one line, no traceback."""


# study name -> (module, config class name). Each module has ``run(config, out_dir=None, progress=True)``
# returning a JSON-serialisable dict; sweepable ones also have ``SWEEP_ADAPTER`` (see arj.sweep).
STUDIES: dict[str, tuple[str, str]] = {
    "uq1d": ("arj.experiments.uq1d", "Uq1dConfig"),
    "reach": ("arj.experiments.reach", "ReachConfig"),
    "oneshot": ("arj.experiments.oneshot", "OneshotConfig"),
    "exploration": ("arj.experiments.exploration", "ExplorationConfig"),
    "ringpeg": ("arj.experiments.ringpeg", "RingpegConfig"),
    "demo": ("arj.experiments.reach", "DemoConfig"),   # the reach study, smaller: arj demo
    "robustness": ("arj.experiments.robustness", "RobustnessConfig"),
    "multistep": ("arj.experiments.multistep", "MultistepConfig"),
}

# What ``arj demo`` runs (on its defaults, config file configs/<study>.toml if present). The align-and-repeat
# issue switches this to its pipeline's study name; nothing else needs to change.
DEMO_STUDY = "demo"


def available(name: str) -> bool:
    """Whether study ``name``'s module is installed."""
    return importlib.util.find_spec(STUDIES[name][0]) is not None


def study_module(name: str):
    """``(module, config class)`` of study ``name``; ``UserError`` for an unknown or missing study."""
    if name not in STUDIES:
        avail = sorted(n for n in STUDIES if available(n))
        raise UserError(f"unknown study {name!r}; available studies: {', '.join(avail)}")
    mod_name, cls_name = STUDIES[name]
    if not available(name):
        raise UserError(f"study {name!r} is not available in this version of arj ({mod_name} is missing)")
    mod = importlib.import_module(mod_name)
    if not hasattr(mod, cls_name) or not hasattr(mod, "run"):
        raise UserError(f"study {name!r}: {mod_name} has no {cls_name} config class or no run()")
    return mod, getattr(mod, cls_name)
