"""Triton kernels of the bilinear backward warp (grid_sample, align_corners=True, in pixels).

x: (B, C, H, W), flow: (B, 2, H, W) contiguous; a target pixel p = (py, px) samples x at
(px + u, py + v). The four corners of a sample are numbered k = 0..3 as (y0,x0), (y0,x1),
(y1,x0), (y1,x1).
"""

from __future__ import annotations

import triton
import triton.language as tl

from ._runtime import autotune_configs

_PIXEL_CONFIGS = autotune_configs(
    [
        {"BLOCK_P": 64, "BLOCK_C": 16, "num_warps": 4},
        {"BLOCK_P": 128, "BLOCK_C": 8, "num_warps": 4},
        {"BLOCK_P": 256, "BLOCK_C": 4, "num_warps": 8},
    ],
    interpreter_config={"BLOCK_P": 64, "BLOCK_C": 8, "num_warps": 1},
)


@triton.jit
def _sample_point(flow, b, ps, p_ok, H, W, BORDER: tl.constexpr, ACC: tl.constexpr):
    """Sample coordinates of target pixels ``ps`` (flat) and the clip gradient of each axis.

    H and W may arrive as Python ints (triton specialises an int argument equal to 1), so
    they are only ever combined with float literals here, never ``.to()``-converted."""
    hw = H * W
    py = ps // W
    px = ps % W
    u = tl.load(flow + b * 2 * hw + ps, mask=p_ok, other=0.0).to(ACC)
    v = tl.load(flow + b * 2 * hw + hw + ps, mask=p_ok, other=0.0).to(ACC)
    sx = px.to(ACC) + u
    sy = py.to(ACC) + v
    if BORDER:
        # grid_sample's clip_coordinates_set_grad: the border itself counts as clipped.
        clip_x = ((sx > 0) & (sx < W - 1)).to(ACC)
        clip_y = ((sy > 0) & (sy < H - 1)).to(ACC)
        sx = tl.minimum(tl.maximum(sx, 0.0), W - 1.0)
        sy = tl.minimum(tl.maximum(sy, 0.0), H - 1.0)
    else:
        clip_x = tl.full(sx.shape, 1.0, ACC)
        clip_y = tl.full(sy.shape, 1.0, ACC)
        # Far-away samples read nothing either way; clamping keeps floor() in int range.
        sx = tl.minimum(tl.maximum(sx, -2.0), W + 1.0)
        sy = tl.minimum(tl.maximum(sy, -2.0), H + 1.0)
    return sx, sy, clip_x, clip_y


@triton.jit
def _corners(sx, sy, p_ok, H, W):
    x0f = tl.floor(sx)
    y0f = tl.floor(sy)
    wx1 = sx - x0f
    wy1 = sy - y0f
    x0 = x0f.to(tl.int32)
    y0 = y0f.to(tl.int32)
    x1 = x0 + 1
    y1 = y0 + 1
    ok_x0 = (x0 >= 0) & (x0 < W)
    ok_x1 = (x1 >= 0) & (x1 < W)
    ok_y0 = p_ok & (y0 >= 0) & (y0 < H)
    ok_y1 = p_ok & (y1 >= 0) & (y1 < H)
    return x0, x1, y0, y1, 1.0 - wx1, wx1, 1.0 - wy1, wy1, ok_x0, ok_x1, ok_y0, ok_y1


@triton.autotune(configs=_PIXEL_CONFIGS, key=["C", "H", "W"])
@triton.jit
def warp_forward_kernel(
    x,
    flow,
    out,
    C,
    H,
    W,
    BORDER: tl.constexpr,
    ACC: tl.constexpr,
    BLOCK_P: tl.constexpr,
    BLOCK_C: tl.constexpr,
):
    """out[b, c, p] = bilinear x[b, c] at p + flow[b, :, p]; grid (pixel blocks, channel blocks, B)."""
    b = tl.program_id(2).to(tl.int64)
    hw = H * W
    ps = tl.program_id(0) * BLOCK_P + tl.arange(0, BLOCK_P)
    p_ok = ps < hw
    cs = tl.program_id(1) * BLOCK_C + tl.arange(0, BLOCK_C)
    c_ok = cs < C
    sx, sy, _, _ = _sample_point(flow, b, ps, p_ok, H, W, BORDER, ACC)
    x0, x1, y0, y1, wx0, wx1, wy0, wy1, ok_x0, ok_x1, ok_y0, ok_y1 = _corners(sx, sy, p_ok, H, W)
    plane = x + b * C * hw + cs[:, None] * hw
    cm = c_ok[:, None]
    v00 = tl.load(plane + (y0 * W + x0)[None, :], mask=cm & (ok_y0 & ok_x0)[None, :], other=0.0)
    v01 = tl.load(plane + (y0 * W + x1)[None, :], mask=cm & (ok_y0 & ok_x1)[None, :], other=0.0)
    v10 = tl.load(plane + (y1 * W + x0)[None, :], mask=cm & (ok_y1 & ok_x0)[None, :], other=0.0)
    v11 = tl.load(plane + (y1 * W + x1)[None, :], mask=cm & (ok_y1 & ok_x1)[None, :], other=0.0)
    value = (v00.to(ACC) * wx0[None, :] + v01.to(ACC) * wx1[None, :]) * wy0[None, :] + (
        v10.to(ACC) * wx0[None, :] + v11.to(ACC) * wx1[None, :]
    ) * wy1[None, :]
    at = b * C * hw + cs[:, None] * hw + ps[None, :]
    tl.store(out + at, value.to(out.dtype.element_ty), mask=cm & p_ok[None, :])


