"""Tiled meshing (mapping.tsdf.tiles): tiles add up to the untiled mesh, and a huge volume meshes in bounded calls."""

import numpy as np
import pytest

from mapping.io.semantic_kitti import SemanticKittiSequence
from mapping.simulation import simulate
from mapping.tsdf import TSDFVolume
from mapping.tsdf.mesh import mesh_from_blocks
from mapping.tsdf.tiles import merge_tiles, tile_meshes


def triangles(mesh) -> np.ndarray:
    """(F, 9) rows of each triangle's vertices, each triangle's corners sorted and the rows sorted."""
    corners = np.sort(np.round(mesh.vertices[mesh.faces], 6).view("f8,f8,f8"), axis=1).view(np.float64)
    rows = corners.reshape(len(mesh.faces), 9)
    return rows[np.lexsort(rows.T[::-1])]


@pytest.fixture(scope="module")
def drive_volume(tmp_path_factory) -> TSDFVolume:
    """A TSDF of 12 scans of a simulated hdl64 street with traffic (true poses), 0.1 m voxels."""
    sequence = SemanticKittiSequence(simulate(tmp_path_factory.mktemp("sim"), "hdl64", 12, seed=5).parents[1])
    volume = TSDFVolume(0.1, 0.3)
    for i, pose in enumerate(sequence.poses):
        points = sequence[i][:, :3].astype(np.float64)
        volume.integrate(points @ pose[:3, :3].T + pose[:3, 3], pose[:3, 3])
    return volume


@pytest.mark.parametrize("tile_blocks", [3, 16])
def test_tiles_give_the_untiled_mesh(drive_volume, tile_blocks):
    """Small tiles cut the street into many squares: the same triangles, each once, and merged vertices."""
    whole = mesh_from_blocks(*drive_volume._impl.blocks(), drive_volume.voxel_size, 0.0)
    tiles = list(drive_volume.extract_tiles(0.0, tile_blocks))
    assert len(tiles) > 4 and sum(len(t.mesh.faces) for t in tiles) == len(whole.faces)
    merged = merge_tiles([t.mesh for t in tiles])
    np.testing.assert_allclose(triangles(merged), triangles(whole), atol=1e-3)
    assert len(merged.vertices) == len(np.unique(whole.vertices[np.unique(whole.faces)], axis=0))
    for tile in tiles:  # every kept triangle's cube lies in its tile's square
        if len(tile.mesh.faces):
            low = tile.mesh.vertices[tile.mesh.faces].min(axis=1)[:, :2]
            assert (low >= np.array(tile.low_xy) - 1e-6).all() and (low < np.array(tile.high_xy) + 0.1).all()


class BlockRows:
    """(B, 512) block values, one of two patterns a block, materialised only for the rows asked for."""

    def __init__(self, chosen: np.ndarray, if_chosen: np.ndarray, otherwise: np.ndarray):
        self.chosen, self.patterns = chosen, np.stack([otherwise, if_chosen]).astype(np.float32)

    def __getitem__(self, rows) -> np.ndarray:
        return self.patterns[self.chosen[rows].astype(np.int64)]


def test_a_volume_of_400k_blocks_meshes_tile_by_tile():
    """400,000 blocks of a 505 m square (Open3D crashed meshing 300k+ in one call): one bounded call a tile.

    The first 8 rows of blocks hold a ground plane (observed, zero crossing between voxel layers 0 and 1);
    the rest are blocks allocated but never observed, which the meshing must still walk.
    """
    side = 633
    bx, by = np.meshgrid(np.arange(side), np.arange(side), indexing="ij")
    coords = np.stack([bx.ravel(), by.ravel(), np.zeros(side * side, np.int64)], 1)[:400_000]
    z = np.arange(512) >> 6  # local voxel index x | y << 3 | z << 6
    ground = coords[:, 0] < 8
    tsdf = BlockRows(ground, np.clip((z - 0.5) * 0.1, -0.3, 0.3), np.full(512, 0.3))
    weights = BlockRows(ground, np.ones(512), np.zeros(512))
    faces = blocks = 0
    for tile in tile_meshes(coords, tsdf, weights, 0.1, 0.0, 64):
        faces += len(tile.mesh.faces)
        blocks += tile.blocks
        assert tile.blocks <= 64 * 64
    assert blocks == 400_000
    assert faces == 2 * (8 * 8 - 1) * (8 * side - 1)  # two triangles a cube of the plane's 64 x 5064 voxels
