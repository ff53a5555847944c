"""The compiled core (mos/sparse/csrc/core.cpp) against the pure-torch reference on random sparse inputs.

float32 runs the kernels compiled for the network's channel pairs; float64 and other sizes the general loop.
"""

import numpy as np
import pytest
import torch

from mos.network import MinkUNet14
from mos.sparse import CoordinateSet, conv, downsampling, kernel_map, strided_conv, submanifold_map, transposed_conv

# (Cin, Cout) of every submanifold conv of MinkUNet14, and of the transposed weights its grad_x runs.
NETWORK_CHANNELS = sorted(
    {
        (m.weight.shape[1], m.weight.shape[2])[::flip]
        for m in MinkUNet14().modules()
        if type(m).__name__ == "SubmanifoldConv"
        for flip in (1, -1)
    }
)
ODD_CHANNELS = [(3, 5), (8, 1), (7, 24), (1, 1)]


def scattered_coords(seed: int, n: int, spread: int = 12) -> CoordinateSet:
    """Unique random [b, x, y, z, t] voxels, t in {-1, 0}, spread thin enough that many offsets are empty."""
    g = torch.Generator().manual_seed(seed)
    coords = torch.cat(
        [
            torch.zeros(n, 1, dtype=torch.int64),
            torch.randint(-spread, spread, (n, 3), generator=g),
            torch.randint(-1, 1, (n, 1), generator=g),
        ],
        1,
    )
    return CoordinateSet.from_coords(coords)[0]


def reference_conv(x: torch.Tensor, w: torch.Tensor, kmap) -> torch.Tensor:
    """The slot loop, one gather-GEMM-scatter a slot: what other devices run."""
    with torch.no_grad():
        return conv._SlotLoopConv.apply(x, w, kmap)


