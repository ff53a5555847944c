"""Numba kernels behind `mapping.tsdf.TSDFVolume`: VDBFusion's ray integration into a hash of 8^3 voxel blocks.

The arithmetic follows VDBFusion 0.1.6 (Vizzo et al., Sensors 2022, MIT licence) and the OpenVDB
`Ray<float>` / `DDA` it walks with, operation by operation and in the same precision (float32 where
they use float, float64 where they use double), so that the voxels match the real library bit for bit
except on rare rounding ties. Storage is ours: an open-addressing table of int64 block keys pointing
into a pool of (block, 512, 2) float32 (tsdf, weight) pairs, side by side so that an update touches
one cache line; local voxel index = x | y << 3 | z << 6.

Threads split the work by block ownership: a block belongs to one of P partitions (by a hash of its
key), each partition has its own table and pools, and partition p's thread walks every ray but only
updates its own blocks. Each voxel thus sees its updates in ray order, one thread at a time, and the
result is the same bit for bit for any number of threads.
"""

import numba as nb
import numpy as np

BLOCK_BITS = 3
BLOCK_VOXELS = 1 << (3 * BLOCK_BITS)
EMPTY_KEY = np.int64(-1)
_KEY_BITS = 21
_KEY_OFFSET = 1 << (_KEY_BITS - 1)
_KEY_MASK = (1 << _KEY_BITS) - 1
_FLT_MAX = np.float32(np.finfo(np.float32).max)


@nb.njit(cache=True, inline="always")
def pack_block_key(bx: int, by: int, bz: int) -> np.int64:
    """Block coordinates (each within +-2^20) -> one non-negative int64 key."""
    return (
        (np.int64(bx + _KEY_OFFSET) << (2 * _KEY_BITS))
        | (np.int64(by + _KEY_OFFSET) << _KEY_BITS)
        | np.int64(bz + _KEY_OFFSET)
    )


def unpack_block_keys(keys: np.ndarray) -> np.ndarray:
    """(B,) int64 keys -> (B, 3) int64 block coordinates."""
    keys = keys.astype(np.int64)
    return np.stack([(keys >> (2 * _KEY_BITS)) & _KEY_MASK, (keys >> _KEY_BITS) & _KEY_MASK, keys & _KEY_MASK], 1) - _KEY_OFFSET


