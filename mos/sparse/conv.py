"""Sparse convolutions on feature matrices: submanifold (any odd kernel), stride-2 and transposed.

Weights are (K, Cin, Cout) with K kernel slots in MinkowskiEngine's order (see kernel_map). All
functions are device-agnostic and differentiable. On the CPU (float32/64, no autocast) a submanifold conv
runs fused numba kernels on torch's thread count: in inference, and in training for the forward, grad_x and
grad_w (with gradients, Cin * K <= IM2COL_MAX_COLUMNS gathers columns instead); other devices loop over GEMMs.
"""

from __future__ import annotations

import numba
import numpy as np
import torch

from mos.sparse.kernel_map import Downsampling, KernelMap

# Below this many input columns (Cin * K) a submanifold conv with gradients gathers all taps into one matrix
# and does one GEMM (the 5x5x5x1 stem on one feature); above it, the fused kernel or one GEMM a slot.
IM2COL_MAX_COLUMNS = 256
# Below this many output channels the fused kernel's weight rows are too short for two pairs to gain.
PAIRED_MIN_COUT = 16


def submanifold_conv(x: torch.Tensor, weight: torch.Tensor, kernel_map: KernelMap) -> torch.Tensor:
    """out[c] = sum_k x[c + d_k] @ weight[k] on the input voxels; x (N, Cin) -> (N, Cout)."""
    num_slots, cin, _ = weight.shape
    if len(kernel_map.in_rows) != num_slots:
        raise ValueError(f"kernel map has {len(kernel_map.in_rows)} slots, weight {num_slots}")
    fused = (
        x.device.type == "cpu"
        and x.dtype == weight.dtype
        and x.dtype in (torch.float32, torch.float64)
        and not torch.is_autocast_enabled("cpu")
    )
    needs_grad = torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad)
    if fused and not needs_grad:
        return _fused_conv(x, weight, kernel_map)
    if cin * num_slots <= IM2COL_MAX_COLUMNS:
        return _im2col_conv(x, weight, kernel_map)
    if fused:
        return _FusedPairsConv.apply(x, weight, kernel_map)
    return _SlotLoopConv.apply(x, weight, kernel_map)


def _fused_conv(x: torch.Tensor, weight: torch.Tensor, kernel_map: KernelMap) -> torch.Tensor:
    """The centre slot as one GEMM, then every stored pair and its mirror accumulated in place,
    the output rows split into one block a torch thread."""
    x, weight = x.contiguous(), weight.detach().contiguous()
    out = x @ weight[kernel_map.center]
    _accumulate_pairs(x.numpy(), weight.numpy(), *_numba_pairs(kernel_map), out.numpy())
    return out


def _numba_pairs(kernel_map: KernelMap) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """src, dst, bounds of the stored pairs as arrays, and the thread count: torch's, at most numba's."""
    src, dst = kernel_map.pairs.numpy()
    return src, dst, kernel_map.bounds.numpy(), min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)


@numba.njit(cache=True, nogil=True, fastmath=True, parallel=True)
def _accumulate_pairs(x, weight, src, dst, bounds, blocks, out):  # pragma: no cover
    """For slot k's pairs p in bounds[k]:bounds[k + 1], out[dst[p]] += x[src[p]] @ weight[k] and, the
    mirrored slot, out[src[p]] += x[dst[p]] @ weight[K-1-k]. x (N, Cin), weight (K, Cin, Cout), out (N, Cout).

    Output rows split into `blocks` ranges, one a thread: within a slot src and dst both ascend (sorted keys,
    one key offset), so the pairs writing into a range are one contiguous run in either direction.
    """
    last, n = weight.shape[0] - 1, out.shape[0]
    for b in numba.prange(blocks):
        low, high = b * n // blocks, (b + 1) * n // blocks
        for k in range(bounds.shape[0] - 1):
            start, end = bounds[k], bounds[k + 1]
            if start == end:
                continue
            into_dst, into_src = dst[start:end], src[start:end]
            _accumulate_run(
                x,
                weight[k],
                src,
                dst,
                start + np.searchsorted(into_dst, low),
                start + np.searchsorted(into_dst, high),
                out,
            )
            _accumulate_run(
                x,
                weight[last - k],
                dst,
                src,
                start + np.searchsorted(into_src, low),
                start + np.searchsorted(into_src, high),
                out,
            )


