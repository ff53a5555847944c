"""LocalMap against a brute-force reference: a Python dict of point lists per voxel."""

import math

import numpy as np
import pytest

from belief.voxel_hash import unpack_keys
from mapping.local_map import LocalMap
from mapping.odometry import OdometryConfig
from tests.ring_sensor import assert_plateau, ring_drive


class DictLocalMap:
    def __init__(self, voxel_size, max_points_per_voxel, max_range):
        self.voxel_size, self.cap, self.max_range = voxel_size, max_points_per_voxel, max_range
        self.voxels: dict[tuple[int, int, int], list[tuple[tuple[float, ...], int]]] = {}

    def voxel(self, p):
        return tuple(math.floor(c / self.voxel_size) for c in p)

    def add(self, points, scan_index):
        for p in points:
            stored = self.voxels.setdefault(self.voxel(p), [])
            if len(stored) < self.cap:
                stored.append((tuple(p), scan_index))

    def prune(self, center):
        dropped = []
        for v in list(self.voxels):
            if np.linalg.norm((np.array(v) + 0.5) * self.voxel_size - center) >= self.max_range:
                dropped += [(v, scan) for _, scan in self.voxels.pop(v)]
        return dropped


def grouped(local_map: LocalMap, ref: DictLocalMap):
    points, scans = local_map.points_and_timestamps()
    np.testing.assert_array_equal(points, local_map.points())
    np.testing.assert_array_equal(scans, local_map.timestamps())
    out: dict = {}
    for p, s in zip(points, scans, strict=True):
        out.setdefault(ref.voxel(p), []).append((tuple(p), int(s)))
    return out


def test_add_and_prune_match_dict_reference_over_a_drive():
    rng = np.random.default_rng(0)
    local_map, ref = LocalMap(0.5, 5, 8.0), DictLocalMap(0.5, 5, 8.0)
    for scan in range(30):
        center = np.array([0.7 * scan, -0.2 * scan, 0.0])
        points = center + rng.normal(0, 4.0, (2000, 3))
        local_map.add(points, scan)
        ref.add(points, scan)
        keys, scans = local_map.prune(center)
        dropped = list(zip(map(tuple, unpack_keys(keys).tolist()), scans.tolist(), strict=True))
        assert sorted(dropped) == sorted(ref.prune(center))
        assert grouped(local_map, ref) == ref.voxels
        points, stamps = local_map.points_and_timestamps()
        added, added_keys = local_map.scan_points(scan)
        np.testing.assert_array_equal(added, points[stamps == scan])
        assert list(map(tuple, unpack_keys(added_keys).tolist())) == [ref.voxel(p) for p in added]
        assert local_map.n_voxels == len(ref.voxels)
        assert len(local_map) == sum(len(v) for v in ref.voxels.values())


def test_full_voxels_keep_their_oldest_points():
    local_map = LocalMap(voxel_size=1.0, max_points_per_voxel=3, max_range=100.0)
    local_map.add(np.full((2, 3), 0.5), scan_index=7)
    local_map.add(np.array([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2], [0.3, 0.3, 0.3], [3.5, 0.5, 0.5]]), scan_index=8)
    np.testing.assert_array_equal(local_map.timestamps(), [7, 7, 8, 8])
    np.testing.assert_allclose(local_map.points()[2], [0.1, 0.1, 0.1])


def test_prune_measures_the_voxel_centre_like_the_belief():
    local_map = LocalMap(voxel_size=1.0, max_points_per_voxel=20, max_range=10.0)
    # voxel [9, 10) x [0, 1) x [0, 1): centre 9.53 m away, first point 10.08 m: kept
    local_map.add(np.array([[9.99, 0.99, 0.99], [9.1, 0.1, 0.1]]), scan_index=0)
    # voxel [10, 11) x [0, 1) x [0, 1): centre 10.52 m away, first point 10.01 m: dropped
    local_map.add(np.array([[10.01, 0.01, 0.01]]), scan_index=1)
    local_map.prune(np.zeros(3))
    np.testing.assert_allclose(local_map.points(), [[9.99, 0.99, 0.99], [9.1, 0.1, 0.1]])


def test_sized_from_the_odometry_config():
    config = OdometryConfig(voxel_size=0.25, max_points_per_voxel=7, max_range=50.0)
    local_map = LocalMap.from_config(config)
    assert (local_map.voxel_size, local_map.max_points_per_voxel, local_map.max_range) == (0.25, 7, 50.0)


def test_memory_is_bounded_by_range_on_a_long_drive():
    """1000 scans of a small ring sensor driving straight: voxel count and bytes plateau."""
    local_map = LocalMap(voxel_size=0.5, max_points_per_voxel=20, max_range=20.0)
    counts, sizes = {}, {}
    for scan, center, points in ring_drive(1000, 512, (2.0, 19.0), (-1.5, 1.5), step=0.5, seed=1):
        local_map.add(points, scan)
        local_map.prune(center)
        counts[scan], sizes[scan] = local_map.n_voxels, local_map.nbytes
    assert_plateau(counts, sizes)
    # a point of scan s lies at most 19 m ahead of x = 0.5 s, so it is gone once 20 m behind the sensor
    assert local_map.timestamps().min() >= 1000 - (19 + 20) / 0.5 - 1


def test_empty_map_and_bad_input():
    local_map = LocalMap.from_config(OdometryConfig())
    assert local_map.points().shape == (0, 3) and local_map.timestamps().shape == (0,)
    local_map.add(np.empty((0, 3)), 0)
    with pytest.raises(ValueError, match="not finite"):
        local_map.add(np.array([[np.inf, 0.0, 0.0]]), 0)
    with pytest.raises(ValueError, match="center"):
        local_map.prune(np.zeros(2))
    with pytest.raises(ValueError, match="max_points_per_voxel"):
        LocalMap(0.5, max_points_per_voxel=0, max_range=100.0)


def test_voxels_match_kiss_icp_voxel_map_on_boundary_values():
    """Points on exact multiples of the voxel size fall in the same voxels as in KISS-ICP's own map."""
    from kiss_icp.mapping import VoxelHashMap

    points = np.round(np.random.default_rng(2).uniform(-5, 5, (5000, 3)), 1)
    kiss = VoxelHashMap(voxel_size=0.1, max_distance=100.0, max_points_per_voxel=1)
    kiss.add_points(points)
    local_map = LocalMap(voxel_size=0.1, max_points_per_voxel=1, max_range=100.0)
    local_map.add(points, 0)
    assert set(map(tuple, kiss.point_cloud())) == set(map(tuple, local_map.points()))
