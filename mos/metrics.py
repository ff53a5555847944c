"""Moving-object segmentation scores: IoU, precision and recall of the moving class (SemanticKITTI MOS)."""

from __future__ import annotations

import math

import numpy as np

MOVING, STATIC, IGNORE = 1, 0, -1
STATIC_MOVABLE = 2  # a static point on a movable object (parked car, standing person): STATIC in every score


class IoUCounts:
    """Moving-class confusion counts; `iou`, `precision`, `recall` in percent (nan with nothing to count)."""

    def __init__(self) -> None:
        self.tp = self.fp = self.fn = self.tn = 0

    def add(self, predicted_moving: np.ndarray, targets: np.ndarray) -> None:
        """Count (N,) bool predictions against (N,) int8 targets (MOVING, else static; IGNORE rows skipped)."""
        labelled = targets != IGNORE
        predicted, truth = predicted_moving[labelled], targets[labelled] == MOVING
        self.tp += int((predicted & truth).sum())
        self.fp += int((predicted & ~truth).sum())
        self.fn += int((~predicted & truth).sum())
        self.tn += int((~predicted & ~truth).sum())

    @staticmethod
    def _percent(num: int, den: int) -> float:
        return 100.0 * num / den if den else math.nan

    @property
    def iou(self) -> float:
        return self._percent(self.tp, self.tp + self.fp + self.fn)

    @property
    def precision(self) -> float:
        return self._percent(self.tp, self.tp + self.fp)

    @property
    def recall(self) -> float:
        return self._percent(self.tp, self.tp + self.fn)

    @property
    def false_positive_rate(self) -> float:
        """Share of static points predicted moving, percent."""
        return self._percent(self.fp, self.fp + self.tn)

    def as_dict(self) -> dict:
        return {
            "iou": self.iou,
            "precision": self.precision,
            "recall": self.recall,
            "false_positive_rate": self.false_positive_rate,
            "tp": self.tp,
            "fp": self.fp,
            "fn": self.fn,
            "tn": self.tn,
        }
