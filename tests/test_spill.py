"""mapping.spill: tiles written out when the sensor leaves and read back when it returns change nothing."""

import numpy as np
import pytest

from mapping.spill import TileSpill, code_tiles, group_by_tile, tile_codes
from mapping.tsdf import TSDFVolume
from mosmap_common import DataError


def loop_scans(laps: int = 2, per_lap: int = 16):
    """Scans of a ground plane seen from a sensor driving a 30 m circle `laps` times: (points, origin) pairs."""
    rng = np.random.default_rng(0)
    for k in range(laps * per_lap):
        angle = 2 * np.pi * k / per_lap
        origin = np.array([30 * np.cos(angle), 30 * np.sin(angle), 1.5])
        points = origin + rng.uniform(-8, 8, size=(3000, 3)) * [1, 1, 0]
        points[:, 2] = rng.normal(0, 0.02, 3000)
        yield points, origin


def test_a_looping_drive_fuses_the_same_volume_with_tiles_on_disk(tmp_path):
    whole, spilled = TSDFVolume(0.1, 0.3), TSDFVolume(0.1, 0.3)
    spill = TileSpill(spilled, tmp_path / "tiles", side=3.2, reach=12.5)  # points lie within 11.4 m (x, y)
    for points, origin in loop_scans():
        whole.integrate(points, origin)
        spill.visit(origin)
        spilled.integrate(points, origin)
        spill.leave(origin)
    assert spill.written > 20 and spill.recalled > 20 and spilled.n_blocks < whole.n_blocks
    tiles, read = spill.everything()
    coords, tsdf, weights = (np.concatenate([read(t)[name] for t in tiles]) for name in ("coords", "tsdf", "weights"))
    expected = whole._impl.blocks()
    mine, theirs = np.lexsort(coords.T[::-1]), np.lexsort(expected[0].T[::-1])
    for ours, reference in zip((coords, tsdf, weights), expected, strict=True):
        assert np.array_equal(ours[mine], reference[theirs])  # bit for bit


def test_tile_codes_and_groups_with_negative_indices():
    tiles = np.array([[-3, 5], [2, -7], [-1, -1], [0, 0], [-3, 5]])
    assert np.array_equal(code_tiles(tile_codes(tiles)), tiles)
    groups = group_by_tile(tiles, {(-3, 5), (0, 0), (9, 9)})
    assert {k: v.tolist() for k, v in groups.items()} == {(-3, 5): [0, 4], (0, 0): [3]}


def test_a_damaged_tile_file_is_named(tmp_path):
    volume = TSDFVolume(0.1, 0.3)
    spill = TileSpill(volume, tmp_path / "tiles", side=3.2, reach=5.0)
    volume.integrate(np.array([[0.5, 0.5, 0.0], [1.0, 0.2, 0.0]]), np.array([0.0, 0.0, 1.0]))
    assert spill.leave(np.array([100.0, 0.0, 0.0])) == 1
    path = next((tmp_path / "tiles").glob("*.npz"))
    path.write_bytes(b"not a tile")
    with pytest.raises(DataError, match=path.name):
        spill.visit(np.array([0.0, 0.0, 0.0]))


def test_voxel_points_with_coarse_voxels_lose_nothing(tmp_path):
    """A voxel's centre (which picks its tile) lies up to half a voxel diagonal beyond its points: with the
    reach the pipeline gives (range + a voxel) a drive there and back keeps every voxel and every mean."""
    from mapping.pipeline import VoxelPoints

    whole, spilled = VoxelPoints(6.0), VoxelPoints(6.0)
    spill = TileSpill(spilled, tmp_path / "tiles", side=6.4, reach=10.0 + 6.0)
    rng = np.random.default_rng(2)
    for x in [*range(0, 120, 2), *range(120, -1, -2)]:
        position = np.array([float(x), 0.0, 0.0])
        points = position + rng.uniform(-1, 1, size=(400, 3)) * [7, 7, 2]  # within 10 m in x, y
        whole.add(points)
        spill.visit(position)
        spilled.add(points)
        spill.leave(position)
    assert spill.written > 5 and spill.recalled > 0
    tiles, read = spill.everything()
    kept = np.concatenate([VoxelPoints.points_of(read(t)) for t in tiles])
    np.testing.assert_allclose(np.sort(kept, axis=0), np.sort(whole.points(), axis=0), atol=1e-9)
