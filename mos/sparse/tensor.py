"""Sparse tensors: sorted integer voxel coordinates (N, 5) [batch, x, y, z, t] with features (N, C).

Coordinates are packed into one int64 key per row (batch slowest, t fastest) and kept sorted, so a
coordinate lookup is a `searchsorted` and rows sharing (batch, x, y, z) are consecutive. A
`CoordinateSet` is shared by every tensor on the same voxels and caches the kernel maps and the
stride-2 downsampling built on it, as MinkowskiEngine's coordinate manager does.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from mos.sparse.core import core

# Kernels up to radius 4 (9 taps per axis) query neighbours; the packing leaves this margin on every
# axis but the batch so that key(c) + key(d) == key(c + d) never wraps onto another coordinate.
PACKING_MARGIN = 4


class KeyPacker:
    """Packs (N, 5) int64 coordinates into sortable int64 keys, t fastest, batch slowest."""

    def __init__(self, coords: torch.Tensor):
        margin = torch.tensor([0] + [PACKING_MARGIN] * 4, device=coords.device)
        self.low = coords.min(0).values - margin
        spans = (coords.max(0).values + margin - self.low + 1).tolist()
        strides = [1] * 5
        for axis in range(3, -1, -1):
            strides[axis] = strides[axis + 1] * spans[axis + 1]
        if strides[0] * spans[0] >= 2**62:
            raise ValueError(f"coordinate range {spans} is too large to pack into int64 keys")
        self.spans = spans
        self.strides = torch.tensor(strides, device=coords.device)

    def pack(self, coords: torch.Tensor) -> torch.Tensor:
        """(N, 5) coordinates -> (N,) keys."""
        return ((coords - self.low) * self.strides).sum(1)

    def unpack(self, keys: torch.Tensor) -> torch.Tensor:
        """(N,) keys -> (N, 5) coordinates."""
        axes = []
        rest = keys
        for stride in self.strides.tolist():
            axes.append(torch.div(rest, stride, rounding_mode="floor"))
            rest = rest - axes[-1] * stride
        return torch.stack(axes, 1) + self.low

    def spatial_key(self, keys: torch.Tensor) -> torch.Tensor:
        """(N,) keys -> (N,) keys of (batch, x, y, z) alone: t is the fastest axis, so drop it."""
        return torch.div(keys, self.spans[4], rounding_mode="floor")

    def spatial_delta(self, offset: tuple[int, int, int]) -> int:
        """Change of `spatial_key` for a move of (dx, dy, dz) voxels."""
        strides = (self.strides[1:4] // self.spans[4]).tolist()
        return sum(d * s for d, s in zip(offset, strides, strict=True))


def unique_inverse(keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """torch.unique(keys, sorted=True, return_inverse=True) of packed (non-negative) keys; on the CPU by the
    compiled core's radix argsort, several times faster."""
    if keys.device.type != "cpu":
        return torch.unique(keys, sorted=True, return_inverse=True)
    values, inverse = core().unique_inverse(keys.contiguous().numpy())
    return torch.from_numpy(values), torch.from_numpy(inverse)


class CoordinateSet:
    """Unique voxel coordinates of one resolution, sorted by packed key, plus cached kernel maps.

    `coords` (N, 5) int64 are in grid units of this level: [batch, x, y, z, t]. `stride` is the
    spatial tensor stride relative to the input voxels (1, 2, 4, ...): MinkowskiEngine stores the same
    voxels as `coords * stride` in x, y, z.
    """

    def __init__(self, keys: torch.Tensor, packer: KeyPacker, stride: int = 1, coords: torch.Tensor | None = None):
        """`coords` (N, 5): the coordinates of `keys` where the caller has them, else unpacked from the keys."""
        self.keys = keys
        self.packer = packer
        self.stride = stride
        self.coords = packer.unpack(keys) if coords is None else coords
        self.cache: dict = {}

    @classmethod
    def from_coords(cls, coords: torch.Tensor, stride: int = 1) -> tuple[CoordinateSet, torch.Tensor]:
        """Build from (N, 5) int coordinates that may repeat; returns the set and (N,) row of each input."""
        coords = coords.long()
        packer = KeyPacker(coords)
        keys, inverse = unique_inverse(packer.pack(coords))
        unique = coords.new_empty(len(keys), 5).index_copy_(0, inverse, coords)  # duplicates write equal rows
        return cls(keys, packer, stride, unique), inverse

    def __len__(self) -> int:
        return self.keys.shape[0]

    @property
    def device(self) -> torch.device:
        return self.keys.device


@dataclass
class SparseTensor:
    """Features (N, C) on the voxels of a `CoordinateSet` (row i of `feats` belongs to row i of it)."""

    feats: torch.Tensor
    coords: CoordinateSet = field(repr=False)

    def __post_init__(self):
        if self.feats.dim() != 2 or self.feats.shape[0] != len(self.coords):
            raise ValueError(f"features {tuple(self.feats.shape)} do not match {len(self.coords)} coordinates")

    def with_feats(self, feats: torch.Tensor) -> SparseTensor:
        """Same coordinates, new (N, C') features."""
        return SparseTensor(feats, self.coords)