@nb.njit(cache=True, inline="always")
def _key_hash(key):
    return (np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(24)


@nb.njit(cache=True, inline="always")
def block_owner(key, n_partitions):
    """The partition (0 .. n_partitions-1) that stores the block with this key."""
    return np.int64((_key_hash(key) >> np.uint64(32)) % np.uint64(n_partitions))


@nb.njit(cache=True, inline="always")
def _find_slot(table_keys, key):
    mask = table_keys.shape[0] - 1
    s = np.int64(_key_hash(key) & np.uint64(mask))
    while table_keys[s] != key and table_keys[s] != EMPTY_KEY:
        s = (s + 1) & mask
    return s


@nb.njit(cache=True)
def rehash(old_keys, old_index, new_keys, new_index):
    """Re-insert every occupied slot of (old_keys, old_index) into the empty, larger (new_keys, new_index)."""
    for i in range(old_keys.shape[0]):
        if old_keys[i] != EMPTY_KEY:
            s = _find_slot(new_keys, old_keys[i])
            new_keys[s] = old_keys[i]
            new_index[s] = old_index[i]


@nb.njit(cache=True, inline="always", error_model="numpy")
def _axis_setup(direction, inv_dir, voxel, pos, t0):
    """One axis of OpenVDB's DDA::init in float32: (step, next crossing time, time between crossings)."""
    if direction == np.float32(0.0):
        return 0, _FLT_MAX, _FLT_MAX
    if inv_dir > np.float32(0.0):
        return 1, t0 + (np.float32(voxel + 1) - pos) * inv_dir, inv_dir
    return -1, t0 + (np.float32(voxel) - pos) * inv_dir, -inv_dir


@nb.njit(cache=True, inline="always")
def _step(next_t, delta, voxel, step, point, origin, vs_d, half_vs_d):
    """Advance the DDA one voxel along one axis: (crossing time, next crossing time, voxel index,
    whether a new block was entered, point - voxel centre, voxel centre - origin) on that axis."""
    voxel += step
    centre = voxel * vs_d + half_vs_d
    return next_t, next_t + delta, voxel, (voxel & 7) == (0 if step > 0 else 7), point - centre, centre - origin


@nb.njit(cache=True, parallel=True)
def integrate_partitions(
    points, origin, voxel_size, sdf_trunc, space_carving, weight,
    table_keys, table_index, pool, n_blocks, next_ray, max_blocks,
):
    """Integrate rays origin -> points[next_ray[p]:] into every partition p, one thread a partition.

    table_keys, table_index (P, slots) int64; pool (P, rows, 512, 2) float32; n_blocks,
    next_ray (P,) int64 are updated in place. See `integrate_owned_rays` for the rest.
    """
    n_partitions = table_keys.shape[0]
    for p in nb.prange(n_partitions):
        n_blocks[p], next_ray[p] = integrate_owned_rays(
            points, origin, voxel_size, sdf_trunc, space_carving, weight, table_keys[p], table_index[p],
            pool[p], n_blocks[p], next_ray[p], max_blocks, p, n_partitions,
        )


@nb.njit(cache=True, error_model="numpy")
def integrate_owned_rays(
    points, origin, voxel_size, sdf_trunc, space_carving, weight,
    table_keys, table_index, pool, n_blocks, start, max_blocks, partition, n_partitions,
):
    """Integrate rays origin -> points[start:] into the blocks this partition owns; returns
    (n_blocks, next ray).

    points (N,3) float64 world metres; origin (3,) float64; voxel_size, sdf_trunc, weight float32.
    Stops early, before ray r, once the table or pools could overflow (`n_blocks` beyond
    `max_blocks`, which leaves room for one ray's worth of new blocks): the caller grows them and
    resumes at r. Points at the origin are skipped (their ray has no direction).
    """
    vs_d = np.float64(voxel_size)
    inv_vs_d = 1.0 / vs_d
    half_vs_d = vs_d / 2.0
    neg_trunc = -sdf_trunc
    ox, oy, oz = origin[0], origin[1], origin[2]
    eye_x = np.float32(np.float64(np.float32(ox)) * inv_vs_d)
    eye_y = np.float32(np.float64(np.float32(oy)) * inv_vs_d)
    eye_z = np.float32(np.float64(np.float32(oz)) * inv_vs_d)
    # Recently used blocks, by their coordinates mod 8: neighbouring rays mostly meet the same few
    # blocks, and this skips 9 in 10 lookups in the (much larger, cache-missing) hash table.
    cache_keys = np.full(512, EMPTY_KEY, np.int64)
    cache_rows = np.zeros(512, np.int64)
    for r in range(start, points.shape[0]):
        if n_blocks > max_blocks:
            return n_blocks, r
        px, py, pz = points[r, 0], points[r, 1], points[r, 2]
        ddx, ddy, ddz = px - ox, py - oy, pz - oz
        norm = np.sqrt(ddx * ddx + ddy * ddy + ddz * ddz)
        if norm == 0.0:
            continue
        # World ray in float (Ray<float>), then worldToIndex: scale eye and direction, renormalise.
        inv_norm = 1.0 / norm
        depth = np.float32(norm)
        t0 = np.float32(0.0) if space_carving else depth - sdf_trunc
        t1 = depth + sdf_trunc
        dx = np.float32(np.float64(np.float32(ddx * inv_norm)) * inv_vs_d)
        dy = np.float32(np.float64(np.float32(ddy * inv_norm)) * inv_vs_d)
        dz = np.float32(np.float64(np.float32(ddz * inv_norm)) * inv_vs_d)
        length = np.float32(np.sqrt(np.float64(dx * dx + dy * dy + dz * dz)))
        dx, dy, dz = dx / length, dy / length, dz / length
        t0 = length * t0
        t1 = length * t1
        pos_x, pos_y, pos_z = eye_x + dx * t0, eye_y + dy * t0, eye_z + dz * t0
        vx, vy, vz = np.int64(np.floor(pos_x)), np.int64(np.floor(pos_y)), np.int64(np.floor(pos_z))
        one = np.float32(1.0)
        step_x, next_x, delta_x = _axis_setup(dx, one / dx, vx, pos_x, t0)
        step_y, next_y, delta_y = _axis_setup(dy, one / dy, vy, pos_y, t0)
        step_z, next_z, delta_z = _axis_setup(dz, one / dz, vz, pos_z, t0)
        entered = True  # into a new block: look it up (first voxel, then on crossing a multiple of 8)
        owned = False
        block = 0
        key = EMPTY_KEY
        near = 0
        # Voxel centre offsets, recomputed (same formula as VDBFusion) only for the axis that stepped.
        cx, cy, cz = vx * vs_d + half_vs_d, vy * vs_d + half_vs_d, vz * vs_d + half_vs_d
        ax, ay, az = px - cx, py - cy, pz - cz
        ex, ey, ez = cx - ox, cy - oy, cz - oz
        while True:
            if entered:
                entered = False
                bx, by, bz = vx >> BLOCK_BITS, vy >> BLOCK_BITS, vz >> BLOCK_BITS
                key = pack_block_key(bx, by, bz)
                owned = n_partitions == 1 or block_owner(key, n_partitions) == partition
                near = (bx & 7) | ((by & 7) << 3) | ((bz & 7) << 6)
                block = cache_rows[near] if cache_keys[near] == key else -1
            proj = ex * ax + ey * ay + ez * az
            # VDBFusion's sign = proj / |proj| is NaN at proj == 0, which fails its sdf > -trunc test.
            if owned and proj != 0.0:
                dist = np.sqrt(ax * ax + ay * ay + az * az)
                sdf = np.float32(dist if proj > 0.0 else -dist)
                if sdf > neg_trunc:
                    if block < 0:
                        s = _find_slot(table_keys, key)
                        if table_keys[s] == EMPTY_KEY:
                            table_keys[s] = key
                            table_index[s] = n_blocks
                            n_blocks += 1
                        block = table_index[s]
                        cache_keys[near] = key
                        cache_rows[near] = block
                    local = (vx & 7) | ((vy & 7) << 3) | ((vz & 7) << 6)
                    last_w = pool[block, local, 1]
                    new_w = weight + last_w
                    pool[block, local, 0] = (pool[block, local, 0] * last_w + min(sdf_trunc, sdf) * weight) / new_w
                    pool[block, local, 1] = new_w
            # OpenVDB's math::MinIndex, ties included: x only when strictly smallest, then y before z.
            if next_x < next_y and next_x < next_z:
                t, next_x, vx, entered, ax, ex = _step(next_x, delta_x, vx, step_x, px, ox, vs_d, half_vs_d)
            elif next_y < next_z:
                t, next_y, vy, entered, ay, ey = _step(next_y, delta_y, vy, step_y, py, oy, vs_d, half_vs_d)
            else:
                t, next_z, vz, entered, az, ez = _step(next_z, delta_z, vz, step_z, pz, oz, vs_d, half_vs_d)
            if not t <= t1:
                break
    return n_blocks, points.shape[0]
