"""Layer 3: predictive uncertainty -- deep ensembles, MC-dropout and MIMO trained by one sweep-friendly
trainer (``make_train(method, net, settings) -> train(key, data, hyper)``), one predictor interface
(``predict`` -> ``Prediction(mean, var, epistemic, aleatoric)``), losses and ``metrics``."""
from arj.uq import losses, metrics
from arj.uq.predict import Prediction, combine, predict
from arj.uq.trainer import (METHOD_KINDS, Data, Hyper, Method, TrainSettings, deep_ensemble, make_hyper,
                            make_train, mc_dropout, mimo, split_output, stack_heads, stack_hypers)

__all__ = ["losses", "metrics", "Prediction", "combine", "predict", "METHOD_KINDS", "Data", "Hyper", "Method",
           "TrainSettings", "deep_ensemble", "make_hyper", "make_train", "mc_dropout", "mimo", "split_output",
           "stack_heads", "stack_hypers"]
