"""Every sparse op against a dense torch reference in float64: forward values and gradients."""

import math

import pytest
import torch
import torch.nn.functional as F

from mos.sparse import (
    CoordinateSet,
    conv,
    downsampling,
    kernel_map,
    kernel_offsets,
    strided_conv,
    submanifold_conv,
    submanifold_map,
    transposed_conv,
)
from mos.sparse.conv import IM2COL_MAX_COLUMNS
from mos.sparse.tensor import unique_inverse

GRID = (7, 6, 5)  # dense x, y, z extent of the random test voxels
TIMES = 3
WIDE_COUT = 17  # past two AVX vectors of float32: a compiled kernel's remainder columns on the general loop


def random_coords(seed: int, n: int = 120, batches: int = 2, times: int = TIMES) -> torch.Tensor:
    """(n', 5) unique [b, x, y, z, t] inside the dense test grid, with negative coordinates too."""
    g = torch.Generator().manual_seed(seed)
    cols = [torch.randint(0, batches, (n,), generator=g)]
    cols += [torch.randint(0, s, (n,), generator=g) - s // 2 for s in GRID]
    cols.append(torch.randint(0, times, (n,), generator=g) - 1)
    return torch.unique(torch.stack(cols, 1), dim=0)


def to_dense(coords: torch.Tensor, feats: torch.Tensor, low: torch.Tensor, shape) -> torch.Tensor:
    """(B, T, C, X, Y, Z) dense grid with feats at coords - low, zeros elsewhere."""
    b, x, y, z, t = (coords - low).unbind(1)
    dense = feats.new_zeros(shape[0], shape[4], feats.shape[1], *shape[1:4])
    dense[b, t, :, x, y, z] = feats
    return dense


def at_voxels(dense: torch.Tensor, coords: torch.Tensor, low: torch.Tensor) -> torch.Tensor:
    """(N, C) rows of a (B, T, C, X, Y, Z) dense tensor at coords - low."""
    b, x, y, z, t = (coords - low).unbind(1)
    return dense[b, t, :, x, y, z]


def assert_same_values_and_gradients(out, ref, inputs):
    assert torch.allclose(out, ref, atol=1e-12)
    grad = torch.randn_like(out)
    for a, r in zip(torch.autograd.grad(out, inputs, grad), torch.autograd.grad(ref, inputs, grad), strict=True):
        assert torch.allclose(a, r, atol=1e-12)


def dense_submanifold(coords, feats, weight, kernel_size):
    """Reference: per output time slice, sum over time taps of conv3d, read at the active voxels."""
    kx, ky, kz, kt = kernel_size
    low = coords.min(0).values
    shape = (coords - low).max(0).values + 1
    dense = to_dense(coords, feats, low, shape.tolist())
    cin, cout = weight.shape[1:]
    # slot order x fastest: weight index = ((dt * kz + dz) * ky + dy) * kx + dx
    w5 = weight.view(kt, kz, ky, kx, cin, cout).permute(0, 5, 4, 3, 2, 1)  # (kt, Cout, Cin, kx, ky, kz)
    padding = (kx // 2, ky // 2, kz // 2)
    out = dense.new_zeros(dense.shape[0], dense.shape[1], cout, *dense.shape[3:])
    for t in range(dense.shape[1]):
        for j in range(kt):
            ts = t + j - kt // 2
            if 0 <= ts < dense.shape[1]:
                out[:, t] += F.conv3d(dense[:, ts], w5[j], padding=padding)
    return at_voxels(out, coords, low)


@pytest.mark.parametrize(
    "kernel_size, cin",
    [((3, 3, 3, 3), 4), ((3, 3, 3, 3), 2), ((5, 5, 5, 1), 1), ((3, 1, 5, 3), 6), ((1, 1, 1, 1), 3)],
)
@pytest.mark.parametrize("cout", [4, WIDE_COUT])
@pytest.mark.parametrize("device_path", [False, True])
def test_submanifold_conv_matches_dense_conv3d(kernel_size, cin, cout, device_path):
    """With gradients on the CPU, Cin * K above IM2COL_MAX_COLUMNS runs the fused pair kernel (its backward the
    same kernel on mirrored weights, and the pairs' outer products), below it gathers columns; `device_path`:
    the slot loop other devices run."""
    coords = random_coords(0)
    cs, inverse = CoordinateSet.from_coords(coords)
    coords = cs.coords
    g = torch.Generator().manual_seed(1)
    x = torch.randn(len(cs), cin, dtype=torch.float64, generator=g, requires_grad=True)
    k = math.prod(kernel_size)
    assert (cin * k > IM2COL_MAX_COLUMNS) == (cin in (4, 6))
    w = torch.randn(k, cin, cout, dtype=torch.float64, generator=g, requires_grad=True)
    kmap = submanifold_map(cs, kernel_size)
    out = conv._SlotLoopConv.apply(x, w, kmap) if device_path else submanifold_conv(x, w, kmap)
    assert_same_values_and_gradients(out, dense_submanifold(coords, x, w, kernel_size), (x, w))


def test_fused_training_conv_in_float32_and_without_an_input_gradient():
    """float32 gradients of the fused kernels within rounding of the slot loop's; a frozen input gets none."""
    cs, _ = CoordinateSet.from_coords(random_coords(2, n=400))
    kmap = submanifold_map(cs, (3, 3, 3, 3))
    g = torch.Generator().manual_seed(3)
    w = torch.randn(81, 8, WIDE_COUT, generator=g, requires_grad=True)
    for frozen in (False, True):
        x = torch.randn(len(cs), 8, generator=g, requires_grad=not frozen)
        grad = torch.randn(len(cs), WIDE_COUT, generator=g)
        inputs = (w,) if frozen else (w, x)
        fused = torch.autograd.grad(conv._FusedPairsConv.apply(x, w, kmap), inputs, grad)
        loop = torch.autograd.grad(conv._SlotLoopConv.apply(x, w, kmap), inputs, grad)
        for a, b in zip(fused, loop, strict=True):
            assert torch.allclose(a, b, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize(
    "kernel_size, cin", [((3, 3, 3, 3), 4), ((5, 5, 5, 1), 1), ((3, 1, 5, 3), 6), ((1, 1, 1, 1), 3)]
)
@pytest.mark.parametrize("cout", [4, 16, WIDE_COUT])
def test_fused_inference_conv_matches_dense_conv3d(kernel_size, cin, cout, torch_threads):
    """Without gradients the conv runs the compiled kernel (float64: its general loop), the rows split between
    threads."""
    cs, _ = CoordinateSet.from_coords(random_coords(0))
    g = torch.Generator().manual_seed(1)
    x = torch.randn(len(cs), cin, dtype=torch.float64, generator=g)
    w = torch.randn(math.prod(kernel_size), cin, cout, dtype=torch.float64, generator=g)
    with torch.no_grad():
        out = conv._fused_conv(x, w, submanifold_map(cs, kernel_size))
    assert torch.allclose(out, dense_submanifold(cs.coords, x, w, kernel_size), atol=1e-12)


def test_kernel_offsets_are_x_fastest():
    offsets = kernel_offsets((3, 3, 3, 3))
    assert offsets[0].tolist() == [-1, -1, -1, -1]
    assert offsets[1].tolist() == [0, -1, -1, -1]
    assert offsets[3].tolist() == [-1, 0, -1, -1]
    assert offsets[40].tolist() == [0, 0, 0, 0]
    assert (offsets.flip(0) == -offsets).all()  # slot K-1-k mirrors slot k


def test_kernel_map_pairs_are_true_neighbours():
    cs, _ = CoordinateSet.from_coords(random_coords(2, n=300))
    kmap = submanifold_map(cs, (3, 3, 3, 3))
    offsets = kernel_offsets((3, 3, 3, 3))
    coords = cs.coords
    all_pairs = set()
    for slot in range(81):
        src, dst = kmap.in_rows[slot], kmap.out_rows[slot]
        assert torch.equal(coords[src, 1:], coords[dst, 1:] + offsets[slot])
        assert torch.equal(coords[src, 0], coords[dst, 0])
        assert dst.unique().numel() == dst.numel()
        all_pairs |= set(zip(src.tolist(), dst.tolist(), strict=True))
    diff = (coords[:, None, 1:] - coords[None, :, 1:]).abs().max(2).values
    same_batch = coords[:, None, 0] == coords[None, :, 0]
    assert len(all_pairs) == int(((diff <= 1) & same_batch).sum())


@pytest.mark.parametrize("kernel_size", [(3, 3, 3, 3), (5, 5, 5, 1), (3, 1, 5, 3)])
@pytest.mark.parametrize("seed", [7, 8])
def test_cpu_merge_map_is_the_searchsorted_map(kernel_size, seed):
    """The CPU build (the compiled merge walk) gives the torch build's pairs in the same order, slot by slot."""
    coords, _ = CoordinateSet.from_coords(random_coords(seed, n=400, times=4))
    merged = kernel_map._merge_submanifold_map(coords, kernel_size)
    searched = kernel_map._build_submanifold_map(coords, kernel_size)
    assert merged.center == searched.center
    for ours, ref in ((merged.in_rows, searched.in_rows), (merged.out_rows, searched.out_rows)):
        assert len(ours) == len(ref) and all(torch.equal(a, b) for a, b in zip(ours, ref, strict=True))
    assert sum(r.numel() for r in merged.in_rows) > len(coords)  # neighbours were found


def test_strided_conv_matches_dense_conv3d_stride2():
    coords = random_coords(3)
    cs, _ = CoordinateSet.from_coords(coords)
    g = torch.Generator().manual_seed(4)
    x = torch.randn(len(cs), 3, dtype=torch.float64, generator=g, requires_grad=True)
    w = torch.randn(8, 3, 5, dtype=torch.float64, generator=g, requires_grad=True)
    down = downsampling(cs)
    out = strided_conv(x, w, down)
    low = cs.coords.min(0).values
    low[1:4] = torch.div(low[1:4], 2, rounding_mode="floor") * 2  # dense grid aligned to even voxels
    shape = ((cs.coords - low).max(0).values + 2).tolist()
    dense = to_dense(cs.coords, x, low, shape)
    w3 = w.view(2, 2, 2, 3, 5).permute(4, 3, 2, 1, 0)  # slot = px + 2 py + 4 pz -> (Cout, Cin, px, py, pz)
    ref_dense = torch.stack([F.conv3d(dense[:, t], w3, stride=2) for t in range(dense.shape[1])], 1)
    child_low = low.clone()
    child_low[1:4] //= 2
    assert_same_values_and_gradients(out, at_voxels(ref_dense, down.child.coords, child_low), (x, w))


def test_transposed_conv_matches_dense_conv_transpose3d():
    cs, _ = CoordinateSet.from_coords(random_coords(5))
    down = downsampling(cs)
    g = torch.Generator().manual_seed(6)
    xc = torch.randn(len(down.child), 4, dtype=torch.float64, generator=g, requires_grad=True)
    w = torch.randn(8, 4, 3, dtype=torch.float64, generator=g, requires_grad=True)
    out = transposed_conv(xc, w, down)
    low = down.child.coords.min(0).values
    shape = ((down.child.coords - low).max(0).values + 1).tolist()
    dense = to_dense(down.child.coords, xc, low, shape)
    w3 = w.view(2, 2, 2, 4, 3).permute(3, 4, 2, 1, 0)  # (Cin, Cout, px, py, pz)
    ref_dense = torch.stack([F.conv_transpose3d(dense[:, t], w3, stride=2) for t in range(dense.shape[1])], 1)
    parent_low = low.clone()
    parent_low[1:4] *= 2
    assert_same_values_and_gradients(out, at_voxels(ref_dense, cs.coords, parent_low), (xc, w))


def test_downsampling_floors_negative_coordinates():
    cs, _ = CoordinateSet.from_coords(torch.tensor([[0, -1, -2, 3, 0], [0, -2, -1, 2, 0], [0, 1, 0, 0, -1]]))
    down = downsampling(cs)
    assert down.child.stride == 2
    children = down.child.coords[down.child_row].tolist()
    parents = zip(cs.coords.tolist(), children, down.slot.tolist(), strict=True)
    by_parent = {tuple(p): (tuple(c), s) for p, c, s in parents}
    assert by_parent[(0, -1, -2, 3, 0)] == ((0, -1, -1, 1, 0), 1 + 0 + 4)
    assert by_parent[(0, -2, -1, 2, 0)] == ((0, -1, -1, 1, 0), 0 + 2 + 0)
    assert by_parent[(0, 1, 0, 0, -1)] == ((0, 0, 0, 0, -1), 1)


def test_unique_inverse_is_torch_unique():
    """Packed keys: small ones (one radix pass), keys up to 2^50 (several), one key, none; negative ones refused."""
    g = torch.Generator().manual_seed(3)
    small, large = torch.randint(0, 100, (5000,), generator=g), torch.randint(0, 2**50, (5000,), generator=g)
    for values in (small, large, torch.cat([large, large[:700]]), small[:1], small[:0]):
        expected = torch.unique(values, sorted=True, return_inverse=True)
        got = unique_inverse(values)
        assert all(torch.equal(a, b) for a, b in zip(got, expected, strict=True))
    with pytest.raises(ValueError, match="non-negative"):
        unique_inverse(torch.tensor([3, -1]))
