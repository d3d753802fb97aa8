"""Layer 3: learned baselines of Chapter 5 -- behavioural cloning (BC-1/50/100, Table 5.1) and coarse-to-fine
(C2F, C2F*, Tables 5.1 and 5.2), evaluated on the same live scenes and success checks as align-and-repeat.

``arj.baselines.common``: planar offsets, wrist observations with randomised lighting, the batched MSE
trainer, checkpoints and the replay of the recorded interaction; ``bc``; ``c2f``; ``study``: what the
reach and one-shot studies call (data, training, checkpoints, rollouts, metrics per row)."""
from arj.baselines import bc, c2f, common
from arj.baselines.bc import BCSettings
from arj.baselines.c2f import C2FSettings
from arj.baselines.common import NetSettings, Regressor, TrainConfig

__all__ = ["bc", "c2f", "common", "BCSettings", "C2FSettings", "NetSettings", "Regressor", "TrainConfig"]
