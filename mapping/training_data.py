"""MOS training samples from labelled drives, replayed through the pipeline's odometry and local map.

A sequence is replayed once (KISS-ICP odometry, then `LocalMap.add` + `prune` per scan, exactly as the
pipeline does) and the result is cached on disk as one .npz: the estimated poses, which scan points
survived the odometry range crop, and the *timeline* of every point that ever entered the local map
(the scan it came from, the last scan whose prediction still saw it, whether it was moving when it was
captured). Any sample i is then rebuilt without replaying: the scan's kept points in its sensor frame
and the map as it was before scan i, moved into that frame, with labels for both. The network sees the
same sensor-frame inputs in training as `ScanToMapMOS.predict` gets in the pipeline.

Map labels: in a simulated drive (it has agents.json) every map point's label is the label of the scan
point it was taken from. For other data (real SemanticKITTI), MapMOS's rule: 0.5 m voxels vote +1 for a
moving and -1 for a static labelled scan point over the whole sequence, and a map point is moving where
its voxel's vote is positive.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from belief.voxel_hash import VoxelHash
from mapping.io.semantic_kitti import SemanticKittiSequence, moving_targets
from mapping.local_map import LocalMap
from mapping.odometry import Odometry, OdometryConfig, transform
from mos.metrics import IGNORE, MOVING, STATIC
from mos.train import Sample
from mosmap_common import DataError, write_bytes_atomic

CACHE_VERSION = 1
MAP_VOTE_VOXEL = 0.5
_MIX = np.array([0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9], dtype=np.uint64)


def cache_key(sequence: SemanticKittiSequence, config: OdometryConfig) -> str:
    """Hash of what a replay depends on: the cache version, the odometry config and every scan/label file."""
    digest = hashlib.sha256(f"{CACHE_VERSION}|{config.model_dump_json()}".encode())
    for index, scan_file in enumerate(sequence.scan_files):
        for path in (scan_file, sequence.label_file(index)):
            stat = path.stat() if path.exists() else None
            digest.update(f"{path.name}:{stat.st_size if stat else -1}:{stat.st_mtime_ns if stat else -1}".encode())
    return digest.hexdigest()[:20]


@dataclass(frozen=True)
class ReplayedSequence:
    """A replayed, labelled sequence; `sample(i)` rebuilds scan i with the local map before it.

    poses (K,4,4) world <- sensor from odometry; kept_bits / kept_offsets: packed (N_i,) masks of scan
    points inside the odometry range crop; map_xyz (P,3) float32 world metres, map_scan (P,) scan each
    point came from, map_until (P,) last scan whose prediction saw it, map_targets (P,) int8.
    """

    sequence: SemanticKittiSequence
    poses: np.ndarray
    kept_bits: np.ndarray
    kept_offsets: np.ndarray
    map_xyz: np.ndarray
    map_scan: np.ndarray
    map_until: np.ndarray
    map_targets: np.ndarray

    def __len__(self) -> int:
        return len(self.poses)

    def kept(self, index: int, num_points: int) -> np.ndarray:
        """(num_points,) bool: which points of scan `index` the odometry kept."""
        bits = self.kept_bits[self.kept_offsets[index] : self.kept_offsets[index + 1]]
        return np.unpackbits(bits, count=num_points).astype(bool)

    def sample(self, index: int) -> Sample:
        """Scan `index` (sensor frame, kept points) and the local map before it, moved into that frame."""
        scan = self.sequence.scan(index)[:, :3].astype(np.float64)
        kept = self.kept(index, len(scan))
        in_map = (self.map_scan < index) & (self.map_until >= index)
        world_to_sensor = np.linalg.inv(self.poses[index])
        return Sample(
            scan_xyz=scan[kept].astype(np.float32),
            scan_targets=moving_targets(self.sequence.labels(index))[kept],
            map_xyz=transform(self.map_xyz[in_map].astype(np.float64), world_to_sensor).astype(np.float32),
            map_scan=self.map_scan[in_map].astype(np.int64),
            map_targets=self.map_targets[in_map],
            scan_index=index,
        )


def replay(
    sequence: SemanticKittiSequence,
    config: OdometryConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, np.ndarray]:
    """Replay a labelled sequence through odometry and the local map; the arrays of a ReplayedSequence."""
    config = config or OdometryConfig()
    if not sequence.labels_dir.is_dir():
        raise DataError(f"{sequence.labels_dir}: no labels folder; training needs labelled scans")
    exact_map_labels = (sequence.folder / "agents.json").is_file()
    odometry = Odometry(config)
    local_map = LocalMap.from_config(config)
    votes = VoxelHash(MAP_VOTE_VOXEL, {"vote": ((), np.int64)})
    n = len(sequence)
    kept_bits, kept_offsets = [], [0]
    added_xyz, added_targets, alive = [], [], []
    until: list[np.ndarray] = []
    previous_counts = np.zeros(0, np.int64)
    for index in range(n):
        scan = sequence.scan(index)
        targets = moving_targets(sequence.labels(index))
        result = odometry.register(scan[:, :3].astype(np.float64), sequence.point_times(index))
        mask = np.zeros(len(scan), bool)
        mask[result.kept] = True
        kept_bits.append(np.packbits(mask))
        kept_offsets.append(kept_offsets[-1] + len(kept_bits[-1]))

        scan_world = result.world_points()
        scan_targets = targets[result.kept]
        labelled = scan_targets != IGNORE
        rows = votes.find_or_insert(votes.keys(scan_world[labelled]))
        np.add.at(votes.columns["vote"], rows, np.where(scan_targets[labelled] == MOVING, 1, -1))

        local_map.add(result.map_points, index)
        local_map.prune(result.position)
        points, stamps = local_map.points_and_timestamps()
        accepted = points[stamps == index]
        _, nearest = cKDTree(scan_world).query(accepted)
        added_xyz.append(accepted)
        added_targets.append(scan_targets[nearest])
        alive.append(np.ones(len(accepted), bool))
        until.append(np.full(len(accepted), n, np.int32))

        counts = np.bincount(stamps, minlength=index + 1)
        for shrunk in np.flatnonzero(counts[: len(previous_counts)] < previous_counts):
            still = _rows_in(added_xyz[shrunk], points[stamps == shrunk])
            gone = alive[shrunk] & ~still
            until[shrunk][gone] = index
            alive[shrunk] &= still
        previous_counts = counts
        if progress is not None:
            progress(index + 1, n)

    map_xyz = np.concatenate(added_xyz) if added_xyz else np.zeros((0, 3))
    map_targets = np.concatenate(added_targets).astype(np.int8)
    if not exact_map_labels:
        vote_rows = votes.find(votes.keys(map_xyz))
        vote = np.where(vote_rows >= 0, votes.columns["vote"][np.maximum(vote_rows, 0)], 0)
        map_targets = np.where(vote > 0, MOVING, STATIC).astype(np.int8)
    return {
        "poses": odometry.poses,
        "kept_bits": np.concatenate(kept_bits),
        "kept_offsets": np.asarray(kept_offsets, np.int64),
        "map_xyz": map_xyz.astype(np.float32),
        "map_scan": np.concatenate([np.full(len(a), i, np.int32) for i, a in enumerate(added_xyz)]),
        "map_until": np.concatenate(until),
        "map_targets": map_targets,
    }


def _rows_in(candidates: np.ndarray, present: np.ndarray) -> np.ndarray:
    """(C,) bool: which rows of (C,3) float64 `candidates` occur in (P,3) `present` (exact copies).

    Rows are compared by a 64-bit mix of their coordinates' bits (a collision among the few million
    points of a drive is vanishingly unlikely), so the search is one integer sort.
    """
    return np.isin(_row_hash(candidates), _row_hash(present))


def _row_hash(points: np.ndarray) -> np.ndarray:
    bits = np.ascontiguousarray(points, dtype=np.float64).view(np.uint64).reshape(-1, 3)
    with np.errstate(over="ignore"):
        return bits[:, 0] * _MIX[0] ^ bits[:, 1] * _MIX[1] ^ bits[:, 2] * _MIX[2]


def load_replayed(
    sequence: SemanticKittiSequence,
    cache_dir: str | os.PathLike,
    config: OdometryConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> ReplayedSequence:
    """The replayed sequence from `cache_dir`, replaying (and caching) it when the cache is missing or stale."""
    config = config or OdometryConfig()
    key = cache_key(sequence, config)
    path = Path(cache_dir) / f"{sequence.folder.name}-{key}.npz"
    arrays = None
    if path.is_file():
        try:
            with np.load(path, allow_pickle=False) as stored:
                meta = json.loads(str(stored["meta"]))
                if meta.get("version") == CACHE_VERSION and meta.get("key") == key:
                    arrays = {name: stored[name] for name in stored.files if name != "meta"}
        except (OSError, ValueError, KeyError):
            arrays = None
    if arrays is None:
        arrays = replay(sequence, config, progress)
        buffer = io.BytesIO()
        meta = {"version": CACHE_VERSION, "key": key, "sequence": str(sequence.folder)}
        np.savez(buffer, meta=np.array(json.dumps(meta)), **arrays)
        write_bytes_atomic(path, buffer.getvalue())
    return ReplayedSequence(sequence=sequence, **arrays)
