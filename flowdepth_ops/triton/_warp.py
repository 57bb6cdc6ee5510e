"""Backward warp and its validity mask as ``torch.library.triton_op``s with autograd.

Ops (namespace ``flowdepth_ops_triton``):
  backward_warp(x, flow, padding_mode) -> (B, C, H, W)
  backward_warp_backward(grad, x, flow, padding_mode, needs) -> (grad_x, grad_flow); ``needs``
    (two bools) skips a gradient nobody asked for (returned empty), e.g. grad_x of an image
  backward_warp_mask(flow) -> (B, 1, H, W)

Determinism of grad_x. The gradient to the image is a scatter (each target pixel adds to four
source pixels). Instead of atomics (whose float summation order varies run to run) it is
computed as a gather: a kernel lists each target's four (source, weight) entries, a stable
``torch.sort`` groups them by source pixel, ``searchsorted`` gives each source pixel its range,
and a second kernel sums each range in that fixed order, a long range in pieces over several
levels so that no program loops over more than ``LIST_PIECE`` entries. Result: bitwise
reproducible, at the cost of one sort of 4*B*H*W keys (int32 while B*H*W fits). grad_flow is a per-pixel sum over channels in order
0..C-1 inside one thread, so it is also independent of the autotuned config.
"""

from __future__ import annotations

import torch
import triton

from .._autograd import register_autograd
from ._runtime import accumulator_dtype, check_plane, kernel_op, launch, size_class
from ._warp_kernels import (
    range_sum_kernel,
    warp_corner_kernel,
    warp_forward_kernel,
    warp_grad_flow_kernel,
    warp_mask_kernel,
)

# Fixed block sizes of the un-tuned helper kernels (simple streaming passes).
_CORNER_BLOCK_P = 256
_GATHER_BLOCK_R = 64
_GATHER_BLOCK_C = 16
_MASK_BLOCK_P = 256
# The most rows one program of the grad_x gather sums before the rest of a list goes to the
# next level (border padding can pile H*W entries on one pixel).
LIST_PIECE = 64


@kernel_op("flowdepth_ops_triton::backward_warp")
def backward_warp_op(x: torch.Tensor, flow: torch.Tensor, padding_mode: str) -> torch.Tensor:
    x, flow = x.contiguous(), flow.contiguous()
    batch, channels, height, width = x.shape
    out = torch.empty_like(x)
    if out.numel() == 0:
        return out
    check_plane(height, width)

    def grid(meta):
        return (
            triton.cdiv(height * width, meta["BLOCK_P"]),
            triton.cdiv(channels, meta["BLOCK_C"]),
            batch,
        )

    launch(
        warp_forward_kernel,
        grid,
        x,
        flow,
        out,
        channels,
        height,
        width,
        size_class(height * width),
        BORDER=padding_mode == "border",
        ACC=accumulator_dtype(x.dtype),
    )
    return out


def _grad_flow(grad, x, flow, border: bool) -> torch.Tensor:
    batch, channels, height, width = x.shape
    grad_flow = torch.empty_like(flow)

    def grid(meta):
        return (triton.cdiv(height * width, meta["BLOCK_P"]), 1, batch)

    launch(
        warp_grad_flow_kernel,
        grid,
        grad,
        x,
        flow,
        grad_flow,
        channels,
        height,
        width,
        size_class(height * width),
        BORDER=border,
        ACC=accumulator_dtype(x.dtype),
    )
    return grad_flow


def _grad_x(grad, x, flow, border: bool) -> torch.Tensor:
    """grad_x as a deterministic gather: corner entries sorted by source pixel, each source
    pixel's list summed in sorted order, long lists in pieces (see ``_sum_lists``)."""
    batch, channels, height, width = x.shape
    hw = height * width
    total = batch * hw
    acc_dtype = torch.float64 if x.dtype == torch.float64 else torch.float32
    # Keys are source pixels 0..total (total = "outside"): int32 halves the sort when they fit.
    key_dtype = torch.int32 if total < 2**31 - 1 else torch.int64
    keys = torch.empty(4 * total, dtype=key_dtype, device=x.device)
    weights = torch.empty(4 * total, dtype=acc_dtype, device=x.device)
    launch(
        warp_corner_kernel,
        (triton.cdiv(hw, _CORNER_BLOCK_P), 1, batch),
        flow,
        keys,
        weights,
        height,
        width,
        total,
        BORDER=border,
        ACC=accumulator_dtype(x.dtype),
        BLOCK_P=_CORNER_BLOCK_P,
    )
    sorted_keys, order = torch.sort(keys, stable=True)
    # Each pixel's run of entries [start, end); no slicing (a view of a fake CUDA tensor fails
    # on a CPU-only torch when torch.compile traces this on a machine without a GPU).
    pixels = torch.arange(total, dtype=key_dtype, device=x.device)
    start = torch.searchsorted(sorted_keys, pixels)
    end = torch.searchsorted(sorted_keys, pixels, right=True)
    grad_x = x.new_empty(x.shape, dtype=acc_dtype)
    _sum_lists(grad, order, weights, start, end, grad_x, channels, hw)
    return grad_x if grad_x.dtype == x.dtype else grad_x.to(x.dtype)


