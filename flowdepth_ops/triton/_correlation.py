"""Correlation and fused dual-head correlation as ``torch.library.triton_op``s with autograd.

Ops (namespace ``flowdepth_ops_triton``):
  correlation(f1, f2, max_displacement, dilation_patch) -> (B, D*D, H, W)
  correlation_backward(grad, f1, f2, max_displacement, dilation_patch, needs) -> (grad_f1, grad_f2)
  dual_head_correlation(f1, m1, f2, m2, max_displacement, dilation_patch) -> (B, D*D, H, W)
  dual_head_correlation_backward(grad, f1, m1, f2, m2, ..., needs) -> (grad_f1, grad_m1, ...)
``needs`` (one bool per tensor input) skips the gradients nobody asked for (returned empty).
Both backwards are gathers: every output element is written by exactly one program and summed
over displacements in a fixed order, so they are deterministic, whatever config the
autotuner picks (block sizes only partition the outputs).
"""

from __future__ import annotations

import torch
import triton

from .._autograd import register_autograd
from ._correlation_kernels import correlation_backward_kernel, correlation_forward_kernel
from ._runtime import accumulator_dtype, check_plane, kernel_op, launch, size_class


def displacement_block(displacements: int) -> int:
    """Displacement rows per forward program for D*D = ``displacements``: the block that
    minimises padded rows plus one f1 read per block (D = 9 -> 8: 88 rows in 11 blocks, where
    a block of 16 wastes 15 and a dx-only block of next_pow2(D) = 16 wasted 7 of every 16)."""
    blocks = (1, 2, 4, 8, 16)
    return min(reversed(blocks), key=lambda b: triton.cdiv(displacements, b) * (b + 1))


def forward_grid(meta, batch: int, height: int, width: int, max_displacement: int):
    """Forward programs: (column blocks * rows * displacement blocks, batch)."""
    dd = (2 * max_displacement + 1) ** 2
    blocks = triton.cdiv(width, meta["BLOCK_W"]) * height * triton.cdiv(dd, meta["BLOCK_J"])
    return (blocks, batch)


def backward_grid(meta, batch: int, channels: int, height: int, width: int):
    """Backward gather programs: (column blocks * rows * channel blocks, batch)."""
    blocks = triton.cdiv(width, meta["BLOCK_W"]) * height * triton.cdiv(channels, meta["BLOCK_C"])
    return (blocks, batch)


def _forward(
    f1: torch.Tensor,
    f2: torch.Tensor,
    m1: torch.Tensor | None,
    m2: torch.Tensor | None,
    max_displacement: int,
    dilation_patch: int,
    store_factors: bool = False,
):
    """Launch the forward kernel; returns ``out`` or, with store_factors, ``(corr_f, corr_m)``."""
    f1, f2 = f1.contiguous(), f2.contiguous()
    batch, channels, height, width = f1.shape
    size = 2 * max_displacement + 1
    dual = m1 is not None
    if dual:
        m1, m2 = m1.contiguous(), m2.contiguous()
        heads = m1.shape[1]
    else:
        m1, m2, heads = f1, f2, 1
    out = f1.new_empty(batch, size * size, height, width)
    factor_f = torch.empty_like(out) if store_factors else out
    factor_m = torch.empty_like(out) if store_factors else out
    if out.numel() == 0:
        return (factor_f, factor_m) if store_factors else out
    if channels == 0 or (dual and heads == 0):
        # An empty channel sum is 0 (the reference divides by max(C, 1)).
        out.zero_()
        return (out, out.clone()) if store_factors else out

    check_plane(height, width)
    launch(
        correlation_forward_kernel,
        lambda meta: forward_grid(meta, batch, height, width, max_displacement),
        f1,
        f2,
        m1,
        m2,
        out,
        factor_f,
        factor_m,
        channels,
        heads,
        height,
        width,
        size_class(width),
        MAX_DISP=max_displacement,
        DILATION=dilation_patch,
        DUAL=dual,
        STORE_FACTORS=store_factors,
        ACC=accumulator_dtype(f1.dtype),
        BLOCK_J=displacement_block(size * size),
    )
    return (factor_f, factor_m) if store_factors else out


def _gather_backward(
    grad: torch.Tensor,
    scale: torch.Tensor | None,
    other: torch.Tensor,
    max_displacement: int,
    dilation_patch: int,
    for_second: bool,
) -> torch.Tensor:
    """Gradient of f1 (``other`` = f2) or, with for_second, of f2 (``other`` = f1)."""
    batch, channels, height, width = other.shape
    grad_in = torch.empty_like(other)
    if grad_in.numel() == 0:
        return grad_in

    check_plane(height, width)
    launch(
        correlation_backward_kernel,
        lambda meta: backward_grid(meta, batch, channels, height, width),
        grad,
        grad if scale is None else scale,
        other,
        grad_in,
        channels,
        height,
        width,
        size_class(width),
        MAX_DISP=max_displacement,
        DILATION=dilation_patch,
        FOR_SECOND=for_second,
        HAS_SCALE=scale is not None,
        ACC=accumulator_dtype(other.dtype),
    )
    return grad_in


