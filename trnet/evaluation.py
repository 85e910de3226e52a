"""Evaluate a :class:`~trnet.TwoStage` over your own batches: the first-stage / refined table
and the paired bootstrap, in one call.

    from trnet import TwoStage, evaluate, format_table

    model = TwoStage.from_pretrained("my_head", predictor=my_predictor, adapter=my_adapter)
    result = evaluate(model, my_val_loader)           # any iterable of your batches
    print(format_table(result))                       # minADE/minFDE/MR/brier at k=6 and k=1
    result["paired"]["minFDE"]                        # {"change", "ci", "p_no_gain", ...}

The metrics are those of :class:`trnet.metrics.ForecastMetrics` (the official Argoverse
definitions by default; ``convention="nuscenes"`` for nuScenes); the bootstrap pairs the two
stages sample by sample (:func:`trnet.metrics.paired_bootstrap`; negative change: refinement is
better).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

from trnet.jobs import evaluate_batches, format_table
from trnet.twostage import TwoStage

__all__ = ["evaluate", "format_table"]


def evaluate(model: TwoStage, batches: Iterable[Any], convention: str = "argoverse",
             ks: Sequence[int] = (6, 1), progress: bool = False,
             total: int | None = None) -> dict:
    """Both stages of ``model`` over ``batches`` (each what ``model.adapter`` accepts, with the
    ground truth its ``targets(batch)`` returns). Returns ``{"num_samples", "first_stage",
    "refined", "paired", ...}``; ``format_table(result)`` prints it. ``total`` (the number of
    batches) sizes the progress bar."""
    if not isinstance(model, TwoStage):
        raise TypeError(f"evaluate: model: expected a trnet.TwoStage (TRNet.wrap(predictor) or "
                        f"TwoStage.from_pretrained(...)), got {type(model).__name__}")
    was_training = model.training
    try:
        return evaluate_batches(model.predictor, model.adapter, model.trnet, batches,
                                convention, ks, progress, total)
    finally:
        model.train(was_training)
