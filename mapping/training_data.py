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
from functools import cached_property
from pathlib import Path

import numba
import numpy as np
from scipy.spatial import cKDTree

from belief.voxel_hash import VoxelHash
from mapping.io.semantic_kitti import SemanticKittiSequence, moving_targets
from mapping.local_map import LocalMap
from mapping.odometry import Odometry, OdometryConfig, map_downsample, transform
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
    point came from, map_until (P,) last scan whose prediction saw it, map_targets (P,) int8; config: the
    odometry settings of the replay.
    """

    sequence: SemanticKittiSequence
    poses: np.ndarray
    kept_bits: np.ndarray
    kept_offsets: np.ndarray
    map_xyz: np.ndarray
    map_scan: np.ndarray
    map_until: np.ndarray
    map_targets: np.ndarray
    config: OdometryConfig

    def __len__(self) -> int:
        return len(self.poses)

    def kept(self, index: int, num_points: int) -> np.ndarray:
        """(num_points,) bool: which points of scan `index` the odometry kept."""
        bits = self.kept_bits[self.kept_offsets[index] : self.kept_offsets[index + 1]]
        return np.unpackbits(bits, count=num_points).astype(bool)

    def sample(self, index: int, history: int | None = None) -> Sample:
        """Scan `index` (sensor frame, kept points) and the local map before it, moved into that frame.

        `history` k: the map of a drive that started k scans earlier instead (`drive_start_map`).
        """
        scan = self.sequence.scan(index)[:, :3].astype(np.float64)
        kept = self.kept(index, len(scan))
        if history is None:
            in_map = (self.map_scan < index) & (self.map_until >= index)
            map_xyz, map_scan, map_targets = self.map_xyz[in_map], self.map_scan[in_map], self.map_targets[in_map]
        else:
            if history < 1:
                raise ValueError(f"history must be at least 1 scan, got {history}")
            map_xyz, map_scan, map_targets = self.drive_start_map(max(0, index - history), index)
        return Sample(
            scan_xyz=scan[kept].astype(np.float32),
            scan_targets=moving_targets(self.sequence.labels(index), movable=True)[kept],
            map_xyz=transform(map_xyz.astype(np.float64), np.linalg.inv(self.poses[index])).astype(np.float32),
            map_scan=map_scan.astype(np.int64),
            map_targets=map_targets,
            scan_index=index,
        )

    def drive_start_map(self, first: int, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The local map before scan `index` of a drive that started at scan `first`: world (M,3), scans (M,), targets.

        Scans first..index-1 go into a fresh LocalMap at the replayed poses, downsampled, added and pruned
        as the pipeline does (their points as registered, not deskewed), labelled by the replay's rule:
        the scan point each map point copies, or (no agents.json) its 0.5 m voxel's vote. The replayed
        map's points of those scans are not that map: a full voxel takes no new points, so late in a
        drive a scan leaves points only where the map had room.
        """
        if not 0 <= first <= index:
            raise ValueError(f"a drive start needs 0 <= first <= index, got first {first}, index {index}")
        local_map = LocalMap.from_config(self.config)
        worlds, targets = {}, {}
        for j in range(first, index):
            scan = self.sequence.scan(j)[:, :3].astype(np.float64)
            kept = self.kept(j, len(scan))
            frame = np.ascontiguousarray(scan[kept])
            worlds[j], targets[j] = transform(frame, self.poses[j]), moving_targets(self.sequence.labels(j))[kept]
            local_map.add(transform(map_downsample(frame, self.config.voxel_size), self.poses[j]), j)
            local_map.prune(self.poses[j][:3, 3])
        points, scans = local_map.points_and_timestamps()
        labels = np.empty(len(points), np.int8)
        for j in worlds:
            rows = scans == j
            labels[rows] = targets[j][_nearest(worlds[j], points[rows])]
        if not _exact_map_labels(self.sequence):
            votes = self._map_votes
            rows = votes.find(votes.keys(points))
            labels = np.where(rows >= 0, votes.columns["target"][np.maximum(rows, 0)], labels).astype(np.int8)
        return points, scans, labels

    @cached_property
    def _map_votes(self) -> VoxelHash:
        """The replayed map's targets on the vote voxels (one target a voxel: its vote labels all its points)."""
        votes = VoxelHash(MAP_VOTE_VOXEL, {"target": ((), np.int8)})
        rows = votes.find_or_insert(votes.keys(self.map_xyz))  # may grow the columns: index them after
        votes.columns["target"][rows] = self.map_targets
        return votes


