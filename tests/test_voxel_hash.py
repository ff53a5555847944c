"""The shared voxel hash under churn: inserts, removals, slot rebuilds, growth and compaction."""

import numpy as np

from belief.voxel_hash import VoxelHash, pack_coords, unpack_keys


def test_churn_keeps_keys_rows_and_columns_consistent_with_a_dict():
    rng = np.random.default_rng(0)
    table = VoxelHash(1.0, {"value": ((), np.float64)})
    reference: dict[int, float] = {}
    for step in range(60):
        # grow fast early, then remove most voxels to force tombstone rebuilds and row compaction
        n_insert = 20_000 if step < 20 else 500
        keys = table.keys(rng.integers(-300, 300, (n_insert, 3)).astype(np.float64))
        rows = table.find_or_insert(keys)
        table.columns["value"][rows] += 1.0
        for key in np.unique(keys):
            reference[int(key)] = reference.get(int(key), 0.0) + 1.0
        live = table.live_rows()
        drop = live[rng.random(live.shape[0]) < (0.9 if step >= 20 else 0.05)]
        for key in table.row_keys[drop]:
            del reference[int(key)]
        table.remove(drop)
        assert len(table) == len(reference)
        assert table.live_rows().max(initial=-1) < table.row_span
        present = np.array(list(reference), dtype=np.int64)
        np.testing.assert_array_equal(table.columns["value"][table.find(present)], list(reference.values()))
    absent = table.keys(np.array([[1000.0, 0.0, 0.0]]))
    assert table.find(absent)[0] == -1
    recycled = table.find_or_insert(absent)
    assert table.columns["value"][recycled[0]] == 0.0
    assert table.nbytes < 4 * 1024 * 1024


def test_keys_round_trip_to_floor_voxel_coordinates():
    table = VoxelHash(0.25, {})
    points = np.array([[-0.01, 0.0, 0.26], [1e5, -1e5, 3.0]])
    keys = table.keys(points)
    np.testing.assert_array_equal(unpack_keys(keys), [[-1, 0, 1], [400000, -400000, 12]])
    np.testing.assert_array_equal(pack_coords(unpack_keys(keys)), keys)


def test_voxel_index_is_floor_of_the_division_like_kiss_icp():
    table = VoxelHash(0.1, {})
    points = np.array([[0.3, 0.7, -0.3]])  # 0.3 / 0.1 = 2.9999999999999996 but 0.3 * 10 = 3.0000000000000004
    np.testing.assert_array_equal(unpack_keys(table.keys(points)), np.floor(points / 0.1).astype(np.int64))