@kernel_op("flowdepth_ops_triton::correlation")
def correlation_op(
    f1: torch.Tensor, f2: torch.Tensor, max_displacement: int, dilation_patch: int
) -> torch.Tensor:
    return _forward(f1, f2, None, None, max_displacement, dilation_patch)


@kernel_op("flowdepth_ops_triton::correlation_backward")
def correlation_backward_op(
    grad: torch.Tensor,
    f1: torch.Tensor,
    f2: torch.Tensor,
    max_displacement: int,
    dilation_patch: int,
    needs: list[bool],
) -> tuple[torch.Tensor, torch.Tensor]:
    grad, f1, f2 = grad.contiguous(), f1.contiguous(), f2.contiguous()
    args = (max_displacement, dilation_patch)
    need_f1, need_f2 = needs
    grad_f1 = _gather_backward(grad, None, f2, *args, for_second=False) if need_f1 else _none(f1)
    grad_f2 = _gather_backward(grad, None, f1, *args, for_second=True) if need_f2 else _none(f2)
    return grad_f1, grad_f2


@kernel_op("flowdepth_ops_triton::dual_head_correlation")
def dual_head_correlation_op(
    f1: torch.Tensor,
    m1: torch.Tensor,
    f2: torch.Tensor,
    m2: torch.Tensor,
    max_displacement: int,
    dilation_patch: int,
) -> torch.Tensor:
    return _forward(f1, f2, m1, m2, max_displacement, dilation_patch)


@kernel_op("flowdepth_ops_triton::dual_head_correlation_backward")
def dual_head_correlation_backward_op(
    grad: torch.Tensor,
    f1: torch.Tensor,
    m1: torch.Tensor,
    f2: torch.Tensor,
    m2: torch.Tensor,
    max_displacement: int,
    dilation_patch: int,
    needs: list[bool],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """out = corr(m1, m2) * corr(f1, f2), so each pair's gradient is a plain correlation
    backward with grad scaled by the other factor (recomputed here, not saved)."""
    grad = grad.contiguous()
    f1, m1, f2, m2 = (t.contiguous() for t in (f1, m1, f2, m2))
    corr_f, corr_m = _forward(f1, f2, m1, m2, max_displacement, dilation_patch, store_factors=True)
    args = (max_displacement, dilation_patch)
    need_f1, need_m1, need_f2, need_m2 = needs
    grad_f1 = _gather_backward(grad, corr_m, f2, *args, for_second=False) if need_f1 else _none(f1)
    grad_f2 = _gather_backward(grad, corr_m, f1, *args, for_second=True) if need_f2 else _none(f2)
    grad_m1 = _gather_backward(grad, corr_f, m2, *args, for_second=False) if need_m1 else _none(m1)
    grad_m2 = _gather_backward(grad, corr_f, m1, *args, for_second=True) if need_m2 else _none(m2)
    return grad_f1, grad_m1, grad_f2, grad_m2


def _none(like: torch.Tensor) -> torch.Tensor:
    """What a backward returns for a gradient nobody needs (dropped by the autograd glue)."""
    return like.new_empty(0)


register_autograd(
    correlation_op,
    lambda grad, tensors, args, needs: correlation_backward_op(grad, *tensors, *args, list(needs)),
    num_tensors=2,
)
register_autograd(
    dual_head_correlation_op,
    lambda grad, tensors, args, needs: dual_head_correlation_backward_op(
        grad, *tensors, *args, list(needs)
    ),
    num_tensors=4,
)


def correlation(
    f1: torch.Tensor, f2: torch.Tensor, max_displacement: int = 4, dilation_patch: int = 1
) -> torch.Tensor:
    """Triton cost volume; contract and shapes as ``flowdepth_ops.reference.correlation``."""
    return correlation_op(f1, f2, int(max_displacement), int(dilation_patch))


def dual_head_correlation(
    f1: torch.Tensor,
    m1: torch.Tensor,
    f2: torch.Tensor,
    m2: torch.Tensor,
    max_displacement: int = 4,
    dilation_patch: int = 1,
) -> torch.Tensor:
    """Fused ``correlation(dual_head_product(f1, m1), dual_head_product(f2, m2))`` computed as
    ``correlation(m1, m2) * correlation(f1, f2)``; f: (B, C, H, W), m: (B, K, H, W)."""
    return dual_head_correlation_op(f1, m1, f2, m2, int(max_displacement), int(dilation_patch))
