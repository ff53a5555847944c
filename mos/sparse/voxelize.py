"""Points to voxels and back: quantise, average features per voxel, slice voxel outputs to points."""

from __future__ import annotations

import torch

from mos.sparse.tensor import CoordinateSet, SparseTensor


def quantize(points: torch.Tensor, voxel_size: float) -> torch.Tensor:
    """(N, 4) float [x, y, z, t] -> (N, 4) int64 voxel indices floor([x/v, y/v, z/v, t]).

    Division happens in the points' dtype, as MapMOS's `torch.div(coordinates, quantization)`, so
    float32 input gives exactly the voxels MapMOS computes.
    """
    scale = torch.tensor([voxel_size, voxel_size, voxel_size, 1.0], dtype=points.dtype, device=points.device)
    return torch.floor(points / scale).long()


def voxelize(
    points: torch.Tensor, feats: torch.Tensor, voxel_size: float, batch: torch.Tensor | None = None
) -> tuple[SparseTensor, torch.Tensor]:
    """Average the (N, C) features of points in the same 4D voxel.

    points (N, 4) [x, y, z, t] (metres, time slice), batch (N,) int sample index or None for one
    sample. Returns the SparseTensor and (N,) int64 voxel row of every point, for `slice_points`.
    """
    if points.dim() != 2 or points.shape[1] != 4:
        raise ValueError(f"points must be (N, 4) [x, y, z, t], got {tuple(points.shape)}")
    if feats.shape[0] != points.shape[0]:
        raise ValueError(f"{feats.shape[0]} feature rows for {points.shape[0]} points")
    voxels = quantize(points, voxel_size)
    if batch is None:
        batch = torch.zeros(points.shape[0], dtype=torch.int64, device=points.device)
    coords, point_to_voxel = CoordinateSet.from_coords(torch.cat([batch.long().view(-1, 1), voxels], 1))
    sums = feats.new_zeros(len(coords), feats.shape[1]).index_add_(0, point_to_voxel, feats)
    counts = torch.bincount(point_to_voxel, minlength=len(coords)).to(feats.dtype)
    return SparseTensor(sums / counts.unsqueeze(1), coords), point_to_voxel


def slice_points(voxel_feats: SparseTensor, point_to_voxel: torch.Tensor) -> torch.Tensor:
    """(N, C) features of every point: its voxel's row (MinkowskiEngine's `slice`)."""
    return voxel_feats.feats.index_select(0, point_to_voxel)