# grad_flow reduces over channels one at a time in each thread, so its result does not depend
# on which config the autotuner picks (a tl.sum across a channel block would: its association
# order follows BLOCK_C and the layout). Only pixels per program and warps are tuned.
_GRAD_FLOW_CONFIGS = autotune_configs(
    [
        {"BLOCK_P": 128, "num_warps": 4},
        {"BLOCK_P": 256, "num_warps": 4},
        {"BLOCK_P": 512, "num_warps": 8},
    ],
    interpreter_config={"BLOCK_P": 64, "num_warps": 1},
)


@triton.autotune(configs=_GRAD_FLOW_CONFIGS, key=["C", "H", "W"])
@triton.jit
def warp_grad_flow_kernel(
    grad_out,
    x,
    flow,
    grad_flow,
    C,
    H,
    W,
    BORDER: tl.constexpr,
    ACC: tl.constexpr,
    BLOCK_P: tl.constexpr,
):
    """grad_flow[b, :, p] = sum_c grad_out[b,c,p] * d(sample)/d(sx, sy), summed over c in
    order 0..C-1 (deterministic, config-independent). grid (pixel blocks, 1, B)."""
    b = tl.program_id(2).to(tl.int64)
    hw = H * W
    ps = tl.program_id(0) * BLOCK_P + tl.arange(0, BLOCK_P)
    p_ok = ps < hw
    sx, sy, clip_x, clip_y = _sample_point(flow, b, ps, p_ok, H, W, BORDER, ACC)
    x0, x1, y0, y1, wx0, wx1, wy0, wy1, ok_x0, ok_x1, ok_y0, ok_y1 = _corners(sx, sy, p_ok, H, W)
    at00 = y0 * W + x0
    at01 = y0 * W + x1
    at10 = y1 * W + x0
    at11 = y1 * W + x1
    ok00 = ok_y0 & ok_x0
    ok01 = ok_y0 & ok_x1
    ok10 = ok_y1 & ok_x0
    ok11 = ok_y1 & ok_x1
    grad_sx = tl.zeros([BLOCK_P], dtype=ACC)
    grad_sy = tl.zeros([BLOCK_P], dtype=ACC)
    for c in range(C):
        plane = x + (b * C + c) * hw
        v00 = tl.load(plane + at00, mask=ok00, other=0.0).to(ACC)
        v01 = tl.load(plane + at01, mask=ok01, other=0.0).to(ACC)
        v10 = tl.load(plane + at10, mask=ok10, other=0.0).to(ACC)
        v11 = tl.load(plane + at11, mask=ok11, other=0.0).to(ACC)
        g = tl.load(grad_out + (b * C + c) * hw + ps, mask=p_ok, other=0.0).to(ACC)
        grad_sx += g * ((v01 - v00) * wy0 + (v11 - v10) * wy1)
        grad_sy += g * ((v10 - v00) * wx0 + (v11 - v01) * wx1)
    base = grad_flow + b * 2 * hw + ps
    tl.store(base, (grad_sx * clip_x).to(grad_flow.dtype.element_ty), mask=p_ok)
    tl.store(base + hw, (grad_sy * clip_y).to(grad_flow.dtype.element_ty), mask=p_ok)


