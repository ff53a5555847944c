"""A growable voxel hash: int64 voxel keys -> dense rows of per-voxel data (numba, open addressing).

Keys pack the integer voxel coordinates `floor(p / voxel_size)` into 21 bits an axis (about +-1048k voxels,
+-262 km at 0.25 m): `pack_key`, `pack_coords`, `key_index`, `unpack_keys` and the Fibonacci hash `hash_key`
are the one definition of that packing, which the TSDF's block table (`mapping.tsdf.kernels`) shares.
Slots use linear probing with tombstones; a row is the index into the per-voxel
columns (numpy arrays whose first axis is the row) that the owner declares. Removed rows go on a free
stack and are zeroed, so a recycled row always starts from zero; the slot table and the columns are
rebuilt smaller when many voxels were removed, so memory follows the live voxel count, not the history.
"""

from collections.abc import Mapping

import numba
import numpy as np

AXIS_BITS = 21
AXIS_OFFSET = 1 << (AXIS_BITS - 1)
AXIS_MASK = (1 << AXIS_BITS) - 1
EMPTY = -1
TOMBSTONE = -2
MAX_LOAD = 0.5
HASH_MULTIPLIER = np.uint64(0x9E3779B97F4A7C15)  # 2^64 / golden ratio: Fibonacci hashing
_MIN_SLOT_BITS = 10
_MIN_ROWS = 1024


@numba.njit(cache=True, inline="always")
def pack_key(ix, iy, iz) -> np.int64:
    """Integer voxel coordinates (each within +-2^20) -> one non-negative int64 key, x in the highest bits."""
    return (
        ((np.int64(ix) + AXIS_OFFSET) << (2 * AXIS_BITS))
        | ((np.int64(iy) + AXIS_OFFSET) << AXIS_BITS)
        | (np.int64(iz) + AXIS_OFFSET)
    )


def pack_coords(ijk: np.ndarray) -> np.ndarray:
    """(N,3) integer voxel coordinates -> (N,) int64 keys: `pack_key` over numpy arrays."""
    ijk = np.asarray(ijk, np.int64) + AXIS_OFFSET
    return (ijk[:, 0] << (2 * AXIS_BITS)) | (ijk[:, 1] << AXIS_BITS) | ijk[:, 2]


@numba.njit(cache=True, inline="always")
def hash_key(key: np.int64) -> np.uint64:
    """Fibonacci hash of a key: its high bits are well mixed (take them with a right shift)."""
    return np.uint64(key) * HASH_MULTIPLIER


@numba.njit(cache=True, nogil=True)
def _pack_keys(points: np.ndarray, voxel_size: float) -> tuple[np.ndarray, int]:
    """(N,3) metres -> (N,) int64 keys; second value is the first bad row (non-finite or too far), or -1.

    Divides (rather than multiplying by the inverse) so voxels match KISS-ICP's `floor(p / voxel_size)`."""
    n = points.shape[0]
    keys = np.empty(n, np.int64)
    for i in range(n):
        vx, vy, vz = points[i, 0] / voxel_size, points[i, 1] / voxel_size, points[i, 2] / voxel_size
        if not (np.abs(vx) < AXIS_OFFSET - 1 and np.abs(vy) < AXIS_OFFSET - 1 and np.abs(vz) < AXIS_OFFSET - 1):
            return keys, i
        keys[i] = pack_key(np.floor(vx), np.floor(vy), np.floor(vz))
    return keys, -1


@numba.njit(cache=True, inline="always")
def key_index(key: np.int64, axis: int) -> np.int64:
    """Integer voxel coordinate along `axis` (0, 1, 2 = x, y, z) of a packed key."""
    return ((key >> (AXIS_BITS * (2 - axis))) & AXIS_MASK) - AXIS_OFFSET


@numba.njit(cache=True, nogil=True)
def unpack_keys(keys: np.ndarray) -> np.ndarray:
    """(N,) int64 keys -> (N,3) int64 integer voxel coordinates."""
    coords = np.empty((keys.shape[0], 3), np.int64)
    for i in range(keys.shape[0]):
        for axis in range(3):
            coords[i, axis] = key_index(keys[i], axis)
    return coords


