"""Kernel maps: which input row feeds which output row through which kernel slot.

Kernel slots follow MinkowskiEngine's order, x fastest: for kernel sizes (kx, ky, kz, kt) the offset
(dx, dy, dz, dt) is slot (dx + rx) + kx * ((dy + ry) + ky * ((dz + rz) + kz * (dt + rt))), r = k // 2.
A submanifold conv computes out[c] = sum_slots x[c + d_slot] @ W[slot] on the input's own voxels.
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass, field

import numpy as np
import torch

from mos.sparse.core import core
from mos.sparse.tensor import PACKING_MARGIN, CoordinateSet, KeyPacker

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
    products with `index_copy_` instead of a scatter-add. Slot K-1-k mirrors slot k (offset -d, the same
    pairs swapped), so only the positive half is stored: `pairs` (2, P) in and out rows, slot k's at
    bounds[k]:bounds[k + 1] (`bounds` (K + 1,) on the CPU, empty for the centre and the negative half).
    """

    pairs: torch.Tensor
    bounds: torch.Tensor
    num_rows: int
    in_rows: list[torch.Tensor] = field(init=False)
    out_rows: list[torch.Tensor] = field(init=False)
    center: int = field(init=False)

    def __post_init__(self):
        num_slots = len(self.bounds) - 1
        self.center = num_slots // 2
        bounds = self.bounds.tolist()
        src, dst = self.pairs
        stored = [(src[start:end], dst[start:end]) for start, end in zip(bounds[:-1], bounds[1:], strict=True)]
        own_or_mirrored = [p if p[0].numel() else stored[num_slots - 1 - k][::-1] for k, p in enumerate(stored)]
        self.in_rows, self.out_rows = (list(rows) for rows in zip(*own_or_mirrored, strict=True))
        self.in_rows[self.center] = self.out_rows[self.center] = torch.arange(self.num_rows, device=self.pairs.device)


@dataclass
class Downsampling:
    """A stride-2 step in x, y, z (kernel 2, time untouched): parent row -> child row and kernel slot.

    `slot` is the parity px + 2 py + 4 pz of the parent voxel inside its child (x fastest, as
    MinkowskiEngine orders the 2x2x2x1 kernel), so (child_row, slot) is unique per parent row.
    """

    child: CoordinateSet
    child_row: torch.Tensor
    slot: torch.Tensor

    @functools.cached_property
    def slot_pairs(self) -> torch.Tensor:
        """(2, N) parent and child rows grouped by slot (the strided conv's kernel map; `slot_bounds` (9,) delimits
        the slots). Within a slot both ascend: for one parity, parent order is child order."""
        parents = torch.argsort(self.slot, stable=True)
        return torch.stack([parents, self.child_row.index_select(0, parents)])

    @functools.cached_property
    def slot_bounds(self) -> torch.Tensor:
        counts = torch.bincount(self.slot, minlength=8)
        return torch.cat([counts.new_zeros(1), torch.cumsum(counts, 0)])


def submanifold_map(coords: CoordinateSet, kernel_size: KernelSize) -> KernelMap:
    """The kernel map of a stride-1 conv whose output voxels are its input voxels (cached).

    Rows that share (batch, x, y, z) form a run. z is the fastest axis of the run keys, so one
    `searchsorted` per (dx, dy) column finds the neighbouring runs for every dz at once, and a dense
    (runs, T) table finds the time neighbour inside a run. Only the positive half of the slots is
    looked up (offsets after zero in (dx, dy, dz, dt) order, so few (dx, dy) columns): slot K-1-k has
    the offset -d and the same pairs swapped.
    """
    kernel_size = tuple(int(k) for k in kernel_size)
    key = ("submanifold", kernel_size)
    if key not in coords.cache:
        build = _merge_submanifold_map if coords.device.type == "cpu" else _build_submanifold_map
        coords.cache[key] = build(coords, kernel_size)
    return coords.cache[key]


