"""PLY point clouds (vertices of any PLY, mesh or cloud), read and written with Open3D; clouds too large for
memory written chunk by chunk."""

import os
from collections.abc import Iterable

import numpy as np

from mosmap_common import DataError, atomic_path, existing_file


def read_ply_points(path: str | os.PathLike) -> np.ndarray:
    """Read the vertices of a PLY file as (N,3) float64 metres."""
    import open3d as o3d

    path = existing_file(path, "PLY")
    with path.open("rb") as handle:
        if handle.read(4).rstrip() != b"ply":
            raise DataError(f"{path}: not a PLY file (missing the 'ply' header line)")
    cloud = o3d.io.read_point_cloud(str(path), format="ply")
    points = np.asarray(cloud.points, dtype=np.float64)
    if len(points) == 0 and b"element vertex 0" not in path.read_bytes()[:4096]:
        raise DataError(f"{path}: PLY file has no readable vertices (corrupt or unsupported layout)")
    return points


def write_ply_points(path: str | os.PathLike, points: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Write (N,3) points (and (N,3) colours, floats in [0,1] or uint8) as a binary PLY, atomically."""
    import open3d as o3d

    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N,3), got {points.shape}")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != points.shape:
            raise ValueError(f"colors must have shape {points.shape}, got {colors.shape}")
        scale = 255.0 if colors.dtype == np.uint8 else 1.0
        cloud.colors = o3d.utility.Vector3dVector(colors.astype(np.float64) / scale)
    with atomic_path(path) as tmp:
        if not o3d.io.write_point_cloud(str(tmp), cloud, write_ascii=False):
            raise OSError(f"{path}: Open3D could not write the PLY file")


def write_ply_chunks(path: str | os.PathLike, chunks: Iterable[np.ndarray]) -> int:
    """Write the (N_i,3) point chunks as one binary PLY of float64 x, y, z, atomically, holding one chunk in
    memory at a time (`PointStream`: the rows go to a body file until the count is known); returns the count."""
    from mapping.io.point_stream import PointStream

    stream = PointStream(path, "<f8")
    stream.body.unlink(missing_ok=True)
    for chunk in chunks:
        stream.append(chunk)
    properties = "".join(f"property double {axis}\n" for axis in "xyz")
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {stream.count}\n{properties}end_header\n"
    stream.finish(header.encode())
    return stream.count
