"""Settings and setup of the renderer-guided explorer, shared by the Figure 5.4 study (``exploration``) and the
align-and-repeat studies (``reach``, ``oneshot``, ``demo``) when ``live.explorer = "guided"``.

``DatasetSettings``, ``RendererSettings`` and ``ExploreSettings`` map config tables onto
``arj.explore.DatasetConfig`` / ``RendererConfig`` / ``ExploreConfig``; ``GuidedSettings`` groups them for the
align-and-repeat studies; ``renderer_for_demo`` trains the renderer from the demo map (or loads a checkpoint)
and ``guided_explorer_for`` returns the ``explorer`` callable that ``arj.imitation.live.align_and_repeat`` takes.
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import numpy as np

from arj.config import field
from arj.explore import (DatasetConfig, ExploreConfig, RendererConfig, coarsen, fit_renderer, guided_explorer,
                         load_renderer, make_dataset)

__all__ = ["DatasetSettings", "RendererSettings", "ExploreSettings", "GuidedSettings", "renderer_factor_for",
           "renderer_for_demo", "guided_explorer_for"]


@dataclasses.dataclass(frozen=True)
class DatasetSettings:
    """Pair generation (``arj.explore.DatasetConfig``; sizes are fractions of the map side)."""

    yaw_range_deg: tuple[float, float] = (-45.0, 45.0)
    n_views: tuple[int, int] = (1, 3)
    view_size: tuple[float, float] = (0.15, 0.55)
    n_covers: tuple[int, int] = (0, 3)
    cover_size: tuple[float, float] = (0.05, 0.25)
    hole_fraction: float = field(0.03, ge=0.0, lt=1.0)

    def to_config(self) -> DatasetConfig:
        return DatasetConfig(yaw_range_deg=tuple(self.yaw_range_deg), n_views=tuple(self.n_views),
                             view_size=tuple(self.view_size), n_covers=tuple(self.n_covers),
                             cover_size=tuple(self.cover_size), hole_fraction=float(self.hole_fraction)).check()


@dataclasses.dataclass(frozen=True)
class RendererSettings:
    """The renderer: grid (``pixel_size``, an integer multiple of the live grid's), data and training."""

    pixel_size: float = field(0.02, gt=0.0, help="renderer cell (m); 0.01 = 100 x 100 on a GPU")
    pairs: int = field(2000, ge=2, help="training pairs (thesis: 10,000)")
    widths: tuple[int, ...] = field((8, 16, 32, 32), ge=1)
    steps: int = field(600, ge=1)
    batch_size: int = field(16, ge=1)
    lr: float = field(2e-3, gt=0.0)
    unseen_weight: float = field(4.0, gt=0.0)
    val_fraction: float = field(0.1, gt=0.0, lt=1.0)
    eval_every: int = field(100, ge=1)
    target_val_loss: float = field(0.0, ge=0.0, help="stop training at this validation loss (0 = all steps)")
    checkpoint: str = field("", help="reuse this renderer checkpoint instead of training ('' = train)")
    seed: int = field(1, ge=0)

    def to_config(self) -> RendererConfig:
        groups = min(8, min(int(w) for w in self.widths))
        return RendererConfig(widths=tuple(int(w) for w in self.widths), groups=groups, steps=int(self.steps),
                              batch_size=int(self.batch_size), lr=float(self.lr),
                              unseen_weight=float(self.unseen_weight), val_fraction=float(self.val_fraction),
                              eval_every=int(self.eval_every), target_val_loss=float(self.target_val_loss)).check()


@dataclasses.dataclass(frozen=True)
class ExploreSettings:
    """The walks (``arj.explore.ExploreConfig``). ``height`` 0 = the scene's default scan height (0.52 m)."""

    steps: int = field(60, ge=1, help="step budget per run")
    step_size: float = field(0.01, gt=0.0, help="m per step (thesis: 1 cm)")
    height: float = field(0.0, ge=0.0, help="TCP height (m); 0 = default_scan_height")
    buffer: int = field(8, ge=1, help="guided: direction estimates averaged")
    pred_threshold: float = field(0.02, gt=0.0)
    fallback_weight: float = field(1e-3, ge=0.0)
    distance_power: float = field(0.0, ge=0.0, help="guided: weights / distance**p (0 = plain centroid)")
    goal: str = field("centroid", choices=("centroid", "coverage"),
                      help="guided: head for the unseen mass' centroid (thesis) or the nearest view that sees it")
    coverage_slack: float = field(0.0, ge=0.0, lt=1.0, help="coverage goal: views within this fraction of the best")
    coverage_fov: float = field(0.4, gt=0.0, le=1.0, help="coverage goal: central image fraction that counts as seen")

    def to_config(self, policy: str) -> ExploreConfig:
        return ExploreConfig(policy=policy, steps=int(self.steps), step_size=float(self.step_size),
                             height=None if self.height == 0 else float(self.height), buffer=int(self.buffer),
                             pred_threshold=float(self.pred_threshold), fallback_weight=float(self.fallback_weight),
                             distance_power=float(self.distance_power), goal=str(self.goal),
                             coverage_slack=float(self.coverage_slack), coverage_fov=float(self.coverage_fov),
                             stop_at_target=False).check()


def _small_renderer() -> "RendererSettings":
    # the 0.5 m reach / task workspaces: 1 cm renderer cells (56 x 56 with the map margin), a short training
    return RendererSettings(pixel_size=0.01, pairs=1000, steps=300)


def _short_walk() -> "ExploreSettings":
    return ExploreSettings(steps=40)


@dataclasses.dataclass(frozen=True)
class GuidedSettings:
    """The renderer-guided explorer of the align-and-repeat studies (used when ``live.explorer = "guided"``):
    the renderer is trained offline from each demo map, then each live scene walks from the workspace centre at
    the scan height until V(h_live) reaches V(h_demo) within ``live.area_tolerance`` or ``explore.steps``."""

    dataset: DatasetSettings = dataclasses.field(default_factory=DatasetSettings)
    renderer: RendererSettings = dataclasses.field(default_factory=_small_renderer)
    explore: ExploreSettings = dataclasses.field(default_factory=_short_walk)


def renderer_factor_for(renderer_pixel_size: float, live_pixel_size: float) -> int:
    """The integer coarsening from the live grid to the renderer grid; ValueError when it is not an integer."""
    factor = int(round(renderer_pixel_size / live_pixel_size))
    if factor < 1 or abs(factor * live_pixel_size - renderer_pixel_size) > 1e-9:
        raise ValueError(f"renderer.pixel_size={renderer_pixel_size!r}: expected an integer multiple of the live "
                         f"pixel_size={live_pixel_size!r}")
    return factor


def renderer_for_demo(h_demo, seen_demo, live_pixel_size: float, renderer: RendererSettings,
                      dataset: DatasetSettings, checkpoint_out: Path | None = None, progress: bool = True):
    """Train the renderer from a demo map (float[R, C] heights in m, bool[R, C] seen, on cells of
    ``live_pixel_size`` m), or load ``renderer.checkpoint`` when it names one. Returns ``(renderer, info, pairs)``:
    ``info`` the JSON-ready training record (losses, sizes, ``dataset_s`` / ``train_s`` wall times),
    ``pairs`` the training ``RenderData`` (8 freshly drawn pairs when loaded from a checkpoint)."""
    factor = renderer_factor_for(renderer.pixel_size, live_pixel_size)
    rcfg = renderer.to_config()
    key = jax.random.PRNGKey(renderer.seed)
    if renderer.checkpoint:
        coarse = coarsen(h_demo, seen_demo, factor).height
        loaded = load_renderer(renderer.checkpoint, rcfg, tuple(coarse.shape))
        pairs = make_dataset(coarse, key, 8, dataset.to_config())
        return loaded, {"checkpoint": str(renderer.checkpoint)}, pairs
    trained, log, pairs, dataset_s = fit_renderer(h_demo, seen_demo, factor, key, renderer.pairs, rcfg,
                                                  dataset.to_config(), progress=progress, checkpoint=checkpoint_out)
    info = {"steps": log.steps.tolist(), "val_loss": log.val_loss.tolist(),
            "train_loss": [None if np.isnan(x) else float(x) for x in log.train_loss],
            "val_loss_initial": float(log.val_loss[0]), "val_loss_final": float(log.val_loss[-1]),
            "val_loss_identity": float(log.val_loss_identity), "n_train": log.n_train, "n_val": log.n_val,
            "dataset_s": float(dataset_s), "train_s": float(log.train_s)}
    return trained, info, pairs


def guided_explorer_for(demo, settings: GuidedSettings, area_tolerance: float, checkpoint_out: Path | None = None,
                        progress: bool = True):
    """Train (or load) the renderer on ``demo.h_demo`` and return ``(explorer, info)``: the ``explorer`` callable
    of ``align_and_repeat`` (the guided walk stopping at V(h_live) >= (1 - ``area_tolerance``) V(h_demo)) and
    the renderer's training record plus ``renderer_s`` (wall time of training or loading)."""
    t0 = time.perf_counter()
    renderer, info, _ = renderer_for_demo(np.asarray(demo.h_demo), np.asarray(demo.seen), demo.spec.pixel_size,
                                          settings.renderer, settings.dataset, checkpoint_out, progress)
    cfg = settings.explore.to_config("guided")._replace(stop_at_target=True, area_tolerance=float(area_tolerance))
    info = dict(info, renderer_s=time.perf_counter() - t0)
    return guided_explorer(renderer, cfg), info