def _merge_submanifold_map(coords: CoordinateSet, kernel_size: KernelSize) -> KernelMap:
    """The CPU build of `submanifold_map`: the same pairs in the same order, by a sequential merge.

    The keys of the neighbours of row i in one (dx, dy) column lie in a window starting at
    keys[i] + delta(dx, dy, -rz, -rt) of width 2 (rz * z step + rt), and that start grows with i, so
    one pointer walks the sorted keys once per column of the positive half (the compiled core's
    `submanifold_pairs`, the columns shared among torch's threads).
    """
    offsets = kernel_offsets(kernel_size)
    num_slots = len(offsets)
    radii = np.array([k // 2 for k in kernel_size], dtype=np.int64)
    columns = np.array(
        sorted({tuple(offsets[slot][:2].tolist()) for slot in _positive_slots(offsets)}), dtype=np.int64
    ).reshape(-1, 2)
    keys, strides = coords.keys.numpy(), coords.packer.strides.numpy()
    sizes = np.array(kernel_size, dtype=np.int64)
    pairs, bounds = core().submanifold_pairs(keys, strides, radii, sizes, columns, num_slots, torch.get_num_threads())
    return KernelMap(torch.from_numpy(pairs), torch.from_numpy(bounds), len(coords))


def _positive_slots(offsets: torch.Tensor) -> list[int]:
    """Slots whose offset is after zero in (dx, dy, dz, dt) order: one of each mirrored pair."""
    return [slot for slot, offset in enumerate(offsets.tolist()) if tuple(offset) > (0, 0, 0, 0)]


def _build_submanifold_map(coords: CoordinateSet, kernel_size: KernelSize) -> KernelMap:
    positive = _positive_slots(kernel_offsets(kernel_size))
    offsets = kernel_offsets(kernel_size).tolist()
    runs = _Runs(coords, time_padding=kernel_size[3] // 2)
    needed = {tuple(offsets[slot][:3]) for slot in positive}
    neighbour_runs = _cached_neighbour_runs(coords, runs, needed)
    empty = torch.empty(2, 0, dtype=torch.int64, device=coords.device)
    found_pairs: list = [empty] * len(offsets)
    for offset in sorted(needed):
        candidates, base = runs.rows_base(neighbour_runs[offset])
        for slot in positive:
            if tuple(offsets[slot][:3]) != offset:
                continue
            neighbour = runs.table.index_select(0, base + offsets[slot][3])
            found = (neighbour >= 0).nonzero().squeeze(1)
            found_pairs[slot] = torch.stack([neighbour.index_select(0, found), candidates.index_select(0, found)])
    counts = torch.tensor([0] + [p.shape[1] for p in found_pairs])
    return KernelMap(torch.cat(found_pairs, 1), torch.cumsum(counts, 0), len(coords))


class _Runs:
    """Runs of rows with equal (batch, x, y, z) and a flat (runs, T + 2 pad) table of their rows.

    table[run * width + pad + t] is the row at time t of the run, -1 where there is none; the pad
    columns are all -1, so time offsets past the first or last slice need no masking.
    """

    def __init__(self, coords: CoordinateSet, time_padding: int):
        n = len(coords)
        spatial = coords.packer.spatial_key(coords.keys)
        starts = torch.ones(n, dtype=torch.bool, device=coords.device)
        starts[1:] = spatial[1:] != spatial[:-1]
        self.run_of_row = torch.cumsum(starts, 0) - 1
        self.keys = spatial[starts]
        self.count = self.keys.numel()
        t = coords.coords[:, 4]
        t_index = t - (t.min() if n else 0)
        self.width = (int(t_index.max()) + 1 if n else 1) + 2 * time_padding
        self.row_column = t_index + time_padding
        self.table = torch.full((self.count * self.width,), -1, dtype=torch.int64, device=coords.device)
        self.table[self.run_of_row * self.width + self.row_column] = torch.arange(n, device=coords.device)

    def rows_base(self, neighbour_run: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Rows whose run has a neighbour run (M,) and the table index of their time slot in it (M,).

        Only those rows can have a neighbour at any time offset, so the per-slot lookups that follow
        touch M rows instead of N.
        """
        run = neighbour_run.index_select(0, self.run_of_row)
        candidates = (run < self.count).nonzero().squeeze(1)
        base = run.index_select(0, candidates) * self.width + self.row_column.index_select(0, candidates)
        return candidates, base


# Neighbour runs of offsets within one voxel stay on the coordinate set: the stem's 5x5x5x1 search
# on the input voxels covers every spatial offset of the 3^4 block convs on the same voxels.
SHARED_RADIUS = 1


def _cached_neighbour_runs(coords: CoordinateSet, runs: _Runs, offsets: set) -> dict:
    """`_neighbour_runs` for `offsets`, reusing and keeping those within SHARED_RADIUS."""
    shared = coords.cache.setdefault("neighbour_runs", {})
    result = _neighbour_runs(runs, coords.packer, offsets - shared.keys())
    shared.update({o: r for o, r in result.items() if max(map(abs, o)) <= SHARED_RADIUS})
    return {**result, **{o: shared[o] for o in offsets & shared.keys()}}


def _neighbour_runs(runs: _Runs, packer: KeyPacker, offsets: set) -> dict:
    """For each spatial offset, the (runs,) index of the neighbour run, `runs.count` where absent.

    The neighbour runs of a run at key k in one (dx, dy) column with dz in [lo, hi] have keys in
    [k + delta(dx, dy, lo), k + delta(dx, dy, hi)] (z is the fastest axis, one key per dz), so one
    `searchsorted` finds them all: walking dz upwards, the run for dz sits `skipped` places after
    that position, where `skipped` counts the dz below it that had a run. Reads past the last run
    hit padding keys that match nothing.
    """
    n = runs.count
    by_column: dict = {}
    for dx, dy, dz in offsets:
        by_column.setdefault((dx, dy), []).append(dz)
    lowest = {column: min(dzs) for column, dzs in by_column.items()}
    deltas = {column: packer.spatial_delta((*column, lowest[column])) for column in by_column}
    span = max((max(dzs) - lowest[c] + 1 for c, dzs in by_column.items()), default=0)
    pad = (int(runs.keys[-1]) if n else 0) + max(deltas.values(), default=0) + span + 1
    padded = torch.cat([runs.keys, runs.keys.new_full((span,), pad)])
    result = {}
    for column, dzs in sorted(by_column.items()):
        wanted = runs.keys + deltas[column]
        position = torch.searchsorted(runs.keys, wanted)
        skipped = torch.zeros_like(position)
        for dz in range(lowest[column], max(dzs) + 1):
            candidate = position + skipped
            hit = padded.index_select(0, candidate) == wanted
            if dz in dzs:
                result[(*column, dz)] = torch.where(hit, candidate, n)
            skipped += hit
            wanted += 1  # the next dz
    return result


def downsampling(coords: CoordinateSet) -> Downsampling:
    """The stride-2 (x, y, z) coarsening of `coords`, floor division as MinkowskiEngine does (cached)."""
    if "downsampling" not in coords.cache:
        parent = coords.coords
        child_coords = parent.clone()
        child_coords[:, 1:4] = torch.div(parent[:, 1:4], 2, rounding_mode="floor")
        parity = parent[:, 1:4] - 2 * child_coords[:, 1:4]
        slot = parity[:, 0] + 2 * parity[:, 1] + 4 * parity[:, 2]
        child, child_row = CoordinateSet.from_coords(child_coords, coords.stride * 2)
        coords.cache["downsampling"] = Downsampling(child, child_row, slot)
    return coords.cache["downsampling"]