@pytest.mark.parametrize("cin, cout", NETWORK_CHANNELS + ODD_CHANNELS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_compiled_conv_matches_the_slot_loop(cin, cout, dtype, torch_threads):
    cs = scattered_coords(cin * 100 + cout, 900)
    kmap = submanifold_map(cs, (3, 3, 3, 3))
    g = torch.Generator().manual_seed(cout)
    x = torch.randn(len(cs), cin, generator=g).to(dtype)
    w = torch.randn(81, cin, cout, generator=g).to(dtype)
    with torch.no_grad():
        out = conv._fused_conv(x, w, kmap)
    ref = reference_conv(x, w, kmap)
    tolerance = 1e-5 if dtype == torch.float32 else 1e-12
    assert out.dtype == dtype and out.shape == (len(cs), cout)
    assert torch.allclose(out, ref, rtol=tolerance, atol=tolerance * cin)


def test_compiled_conv_on_a_single_point_and_isolated_points():
    """With no neighbours every slot but the centre is empty: out = x @ W[centre]."""
    g = torch.Generator().manual_seed(0)
    w = torch.randn(81, 8, 16, generator=g)
    for coords in ([[0, 0, 0, 0, 0]], [[0, 0, 0, 0, 0], [0, 5, 0, 0, 0], [0, 0, -7, 3, -1]]):
        cs, _ = CoordinateSet.from_coords(torch.tensor(coords))
        kmap = submanifold_map(cs, (3, 3, 3, 3))
        assert kmap.pairs.shape[1] == 0
        x = torch.randn(len(cs), 8, generator=g)
        with torch.no_grad():
            assert torch.allclose(conv._fused_conv(x, w, kmap), x @ w[40], atol=1e-6)


@pytest.mark.parametrize("cin, cout", [(16, 16), (96, 64), (8, 1), (3, 5)])
def test_compiled_gradients_match_the_slot_loop(cin, cout, torch_threads):
    """grad_x (the conv on mirrored, transposed weights) and grad_w (the pairs' outer products) in float32."""
    cs = scattered_coords(cin + cout, 700)
    kmap = submanifold_map(cs, (3, 3, 3, 3))
    g = torch.Generator().manual_seed(1)
    x = torch.randn(len(cs), cin, generator=g, requires_grad=True)
    w = torch.randn(81, cin, cout, generator=g, requires_grad=True)
    grad = torch.randn(len(cs), cout, generator=g)
    fused = torch.autograd.grad(conv._FusedPairsConv.apply(x, w, kmap), (x, w), grad)
    loop = torch.autograd.grad(conv._SlotLoopConv.apply(x, w, kmap), (x, w), grad)
    for a, b in zip(fused, loop, strict=True):
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("kernel_size", [(3, 3, 3, 3), (5, 5, 5, 1)])
def test_compiled_merge_walk_on_edge_sets(kernel_size, torch_threads):
    """One voxel (no pairs) and a dense block (every offset found): the same pairs as the searchsorted build."""
    block = torch.stack(torch.meshgrid(*[torch.arange(4)] * 3, torch.arange(-1, 1), indexing="ij"), -1).reshape(-1, 4)
    for coords in (torch.zeros(1, 5), torch.cat([torch.zeros(len(block), 1), block], 1)):
        cs, _ = CoordinateSet.from_coords(coords.long())
        merged = kernel_map._merge_submanifold_map(cs, kernel_size)
        searched = kernel_map._build_submanifold_map(cs, kernel_size)
        assert torch.equal(merged.pairs, searched.pairs) and torch.equal(merged.bounds, searched.bounds)


def test_compiled_core_rejects_bad_arguments_with_an_error_not_a_crash():
    """Shapes, rows out of range, bounds out of order, both halves of a mirrored pair, unsorted keys, an output
    it would have to copy: a ValueError or TypeError each, never a segfault or lost results."""
    from mos.sparse.core import core

    c = core()
    x, w, out = np.zeros((4, 3), np.float32), np.zeros((81, 3, 2), np.float32), np.zeros((4, 2), np.float32)
    bounds = np.zeros(82, np.int64)
    pair = np.zeros(1, np.int64)
    one_pair = np.r_[np.zeros(42, np.int64), np.ones(40, np.int64)]  # one pair in slot 41
    with pytest.raises(ValueError, match="shapes"):
        c.conv_pairs(x, np.zeros((81, 5, 2), np.float32), pair[:0], pair[:0], bounds, True, out, 1)
    with pytest.raises(ValueError, match="rows"):
        c.conv_pairs(x, w, pair + 10**9, pair, one_pair, True, out, 1)
    with pytest.raises(ValueError, match="ascend"):
        c.conv_pairs(x, w, pair, pair, one_pair[::-1].copy(), True, out, 1)
    both_halves = np.r_[np.zeros(40, np.int64), np.ones(1, np.int64), np.ones(1, np.int64), np.full(40, 2)]
    with pytest.raises(ValueError, match="centre"):
        c.conv_pairs(x, w, np.zeros(2, np.int64), np.ones(2, np.int64), both_halves, True, out, 1)
    with pytest.raises(TypeError):
        c.conv_pairs(x, w, pair[:0], pair[:0], bounds, True, np.zeros((2, 4), np.float32).T, 1)
    c.conv_pairs(x + 1, w + 1, pair[:0], pair[:0], bounds, True, out, 10**6)  # a huge thread count is capped
    assert (out == 3).all()
    keys = np.array([5, 3, 9], np.int64)
    args = (np.array([1000, 100, 10, 2, 1]), np.array([1, 1, 1, 1]), np.array([3, 3, 3, 3]))
    with pytest.raises(ValueError, match="ascend"):
        c.submanifold_pairs(keys, *args, np.array([[0, 1]]), 81, 1)
    with pytest.raises(ValueError, match="columns distinct"):
        c.submanifold_pairs(np.sort(keys), *args, np.array([[0, 1], [0, 1]]), 81, 1)
    with pytest.raises(ValueError, match="product"):
        c.submanifold_pairs(np.sort(keys), *args, np.array([[0, 1]]), 80, 1)


def test_convs_refuse_features_of_another_voxel_set():
    cs = scattered_coords(3, 300, spread=5)
    x = torch.zeros(len(cs) - 1, 4)
    with pytest.raises(ValueError, match="feature rows"):
        conv.submanifold_conv(x, torch.zeros(81, 4, 4), submanifold_map(cs, (3, 3, 3, 3)))
    with pytest.raises(ValueError, match="feature rows"):
        strided_conv(x, torch.zeros(8, 4, 4), downsampling(cs))
    with pytest.raises(ValueError, match="feature rows"):
        transposed_conv(torch.zeros(len(downsampling(cs).child) + 1, 4), torch.zeros(8, 4, 4), downsampling(cs))


@pytest.mark.parametrize("cin, cout", [(8, 8), (32, 32), (64, 32), (3, 5)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_compiled_strided_and_transposed_convs_match_the_torch_path(cin, cout, dtype, torch_threads):
    """Inference on the CPU runs the compiled core on the slot-grouped pairs; with gradients, the torch GEMMs."""
    cs = scattered_coords(cin * 7 + cout, 800, spread=6)
    down = downsampling(cs)
    g = torch.Generator().manual_seed(cin)
    x = torch.randn(len(cs), cin, generator=g).to(dtype)
    xc = torch.randn(len(down.child), cin, generator=g).to(dtype)
    w = torch.randn(8, cin, cout, generator=g).to(dtype)
    tolerance = 1e-5 if dtype == torch.float32 else 1e-12
    for conv_fn, features in ((strided_conv, x), (transposed_conv, xc)):
        with torch.no_grad():
            compiled = conv_fn(features, w, down)
        reference = conv_fn(features.clone().requires_grad_(), w, down).detach()
        assert compiled.shape == reference.shape
        assert torch.allclose(compiled, reference, rtol=tolerance, atol=tolerance * cin)
