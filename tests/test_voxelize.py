"""Voxelisation: floor quantisation, per-voxel feature averages, slicing back to every point."""

import torch

from mos.sparse import quantize, slice_points, voxelize


def test_quantize_floors_like_mapmos():
    points = torch.tensor([[0.05, -0.05, 0.1, 0.0], [-0.1, 0.19, -0.21, -1.0]], dtype=torch.float32)
    assert quantize(points, 0.1).tolist() == [[0, -1, 1, 0], [-1, 1, -3, -1]]


def test_voxelize_averages_features_and_slices_back():
    points = torch.tensor(
        [
            [0.01, 0.02, 0.03, 0.0],
            [0.09, 0.01, 0.05, 0.0],  # same voxel as the first
            [0.01, 0.02, 0.03, -1.0],  # same place, map time slice: its own voxel
            [-0.01, 0.02, 0.03, 0.0],
        ]
    )
    feats = torch.tensor([[1.0], [2.0], [5.0], [7.0]])
    voxels, point_to_voxel = voxelize(points, feats, 0.1)
    assert len(voxels.coords) == 3
    assert point_to_voxel[0] == point_to_voxel[1]
    assert len(set(point_to_voxel.tolist())) == 3
    per_point = slice_points(voxels, point_to_voxel).view(-1).tolist()
    assert per_point == [1.5, 1.5, 5.0, 7.0]
    assert voxels.coords.coords[point_to_voxel[2]].tolist() == [0, 0, 0, 0, -1]


def test_voxelize_keeps_batches_apart():
    points = torch.zeros(2, 4)
    voxels, point_to_voxel = voxelize(points, torch.tensor([[1.0], [3.0]]), 0.1, batch=torch.tensor([0, 1]))
    assert len(voxels.coords) == 2 and point_to_voxel.tolist() == [0, 1]
    assert voxels.feats.view(-1).tolist() == [1.0, 3.0]
