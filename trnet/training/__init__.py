"""Training: the loop with resume, DDP and a validation-selected epoch
(:mod:`~trnet.training.loop`) and the pipeline's jobs (:mod:`~trnet.training.jobs`)."""

from trnet.training.jobs import (
    build_cache,
    build_out_of_fold_cache,
    carve_validation,
    head_config_for,
    train_baseline,
    train_head,
)
from trnet.training.loop import TrainConfig, TrainResult, fit, global_mean, init_distributed

__all__ = ["TrainConfig", "TrainResult", "build_cache", "build_out_of_fold_cache",
           "carve_validation", "fit", "global_mean", "head_config_for", "init_distributed",
           "train_baseline", "train_head"]
