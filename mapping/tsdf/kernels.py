"""Numba kernels behind `mapping.tsdf.TSDFVolume`: VDBFusion's ray integration into a hash of 8^3 voxel blocks.

The arithmetic follows VDBFusion 0.1.6 (Vizzo et al., Sensors 2022, MIT licence) and the OpenVDB
`Ray<float>` / `DDA` it walks with, operation by operation and in the same precision (float32 where
they use float, float64 where they use double), so that the voxels match the real library bit for bit
except on rare rounding ties. Storage is ours: an open-addressing table of int64 block keys (packed and hashed as
`belief.voxel_hash` packs voxel keys) pointing
into a pool of (block, 512, 2) float32 (tsdf, weight) pairs, side by side so that an update touches
one cache line; local voxel index = x | y << 3 | z << 6.

Threads split the work in two phases. Phase 1: thread c walks a contiguous share of the rays and
records its voxel updates (block key, voxel, sdf). Phase 2: a block belongs to one of P partitions (by
a hash of its key), each with its own table and pool, and partition p's thread fuses p's records share
after share. Each voxel thus sees its updates in ray order, one thread at a time, and the result is the
same bit for bit for any number of threads. One thread fuses while it walks, with no records.
"""

import numba as nb
import numpy as np

from belief.voxel_hash import AXIS_BITS, EMPTY, hash_key, pack_key

BLOCK_BITS = 3
BLOCK_VOXELS = 1 << (3 * BLOCK_BITS)
EMPTY_KEY = np.int64(EMPTY)
_FLT_MAX = np.float32(np.finfo(np.float32).max)


@nb.njit(cache=True, inline="always")
def _key_hash(key):
    return hash_key(key) >> np.uint64(24)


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


@nb.njit(cache=True, nogil=True)
def rehash(old_keys, old_index, new_keys, new_index):
    """Re-insert every occupied slot of (old_keys, old_index) into the empty, larger (new_keys, new_index)."""
    for i in range(old_keys.shape[0]):
        if old_keys[i] != EMPTY_KEY:
            s = _find_slot(new_keys, old_keys[i])
            new_keys[s] = old_keys[i]
            new_index[s] = old_index[i]


@nb.njit(cache=True, nogil=True)
def block_owners(keys, n_partitions):
    """(N,) partition of each block key (`block_owner`)."""
    owners = np.empty(keys.shape[0], np.int64)
    for i in range(keys.shape[0]):
        owners[i] = block_owner(keys[i], n_partitions)
    return owners


@nb.njit(cache=True, nogil=True)
def insert_keys(table_keys, table_index, keys, rows):
    """Put keys (absent from the table) at their slots with their pool rows; False if one was present."""
    for i in range(keys.shape[0]):
        s = _find_slot(table_keys, keys[i])
        if table_keys[s] != EMPTY_KEY:
            return False
        table_keys[s] = keys[i]
        table_index[s] = rows[i]
    return True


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


@nb.njit(cache=True, inline="always")
def _cache_slot(key):
    """Slot of a block in the recent-block cache: its coordinates mod 8. Neighbouring rays mostly meet
    the same few blocks, and the cache skips 9 in 10 lookups in the (much larger, cache-missing) table."""
    return (key & 7) | (((key >> AXIS_BITS) & 7) << 3) | (((key >> (2 * AXIS_BITS)) & 7) << 6)


@nb.njit(cache=True, inline="always")
def _table_row(key, near, cache_keys, cache_rows, table_keys, table_index, n_blocks):
    """Pool row of the block with this key from the hash table, allocated if new, and cached in slot
    near: (row, n_blocks)."""
    s = _find_slot(table_keys, key)
    if table_keys[s] == EMPTY_KEY:
        table_keys[s] = key
        table_index[s] = n_blocks
        n_blocks += 1
    cache_keys[near] = key
    cache_rows[near] = table_index[s]
    return table_index[s], n_blocks