def _exact_map_labels(sequence: SemanticKittiSequence) -> bool:
    """Whether map points take their scan point's label (a simulated drive) rather than a voxel vote."""
    return (sequence.folder / "agents.json").is_file()


def replay(
    sequence: SemanticKittiSequence,
    config: OdometryConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, np.ndarray]:
    """Replay a labelled sequence through odometry and the local map; the arrays of a ReplayedSequence."""
    config = config or OdometryConfig()
    if not sequence.labels_dir.is_dir():
        raise DataError(f"{sequence.labels_dir}: no labels folder; training needs labelled scans")
    exact_map_labels = _exact_map_labels(sequence)
    odometry = Odometry(config)
    local_map = LocalMap.from_config(config)
    votes = VoxelHash(MAP_VOTE_VOXEL, {"vote": ((), np.int64)})
    n = len(sequence)
    kept_bits, kept_offsets = [], [0]
    added_xyz, added_keys, added_targets, dropped = [], [], [], []
    for index in range(n):
        scan = sequence.scan(index)
        targets = moving_targets(sequence.labels(index))
        times = sequence.point_times(index) if config.deskew else None  # only deskewing reads them
        result = odometry.register(scan[:, :3].astype(np.float64), times)
        mask = np.zeros(len(scan), bool)
        mask[result.kept] = True
        kept_bits.append(np.packbits(mask))
        kept_offsets.append(kept_offsets[-1] + len(kept_bits[-1]))

        scan_world = result.world_points()
        scan_targets = targets[result.kept]
        local_map.add(result.map_points, index)
        dropped.append(local_map.prune(result.position))
        accepted, keys = local_map.scan_points(index)
        added_xyz.append(accepted)
        added_keys.append(keys)
        if exact_map_labels:
            added_targets.append(scan_targets[_nearest(scan_world, accepted)])
        else:
            _vote(votes, scan_world, scan_targets)
        if progress is not None:
            progress(index + 1, n)

    map_xyz = np.concatenate(added_xyz)
    map_scan = np.concatenate([np.full(len(a), i, np.int32) for i, a in enumerate(added_xyz)])
    return {
        "poses": odometry.poses,
        "kept_bits": np.concatenate(kept_bits),
        "kept_offsets": np.asarray(kept_offsets, np.int64),
        "map_xyz": map_xyz.astype(np.float32),
        "map_scan": map_scan,
        "map_until": _until(map_scan, np.concatenate(added_keys), dropped, n),
        "map_targets": np.concatenate(added_targets).astype(np.int8) if exact_map_labels else _voted(votes, map_xyz),
    }


def _vote(votes: VoxelHash, points: np.ndarray, targets: np.ndarray) -> None:
    """Add +1 for each moving and -1 for each static labelled point of (N,3) `points` to its voxel's vote."""
    labelled = targets != IGNORE
    rows = votes.find_or_insert(votes.keys(points[labelled]))
    np.add.at(votes.columns["vote"], rows, np.where(targets[labelled] == MOVING, 1, -1))


def _voted(votes: VoxelHash, points: np.ndarray) -> np.ndarray:
    """(N,) int8 targets of (N,3) `points`: moving where their voxel's vote is positive, else static."""
    rows = votes.find(votes.keys(points))
    vote = np.where(rows >= 0, votes.columns["vote"][np.maximum(rows, 0)], 0)
    return np.where(vote > 0, MOVING, STATIC).astype(np.int8)


