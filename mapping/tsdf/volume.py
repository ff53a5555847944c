"""TSDF integration of LiDAR scans with VDBFusion's rules, and mesh export.

`TSDFVolume(voxel_size, sdf_trunc, space_carving=False)` mirrors `vdbfusion.VDBVolume`:
`integrate(points, origin)` walks a 3D-DDA along each ray over [depth - trunc, depth + trunc] (from
the sensor when space carving), sets sdf = signed distance from the point to each voxel centre (sign
from its projection on the ray), and updates voxels with sdf > -trunc by a running weighted mean of
min(trunc, sdf). The voxels live in a hash of 8^3 voxel blocks (numba kernels, `mapping.tsdf.kernels`),
so memory grows with the observed surface, never with the scene's bounding box. The real vdbfusion
(Python <= 3.10, numpy < 2) is only the reference of the parity fixtures: tools/vdbfusion_parity.py.
"""

from collections.abc import Iterator

import numpy as np
import trimesh

from belief.voxel_hash import AXIS_OFFSET, pack_coords, unpack_keys
from mapping.spill import group_by_tile, unique_tiles
from mapping.tsdf.mesh import mesh_from_blocks
from mapping.tsdf.tiles import Tile, merge_tiles, tile_meshes, tile_of_blocks

# Measured with benchmarks/bench_tsdf.py on 2 cores (see the README): one thread integrates KITTI-sized
# scans faster than two, because the two-thread path records and then fuses every update.
DEFAULT_THREADS = 1
_MAX_LOAD = 0.5
_INITIAL_SLOTS = 1 << 13
# Pools start large and grow 4x: zeroed pages cost no memory until written (np.zeros maps them
# lazily), while copying a grown pool costs time. 1 << 16 blocks is a 100-scan drive at 0.1 m.
_INITIAL_BLOCKS = 1 << 16
_POOL_GROWTH = 4
# Multi-threaded integration records at most this many voxel updates (16 bytes each) between fusing.
_MAX_RECORDS = 1 << 22
# Block coordinates fit the 21 bits an axis of the packed keys (belief.voxel_hash), voxel indices 24.
MAX_BLOCK_COORD = AXIS_OFFSET - 1
# Open3D's VoxelBlockGrid meshing crashed the process (SIGSEGV) on 300k+ blocks in one call, and ran on 200k: a
# volume of more blocks than this is meshed tile by tile (mapping.tsdf.tiles) and the tiles merged.
MAX_BLOCKS_PER_MESHING = 100_000
# Tiles of a large volume's mesh: squares of this many blocks a side (64 blocks = 51.2 m at 0.1 m voxels).
MESH_TILE_BLOCKS = 64


