"""TSDF integration of LiDAR scans with VDBFusion's rules and marching-cubes meshes.

`volume` holds `TSDFVolume` (the public entry point), `kernels` the numba ray integration into a hash of
8^3 voxel blocks, `mesh` the marching cubes over those blocks (Open3D).
"""

from mapping.tsdf.volume import TSDFVolume

__all__ = ["TSDFVolume"]
