"""Sparse convolutions on feature matrices: submanifold (any odd kernel), stride-2 and transposed.

Weights are (K, Cin, Cout) with K kernel slots in MinkowskiEngine's order (see kernel_map). All
functions are device-agnostic and differentiable. On the CPU (float32/64, no autocast) a submanifold conv
runs the compiled core's fused kernels on torch's thread count: in inference, and in training for the forward,
grad_x and grad_w (with gradients, Cin * K <= IM2COL_MAX_COLUMNS gathers columns instead); other devices loop
over GEMMs (`_SlotLoopConv`, the pure-torch reference).
"""

from __future__ import annotations

import torch

from mos.sparse.core import core
from mos.sparse.kernel_map import Downsampling, KernelMap

# Below this many input columns (Cin * K) a submanifold conv with gradients gathers all taps into one matrix
# and does one GEMM (the 5x5x5x1 stem on one feature); above it, the fused kernel or one GEMM a slot.
IM2COL_MAX_COLUMNS = 256


def submanifold_conv(x: torch.Tensor, weight: torch.Tensor, kernel_map: KernelMap) -> torch.Tensor:
    """out[c] = sum_k x[c + d_k] @ weight[k] on the input voxels; x (N, Cin) -> (N, Cout)."""
    num_slots, cin, _ = weight.shape
    if len(kernel_map.in_rows) != num_slots:
        raise ValueError(f"kernel map has {len(kernel_map.in_rows)} slots, weight {num_slots}")
    if x.shape[0] != kernel_map.num_rows:
        raise ValueError(f"{x.shape[0]} feature rows for a kernel map of {kernel_map.num_rows} voxels")
    if _compiled_inference(x, weight):
        return _fused_conv(x, weight, kernel_map)
    if cin * num_slots <= IM2COL_MAX_COLUMNS:
        return _im2col_conv(x, weight, kernel_map)
    if _compiled(x, weight):
        return _FusedPairsConv.apply(x, weight, kernel_map)
    return _SlotLoopConv.apply(x, weight, kernel_map)


def _compiled(x: torch.Tensor, weight: torch.Tensor) -> bool:
    """Whether the compiled core runs this conv: CPU, float32/64 alike, no autocast."""
    return (
        x.device.type == "cpu"
        and x.dtype == weight.dtype
        and x.dtype in (torch.float32, torch.float64)
        and not torch.is_autocast_enabled("cpu")
    )


def _compiled_inference(x: torch.Tensor, weight: torch.Tensor) -> bool:
    """Whether the compiled core runs this conv without autograd: `_compiled`, and no gradient is wanted."""
    return _compiled(x, weight) and not (torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad))


def _core_conv(
    x: torch.Tensor, weight: torch.Tensor, pairs: torch.Tensor, bounds: torch.Tensor, mirrored: bool, rows: int
) -> torch.Tensor:
    """(rows, Cout) = for each slot k, x[pairs[0]] @ weight[k] added into rows pairs[1] of slot k's range
    bounds[k]:bounds[k + 1] (`mirrored`: the stored half of a submanifold map, see KernelMap), by the compiled
    core on torch's thread count."""
    x, weight = x.contiguous(), weight.detach().contiguous()
    out = x.new_empty(rows, weight.shape[2])
    src, dst = pairs.numpy()
    core().conv_pairs(
        x.numpy(), weight.numpy(), src, dst, bounds.numpy(), mirrored, out.numpy(), torch.get_num_threads()
    )
    return out


def _fused_conv(x: torch.Tensor, weight: torch.Tensor, kernel_map: KernelMap) -> torch.Tensor:
    """Every slot's pairs, the stored half and its mirror, accumulated by the compiled core into output tiles
    (see mos/sparse/csrc/core.cpp)."""
    return _core_conv(x, weight, kernel_map.pairs, kernel_map.bounds, True, x.shape[0])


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
        x = x.contiguous()  # the compiled grad_w reads it as an array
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
    GEMM, the stored pairs and their mirrors by the compiled core (slots dealt to the threads)."""
    grad_w = x.new_zeros(len(kernel_map.in_rows), x.shape[1], grad_out.shape[1])
    torch.mm(x.t(), grad_out, out=grad_w[kernel_map.center])
    src, dst = kernel_map.pairs.numpy()
    core().weight_grad_pairs(
        x.detach().numpy(),
        grad_out.numpy(),
        src,
        dst,
        kernel_map.bounds.numpy(),
        grad_w.numpy(),
        torch.get_num_threads(),
    )
    return grad_w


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

    Each parent lands in its child's block of 8 slots; the blocks flatten to (Nc, 8 * Cin). CPU inference runs
    the compiled core on the slot-grouped pairs instead (no (Nc, 8 Cin) block matrix).
    """
    num_children = len(down.child)
    if x.shape[0] != len(down.child_row):
        raise ValueError(f"{x.shape[0]} feature rows for a downsampling of {len(down.child_row)} voxels")
    if _compiled_inference(x, weight):
        return _core_conv(x, weight, down.slot_pairs, down.slot_bounds, False, num_children)
    slots, cin, cout = weight.shape
    blocks = x.new_zeros(num_children * slots, cin).index_copy(0, down.child_row * slots + down.slot, x)
    return blocks.view(num_children, slots * cin) @ weight.reshape(slots * cin, cout)


def transposed_conv(x: torch.Tensor, weight: torch.Tensor, down: Downsampling) -> torch.Tensor:
    """The transpose of `strided_conv`: x (Nc, Cin) children -> (N, Cout) on the parents, one GEMM.

    out[p] = x[child(p)] @ weight[slot(p)]: the output voxels are the parent set of `down`. CPU inference runs
    the compiled core on the slot-grouped pairs, child -> parent.
    """
    if x.shape[0] != len(down.child):
        raise ValueError(f"{x.shape[0]} feature rows for a downsampling to {len(down.child)} voxels")
    if _compiled_inference(x, weight):
        return _core_conv(x, weight, down.slot_pairs.flip(0), down.slot_bounds, False, len(down.child_row))
    slots, cin, cout = weight.shape
    per_slot = x @ weight.permute(1, 0, 2).reshape(cin, slots * cout)
    return per_slot.view(-1, cout).index_select(0, down.child_row * slots + down.slot)
