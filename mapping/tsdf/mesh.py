"""Marching cubes over sparse 8^3 TSDF blocks with VDBFusion's meshing rules (fill_holes=False, min_weight).

The blocks are copied into an Open3D `VoxelBlockGrid` (block resolution 8, the same layout) whose C++
marching cubes uses the same case and triangle tables as VDBFusion's (both descend from Open3D's
legacy implementation): a cube is meshed only when all 8 corners are observed, so no surfaces appear
behind the truncation band or between unobserved voxels.
"""

import numpy as np
import trimesh


def open3d_weight_threshold(min_weight: float) -> float:
    """VDBFusion keeps a corner when weight != 0 and weight >= min_weight; Open3D when weight > threshold."""
    min_weight = np.float32(min_weight)
    if min_weight <= 0:
        return 0.0
    return float(np.nextafter(min_weight, np.float32(-np.inf)))


def mesh_from_blocks(
    block_coords: np.ndarray, tsdf: np.ndarray, weights: np.ndarray, voxel_size: float, min_weight: float = 0.0
) -> trimesh.Trimesh:
    """Triangle mesh of the zero level set of sparse TSDF blocks.

    block_coords (B,3) int block indices (voxel index // 8); tsdf, weights (B,512) float32 with local
    voxel index x | y << 3 | z << 6; voxel_size in metres. Voxel (i, j, k) has its centre at
    ((i, j, k) + 0.5) * voxel_size, as in VDBFusion, so the vertices are in world metres.
    """
    import open3d as o3d
    import open3d.core as o3c

    if len(block_coords) == 0:
        return _empty_mesh()
    grid = o3d.t.geometry.VoxelBlockGrid(
        ("tsdf", "weight"),
        (o3c.float32, o3c.float32),
        ((1,), (1,)),
        float(voxel_size),
        8,
        len(block_coords) + 16,
        o3c.Device("CPU:0"),
    )
    keys = o3c.Tensor.from_numpy(np.ascontiguousarray(block_coords, dtype=np.int32))
    slots, _ = grid.hashmap().activate(keys)
    slots = slots.numpy().astype(np.int64)
    grid.attribute("tsdf").numpy()[slots] = tsdf.reshape(-1, 8, 8, 8, 1)
    grid.attribute("weight").numpy()[slots] = weights.reshape(-1, 8, 8, 8, 1)
    try:
        mesh = grid.extract_triangle_mesh(weight_threshold=open3d_weight_threshold(min_weight))
    except RuntimeError as error:
        # Open3D 0.19 raises instead of returning an empty mesh when no cube has a zero crossing.
        if "Tensor has shape {0}" in str(error):
            return _empty_mesh()
        raise
    vertices = mesh.vertex.positions.numpy().astype(np.float64) + 0.5 * float(np.float32(voxel_size))
    faces = mesh.triangle.indices.numpy().astype(np.int64)
    return trimesh.Trimesh(vertices, faces, process=False)


def _empty_mesh() -> trimesh.Trimesh:
    return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), process=False)
