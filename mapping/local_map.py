"""The local map of past scans that MapMOS segments together with the current scan.

A voxel hash at the odometry voxel size holding at most `max_points_per_voxel` points a voxel, each with
the index of the scan it came from. A full voxel takes no new points, so the oldest points survive
(MapMOS's rule; KISS-ICP 1.x also skips points within voxel/sqrt(max points) of one already there, MapMOS
does not). Pruning is by distance only, no decay in time, by the rule the belief prunes by
(`belief.voxel_hash.VoxelHashBacked.prune`: a voxel goes when its centre is `max_range` or farther from
the sensor).
"""

from typing import TYPE_CHECKING

import numba
import numpy as np

from belief.voxel_hash import VoxelHash, VoxelHashBacked

if TYPE_CHECKING:  # the odometry imports KISS-ICP; the local map needs only the config's fields
    from mapping.odometry import OdometryConfig


@numba.njit(cache=True, nogil=True)
def _append_until_full(counts, slots, slot_scans, rows, points, scan_index):
    """Append points[i] to voxel rows[i] unless that voxel already holds slots.shape[1] points."""
    capacity = slots.shape[1]
    for i in range(rows.shape[0]):
        row = rows[i]
        c = counts[row]
        if c < capacity:
            slots[row, c] = points[i]
            slot_scans[row, c] = scan_index
            counts[row] = c + 1


@numba.njit(cache=True, nogil=True)
def _gather_points(counts, slots, slot_scans, row_keys, rows, scan_index):
    """Points (M,3), scan indices (M,) and voxel keys (M,) held in `rows`, row then slot order; only those
    of scan `scan_index` unless it is negative."""
    total = 0
    for row in rows:
        for j in range(counts[row]):
            if scan_index < 0 or slot_scans[row, j] == scan_index:
                total += 1
    points = np.empty((total, 3), np.float64)
    scans = np.empty(total, np.int64)
    keys = np.empty(total, np.int64)
    k = 0
    for row in rows:
        for j in range(counts[row]):
            if scan_index < 0 or slot_scans[row, j] == scan_index:
                points[k] = slots[row, j]
                scans[k] = slot_scans[row, j]
                keys[k] = row_keys[row]
                k += 1
    return points, scans, keys


class LocalMap(VoxelHashBacked):
    """Timestamped points of past scans on a voxel hash, bounded per voxel and by range.

    >>> local_map = LocalMap.from_config(odometry.config)   # MapMOS: 0.5 m, 20 points a voxel, 100 m
    >>> local_map.add(world_points, scan_index)       # (N,3) metres, world frame
    >>> local_map.prune(sensor_position)              # (3,) metres; the dropped points' voxel keys and scans
    >>> local_map.scan_points(scan_index)             # (S,3) points of one scan, (S,) their voxel keys
    >>> local_map.points(), local_map.timestamps()    # (M,3), (M,) scan index of each point
    """

    def __init__(self, voxel_size: float, max_points_per_voxel: int, max_range: float):
        if max_points_per_voxel < 1:
            raise ValueError(f"max_points_per_voxel must be at least 1, got {max_points_per_voxel}")
        if not max_range > 0:
            raise ValueError(f"max_range must be positive, got {max_range}")
        self.max_points_per_voxel = int(max_points_per_voxel)
        self.max_range = float(max_range)
        self._hash = VoxelHash(
            voxel_size,
            {
                "count": ((), np.int64),
                "points": ((self.max_points_per_voxel, 3), np.float64),
                "scans": ((self.max_points_per_voxel,), np.int64),
            },
        )

    @classmethod
    def from_config(cls, config: "OdometryConfig") -> "LocalMap":
        """The local map MapMOS keeps beside KISS-ICP: the odometry's voxel size, points a voxel and max range."""
        return cls(config.voxel_size, config.max_points_per_voxel, config.max_range)

    def __len__(self) -> int:
        """Number of points in the map."""
        return int(self._hash.columns["count"].sum())

    @property
    def n_voxels(self) -> int:
        """Number of occupied voxels."""
        return len(self._hash)

    def add(self, points: np.ndarray, scan_index: int) -> None:
        """Add (N,3) world-frame points of scan `scan_index`; points falling in full voxels are dropped."""
        points = np.ascontiguousarray(points, dtype=np.float64)
        rows = self._hash.find_or_insert(self._hash.keys(points))
        columns = self._hash.columns
        _append_until_full(columns["count"], columns["points"], columns["scans"], rows, points, int(scan_index))

    def prune(self, center: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`VoxelHashBacked.prune`; returns the voxel key (D,) int64 and scan index (D,) of every point dropped."""
        rows = self._hash.rows_beyond(center, self.max_range)
        _, scans, keys = self._gather(rows)
        self._hash.remove(rows)
        return keys, scans

    def points_and_timestamps(self) -> tuple[np.ndarray, np.ndarray]:
        """All map points (M,3) metres and the scan index of each (M,), in one pass."""
        points, scans, _ = self._gather(self._hash.live_rows())
        return points, scans

    def scan_points(self, scan_index: int) -> tuple[np.ndarray, np.ndarray]:
        """The map points (S,3) metres of scan `scan_index`, in the order of `points()`, and their voxel keys (S,)."""
        points, _, keys = self._gather(self._hash.live_rows(), int(scan_index))
        return points, keys

    def _gather(self, rows: np.ndarray, scan_index: int = -1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        columns = self._hash.columns
        return _gather_points(
            columns["count"], columns["points"], columns["scans"], self._hash.row_keys, rows, scan_index
        )

    def points(self) -> np.ndarray:
        """(M,3) world-frame metres."""
        return self.points_and_timestamps()[0]

    def timestamps(self) -> np.ndarray:
        """(M,) int64 scan index of every point, in the order of `points()`."""
        return self.points_and_timestamps()[1]
