"""Meshes of a TSDF in square tiles: every Open3D meshing call bounded in size, the tiles' union the whole mesh.

A tile owns the marching-cubes cubes whose lower corner voxel lies in its square of `tile_blocks` x
`tile_blocks` voxel blocks (x, y; every z). It is meshed from its own blocks and a ring of one block around
them, so every cube it owns has its 8 corners; of the triangles that comes out with, it keeps those whose
cube it owns. A triangle's cube is the floor of its vertices' smallest voxel coordinates (vertices lie on the
edges of their cube, in voxel-centre units), so each triangle of the whole volume is kept by exactly one tile:
no duplicate faces, and the vertices on a tile border are computed from the same voxels on both sides, so no
cracks.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import trimesh

from mapping.spill import group_by_tile, unique_tiles
from mapping.tsdf.mesh import mesh_from_blocks

BLOCK = 8  # voxels along a block's edge


@dataclass
class Tile:
    """One square of the tiling: index (ix, iy), its mesh (world metres), its own block count and its
    square's (x, y) bounds in metres."""

    index: tuple[int, int]
    mesh: trimesh.Trimesh
    blocks: int
    low_xy: tuple[float, float]
    high_xy: tuple[float, float]

    @property
    def name(self) -> str:
        return f"{self.index[0]}_{self.index[1]}"


def tile_of_blocks(block_coords: np.ndarray, tile_blocks: int) -> np.ndarray:
    """(B, 2) int64 tile index (ix, iy) of each block (B, 3) block coordinates."""
    if tile_blocks < 1:
        raise ValueError(f"tile_blocks must be at least 1, got {tile_blocks}")
    return np.floor_divide(block_coords[:, :2], tile_blocks)


Blocks = tuple[np.ndarray, np.ndarray, np.ndarray]  # coords (B,3) int64, tsdf and weights (B,512) float32


def tile_meshes(
    block_coords: np.ndarray,
    tsdf: np.ndarray,
    weights: np.ndarray,
    voxel_size: float,
    min_weight: float,
    tile_blocks: int,
) -> Iterator[Tile]:
    """Mesh every tile that holds blocks, in (ix, iy) order; block arrays as `mesh_from_blocks` takes them."""
    if len(block_coords) == 0:
        return
    tiles = tile_of_blocks(block_coords, tile_blocks)
    rows_of = group_by_tile(tiles, {tuple(t) for t in unique_tiles(tiles).tolist()})

    def blocks_of(tile: tuple[int, int]) -> Blocks | None:
        rows = rows_of.get(tile)
        return None if rows is None else (block_coords[rows], tsdf[rows], weights[rows])

    yield from mesh_tiles(sorted(rows_of), blocks_of, voxel_size, min_weight, tile_blocks)


def mesh_tiles(
    tiles: list[tuple[int, int]],
    blocks_of: Callable[[tuple[int, int]], Blocks | None],
    voxel_size: float,
    min_weight: float,
    tile_blocks: int,
) -> Iterator[Tile]:
    """Mesh `tiles` (sorted) whose blocks `blocks_of(tile)` gives (None: a tile without blocks), each from its
    blocks and the ring of one block around it that its neighbours hold: one Open3D call a tile, seeing at
    most (tile_blocks + 2)^2 columns of blocks."""
    if tile_blocks < 1:
        raise ValueError(f"tile_blocks must be at least 1, got {tile_blocks}")
    voxel = float(np.float32(voxel_size))
    for ix, iy in tiles:
        own = blocks_of((ix, iy))
        if own is None:
            continue
        low, high = np.array([ix, iy]) * tile_blocks - 1, np.array([ix + 1, iy + 1]) * tile_blocks
        parts = [own]
        for nx, ny in ((x, y) for x in (ix - 1, ix, ix + 1) for y in (iy - 1, iy, iy + 1) if (x, y) != (ix, iy)):
            neighbour = blocks_of((nx, ny))
            if neighbour is not None:
                near = ((neighbour[0][:, :2] >= low) & (neighbour[0][:, :2] <= high)).all(1)
                parts.append(tuple(a[near] for a in neighbour))
        coords, values, weights = (np.concatenate(arrays) for arrays in zip(*parts, strict=True))
        mesh = mesh_from_blocks(coords, values, weights, voxel_size, min_weight)
        side = tile_blocks * BLOCK * voxel
        square = ((ix * side, iy * side), ((ix + 1) * side, (iy + 1) * side))
        yield Tile((ix, iy), _owned_faces(mesh, (ix, iy), tile_blocks, voxel), len(own[0]), *square)


def _owned_faces(mesh: trimesh.Trimesh, index: tuple[int, int], tile_blocks: int, voxel: float) -> trimesh.Trimesh:
    """The triangles whose cube's lower corner voxel lies in tile `index`, with only the vertices they use."""
    if len(mesh.faces) == 0:
        return mesh
    # Vertices are at voxel centres (i + 0.5) * voxel along their edge: back to voxel units first.
    grid = mesh.vertices[:, :2] / voxel - 0.5
    cube = np.floor(grid[mesh.faces].min(axis=1) + 1e-3).astype(np.int64)  # float32 vertices: ~1e-5 voxels off
    tile = np.floor_divide(cube, tile_blocks * BLOCK)
    keep = (tile[:, 0] == index[0]) & (tile[:, 1] == index[1])
    faces = mesh.faces[keep]
    used, inverse = np.unique(faces, return_inverse=True)
    return trimesh.Trimesh(mesh.vertices[used], inverse.reshape(-1, 3), process=False)


def merge_tiles(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    """One mesh of the tiles' triangles, the vertices shared by neighbouring tiles merged (exact positions)."""
    meshes = [m for m in meshes if len(m.faces)]
    if not meshes:
        return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), process=False)
    vertices = np.concatenate([m.vertices for m in meshes])
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    faces = np.concatenate([m.faces + offset for m, offset in zip(meshes, offsets, strict=True)])
    unique, inverse = np.unique(vertices, axis=0, return_inverse=True)
    return trimesh.Trimesh(unique, inverse.reshape(-1)[faces], process=False)
