"""`mosmap eval`: moving-object scores of any folder of .label predictions against SemanticKITTI labels."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from mapping.io.semantic_kitti import is_moving, moving_targets, read_labels
from mos.metrics import IoUCounts
from mosmap_common import DataError


def label_files(folder: Path) -> dict[str, Path]:
    """stem -> path of every .label in `folder` (or in `folder/labels` for a sequence folder)."""
    if (folder / "labels").is_dir():
        folder = folder / "labels"
    if not folder.is_dir():
        raise DataError(f"{folder}: no such label folder")
    return {path.stem: path for path in sorted(folder.glob("*.label"))}


def add_scan(counts: IoUCounts, predicted: np.ndarray, truth: np.ndarray) -> None:
    """Count one scan's (N,) predicted labels against its (N,) ground-truth labels, every point, ground-truth
    classes 0-1 ignored, 251-259 moving: the one rule of `mosmap eval` and the pipeline's metrics.json."""
    counts.add(is_moving(predicted), moving_targets(truth))


def score_label_folders(predictions: str | os.PathLike, ground_truth: str | os.PathLike) -> dict:
    """Moving IoU / precision / recall (percent) over every ground-truth scan that has a prediction.

    Ground truth classes 0-1 are ignored; a label is moving when its class is 251-259. Files of one scan
    must have the same count; the result lists the ground-truth scans without a prediction.
    """
    predicted, truth = label_files(Path(predictions)), label_files(Path(ground_truth))
    if not truth:
        raise DataError(f"{ground_truth}: no .label files")
    matched = [stem for stem in truth if stem in predicted]
    if not matched:
        raise DataError(f"{predictions}: none of its .label files matches a scan of {ground_truth}")
    counts = IoUCounts()
    for stem in matched:
        gt = read_labels(truth[stem])
        add_scan(counts, read_labels(predicted[stem], len(gt), truth[stem]), gt)
    return {"scans": len(matched), "missing": [s for s in truth if s not in predicted], **counts.as_dict()}
