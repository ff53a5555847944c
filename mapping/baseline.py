"""The 4DMOS-style baseline: a receding horizon of the last scans, fused point-wise, no map and no belief.

4DMOS (Mersch et al., RA-L 2022) predicts the last `horizon` scans together at every step and fuses each
point's predictions with a binary Bayes filter: the first observation is the logit alone, every later one
adds `logit - logodds(prior)` (prior 0.25); a scan leaves the buffer after `horizon` observations with
its fused label (moving where the sum is > 0). Here the same Scan2Map network plays 4DMOS's role: the
current scan is its scan input and the older scans of the buffer (their KISS-ICP downsampled points, as
in the local map) its map input, so a buffered scan's full-resolution point takes the map logit of its
nearest downsampled point. Points the network does not see (outside its range crop) are not observed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from mapping.odometry import transform
from mosmap_common import within_range

HORIZON = 10
PRIOR = 0.25


@dataclass
class _Buffered:
    index: int
    pose: np.ndarray
    world: np.ndarray
    down_world: np.ndarray
    nearest: np.ndarray
    log_odds: np.ndarray
    info: object


class RecedingHorizonMOS:
    """4DMOS's receding-horizon fusion around any Scan2Map predictor (`.config`, `.predict`)."""

    def __init__(self, predictor, horizon: int = HORIZON, prior: float = PRIOR):
        if horizon < 1 or not 0 < prior < 1:
            raise ValueError(f"horizon must be >= 1 and prior in (0, 1), got {horizon} and {prior}")
        self.predictor = predictor
        self.horizon = horizon
        self.prior_log_odds = float(np.log(prior / (1 - prior)))
        self.buffer: list[_Buffered] = []

    def step(self, index: int, points: np.ndarray, map_points: np.ndarray, pose: np.ndarray, info: object) -> list:
        """Observe scan `index` and re-observe the buffer; returns the scans leaving it.

        points (N,3) sensor frame, map_points (D,3) its downsampled points in the world frame, pose (4,4)
        world <- sensor; `info` is handed back with the scan. Each leaving scan is (world (N,3), pose,
        moving (N,) bool, info).
        """
        to_sensor = np.linalg.inv(pose)
        older = self.buffer
        map_sensor = transform(np.concatenate([b.down_world for b in older]), to_sensor) if older else np.zeros((0, 3))
        stamps = np.concatenate([np.full(len(b.down_world), b.index, np.float64) for b in older]) if older else []
        scan_logits, map_logits = self.predictor.predict(points, map_sensor, np.asarray(stamps), scan_index=index)
        config = self.predictor.config
        observed = within_range(map_sensor, config.min_range, config.max_range)
        start = 0
        for b in older:
            end = start + len(b.down_world)
            logits, seen = map_logits[start:end][b.nearest], observed[start:end][b.nearest]
            b.log_odds += np.where(seen, logits - self.prior_log_odds, 0.0)
            start = end
        down_sensor = transform(map_points, to_sensor)
        nearest = cKDTree(down_sensor).query(points)[1] if len(down_sensor) else np.zeros(len(points), np.int64)
        world = transform(points, pose)
        self.buffer.append(_Buffered(index, pose, world, map_points, nearest, scan_logits.astype(np.float64), info))
        return self._leaving(self.horizon)

    def flush(self) -> list:
        """Every scan still in the buffer, with the observations it got."""
        return self._leaving(0)

    def _leaving(self, keep_below: int) -> list:
        out = []
        while self.buffer and len(self.buffer) >= max(keep_below, 1):
            b = self.buffer.pop(0)
            out.append((b.world, b.pose, b.log_odds > 0, b.info))
        return out
