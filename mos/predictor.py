"""ScanToMapMOS: moving-object logits for a scan and its local map from MapMOS's sparse 4D U-Net.

Input encoding follows MapMOS (PRBonn/MapMOS, src/mapmos/mapmos_net.py and pipeline.py):
- every point is (x, y, z, t) with t = 0 for the current scan and t = -1 for every map point, and
  x, y, z divided by the voxel size (0.1 m) then floored into 4D voxels;
- the single feature is the normalised age 1 + (i_max - i) / (i_max - i_min) over all scan and map
  points given to the network, where i is the index of the scan a point came from. MapMOS's pipeline
  passes `scan_index * ones` for the scan and each map point's scan index, so the current scan is the
  newest: feature 1 for the scan, up to 2 for the oldest map point, all 1 when every index is equal;
- points in one voxel average their features; every point reads its voxel's logit back (slice);
- MapMOS crops scan and map to `max_range_mos` (50 m) around the sensor *before* predicting, so its
  output has fewer labels than the scan has points. Here every input point gets a logit: points not
  within min_range < |p| < max_range (`mosmap_common.within_range`) are not seen by the network, do not
  take part in the age normalisation, and get logit 0 (OUTSIDE_CROP_LOGIT): "no evidence", i.e. static
  under label = logit > 0 and neutral in a log-odds belief.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch

from mos.checkpoint import load_checkpoint, network_from_state_dict
from mos.config import MOSConfig
from mos.network import MinkUNet14
from mos.sparse import slice_points, voxelize
from mosmap_common import within_range

DEFAULT_WEIGHTS = Path(__file__).parent / "weights" / "default.pt"
OUTSIDE_CROP_LOGIT = 0.0
SCAN_TIME = 0.0
MAP_TIME = -1.0


def normalized_age(indices: torch.Tensor) -> torch.Tensor:
    """(N,) scan indices -> (N,) float32 feature 1 + (i_max - i) / (i_max - i_min), all 1 if constant."""
    indices = indices.to(torch.float32)
    i_max, i_min = indices.max(), indices.min()
    if i_max == i_min:
        return torch.ones_like(indices)
    return 1 + (i_max - indices) / (i_max - i_min)


def point_logits(
    network: MinkUNet14, points: torch.Tensor, feats: torch.Tensor, voxel_size: float, batch: torch.Tensor | None = None
) -> torch.Tensor:
    """(N,) logit of every point: voxelise (N, 4) [x, y, z, t] with (N, 1) feats, run, slice back.

    Differentiable; `batch` (N,) int sample index for a training batch, None for one sample.
    """
    voxels, point_to_voxel = voxelize(points, feats, voxel_size, batch)
    return slice_points(network(voxels), point_to_voxel).reshape(-1)


class ScanToMapMOS:
    """Moving object segmentation of a LiDAR scan and its local map (MapMOS's Scan2Map network).

    `ScanToMapMOS()` loads mosmap's shipped weights (mos/weights/default.pt) when present and warns
    and starts from fresh weights otherwise; `ScanToMapMOS.from_checkpoint(path)` loads a file.
    `.network` is the torch module.
    """

    def __init__(self, config: MOSConfig | None = None, network: MinkUNet14 | None = None):
        if network is None:
            if DEFAULT_WEIGHTS.is_file():
                state_dict, stored, _ = load_checkpoint(DEFAULT_WEIGHTS)
                network = network_from_state_dict(state_dict, str(DEFAULT_WEIGHTS))
                config = config or stored
            else:
                warnings.warn(
                    f"no default MOS weights at {DEFAULT_WEIGHTS}: using freshly initialised (untrained) weights",
                    stacklevel=2,
                )
                network = MinkUNet14()
        self.config = config or MOSConfig()
        self.network = network.to(self.config.device)

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str | None = None) -> ScanToMapMOS:
        """Load a mosmap checkpoint (see mos.checkpoint); `device` overrides the default "cpu"."""
        state_dict, config, _ = load_checkpoint(path)
        if device is not None:
            config = config.model_copy(update={"device": device})
        return cls(config, network_from_state_dict(state_dict, str(path)))

    def predict(
        self,
        scan_points: np.ndarray,
        map_points: np.ndarray,
        map_timestamps: np.ndarray,
        scan_index: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Moving logits (> 0 = moving) for every scan point (N,) and every map point (M,), float32.

        scan_points (N, 3) and map_points (M, 3): metres, in the current sensor frame.
        map_timestamps (M,): index of the scan each map point came from. scan_index: the current
        scan's index, newer than every map point; None takes max(map_timestamps) + 1. Points outside
        the config's range crop get OUTSIDE_CROP_LOGIT (0).
        """
        scan_points, map_points, map_timestamps = _validated(scan_points, map_points, map_timestamps)
        if scan_index is None:
            scan_index = float(map_timestamps.max()) + 1 if len(map_timestamps) else 0.0
        elif len(map_timestamps) and map_timestamps.max() > scan_index:
            raise ValueError(f"map_timestamps up to {map_timestamps.max()} are newer than scan_index {scan_index}")
        scan_keep, map_keep = self._in_crop(scan_points), self._in_crop(map_points)
        scan_logits = np.full(len(scan_points), OUTSIDE_CROP_LOGIT, dtype=np.float32)
        map_logits = np.full(len(map_points), OUTSIDE_CROP_LOGIT, dtype=np.float32)
        num_scan = int(scan_keep.sum())
        if num_scan + int(map_keep.sum()) == 0:
            return scan_logits, map_logits
        device = self.config.device
        xyz = torch.from_numpy(np.concatenate([scan_points[scan_keep], map_points[map_keep]])).to(device)
        times = torch.full((len(xyz), 1), MAP_TIME, device=device)
        times[:num_scan] = SCAN_TIME
        indices = torch.cat(
            [
                torch.full((num_scan,), float(scan_index)),
                torch.from_numpy(map_timestamps[map_keep]).to(torch.float32),
            ]
        ).to(device)
        self.network.eval()
        with torch.inference_mode():
            logits = (
                point_logits(
                    self.network,
                    torch.cat([xyz, times], 1),
                    normalized_age(indices).view(-1, 1),
                    self.config.voxel_size,
                )
                .cpu()
                .numpy()
            )
        scan_logits[scan_keep] = logits[:num_scan]
        map_logits[map_keep] = logits[num_scan:]
        return scan_logits, map_logits

    def _in_crop(self, points: np.ndarray) -> np.ndarray:
        return within_range(points, self.config.min_range, self.config.max_range)


def _validated(scan_points, map_points, map_timestamps) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    scan_points = np.asarray(scan_points, dtype=np.float32)
    map_points = np.asarray(map_points, dtype=np.float32)
    map_timestamps = np.asarray(map_timestamps, dtype=np.float64)
    for name, pts in (("scan_points", scan_points), ("map_points", map_points)):
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"{name} must be (N, 3) metres, got shape {pts.shape}")
        if not np.isfinite(pts).all():
            raise ValueError(f"{name} has {int((~np.isfinite(pts)).any(1).sum())} non-finite points")
    if map_timestamps.shape != (len(map_points),):
        raise ValueError(f"map_timestamps must be ({len(map_points)},), got shape {map_timestamps.shape}")
    return scan_points, map_points, map_timestamps