@numba.njit(cache=True, fastmath=True, inline="always")
def _accumulate_run(x, w, rows_in, rows_out, p, end, out):  # pragma: no cover
    """out[rows_out[q]] += x[rows_in[q]] @ w for q in p:end; from PAIRED_MIN_COUT output channels on, two
    pairs share each load of the weights."""
    while w.shape[1] >= PAIRED_MIN_COUT and p + 1 < end:
        _add_two_row_products(x[rows_in[p]], x[rows_in[p + 1]], w, out[rows_out[p]], out[rows_out[p + 1]])
        p += 2
    for q in range(p, end):
        _add_row_product(x[rows_in[q]], w, out[rows_out[q]])


@numba.njit(cache=True, fastmath=True, inline="always")
def _add_row_product(row, w, acc):  # pragma: no cover
    """acc (Cout,) += row (Cin,) @ w (Cin, Cout), four input channels a step: one acc load per four FMAs."""
    cin, cout = w.shape
    main = cin - cin % 4
    for i in range(0, main, 4):
        a0, a1, a2, a3 = row[i], row[i + 1], row[i + 2], row[i + 3]
        for o in range(cout):
            acc[o] += a0 * w[i, o] + a1 * w[i + 1, o] + a2 * w[i + 2, o] + a3 * w[i + 3, o]
    for i in range(main, cin):
        for o in range(cout):
            acc[o] += row[i] * w[i, o]


@numba.njit(cache=True, fastmath=True, inline="always")
def _add_two_row_products(row_a, row_b, w, acc_a, acc_b):  # pragma: no cover
    """`_add_row_product` for two rows at once: each weight load feeds both."""
    cin, cout = w.shape
    main = cin - cin % 4
    for i in range(0, main, 4):
        a0, a1, a2, a3 = row_a[i], row_a[i + 1], row_a[i + 2], row_a[i + 3]
        b0, b1, b2, b3 = row_b[i], row_b[i + 1], row_b[i + 2], row_b[i + 3]
        for o in range(cout):
            w0, w1, w2, w3 = w[i, o], w[i + 1, o], w[i + 2, o], w[i + 3, o]
            acc_a[o] += a0 * w0 + a1 * w1 + a2 * w2 + a3 * w3
            acc_b[o] += b0 * w0 + b1 * w1 + b2 * w2 + b3 * w3
    for i in range(main, cin):
        for o in range(cout):
            acc_a[o] += row_a[i] * w[i, o]
            acc_b[o] += row_b[i] * w[i, o]


def _im2col_conv(x: torch.Tensor, weight: torch.Tensor, kernel_map: KernelMap) -> torch.Tensor:
    columns = x.new_zeros(weight.shape[0], x.shape[0], x.shape[1])  # slot-major: contiguous writes
    for slot, (src, dst) in enumerate(zip(kernel_map.in_rows, kernel_map.out_rows, strict=True)):
        columns[slot].index_copy_(0, dst, x.index_select(0, src))
    return torch.einsum("knc,kco->no", columns, weight)


