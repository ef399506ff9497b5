"""Evaluation: confusion-matrix metrics and the evaluation driver."""

from ggsd.eval.metrics import ConfusionMatrix, SegmentationScores

__all__ = ["ConfusionMatrix", "SegmentationScores"]
