"""The volumetric belief of MapMOS (paper Sec. III-C): voxel-wise log-odds of being moving.

A binary Bayes filter with prior 0.5 (log-odds 0), unclamped: each update adds, to every voxel hit,
the mean logit of the points that fell in it during that update (a voxel counts once per update, however
many points hit it). Unknown voxels read 0 (static). `prune` drops the voxels out of range of the
sensor (`VoxelHashBacked.prune`: centre at `max_range` or farther), which bounds memory by range rather
than by the length of a drive.
"""

import os

import numba
import numpy as np

from belief.voxel_hash import VoxelHash, VoxelHashBacked
from mosmap_common import DataError, atomic_path

_FORMAT = "mosmap-volumetric-belief-v1"


@numba.njit(cache=True, nogil=True)
def _add_mean_logits(log_odds, logit_sum, hit_count, rows, logits, touched):
    """log_odds[v] += mean of logits[rows == v] for every voxel v hit; scratch arrays are left zeroed."""
    n_touched = 0
    for i in range(rows.shape[0]):
        row = rows[i]
        if hit_count[row] == 0:
            touched[n_touched] = row
            n_touched += 1
        logit_sum[row] += logits[i]
        hit_count[row] += 1
    for j in range(n_touched):
        row = touched[j]
        log_odds[row] += logit_sum[row] / hit_count[row]
        logit_sum[row] = 0.0
        hit_count[row] = 0


@numba.njit(cache=True, nogil=True)
def _gather_or_zero(values, rows):
    out = np.zeros(rows.shape[0], np.float64)
    for i in range(rows.shape[0]):
        if rows[i] >= 0:
            out[i] = values[rows[i]]
    return out


class VolumetricBelief(VoxelHashBacked):
    """Voxel hash of log-odds that points are moving, fused with a binary Bayes filter.

    >>> belief = VolumetricBelief(voxel_size=0.25, max_range=150.0)
    >>> belief.update(points, logits)            # (N,3) world metres, (N,) network logits
    >>> moving = belief.query(points) > 0        # (N,) log-odds, 0 for unknown voxels
    >>> belief.prune(sensor_position)            # drop voxels whose centre is >= max_range away
    """

    def __init__(self, voxel_size: float = 0.25, max_range: float = 150.0):
        if not max_range > 0:
            raise ValueError(f"max_range must be positive, got {max_range}")
        self.max_range = float(max_range)
        self._hash = VoxelHash(
            voxel_size,
            {"log_odds": ((), np.float64), "logit_sum": ((), np.float64), "hit_count": ((), np.int32)},
        )

    def __len__(self) -> int:
        return len(self._hash)

    def update(self, points: np.ndarray, logits: np.ndarray) -> None:
        """Add the mean logit of the points in each voxel hit. points (N,3) world metres, logits (N,)."""
        logits = np.ascontiguousarray(logits, dtype=np.float64).reshape(-1)
        keys = self._hash.keys(points)
        if logits.shape[0] != keys.shape[0]:
            raise ValueError(f"got {keys.shape[0]} points but {logits.shape[0]} logits")
        if not np.isfinite(logits).all():
            raise ValueError("logits contain NaN or infinity")
        rows = self._hash.find_or_insert(keys)
        columns = self._hash.columns
        touched = np.empty(rows.shape[0], np.int64)
        _add_mean_logits(columns["log_odds"], columns["logit_sum"], columns["hit_count"], rows, logits, touched)

    def query(self, points: np.ndarray) -> np.ndarray:
        """(N,3) world metres -> (N,) log-odds of the voxel each point falls in (0 where unknown)."""
        rows = self._hash.find(self._hash.keys(points))
        return _gather_or_zero(self._hash.columns["log_odds"], rows)

    def voxels(self) -> tuple[np.ndarray, np.ndarray]:
        """Every voxel: centres (V,3) metres and log-odds (V,)."""
        rows = self._hash.live_rows()
        return self._hash.voxel_centers(rows), self._hash.columns["log_odds"][rows].copy()

    def save(self, path: str | os.PathLike) -> None:
        """Write the belief to an .npz file atomically (voxel keys and log-odds, with the settings)."""
        rows = self._hash.live_rows()
        with atomic_path(path) as tmp, tmp.open("wb") as handle:
            np.savez(
                handle,
                format=np.array(_FORMAT),
                voxel_size=np.float64(self.voxel_size),
                max_range=np.float64(self.max_range),
                keys=self._hash.row_keys[rows],
                log_odds=self._hash.columns["log_odds"][rows],
            )

    @classmethod
    def load(cls, path: str | os.PathLike) -> "VolumetricBelief":
        """Read a belief written by `save`; a DataError naming the file if it is not one."""
        try:
            with np.load(path, allow_pickle=False) as data:
                fields = {name: data[name] for name in data.files}
        except (OSError, ValueError) as error:
            raise DataError(f"{path}: not a readable .npz belief file ({error})") from None
        missing = {"format", "voxel_size", "max_range", "keys", "log_odds"} - set(fields)
        if missing or str(fields.get("format")) != _FORMAT:
            raise DataError(f"{path}: not a {_FORMAT} file (missing {sorted(missing)} or wrong format tag)")
        keys, log_odds = fields["keys"], fields["log_odds"]
        if keys.dtype != np.int64 or keys.shape != log_odds.shape or keys.ndim != 1 or (keys < 0).any():
            raise DataError(f"{path}: keys and log_odds must be two equal-length 1-D arrays of valid keys")
        if np.unique(keys).shape[0] != keys.shape[0]:
            raise DataError(f"{path}: duplicate voxel keys")
        belief = cls(float(fields["voxel_size"]), float(fields["max_range"]))
        rows = belief._hash.find_or_insert(keys)
        belief._hash.columns["log_odds"][rows] = log_odds
        return belief