def _check_points(points: np.ndarray, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Validate and convert to (N,3) float64 contiguous points, a (3,) float64 origin, and their extent:
    the largest absolute coordinate of either, metres.

    A (4,4) world <- sensor pose is accepted for the origin, like vdbfusion's extrinsic: its translation.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    points = np.ascontiguousarray(points, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)
    if origin.shape == (4, 4):
        origin = origin[:3, 3]
    origin = origin.reshape(-1)
    if origin.shape != (3,):
        raise ValueError(f"origin must have shape (3,) or be a (4, 4) pose, got {np.shape(origin)}")
    # NaN and inf propagate into the extremes: no separate pass over the points.
    extremes = [np.abs(origin).max()] + ([points.max(), -points.min()] if len(points) else [])
    extent = float(np.max(extremes))
    if not np.isfinite(extent):
        raise ValueError("points and origin must be finite (found NaN or inf)")
    return points, np.ascontiguousarray(origin), extent


class TSDFVolume:
    """A truncated signed distance field built from LiDAR rays, meshed with marching cubes.

    voxel_size and sdf_trunc in metres (stored as float32, as VDBFusion does); space_carving also
    updates the free space between the sensor and each point. threads: how many threads integrate
    (default DEFAULT_THREADS, the faster on KITTI-sized scans as measured; None: numba's thread count,
    all cores unless NUMBA_NUM_THREADS says otherwise); the result is identical bit for bit for any count.
    """

    def __init__(
        self, voxel_size: float, sdf_trunc: float, space_carving: bool = False, threads: int | None = DEFAULT_THREADS
    ):
        if not voxel_size > 0 or not sdf_trunc > 0:
            raise ValueError(f"voxel_size and sdf_trunc must be positive, got {voxel_size} and {sdf_trunc}")
        if threads is not None and threads < 1:
            raise ValueError(f"threads must be at least 1 (or None: all of numba's), got {threads}")
        self.voxel_size = float(np.float32(voxel_size))
        self.sdf_trunc = float(np.float32(sdf_trunc))
        self.space_carving = bool(space_carving)
        self._impl = _BlockHash(self, threads)

    def integrate(self, points: np.ndarray, origin: np.ndarray, weight: float = 1.0) -> None:
        """Fuse one scan: points (N,3) float64 world metres, origin (3,) sensor position in metres.

        weight (> 0) is the weight every update adds (VDBFusion's constant weighting).
        """
        if not weight > 0:
            raise ValueError(f"weight must be positive, got {weight}")
        points, origin, extent = _check_points(points, origin)
        if (extent + self.sdf_trunc) / self.voxel_size / 8 >= MAX_BLOCK_COORD:
            raise ValueError(f"points reach {extent:.0f} m from the world origin, beyond this volume's index range")
        if len(points):
            self._impl.integrate(points, origin, float(weight))

    def voxels(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every observed voxel: ijk (V,3) int64 grid index (centre at (ijk + 0.5) * voxel_size), tsdf (V,)
        float32 metres, weight (V,) float32; sorted by (i, j, k)."""
        ijk, tsdf, weight = self._impl.voxels()
        order = np.lexsort((ijk[:, 2], ijk[:, 1], ijk[:, 0]))
        return ijk[order], tsdf[order], weight[order]

    def extract_mesh(self, min_weight: float = 0.0) -> trimesh.Trimesh:
        """Marching-cubes mesh of the zero crossing (world metres), VDBFusion's fill_holes=False rules:
        a cube is meshed only when all 8 corner voxels are observed with weight >= min_weight. A volume of
        more than MAX_BLOCKS_PER_MESHING blocks is meshed in tiles and merged: the same triangles."""
        if self.n_blocks <= MAX_BLOCKS_PER_MESHING:
            return mesh_from_blocks(*self._impl.blocks(), self.voxel_size, float(min_weight))
        return merge_tiles([tile.mesh for tile in self.extract_tiles(min_weight)])

    def extract_tiles(self, min_weight: float = 0.0, tile_blocks: int = MESH_TILE_BLOCKS) -> Iterator[Tile]:
        """The mesh in square tiles of `tile_blocks` x `tile_blocks` blocks (mapping.tsdf.tiles), one Open3D
        call a tile: their union is `extract_mesh`'s triangles, each exactly once."""
        yield from tile_meshes(*self._impl.blocks(), self.voxel_size, float(min_weight), tile_blocks)

    @property
    def n_blocks(self) -> int:
        """Allocated 8^3 voxel blocks: the memory footprint is n_blocks * 4 KiB."""
        return self._impl.n_blocks

    def tile_blocks(self, side: float) -> int:
        """Blocks along a tile of `side` metres, which must be a whole number of blocks (8 voxels)."""
        blocks = round(side / (8 * self.voxel_size))
        if blocks < 1 or not np.isclose(blocks * 8 * self.voxel_size, side, rtol=1e-6):
            raise ValueError(f"tile side {side} m is not a whole number of {8 * self.voxel_size:g} m blocks")
        return blocks

    def resident_tiles(self, side: float) -> np.ndarray:
        """(T, 2) tiles of `side` metres (x, y) holding blocks: mapping.spill's store interface."""
        coords = unpack_keys(self._impl.live_keys())
        return unique_tiles(tile_of_blocks(coords, self.tile_blocks(side)))

    def pop_tiles(self, side: float, tiles: set[tuple[int, int]]) -> dict[tuple[int, int], dict[str, np.ndarray]]:
        """Remove the blocks of these tiles; returns each tile's block coords (B,3), tsdf and weights (B,512)."""
        coords, tsdf, weights = self._impl.blocks()
        groups = group_by_tile(tile_of_blocks(coords, self.tile_blocks(side)), tiles)
        out = {tile: {"coords": coords[r], "tsdf": tsdf[r], "weights": weights[r]} for tile, r in groups.items()}
        if groups:
            kept = np.ones(len(coords), bool)
            kept[np.concatenate(list(groups.values()))] = False
            self._impl.replace(coords[kept], tsdf[kept], weights[kept])
        return out

    def put(self, arrays: dict[str, np.ndarray]) -> None:
        """Take back blocks `pop_tiles` gave (none of them may be in the volume)."""
        self._impl.insert(arrays["coords"], arrays["tsdf"], arrays["weights"])

    def __getstate__(self) -> dict:
        """A run checkpoint's copy (mapping.checkpoint): the settings and the blocks, not the tables' spare room."""
        state = {k: getattr(self, k) for k in ("voxel_size", "sdf_trunc", "space_carving")}
        return {**state, "threads": len(self._impl._keys), "blocks": self._impl.blocks()}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["voxel_size"], state["sdf_trunc"], state["space_carving"], state["threads"])
        self._impl.insert(*state["blocks"])

    def __repr__(self) -> str:
        return (
            f"TSDFVolume(voxel_size={self.voxel_size:g}, sdf_trunc={self.sdf_trunc:g}, "
            f"space_carving={self.space_carving})"
        )


class _BlockHash:
    """P partitions, each an open-addressing hash of block keys -> rows of a (rows, 512, 2) float32 pool
    of (tsdf, weight) pairs, stacked as (P, slots) and (P, rows, 512, 2) arrays; P = threads."""

    def __init__(self, volume: TSDFVolume, threads: int | None):
        import numba

        from mapping.tsdf import kernels as tsdf_kernels

        threads = numba.get_num_threads() if threads is None else int(threads)

        self._k = tsdf_kernels
        self._volume = volume
        self._keys = np.full((threads, _INITIAL_SLOTS), tsdf_kernels.EMPTY_KEY, np.int64)
        self._index = np.zeros_like(self._keys)
        self._pool = np.zeros((threads, _INITIAL_BLOCKS, tsdf_kernels.BLOCK_VOXELS, 2), np.float32)
        self._n_blocks = np.zeros(threads, np.int64)
        self._ray_blocks = 0
        self._cache = tsdf_kernels.new_block_cache()
        self._no_records = (np.empty(0, np.int64), np.empty(0, np.int32), np.empty(0, np.float32))
        self._records = None

    @property
    def n_blocks(self) -> int:
        return int(self._n_blocks.sum())

    def _grow(self) -> None:
        """Double the hash tables, and the pools where one more ray could overfill them."""
        keys = np.full((len(self._keys), 2 * self._keys.shape[1]), self._k.EMPTY_KEY, np.int64)
        index = np.zeros_like(keys)
        for p in range(len(keys)):
            self._k.rehash(self._keys[p], self._index[p], keys[p], index[p])
        self._keys, self._index = keys, index
        used = int(self._n_blocks.max())
        if used + self._ray_blocks >= self._pool.shape[1]:
            self._grow_pool(used + 2 * self._ray_blocks)

    def _grow_pool(self, rows: int) -> None:
        """Pools of at least `rows` rows (4x the old size or more), the used rows copied."""
        used = int(self._n_blocks.max())
        rows = max(_POOL_GROWTH * self._pool.shape[1], rows)
        pool = np.zeros((len(self._keys), rows, *self._pool.shape[2:]), np.float32)
        pool[:, :used] = self._pool[:, :used]
        self._pool = pool

    def _max_blocks(self) -> int:
        """Blocks a partition may hold before the kernel pauses: one more ray could then overfill it."""
        return min(int(_MAX_LOAD * self._keys.shape[1]), self._pool.shape[1]) - self._ray_blocks

    def integrate(self, points: np.ndarray, origin: np.ndarray, weight: float) -> None:
        v = self._volume
        ray_length = 2 * v.sdf_trunc
        if v.space_carving:
            ray_length += np.sqrt(((points - origin) ** 2).sum(1).max())
        # A segment of length L crosses at most 3 * (L / cell size + 1) cells (voxels or blocks).
        self._ray_blocks = max(self._ray_blocks, 3 * (int(np.ceil(ray_length / (8 * v.voxel_size))) + 2))
        ray_voxels = 3 * (int(np.ceil(ray_length / v.voxel_size)) + 2)
        settings = (np.float32(v.voxel_size), np.float32(v.sdf_trunc), v.space_carving)
        if len(self._keys) == 1:
            self._integrate_one_thread(points, origin, settings, np.float32(weight))
        else:
            batch = max(1, _MAX_RECORDS // ray_voxels)
            for start in range(0, len(points), batch):
                self._integrate_recorded(
                    points[start : start + batch], origin, settings, np.float32(weight), ray_voxels
                )

    def _make_room(self) -> None:
        """Grow until every partition has room for one more ray's new blocks."""
        while self._max_blocks() <= self._n_blocks.max():
            self._grow()

    def _integrate_one_thread(self, points, origin, settings, weight) -> None:
        """Walk and fuse every ray in one pass (no records, no thread pool)."""
        next_ray = 0
        while next_ray < len(points):
            self._make_room()
            self._n_blocks[0], next_ray, _ = self._k.walk_rays(
                points,
                origin,
                *settings,
                weight,
                self._keys[0],
                self._index[0],
                self._pool[0],
                self._n_blocks[0],
                next_ray,
                self._max_blocks(),
                *self._cache,
                0,
                *self._no_records,
            )

    def _integrate_recorded(self, points, origin, settings, weight, ray_voxels) -> None:
        """Two phases, one thread each a share: thread c walks a contiguous share of the rays and records
        their updates; then the thread of partition p fuses p's records in ray order."""
        shares = len(self._keys)
        bounds = np.linspace(0, len(points), shares + 1).astype(np.int64)
        capacity = int(np.diff(bounds).max()) * ray_voxels
        if self._records is None or self._records[0].shape[1] < capacity:
            self._records = (
                np.empty((shares, capacity), np.int64),
                np.empty((shares, capacity), np.int32),
                np.empty((shares, capacity), np.float32),
            )
        n_records = np.zeros(shares, np.int64)
        self._k.record_chunks(points, origin, *settings, bounds, len(self._keys), *self._records, n_records)
        progress = np.zeros(len(self._keys), np.int64)
        done = shares * self._records[0].shape[1]
        while progress.min() < done:
            self._make_room()
            self._k.apply_records(
                *self._records,
                n_records,
                settings[1],
                weight,
                self._keys,
                self._index,
                self._pool,
                self._n_blocks,
                progress,
                self._max_blocks(),
            )

    def live_keys(self) -> np.ndarray:
        return self._keys[self._keys != self._k.EMPTY_KEY]

    def replace(self, coords: np.ndarray, tsdf: np.ndarray, weights: np.ndarray) -> None:
        """Hold exactly these blocks (B,3) with their (B,512) tsdf and weights: tables and pools rebuilt."""
        self._clear()
        self.insert(coords, tsdf, weights)

    def insert(self, coords: np.ndarray, tsdf: np.ndarray, weights: np.ndarray) -> None:
        """Add blocks (B,3) with their (B,512) tsdf and weights; a block already present is an error."""
        keys, parts = pack_coords(coords), len(self._keys)
        owner = self._k.block_owners(keys, parts)
        for p in range(parts):
            mine = np.flatnonzero(owner == p)
            while int(_MAX_LOAD * self._keys.shape[1]) <= self._n_blocks[p] + len(mine) + self._ray_blocks:
                self._grow()
            start = int(self._n_blocks[p])
            rows = np.arange(start, start + len(mine))
            if rows[-1:].size and rows[-1] >= self._pool.shape[1]:
                self._grow_pool(rows[-1] + 1)
            if not self._k.insert_keys(self._keys[p], self._index[p], keys[mine], rows):
                raise ValueError("insert: a block is already in the volume")
            self._pool[p, rows, :, 0] = tsdf[mine]
            self._pool[p, rows, :, 1] = weights[mine]
            self._n_blocks[p] = start + len(mine)
        self._cache = self._k.new_block_cache()

    def _clear(self) -> None:
        self._keys[:] = self._k.EMPTY_KEY
        self._index[:] = 0
        self._pool[:, : int(self._n_blocks.max())] = 0
        self._n_blocks[:] = 0
        self._cache = self._k.new_block_cache()

    def blocks(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All partitions' blocks: coordinates (B,3) int64 and their tsdf, weights (B,512) float32."""
        partition, slot = np.nonzero(self._keys != self._k.EMPTY_KEY)
        rows = self._index[partition, slot]
        coords = unpack_keys(self._keys[partition, slot])
        pool = self._pool[partition, rows]
        return coords, pool[..., 0], pool[..., 1]

    def voxels(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        block_coords, tsdf, weights = self.blocks()
        block, local = np.nonzero(weights > 0)
        offsets = np.stack([local & 7, (local >> 3) & 7, (local >> 6) & 7], 1)
        return block_coords[block] * 8 + offsets, tsdf[block, local], weights[block, local]