@nb.njit(cache=True, inline="always")
def _fuse(pool, block, local, sdf, sdf_trunc, weight):
    """VDBFusion's update of one voxel: running weighted mean of min(trunc, sdf), float32."""
    last_w = pool[block, local, 1]
    new_w = weight + last_w
    pool[block, local, 0] = (pool[block, local, 0] * last_w + min(sdf_trunc, sdf) * weight) / new_w
    pool[block, local, 1] = new_w


def new_block_cache() -> tuple[np.ndarray, np.ndarray]:
    """An empty recent-block cache for `walk_rays`: keys and rows, (512,) int64 each (see `_cache_slot`)."""
    return np.full(512, EMPTY_KEY, np.int64), np.zeros(512, np.int64)


@nb.njit(cache=True, nogil=True, error_model="numpy")
def walk_rays(
    points,
    origin,
    voxel_size,
    sdf_trunc,
    space_carving,
    weight,
    table_keys,
    table_index,
    pool,
    n_blocks,
    start,
    max_blocks,
    cache_keys,
    cache_rows,
    n_partitions,
    record_key,
    record_voxel,
    record_sdf,
):
    """Walk the rays origin -> points[start:] and either fuse their updates (n_partitions == 0) or
    record them (n_partitions = P > 0) in ray order; returns (n_blocks, next ray, records written).

    points (N,3) float64 world metres; origin (3,) float64; voxel_size, sdf_trunc, weight float32.
    Fusing: table_keys, table_index (slots,) int64 and pool (rows, 512, 2) float32 are updated in
    place; stops early, before ray r, once they could overflow (`n_blocks` beyond `max_blocks`,
    which leaves room for one ray's worth of new blocks): the caller grows them and resumes at r.
    Recording: update k goes to record_key[k] (block key), record_voxel[k] (local voxel index |
    owner partition << 9), record_sdf[k] (float32 metres), which must have room for every update;
    the table and pool are not touched. Points at the origin are skipped (their ray has no direction).
    """
    record = n_partitions > 0
    n_records = 0
    vs_d = np.float64(voxel_size)
    inv_vs_d = 1.0 / vs_d
    half_vs_d = vs_d / 2.0
    neg_trunc = -sdf_trunc
    ox, oy, oz = origin[0], origin[1], origin[2]
    eye_x = np.float32(np.float64(np.float32(ox)) * inv_vs_d)
    eye_y = np.float32(np.float64(np.float32(oy)) * inv_vs_d)
    eye_z = np.float32(np.float64(np.float32(oz)) * inv_vs_d)
    for r in range(start, points.shape[0]):
        if n_blocks > max_blocks:
            return n_blocks, r, n_records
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
        block = -1
        key = EMPTY_KEY
        near = 0
        owner = 0
        # Voxel centre offsets, recomputed (same formula as VDBFusion) only for the axis that stepped.
        cx, cy, cz = vx * vs_d + half_vs_d, vy * vs_d + half_vs_d, vz * vs_d + half_vs_d
        ax, ay, az = px - cx, py - cy, pz - cz
        ex, ey, ez = cx - ox, cy - oy, cz - oz
        while True:
            if entered:
                entered = False
                key = pack_key(vx >> BLOCK_BITS, vy >> BLOCK_BITS, vz >> BLOCK_BITS)
                near = _cache_slot(key)
                block = cache_rows[near] if cache_keys[near] == key else -1
                if record:
                    owner = block_owner(key, n_partitions) << 9
            proj = ex * ax + ey * ay + ez * az
            # VDBFusion's sign = proj / |proj| is NaN at proj == 0, which fails its sdf > -trunc test.
            if proj != 0.0:
                dist = np.sqrt(ax * ax + ay * ay + az * az)
                sdf = np.float32(dist if proj > 0.0 else -dist)
                if sdf > neg_trunc:
                    local = (vx & 7) | ((vy & 7) << 3) | ((vz & 7) << 6)
                    if record:
                        record_key[n_records] = key
                        record_voxel[n_records] = local | owner
                        record_sdf[n_records] = sdf
                        n_records += 1
                    else:
                        if block < 0:
                            block, n_blocks = _table_row(
                                key, near, cache_keys, cache_rows, table_keys, table_index, n_blocks
                            )
                        _fuse(pool, block, local, sdf, sdf_trunc, weight)
            # OpenVDB's math::MinIndex, ties included: x only when strictly smallest, then y before z.
            if next_x < next_y and next_x < next_z:
                t, next_x, vx, entered, ax, ex = _step(next_x, delta_x, vx, step_x, px, ox, vs_d, half_vs_d)
            elif next_y < next_z:
                t, next_y, vy, entered, ay, ey = _step(next_y, delta_y, vy, step_y, py, oy, vs_d, half_vs_d)
            else:
                t, next_z, vz, entered, az, ez = _step(next_z, delta_z, vz, step_z, pz, oz, vs_d, half_vs_d)
            if not t <= t1:
                break
    return n_blocks, points.shape[0], n_records


