"""The renderer-guided explorer of the studies: the Figure 5.4 study (``exploration``) and the align-and-repeat
studies (``reach``, ``oneshot``, ``demo``) when ``explorer = "guided"``.

``GuidedConfig`` is the study table ``guided``: the study's own choices (the renderer grid's ``factor``, how many
training ``pairs``, a ``checkpoint`` to reuse, the ``seed``) and the method configs nested as they are --
``guided.dataset`` is ``arj.explore.DatasetConfig``, ``guided.renderer`` ``arj.explore.RendererConfig``,
``guided.explore`` ``arj.explore.ExploreConfig`` -- so every method knob is one dotted key with one default.
``renderer_for_demo`` trains the renderer from the demo map (or loads the checkpoint) and
``guided_explorer_for`` returns the ``explorer`` callable that ``arj.imitation.live.align_and_repeat`` takes.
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

__all__ = ["GuidedConfig", "SMALL_RENDERER", "renderer_for_demo", "guided_explorer_for"]

# the studies' renderer on 2 CPU cores: a small UNet (GroupNorm of 8 groups divides every width), batch 16
SMALL_RENDERER = RendererConfig(widths=(8, 16, 32, 32), groups=8, steps=300, batch_size=16)


@dataclasses.dataclass(frozen=True)
class GuidedConfig:
    """The renderer-guided walk of a study: the renderer is trained offline from each demo map on the live grid
    coarsened by ``factor``, then each live scene walks from the workspace centre at the scan height (in the
    align-and-repeat studies until V(h_live) reaches V(h_demo) within ``live.area_tolerance`` or
    ``explore.steps`` moves). Defaults: the align-and-repeat studies' 0.5 m workspaces (2 mm live cells x 5 =
    1 cm renderer cells, 56 x 56 with the map margin), 1,000 pairs, 300 steps, walks of 40 moves."""

    factor: int = field(5, ge=1, le=64, help="renderer cell / live cell (an integer coarsening of the live grid)")
    pairs: int = field(1000, ge=2, help="training pairs drawn from the demo map (thesis: 10,000)")
    checkpoint: str = field("", help="reuse this renderer checkpoint instead of training ('' = train)")
    seed: int = field(1, ge=0, help="PRNG seed of the pairs and the training")
    dataset: DatasetConfig = DatasetConfig()
    renderer: RendererConfig = SMALL_RENDERER
    explore: ExploreConfig = ExploreConfig(steps=40)


def _training_record(log, dataset_s: float) -> dict:
    """The JSON-ready record of one renderer training (``arj.explore.TrainLog``)."""
    return {"steps": log.steps.tolist(), "val_loss": log.val_loss.tolist(),
            "train_loss": [None if np.isnan(x) else float(x) for x in log.train_loss],
            "val_loss_initial": float(log.val_loss[0]), "val_loss_final": float(log.val_loss[-1]),
            "val_loss_identity": float(log.val_loss_identity), "n_train": log.n_train, "n_val": log.n_val,
            "dataset_s": float(dataset_s), "train_s": float(log.train_s)}


def renderer_for_demo(h_demo, seen_demo, guided: GuidedConfig, checkpoint_out: Path | None = None,
                      progress: bool = True):
    """Train the renderer from a demo map (``h_demo`` float[R, C] heights in m, ``seen_demo`` bool[R, C], on
    the live grid) coarsened by ``guided.factor``, or load ``guided.checkpoint`` when it names one (its
    architecture, grid and factor must match). Returns ``(renderer, info, pairs)``: ``info`` the JSON-ready
    training record (losses, sizes, ``dataset_s`` / ``train_s`` wall times), ``pairs`` the training
    ``RenderData`` (8 freshly drawn pairs when loaded from a checkpoint)."""
    key = jax.random.PRNGKey(guided.seed)
    if guided.checkpoint:
        coarse = coarsen(h_demo, seen_demo, guided.factor).height
        loaded = load_renderer(guided.checkpoint, guided.renderer, tuple(coarse.shape), guided.factor)
        pairs = make_dataset(coarse, key, 8, guided.dataset)
        return loaded, {"checkpoint": str(guided.checkpoint)}, pairs
    trained, log, pairs, dataset_s = fit_renderer(h_demo, seen_demo, guided.factor, key, guided.pairs,
                                                  guided.renderer, guided.dataset, progress=progress,
                                                  checkpoint=checkpoint_out)
    return trained, _training_record(log, dataset_s), pairs


def guided_explorer_for(demo, guided: GuidedConfig, checkpoint_out: Path | None = None, progress: bool = True,
                        with_renderer: bool = False):
    """Train (or load) the renderer on ``demo.h_demo`` and return ``(explorer, info)``: the ``explorer`` callable
    of ``align_and_repeat`` (the guided walk with ``guided.explore``; ``align_and_repeat`` calls it with its
    ``LiveConfig.area_tolerance``, where each scene stops) and the renderer's training record plus
    ``renderer_s`` (wall time of training or loading). ``with_renderer``: ``(explorer, info, renderer)``, the
    trained renderer too (the live-phase videos re-run the walk with it)."""
    t0 = time.perf_counter()
    renderer, info, _ = renderer_for_demo(np.asarray(demo.h_demo), np.asarray(demo.seen), guided, checkpoint_out,
                                          progress)
    info = dict(info, renderer_s=time.perf_counter() - t0)
    explorer = guided_explorer(renderer, guided.explore)
    return (explorer, info, renderer) if with_renderer else (explorer, info)
