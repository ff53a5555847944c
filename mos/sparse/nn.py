"""torch.nn modules on SparseTensor: convolutions, BatchNorm, ReLU and channel concatenation.

Parameter names and shapes follow MinkowskiEngine's, renamed to torch's usual `weight`: a conv with
K > 1 slots holds (K, Cin, Cout), a 1x1 conv holds (Cin, Cout), BatchNorm is a plain BatchNorm1d.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from mos.sparse.conv import strided_conv, submanifold_conv, transposed_conv
from mos.sparse.kernel_map import KernelSize, downsampling, submanifold_map
from mos.sparse.tensor import CoordinateSet, SparseTensor

DOWNSAMPLING_SLOTS = 8  # kernel 2x2x2x1


def _kaiming_fan_out(weight: torch.Tensor, fan_out: int) -> None:
    """MinkowskiEngine's initialisation in MapMOS: kaiming normal, mode fan_out, ReLU gain."""
    with torch.no_grad():
        weight.normal_(0.0, math.sqrt(2.0 / fan_out))


class SubmanifoldConv(nn.Module):
    """Stride-1 sparse conv with an odd kernel (kx, ky, kz, kt); output voxels = input voxels."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: KernelSize):
        super().__init__()
        self.kernel_size = tuple(kernel_size)
        volume = math.prod(self.kernel_size)
        self.weight = nn.Parameter(torch.empty(volume, in_channels, out_channels))
        _kaiming_fan_out(self.weight, volume * out_channels)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.with_feats(submanifold_conv(x.feats, self.weight, submanifold_map(x.coords, self.kernel_size)))


class StridedConv(nn.Module):
    """Kernel 2x2x2x1, stride 2x2x2x1 sparse conv: halves the spatial resolution, keeps time."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(DOWNSAMPLING_SLOTS, in_channels, out_channels))
        _kaiming_fan_out(self.weight, DOWNSAMPLING_SLOTS * out_channels)

    def forward(self, x: SparseTensor) -> SparseTensor:
        down = downsampling(x.coords)
        return SparseTensor(strided_conv(x.feats, self.weight, down), down.child)


class TransposedConv(nn.Module):
    """Kernel 2x2x2x1 transposed conv back onto `target`, the voxels the input was downsampled from."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(DOWNSAMPLING_SLOTS, in_channels, out_channels))
        _kaiming_fan_out(self.weight, DOWNSAMPLING_SLOTS * out_channels)

    def forward(self, x: SparseTensor, target: CoordinateSet) -> SparseTensor:
        down = downsampling(target)
        if down.child is not x.coords:
            raise ValueError("transposed conv input must live on the downsampling of its target voxels")
        return SparseTensor(transposed_conv(x.feats, self.weight, down), target)


class PointwiseConv(nn.Module):
    """1x1 sparse conv (a linear map of every voxel's features), weight (Cin, Cout), optional bias."""

    def __init__(self, in_channels: int, out_channels: int, bias: bool = False):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        _kaiming_fan_out(self.weight, out_channels)

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = x.feats @ self.weight
        return x.with_feats(out if self.bias is None else out + self.bias)


class BatchNorm(nn.BatchNorm1d):
    """BatchNorm over all voxels of a SparseTensor (statistics per channel)."""

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.with_feats(super().forward(x.feats))


class ReLU(nn.Module):
    """ReLU on the features."""

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.with_feats(torch.relu(x.feats))


def cat(*tensors: SparseTensor) -> SparseTensor:
    """Concatenate channels of tensors on the same voxels (MinkowskiEngine's ME.cat)."""
    coords = tensors[0].coords
    if any(t.coords is not coords for t in tensors):
        raise ValueError("cat needs tensors on the same CoordinateSet")
    return SparseTensor(torch.cat([t.feats for t in tensors], 1), coords)
