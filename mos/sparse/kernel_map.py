"""Kernel maps: which input row feeds which output row through which kernel slot.

Kernel slots follow MinkowskiEngine's order, x fastest: for kernel sizes (kx, ky, kz, kt) the offset
(dx, dy, dz, dt) is slot (dx + rx) + kx * ((dy + ry) + ky * ((dz + rz) + kz * (dt + rt))), r = k // 2.
A submanifold conv computes out[c] = sum_slots x[c + d_slot] @ W[slot] on the input's own voxels.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch

from mos.sparse.tensor import PACKING_MARGIN, CoordinateSet, KeyPacker, lookup

KernelSize = tuple[int, int, int, int]


def kernel_offsets(kernel_size: KernelSize) -> torch.Tensor:
    """(K, 4) int64 offsets (dx, dy, dz, dt) of an odd kernel, in slot order (x fastest)."""
    if any(k % 2 == 0 or k < 1 for k in kernel_size):
        raise ValueError(f"submanifold kernels need odd sizes, got {kernel_size}")
    if max(kernel_size) // 2 > PACKING_MARGIN:
        raise ValueError(f"kernel {kernel_size} is wider than the packing margin {PACKING_MARGIN}")
    ranges = [range(-(k // 2), k // 2 + 1) for k in reversed(kernel_size)]
    return torch.tensor([tuple(reversed(o)) for o in itertools.product(*ranges)], dtype=torch.int64)


@dataclass
class KernelMap:
    """Per kernel slot k, the pairs (in_rows[k][p] -> out_rows[k][p]); the centre slot is the identity.

    Within one slot every output row appears at most once, which lets the conv accumulate a slot's
    products with `index_copy_` instead of a scatter-add.
    """

    in_rows: list[torch.Tensor]
    out_rows: list[torch.Tensor]
    center: int

    @property
    def num_pairs(self) -> int:
        return sum(int(r.numel()) for r in self.in_rows)


@dataclass
class Downsampling:
    """A stride-2 step in x, y, z (kernel 2, time untouched): parent row -> child row and kernel slot.

    `slot` is the parity px + 2 py + 4 pz of the parent voxel inside its child (x fastest, as
    MinkowskiEngine orders the 2x2x2x1 kernel), so (child_row, slot) is unique per parent row.
    """

    child: CoordinateSet
    child_row: torch.Tensor
    slot: torch.Tensor


def submanifold_map(coords: CoordinateSet, kernel_size: KernelSize) -> KernelMap:
    """The kernel map of a stride-1 conv whose output voxels are its input voxels (cached).

    Rows that share (batch, x, y, z) form a run; one `searchsorted` over the run keys per spatial
    offset finds the neighbouring run, and a dense (runs, T) table finds the time neighbour in it.
    Only the positive half of the slots is searched: slot K-1-k has offset -d and the swapped pairs.
    """
    kernel_size = tuple(int(k) for k in kernel_size)
    key = ("submanifold", kernel_size)
    if key not in coords.cache:
        coords.cache[key] = _build_submanifold_map(coords, kernel_size)
    return coords.cache[key]


def _build_submanifold_map(coords: CoordinateSet, kernel_size: KernelSize) -> KernelMap:
    offsets = kernel_offsets(kernel_size)
    num_slots = offsets.shape[0]
    center = num_slots // 2
    n = len(coords)
    device = coords.device
    rows = torch.arange(n, device=device)

    spatial = coords.packer.spatial_key(coords.keys)
    run_start = torch.ones(n, dtype=torch.bool, device=device)
    run_start[1:] = spatial[1:] != spatial[:-1]
    run_of_row = torch.cumsum(run_start, 0) - 1
    run_keys = spatial[run_start]
    t = coords.coords[:, 4]
    t_low = int(t.min()) if n else 0
    t_index = t - t_low
    num_t = int(t_index.max()) + 1 if n else 1
    time_table = torch.full((run_keys.numel() + 1, num_t), -1, dtype=torch.int64, device=device)
    time_table[run_of_row, t_index] = rows  # the extra last run stands for "no neighbour run"

    in_rows: list = [None] * num_slots
    out_rows: list = [None] * num_slots
    in_rows[center] = out_rows[center] = rows
    neighbour_runs: dict[tuple[int, int, int], torch.Tensor] = {}
    for slot in range(center + 1, num_slots):
        dx, dy, dz, dt = offsets[slot].tolist()
        if (dx, dy, dz) not in neighbour_runs:
            found = lookup(run_keys, run_keys + coords.packer.spatial_delta((dx, dy, dz)))
            neighbour_runs[(dx, dy, dz)] = torch.where(found >= 0, found, run_keys.numel())
        t_query = t_index + dt
        in_range = (t_query >= 0) & (t_query < num_t)
        neighbour = torch.full_like(rows, -1)
        neighbour[in_range] = time_table[neighbour_runs[(dx, dy, dz)][run_of_row[in_range]], t_query[in_range]]
        found_rows = (neighbour >= 0).nonzero().squeeze(1)
        found_neighbours = neighbour[found_rows]
        in_rows[slot], out_rows[slot] = found_neighbours, found_rows
        in_rows[num_slots - 1 - slot], out_rows[num_slots - 1 - slot] = found_rows, found_neighbours
    return KernelMap(in_rows, out_rows, center)


def downsampling(coords: CoordinateSet) -> Downsampling:
    """The stride-2 (x, y, z) coarsening of `coords`, floor division as MinkowskiEngine does (cached)."""
    if "downsampling" not in coords.cache:
        parent = coords.coords
        child_coords = parent.clone()
        child_coords[:, 1:4] = torch.div(parent[:, 1:4], 2, rounding_mode="floor")
        parity = parent[:, 1:4] - 2 * child_coords[:, 1:4]
        slot = parity[:, 0] + 2 * parity[:, 1] + 4 * parity[:, 2]
        packer = KeyPacker(child_coords)
        keys, child_row = torch.unique(packer.pack(child_coords), sorted=True, return_inverse=True)
        child = CoordinateSet(keys, packer, coords.stride * 2)
        coords.cache["downsampling"] = Downsampling(child, child_row, slot)
    return coords.cache["downsampling"]