def _sum_lists(grad, order, weights, start, end, grad_x, channels: int, hw: int) -> None:
    """grad_x[q] = the sum of source pixel q's sorted entries [start[q], end[q]), computed so
    that no program sums more than LIST_PIECE rows (border padding can send every sample of
    an image to one corner pixel, and one serial loop over H*W entries would stall the warp).

    Level by level: the first piece of each list is summed into grad_x, the later pieces into
    a buffer of partial sums whose rows, per pixel, form the next level's (shorter) lists. The
    levels follow from H*W alone (a list has at most H*W entries: a target's four corners are
    distinct pixels), so there is no host sync, and the summation order depends only on the
    data: bitwise reproducible for any block sizes."""
    total = start.numel()
    values, source_rows, longest_bound, level = grad, 4 * total, hw, 0
    while True:
        first_end = torch.minimum(end, start + LIST_PIECE)
        _launch_range_sum(values, order, weights, start, first_end, grad_x, channels, hw, level)
        if longest_bound <= LIST_PIECE:
            return
        # Pieces 1.. of every list: pixel q owns piece numbers [last[q] - extra[q], last[q]).
        extra = (end - start + LIST_PIECE - 1).div(LIST_PIECE, rounding_mode="floor") - 1
        extra = extra.clamp_min(0)
        last = torch.cumsum(extra, 0)
        first = last - extra
        pieces = triton.cdiv(source_rows, LIST_PIECE)  # a bound on the number of pieces
        numbers = torch.arange(pieces, dtype=torch.int64, device=start.device)
        owner = torch.searchsorted(last, numbers, right=True).clamp_max(total - 1)
        piece_start = start[owner] + (numbers - first[owner] + 1) * LIST_PIECE
        piece_end = torch.minimum(piece_start + LIST_PIECE, end[owner])
        piece_end = torch.where(numbers < last.max(), piece_end, piece_start)
        partial = grad_x.new_empty(pieces, channels)
        _launch_range_sum(
            values, order, weights, piece_start, piece_end, partial, channels, hw, level
        )
        values, start, end = partial, first, last
        source_rows, longest_bound, level = (
            pieces,
            triton.cdiv(longest_bound, LIST_PIECE),
            level + 1,
        )


def _launch_range_sum(values, order, weights, start, end, dest, channels, hw, level) -> None:
    rows = start.numel()
    launch(
        range_sum_kernel,
        (triton.cdiv(rows, _GATHER_BLOCK_R), triton.cdiv(channels, _GATHER_BLOCK_C)),
        values,
        order,
        weights,
        start,
        end,
        dest,
        rows,
        channels,
        hw,
        GATHER=level == 0,
        TO_IMAGE=dest.dim() == 4,
        ACCUMULATE=dest.dim() == 4 and level > 0,
        ACC=accumulator_dtype(dest.dtype),
        BLOCK_R=_GATHER_BLOCK_R,
        BLOCK_C=_GATHER_BLOCK_C,
    )


@kernel_op("flowdepth_ops_triton::backward_warp_backward")
def backward_warp_backward_op(
    grad: torch.Tensor, x: torch.Tensor, flow: torch.Tensor, padding_mode: str, needs: list[bool]
) -> tuple[torch.Tensor, torch.Tensor]:
    grad, x, flow = grad.contiguous(), x.contiguous(), flow.contiguous()
    need_x, need_flow = needs
    if x.numel() == 0:
        return torch.zeros_like(x), torch.zeros_like(flow)
    check_plane(*x.shape[-2:])
    border = padding_mode == "border"
    grad_x = _grad_x(grad, x, flow, border) if need_x else x.new_empty(0)
    grad_flow = _grad_flow(grad, x, flow, border) if need_flow else flow.new_empty(0)
    return grad_x, grad_flow


register_autograd(
    backward_warp_op,
    lambda grad, tensors, args, needs: backward_warp_backward_op(
        grad, *tensors, *args, list(needs)
    ),
    num_tensors=2,
)


@kernel_op("flowdepth_ops_triton::backward_warp_mask")
def backward_warp_mask_op(flow: torch.Tensor) -> torch.Tensor:
    flow = flow.contiguous()
    batch, _, height, width = flow.shape
    mask = flow.new_empty(batch, 1, height, width)
    if mask.numel() == 0:
        return mask
    launch(
        warp_mask_kernel,
        (triton.cdiv(height * width, _MASK_BLOCK_P), batch),
        flow,
        mask,
        height,
        width,
        ACC=accumulator_dtype(flow.dtype),
        BLOCK_P=_MASK_BLOCK_P,
    )
    return mask


def backward_warp(x: torch.Tensor, flow: torch.Tensor, padding_mode: str = "zeros") -> torch.Tensor:
    """Triton bilinear backward warp; contract as ``flowdepth_ops.reference.backward_warp``.

    x: (B, C, H, W), flow: (B, 2, H, W) in pixels -> (B, C, H, W). grad_x is deterministic
    (sort + gather, no atomics); see the module docstring.
    """
    if padding_mode not in ("zeros", "border"):
        raise ValueError(f"padding_mode must be 'zeros' or 'border', got {padding_mode!r}")
    return backward_warp_op(x, flow, padding_mode)


def backward_warp_mask(flow: torch.Tensor) -> torch.Tensor:
    """flow: (B, 2, H, W) -> (B, 1, H, W) of flow's dtype, 1 where the sample is inside the
    image. Not differentiable (like the reference, whose output is a cast boolean)."""
    return backward_warp_mask_op(flow.detach())