@nb.njit(cache=True, nogil=True, parallel=True)
def record_chunks(
    points,
    origin,
    voxel_size,
    sdf_trunc,
    space_carving,
    bounds,
    n_partitions,
    record_key,
    record_voxel,
    record_sdf,
    n_records,
):
    """Phase 1 of multi-threaded integration: thread c records the updates of rays
    points[bounds[c]:bounds[c+1]] into row c of record_key, record_voxel, record_sdf (C, capacity),
    and their count into n_records[c] (see `walk_rays`)."""
    no_table = np.empty(0, np.int64)
    no_pool = np.empty((0, BLOCK_VOXELS, 2), np.float32)
    for c in nb.prange(len(bounds) - 1):
        _, _, n_records[c] = walk_rays(
            points[bounds[c] : bounds[c + 1]],
            origin,
            voxel_size,
            sdf_trunc,
            space_carving,
            np.float32(0.0),
            no_table,
            no_table,
            no_pool,
            0,
            0,
            1,
            no_table,
            no_table,
            n_partitions,
            record_key[c],
            record_voxel[c],
            record_sdf[c],
        )


@nb.njit(cache=True, nogil=True, parallel=True)
def apply_records(
    record_key,
    record_voxel,
    record_sdf,
    n_records,
    sdf_trunc,
    weight,
    table_keys,
    table_index,
    pool,
    n_blocks,
    progress,
    max_blocks,
):
    """Phase 2: the thread of partition p fuses the records it owns, chunk after chunk, so every voxel
    sees its updates in ray order. table_keys, table_index (P, slots) int64; pool (P, rows, 512, 2)
    float32; n_blocks (P,). progress (P,) int64: the flat record position (chunk * capacity + index)
    each partition resumes at, updated in place; it pauses before a new block once n_blocks passes
    max_blocks, and reaches chunks * capacity when done."""
    n_chunks, capacity = record_key.shape
    for p in nb.prange(table_keys.shape[0]):
        cache_keys, cache_rows = np.full(512, EMPTY_KEY, np.int64), np.zeros(512, np.int64)
        n, c, i = n_blocks[p], progress[p] // capacity, progress[p] % capacity
        last_key, block = EMPTY_KEY, 0
        while c < n_chunks:
            if i >= n_records[c]:
                c, i = c + 1, 0
                continue
            voxel = record_voxel[c, i]
            if voxel >> 9 == p:
                key = record_key[c, i]
                if key != last_key:
                    if n > max_blocks:
                        break
                    near = _cache_slot(key)
                    if cache_keys[near] == key:
                        block = cache_rows[near]
                    else:
                        block, n = _table_row(key, near, cache_keys, cache_rows, table_keys[p], table_index[p], n)
                    last_key = key
                _fuse(pool[p], block, voxel & 511, record_sdf[c, i], sdf_trunc, weight)
            i += 1
        n_blocks[p], progress[p] = n, c * capacity + i
