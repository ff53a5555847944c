"""Sparse 4D convolution on PyTorch: sorted packed-key coordinates, kernel maps, convs, modules; on the CPU
the hot loops run in the compiled core (mos.sparse.core)."""

from mos.sparse.conv import strided_conv, submanifold_conv, transposed_conv
from mos.sparse.kernel_map import Downsampling, KernelMap, downsampling, kernel_offsets, submanifold_map
from mos.sparse.nn import BatchNorm, PointwiseConv, ReLU, StridedConv, SubmanifoldConv, TransposedConv, cat
from mos.sparse.tensor import CoordinateSet, SparseTensor
from mos.sparse.voxelize import quantize, slice_points, voxelize

__all__ = [
    "BatchNorm",
    "CoordinateSet",
    "Downsampling",
    "KernelMap",
    "PointwiseConv",
    "ReLU",
    "SparseTensor",
    "StridedConv",
    "SubmanifoldConv",
    "TransposedConv",
    "cat",
    "downsampling",
    "kernel_offsets",
    "quantize",
    "slice_points",
    "strided_conv",
    "submanifold_conv",
    "submanifold_map",
    "transposed_conv",
    "voxelize",
]