def _until(
    map_scan: np.ndarray, map_keys: np.ndarray, dropped: list[tuple[np.ndarray, np.ndarray]], n: int
) -> np.ndarray:
    """(P,) int32: the scan whose prune dropped each map point, n for points the map kept to the end.

    map_scan / map_keys (P,): each point's scan and voxel key; dropped[t]: the voxel keys and scans of the
    points scan t's prune dropped. A voxel goes with all its points and a scan adds points once, so the
    pair (scan, voxel key) names a point's drop.
    """
    dropped_keys = np.concatenate([keys for keys, _ in dropped])
    dropped_at = np.repeat(np.arange(len(dropped), dtype=np.int32), [len(keys) for keys, _ in dropped])
    _, voxel_ids = np.unique(np.concatenate([map_keys, dropped_keys]), return_inverse=True)  # dense, < P + D
    scans = np.concatenate([map_scan, *(scans for _, scans in dropped)]).astype(np.int64)
    pairs = scans * (len(voxel_ids) + 1) + voxel_ids
    map_pairs, dropped_pairs = pairs[: len(map_keys)], pairs[len(map_keys) :]
    order = np.argsort(dropped_pairs)
    sorted_pairs = np.append(dropped_pairs[order], np.iinfo(np.int64).max)
    sorted_at = np.append(dropped_at[order], n)
    at = np.searchsorted(sorted_pairs, map_pairs)
    return np.where(sorted_pairs[at] == map_pairs, sorted_at[at], n).astype(np.int32)


def _nearest(points: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """(Q,) index of the row of (N,3) `points` nearest each of (Q,3) `queries`, cKDTree's answer: a query
    that is a copy of exactly one point (the map's downsampled points are copies of their scan's) is looked
    up, the tree searches for the rest."""
    bits = _bits(points)
    index = _copy_rows(bits, _bits(queries), (2 * len(bits) + 1).bit_length())
    missing = np.flatnonzero(index < 0)
    if len(missing):
        index[missing] = cKDTree(points).query(queries[missing])[1]
    return index


def _bits(points: np.ndarray) -> np.ndarray:
    """(N,3) float64 metres -> (N,3) uint64 bit patterns, -0 made +0: equal coordinates, equal bits."""
    return (np.asarray(points, np.float64) + 0.0).view(np.uint64)


@numba.njit(cache=True)
def _copy_rows(points, queries, slot_bits):
    """(Q,) index of the one row of (N,3) `points` equal to each row of (Q,3) `queries`, -1 where none or
    several are; uint64 bits (`_bits`), looked up in an open-addressing table of 2**slot_bits slots."""
    shift = np.uint64(64 - slot_bits)
    mask = (1 << slot_bits) - 1
    table = np.full(mask + 1, -1, np.int64)
    repeated = np.zeros(points.shape[0], np.bool_)
    for i in range(points.shape[0]):
        slot = _probe(table, points, points[i], shift, mask)
        if table[slot] >= 0:
            repeated[table[slot]] = True
        else:
            table[slot] = i
    index = np.empty(queries.shape[0], np.int64)
    for q in range(queries.shape[0]):
        row = table[_probe(table, points, queries[q], shift, mask)]
        index[q] = -1 if row < 0 or repeated[row] else row
    return index


@numba.njit(cache=True, inline="always")
def _probe(table, points, row, shift, mask):
    """The slot holding the point equal to `row` (3,) uint64, or the empty slot where it would go."""
    slot = np.int64((row[0] * _MIX[0] ^ row[1] * _MIX[1] ^ row[2] * _MIX[2]) >> shift)
    while table[slot] >= 0:
        other = points[table[slot]]
        if other[0] == row[0] and other[1] == row[1] and other[2] == row[2]:
            break
        slot = (slot + 1) & mask
    return slot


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
    return ReplayedSequence(sequence=sequence, config=config, **arrays)