@triton.jit
def warp_corner_kernel(
    flow,
    keys,
    weights,
    H,
    W,
    sentinel,
    BORDER: tl.constexpr,
    ACC: tl.constexpr,
    BLOCK_P: tl.constexpr,
):
    """For each target pixel (flat t = b*H*W + p) and corner k, entry e = 4*t + k gets
    keys[e] = b*H*W + (source pixel of corner k), or ``sentinel`` when that corner is outside,
    and weights[e] = its bilinear weight. grid (pixel blocks, 1, B)."""
    b = tl.program_id(2).to(tl.int64)
    hw = H * W
    ps = tl.program_id(0) * BLOCK_P + tl.arange(0, BLOCK_P)
    p_ok = ps < hw
    sx, sy, _, _ = _sample_point(flow, b, ps, p_ok, H, W, BORDER, ACC)
    x0, x1, y0, y1, wx0, wx1, wy0, wy1, ok_x0, ok_x1, ok_y0, ok_y1 = _corners(sx, sy, p_ok, H, W)
    entry = (b * hw + ps) * 4
    src = b * hw
    tl.store(keys + entry, tl.where(ok_y0 & ok_x0, src + y0 * W + x0, sentinel), mask=p_ok)
    tl.store(keys + entry + 1, tl.where(ok_y0 & ok_x1, src + y0 * W + x1, sentinel), mask=p_ok)
    tl.store(keys + entry + 2, tl.where(ok_y1 & ok_x0, src + y1 * W + x0, sentinel), mask=p_ok)
    tl.store(keys + entry + 3, tl.where(ok_y1 & ok_x1, src + y1 * W + x1, sentinel), mask=p_ok)
    tl.store(weights + entry, wy0 * wx0, mask=p_ok)
    tl.store(weights + entry + 1, wy0 * wx1, mask=p_ok)
    tl.store(weights + entry + 2, wy1 * wx0, mask=p_ok)
    tl.store(weights + entry + 3, wy1 * wx1, mask=p_ok)


@triton.jit
def warp_grad_x_kernel(
    grad_out,
    order,
    weights,
    starts,
    grad_x,
    C,
    hw,
    total,
    ACC: tl.constexpr,
    BLOCK_Q: tl.constexpr,
    BLOCK_C: tl.constexpr,
):
    """grad_x[b, c, q] = sum over entries e of source pixel q (in sorted order) of
    weights[e] * grad_out[b, c, target(e)]: the scatter of grid_sample's backward, rewritten
    as a gather over the CSR lists ``starts``/``order``. grid (source blocks, channel blocks)."""
    qs = tl.program_id(0) * BLOCK_Q + tl.arange(0, BLOCK_Q).to(tl.int64)
    q_ok = qs < total
    cs = tl.program_id(1) * BLOCK_C + tl.arange(0, BLOCK_C)
    c_ok = cs < C
    b = qs // hw
    start = tl.load(starts + qs, mask=q_ok, other=0)
    end = tl.load(starts + qs + 1, mask=q_ok, other=0)
    longest = tl.max(end - start, axis=0)
    plane = grad_out + (b * C * hw)[None, :] + cs[:, None] * hw
    acc = tl.zeros([BLOCK_C, BLOCK_Q], dtype=ACC)
    for step in range(0, longest):
        idx = start + step
        ok = q_ok & (idx < end)
        entry = tl.load(order + idx, mask=ok, other=0)
        weight = tl.load(weights + entry, mask=ok, other=0.0)
        target = (entry // 4) % hw
        g = tl.load(plane + target[None, :], mask=c_ok[:, None] & ok[None, :], other=0.0)
        acc += weight[None, :] * g.to(ACC)
    at = (b * C * hw + qs % hw)[None, :] + cs[:, None] * hw
    tl.store(grad_x + at, acc.to(grad_x.dtype.element_ty), mask=c_ok[:, None] & q_ok[None, :])


@triton.jit
def warp_mask_kernel(flow, mask, H, W, ACC: tl.constexpr, BLOCK_P: tl.constexpr):
    """mask[b, 0, p] = 1 where 0 <= px + u <= W - 1 and 0 <= py + v <= H - 1, else 0.

    The sum is formed in ACC, as the warp forms its sample point: for float32/float64 flows
    this is the reference's arithmetic; for a half flow the decision uses the exact sum, where
    the reference rounds it to half first (they can differ within half an ulp of the border)."""
    b = tl.program_id(1).to(tl.int64)
    hw = H * W
    ps = tl.program_id(0) * BLOCK_P + tl.arange(0, BLOCK_P)
    p_ok = ps < hw
    u = tl.load(flow + b * 2 * hw + ps, mask=p_ok, other=0.0)
    v = tl.load(flow + b * 2 * hw + hw + ps, mask=p_ok, other=0.0)
    sx = (ps % W).to(ACC) + u.to(ACC)
    sy = (ps // W).to(ACC) + v.to(ACC)
    inside = (sx >= 0) & (sx <= W - 1) & (sy >= 0) & (sy <= H - 1)
    # Through float32: the interpreter casts a boolean straight to bfloat16 wrongly.
    value = tl.where(inside, 1.0, 0.0).to(mask.dtype.element_ty)
    tl.store(mask + b * hw + ps, value, mask=p_ok)