@numba.njit(cache=True, inline="always")
def _home_slot(key: np.int64, shift: np.uint64) -> np.int64:
    return np.int64(hash_key(key) >> shift)


@numba.njit(cache=True, nogil=True)
def _find_rows(slot_keys, slot_rows, shift, keys):
    """Row of every key, -1 where the key is absent."""
    mask = slot_keys.shape[0] - 1
    rows = np.empty(keys.shape[0], np.int64)
    for i in range(keys.shape[0]):
        key = keys[i]
        s = _home_slot(key, shift)
        row = -1
        while True:
            k = slot_keys[s]
            if k == key:
                row = slot_rows[s]
                break
            if k == EMPTY:
                break
            s = (s + 1) & mask
        rows[i] = row
    return rows


@numba.njit(cache=True, nogil=True)
def _find_or_insert_rows(slot_keys, slot_rows, shift, row_keys, free_rows, n_free, row_span, keys):
    """Row of every key, inserting absent keys with rows popped from the free stack.

    Returns (rows, n_free, row_span, n_new_slots): the caller guarantees enough free rows and empty slots.
    """
    mask = slot_keys.shape[0] - 1
    rows = np.empty(keys.shape[0], np.int64)
    new_slots = 0
    for i in range(keys.shape[0]):
        key = keys[i]
        s = _home_slot(key, shift)
        reuse = -1
        while True:
            k = slot_keys[s]
            if k == key:
                rows[i] = slot_rows[s]
                break
            if k == EMPTY:
                if reuse < 0:
                    reuse = s
                    new_slots += 1
                n_free -= 1
                row = free_rows[n_free]
                if row >= row_span:
                    row_span = row + 1
                slot_keys[reuse] = key
                slot_rows[reuse] = row
                row_keys[row] = key
                rows[i] = row
                break
            if k == TOMBSTONE and reuse < 0:
                reuse = s
            s = (s + 1) & mask
    return rows, n_free, row_span, new_slots


@numba.njit(cache=True, nogil=True)
def _remove_rows(slot_keys, slot_rows, shift, row_keys, free_rows, n_free, rows):
    """Tombstone the slots of `rows`, mark the rows free and push them on the free stack; returns n_free."""
    mask = slot_keys.shape[0] - 1
    for i in range(rows.shape[0]):
        row = rows[i]
        key = row_keys[row]
        s = _home_slot(key, shift)
        while slot_keys[s] != key:
            s = (s + 1) & mask
        slot_keys[s] = TOMBSTONE
        row_keys[row] = EMPTY
        free_rows[n_free] = row
        n_free += 1
    return n_free


@numba.njit(cache=True, nogil=True)
def _fill_slots(slot_keys, slot_rows, shift, row_keys):
    """Insert every live row (row_keys >= 0) into an empty slot table."""
    mask = slot_keys.shape[0] - 1
    for row in range(row_keys.shape[0]):
        key = row_keys[row]
        if key < 0:
            continue
        s = _home_slot(key, shift)
        while slot_keys[s] != EMPTY:
            s = (s + 1) & mask
        slot_keys[s] = key
        slot_rows[s] = row


@numba.njit(cache=True, nogil=True)
def _beyond_mask(row_keys, voxel_size, center, max_range):
    """(R,) bool: the row is live and its voxel centre is max_range or farther from center.

    Branch-free so that the compiler vectorises it: this pass over every voxel is most of a prune.
    """
    far = np.empty(row_keys.shape[0], np.bool_)
    limit = max_range * max_range
    for row in range(row_keys.shape[0]):
        key = row_keys[row]
        dx = (key_index(key, 0) + 0.5) * voxel_size - center[0]
        dy = (key_index(key, 1) + 0.5) * voxel_size - center[1]
        dz = (key_index(key, 2) + 0.5) * voxel_size - center[2]
        far[row] = (key >= 0) & (dx * dx + dy * dy + dz * dz >= limit)
    return far


def as_center(center) -> np.ndarray:
    """A pruning centre as a (3,) float64 array; a clear error for anything else."""
    array = np.asarray(center, dtype=np.float64).reshape(-1)
    if array.shape != (3,) or not np.isfinite(array).all():
        raise ValueError(f"center must be 3 finite numbers, got {array.tolist()}")
    return array