def _add_rows_mm_(out: torch.Tensor, rows: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> None:
    """out[rows] += a @ b for unique `rows`: gather, GEMM in place, write back (faster than index_add_)."""
    block = out.index_select(0, rows)
    torch.addmm(block, a, b, out=block)
    out.index_copy_(0, rows, block)


class _FusedPairsConv(torch.autograd.Function):
    """CPU training: the fused pair kernel forward; backward, the same kernel on the mirrored, transposed
    weights for grad_x (out[dst] += x[src] @ W[k] gives grad_x[src] += g[dst] @ W[k].T) and the pairs' outer
    products for grad_w."""

    @staticmethod
    def forward(ctx, x, weight, kernel_map):
        x = x.contiguous()  # the numba grad_w reads it as an array
        ctx.save_for_backward(x, weight)
        ctx.kernel_map = kernel_map
        return _fused_conv(x, weight, kernel_map)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        x, weight = ctx.saved_tensors
        grad_out = grad_out.contiguous()
        need_x, need_w = ctx.needs_input_grad[:2]
        grad_x = _fused_conv(grad_out, weight.flip(0).transpose(1, 2), ctx.kernel_map) if need_x else None
        grad_w = _weight_grad(x, grad_out, ctx.kernel_map) if need_w else None
        return grad_x, grad_w, None


def _weight_grad(x: torch.Tensor, grad_out: torch.Tensor, kernel_map: KernelMap) -> torch.Tensor:
    """grad_w[k] = x[in_rows[k]].T @ grad_out[out_rows[k]] for every slot: (K, Cin, Cout), the centre as one
    GEMM, the stored pairs and their mirrors by the numba kernel."""
    grad_w = x.new_zeros(len(kernel_map.in_rows), x.shape[1], grad_out.shape[1])
    torch.mm(x.t(), grad_out, out=grad_w[kernel_map.center])
    _pair_weight_grads(x.detach().numpy(), grad_out.numpy(), *_numba_pairs(kernel_map), grad_w.numpy())
    return grad_w


@numba.njit(cache=True, nogil=True, fastmath=True, parallel=True)
def _pair_weight_grads(x, g, src, dst, bounds, blocks, grad_w):  # pragma: no cover
    """For slot k's pairs p in bounds[k]:bounds[k + 1], grad_w[k] += outer(x[src[p]], g[dst[p]]) and, the
    mirrored slot, grad_w[K-1-k] += outer(x[dst[p]], g[src[p]]). Slots dealt round-robin to `blocks` threads:
    each slot's two matrices belong to one thread."""
    last = grad_w.shape[0] - 1
    for b in numba.prange(blocks):
        for k in range(b, bounds.shape[0] - 1, blocks):
            if bounds[k] < bounds[k + 1]:
                _accumulate_outer(x, g, src, dst, bounds[k], bounds[k + 1], grad_w[k])
                _accumulate_outer(x, g, dst, src, bounds[k], bounds[k + 1], grad_w[last - k])


@numba.njit(cache=True, fastmath=True, inline="always")
def _accumulate_outer(x, g, rows_x, rows_g, p, end, acc):  # pragma: no cover
    """acc (Cin, Cout) += sum over q in p:end of outer(x[rows_x[q]], g[rows_g[q]]), two pairs a step."""
    cin, cout = acc.shape
    while p + 1 < end:
        xa, xb, ga, gb = x[rows_x[p]], x[rows_x[p + 1]], g[rows_g[p]], g[rows_g[p + 1]]
        for i in range(cin):
            a, b = xa[i], xb[i]
            for o in range(cout):
                acc[i, o] += a * ga[o] + b * gb[o]
        p += 2
    if p < end:
        xa, ga = x[rows_x[p]], g[rows_g[p]]
        for i in range(cin):
            for o in range(cout):
                acc[i, o] += xa[i] * ga[o]


class _SlotLoopConv(torch.autograd.Function):
    """Centre slot as one GEMM, every other slot as gather -> GEMM -> write back, with a matching backward."""

    @staticmethod
    def forward(ctx, x, weight, kernel_map):
        ctx.save_for_backward(x, weight)
        ctx.kernel_map = kernel_map
        c = kernel_map.center
        out = x @ weight[c]
        for slot, (src, dst) in enumerate(zip(kernel_map.in_rows, kernel_map.out_rows, strict=True)):
            if slot != c and src.numel():
                _add_rows_mm_(out, dst, x.index_select(0, src), weight[slot])
        return out

    @staticmethod
    def backward(ctx, grad_out):
        x, weight = ctx.saved_tensors
        kernel_map = ctx.kernel_map
        c = kernel_map.center
        need_x, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_x = grad_out @ weight[c].t() if need_x else None
        grad_w = torch.zeros_like(weight) if need_w else None
        if need_w:
            grad_w[c] = x.t() @ grad_out
        for slot, (src, dst) in enumerate(zip(kernel_map.in_rows, kernel_map.out_rows, strict=True)):
            if slot == c or not src.numel():
                continue
            grad_dst = grad_out.index_select(0, dst)
            if need_w:
                torch.mm(x.index_select(0, src).t(), grad_dst, out=grad_w[slot])
            if need_x:
                _add_rows_mm_(grad_x, src, grad_dst, weight[slot].t())
        return grad_x, grad_w, None


def strided_conv(x: torch.Tensor, weight: torch.Tensor, down: Downsampling) -> torch.Tensor:
    """Kernel 2x2x2x1, stride 2x2x2x1: x (N, Cin) parents -> (Nc, Cout) children, one GEMM.

    Each parent lands in its child's block of 8 slots; the blocks flatten to (Nc, 8 * Cin).
    """
    num_children = len(down.child)
    slots, cin, cout = weight.shape
    blocks = x.new_zeros(num_children * slots, cin).index_copy(0, down.child_row * slots + down.slot, x)
    return blocks.view(num_children, slots * cin) @ weight.reshape(slots * cin, cout)


def transposed_conv(x: torch.Tensor, weight: torch.Tensor, down: Downsampling) -> torch.Tensor:
    """The transpose of `strided_conv`: x (Nc, Cin) children -> (N, Cout) on the parents, one GEMM.

    out[p] = x[child(p)] @ weight[slot(p)]: the output voxels are the parent set of `down`.
    """
    slots, cin, cout = weight.shape
    per_slot = x @ weight.permute(1, 0, 2).reshape(cin, slots * cout)
    return per_slot.view(-1, cout).index_select(0, down.child_row * slots + down.slot)
