"""Evaluation: the official metrics and the paired bootstrap (:mod:`~trnet.evaluation.metrics`),
the evaluators (:mod:`~trnet.evaluation.evaluators`) and the pictures
(:mod:`~trnet.evaluation.pictures`, with the ``viz`` extra)."""

from trnet.evaluation.evaluators import evaluate, format_table
from trnet.evaluation.metrics import ForecastMetrics, paired_bootstrap

__all__ = ["ForecastMetrics", "evaluate", "format_table", "paired_bootstrap"]