def _pow2_at_least(n: int, minimum: int) -> int:
    return max(minimum, 1 << max(0, int(n - 1).bit_length()))


def _row_capacity_for(n_rows: int) -> int:
    return max(_MIN_ROWS, -(-n_rows // _MIN_ROWS) * _MIN_ROWS)


class VoxelHash:
    """Voxel keys mapped to rows of owner-declared per-voxel columns.

    `columns` maps a name to `(shape_per_voxel, dtype)`; `self.columns[name]` is then an array of shape
    `(row_capacity, *shape_per_voxel)`. Rows of live voxels are `self.live_rows()`; every live row is
    below `self.row_span` (never-used rows are handed out lowest first), so per-row kernels scan only
    that prefix.
    """

    def __init__(self, voxel_size: float, columns: Mapping[str, tuple[tuple[int, ...], type]]):
        if not voxel_size > 0:
            raise ValueError(f"voxel_size must be positive, got {voxel_size}")
        self.voxel_size = float(voxel_size)
        self.columns = {name: np.zeros((_MIN_ROWS, *shape), dtype) for name, (shape, dtype) in columns.items()}
        self.row_keys = np.full(_MIN_ROWS, EMPTY, np.int64)
        self.row_span = 0
        self._set_free_rows(np.empty(0, np.int32), first_unused=0)
        self._rebuild_slots(1 << _MIN_SLOT_BITS)

    def __len__(self) -> int:
        return self.row_keys.shape[0] - self.n_free

    @property
    def nbytes(self) -> int:
        """Bytes held by the table and the columns (what pruning releases)."""
        arrays = [self.slot_keys, self.slot_rows, self.row_keys, self.free_rows, *self.columns.values()]
        return sum(a.nbytes for a in arrays)

    def keys(self, points: np.ndarray) -> np.ndarray:
        """(N,3) metres -> (N,) int64 voxel keys; a clear error for non-finite or out-of-range points."""
        points = np.ascontiguousarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {points.shape}")
        keys, bad = _pack_keys(points, self.voxel_size)
        if bad >= 0:
            limit = (AXIS_OFFSET - 1) * self.voxel_size
            raise ValueError(f"point {bad} = {points[bad].tolist()} is not finite or beyond +-{limit:.0f} m")
        return keys

    def find(self, keys: np.ndarray) -> np.ndarray:
        """(N,) keys -> (N,) rows, -1 where the voxel is unknown."""
        return _find_rows(self.slot_keys, self.slot_rows, self._shift, keys)

    def find_or_insert(self, keys: np.ndarray) -> np.ndarray:
        """(N,) keys -> (N,) rows, creating zeroed rows for new voxels."""
        self._reserve(keys.shape[0])
        rows, self.n_free, self.row_span, new_slots = _find_or_insert_rows(
            self.slot_keys, self.slot_rows, self._shift, self.row_keys, self.free_rows, self.n_free, self.row_span, keys
        )
        self._used_slots += new_slots
        return rows

    def live_rows(self) -> np.ndarray:
        """(V,) rows of the voxels present, in row order."""
        return np.flatnonzero(self.row_keys[: self.row_span] >= 0)

    def rows_beyond(self, center: np.ndarray, max_range: float) -> np.ndarray:
        """Rows of the voxels out of range of `center` (3,) metres: centre at max_range metres or farther
        (the complement of mosmap_common.within_range's upper bound, applied to the voxel centre)."""
        span = self.row_span
        return np.flatnonzero(_beyond_mask(self.row_keys[:span], self.voxel_size, as_center(center), max_range))

    def voxel_centers(self, rows: np.ndarray) -> np.ndarray:
        """(R,) rows -> (R,3) voxel centres in metres."""
        return (unpack_keys(self.row_keys[rows]) + 0.5) * self.voxel_size

    def remove(self, rows: np.ndarray) -> None:
        """Drop the voxels in `rows` (unique, live); their columns are zeroed for reuse."""
        if rows.shape[0] == 0:
            return
        self.n_free = _remove_rows(
            self.slot_keys, self.slot_rows, self._shift, self.row_keys, self.free_rows, self.n_free, rows
        )
        for column in self.columns.values():
            column[rows] = 0
        if len(self) < self.row_keys.shape[0] // 4 and self.row_keys.shape[0] > _MIN_ROWS:
            self._compact_rows()
        elif self._used_slots > 2 * max(len(self), 1) and self.slot_keys.shape[0] > (1 << _MIN_SLOT_BITS):
            self._rebuild_slots(self._slot_count_for(len(self)))

    def _slot_count_for(self, n_keys: int) -> int:
        return _pow2_at_least(int(np.ceil(n_keys / MAX_LOAD)) + 1, 1 << _MIN_SLOT_BITS)

    def _reserve(self, n_new: int) -> None:
        """Make room for up to `n_new` new voxels: enough free rows and empty slots under the load limit."""
        if self.n_free < n_new:
            self._resize_rows(_row_capacity_for(max(len(self) + n_new, 3 * self.row_keys.shape[0] // 2)))
        if self._used_slots + n_new > MAX_LOAD * self.slot_keys.shape[0]:
            self._rebuild_slots(self._slot_count_for(len(self) + n_new))

    def _resize_rows(self, capacity: int) -> None:
        """Grow the columns to `capacity` rows, keeping row numbers."""
        old = self.row_keys.shape[0]
        for name, column in self.columns.items():
            grown = np.zeros((capacity, *column.shape[1:]), column.dtype)
            grown[:old] = column
            self.columns[name] = grown
        self.row_keys = np.concatenate([self.row_keys, np.full(capacity - old, EMPTY, np.int64)])
        self._set_free_rows(self.free_rows[: self.n_free], first_unused=old)

    def _compact_rows(self) -> None:
        """Move the live rows to the front and shrink the columns to fit them (rare; after big prunes)."""
        live = self.live_rows()
        capacity = _row_capacity_for(2 * live.shape[0])
        for name, column in self.columns.items():
            shrunk = np.zeros((capacity, *column.shape[1:]), column.dtype)
            shrunk[: live.shape[0]] = column[live]
            self.columns[name] = shrunk
        live_keys = self.row_keys[live]
        self.row_keys = np.full(capacity, EMPTY, np.int64)
        self.row_keys[: live.shape[0]] = live_keys
        self.row_span = live.shape[0]
        self._set_free_rows(np.empty(0, np.int32), first_unused=live.shape[0])
        self._rebuild_slots(self._slot_count_for(live.shape[0]))

    def _set_free_rows(self, free: np.ndarray, first_unused: int) -> None:
        """Free stack = every row from `first_unused` on (popped lowest first) under the reusable `free`."""
        capacity = self.row_keys.shape[0]
        unused = np.arange(capacity - 1, first_unused - 1, -1, dtype=np.int32)
        self.n_free = free.shape[0] + unused.shape[0]
        self.free_rows = np.empty(capacity, np.int32)
        self.free_rows[: self.n_free] = np.concatenate([unused, free])

    def _rebuild_slots(self, n_slots: int) -> None:
        self.slot_keys = np.full(n_slots, EMPTY, np.int64)
        self.slot_rows = np.empty(n_slots, np.int32)
        self._shift = np.uint64(64 - (n_slots.bit_length() - 1))
        _fill_slots(self.slot_keys, self.slot_rows, self._shift, self.row_keys)
        self._used_slots = len(self)


class VoxelHashBacked:
    """Base of the structures kept in a `VoxelHash` at `self._hash` and bounded by `self.max_range` metres
    (the belief, the local map)."""

    _hash: VoxelHash
    max_range: float

    def prune(self, center: np.ndarray) -> None:
        """Drop every voxel whose centre lies max_range metres or farther from `center` (3,) metres, the
        sensor position: memory then follows the range, not the length of a drive.

        MapMOS's C++ measures the voxel's minimum corner instead of its centre (and KISS-ICP's own map
        the voxel's first point): the kept sets differ by at most half a voxel diagonal.
        """
        self._hash.remove(self._hash.rows_beyond(center, self.max_range))

    @property
    def voxel_size(self) -> float:
        """Voxel edge, metres."""
        return self._hash.voxel_size

    @property
    def nbytes(self) -> int:
        """Bytes of memory held (what pruning bounds)."""
        return self._hash.nbytes
