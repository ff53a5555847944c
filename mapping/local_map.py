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


@numba.njit(cache=True)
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


@numba.njit(cache=True)
def _gather_points(counts, slots, slot_scans, rows):
    total = 0
    for row in rows:
        total += counts[row]
    points = np.empty((total, 3), np.float64)
    scans = np.empty(total, np.int64)
    k = 0
    for row in rows:
        for j in range(counts[row]):
            points[k] = slots[row, j]
            scans[k] = slot_scans[row, j]
            k += 1
    return points, scans


class LocalMap(VoxelHashBacked):
    """Timestamped points of past scans on a voxel hash, bounded per voxel and by range.

    >>> local_map = LocalMap.from_config(odometry.config)   # MapMOS: 0.5 m, 20 points a voxel, 100 m
    >>> local_map.add(world_points, scan_index)       # (N,3) metres, world frame
    >>> local_map.prune(sensor_position)              # (3,) metres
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

    def points_and_timestamps(self) -> tuple[np.ndarray, np.ndarray]:
        """All map points (M,3) metres and the scan index of each (M,), in one pass."""
        columns = self._hash.columns
        return _gather_points(columns["count"], columns["points"], columns["scans"], self._hash.live_rows())

    def points(self) -> np.ndarray:
        """(M,3) world-frame metres."""
        return self.points_and_timestamps()[0]

    def timestamps(self) -> np.ndarray:
        """(M,) int64 scan index of every point, in the order of `points()`."""
        return self.points_and_timestamps()[1]
