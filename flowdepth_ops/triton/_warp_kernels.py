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
    """Sample coordinates of target pixels ``ps`` (flat), the clip gradient of each axis, and
    which pixels sample a number (``sampled``: in range and the flow not NaN).

    A NaN flow samples nothing: its corners read and receive nothing and its flow gradient is
    0, as in grid_sample; the forward then writes NaN there (``tl.maximum`` would otherwise
    turn NaN into the clamp bound). H and W may arrive as Python ints (triton specialises an
    int argument equal to 1), so they are only combined with float literals, never ``.to()``."""
    hw = H * W
    py = ps // W
    px = ps % W
    u = tl.load(flow + b * 2 * hw + ps, mask=p_ok, other=0.0).to(ACC)
    v = tl.load(flow + b * 2 * hw + hw + ps, mask=p_ok, other=0.0).to(ACC)
    sx = px.to(ACC) + u
    sy = py.to(ACC) + v
    sampled = p_ok & (sx == sx) & (sy == sy)
    sx = tl.where(sampled, sx, 0.0)
    sy = tl.where(sampled, sy, 0.0)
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
    return sx, sy, clip_x, clip_y, sampled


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


@triton.autotune(configs=_PIXEL_CONFIGS, key=["C", "HW_CLASS"])
@triton.jit
def warp_forward_kernel(
    x,
    flow,
    out,
    C,
    H,
    W,
    HW_CLASS,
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
    sx, sy, _, _, sampled = _sample_point(flow, b, ps, p_ok, H, W, BORDER, ACC)
    x0, x1, y0, y1, wx0, wx1, wy0, wy1, ok_x0, ok_x1, ok_y0, ok_y1 = _corners(sx, sy, sampled, H, W)
    channel_at = b * C * hw + cs.to(tl.int64)[:, None] * hw
    plane = x + channel_at
    cm = c_ok[:, None]
    v00 = tl.load(plane + (y0 * W + x0)[None, :], mask=cm & (ok_y0 & ok_x0)[None, :], other=0.0)
    v01 = tl.load(plane + (y0 * W + x1)[None, :], mask=cm & (ok_y0 & ok_x1)[None, :], other=0.0)
    v10 = tl.load(plane + (y1 * W + x0)[None, :], mask=cm & (ok_y1 & ok_x0)[None, :], other=0.0)
    v11 = tl.load(plane + (y1 * W + x1)[None, :], mask=cm & (ok_y1 & ok_x1)[None, :], other=0.0)
    value = (v00.to(ACC) * wx0[None, :] + v01.to(ACC) * wx1[None, :]) * wy0[None, :] + (
        v10.to(ACC) * wx0[None, :] + v11.to(ACC) * wx1[None, :]
    ) * wy1[None, :]
    value = tl.where(sampled[None, :] | ~p_ok[None, :], value, float("nan"))
    tl.store(
        out + channel_at + ps[None, :], value.to(out.dtype.element_ty), mask=cm & p_ok[None, :]
    )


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


@triton.autotune(configs=_GRAD_FLOW_CONFIGS, key=["C", "HW_CLASS"])
@triton.jit
def warp_grad_flow_kernel(
    grad_out,
    x,
    flow,
    grad_flow,
    C,
    H,
    W,
    HW_CLASS,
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
    sx, sy, clip_x, clip_y, sampled = _sample_point(flow, b, ps, p_ok, H, W, BORDER, ACC)
    x0, x1, y0, y1, wx0, wx1, wy0, wy1, ok_x0, ok_x1, ok_y0, ok_y1 = _corners(sx, sy, sampled, H, W)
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
        g = tl.load(grad_out + (b * C + c) * hw + ps, mask=sampled, other=0.0).to(ACC)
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
    sx, sy, _, _, sampled = _sample_point(flow, b, ps, p_ok, H, W, BORDER, ACC)
    x0, x1, y0, y1, wx0, wx1, wy0, wy1, ok_x0, ok_x1, ok_y0, ok_y1 = _corners(sx, sy, sampled, H, W)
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
def range_sum_kernel(
    values,
    order,
    weights,
    range_start,
    range_end,
    dest,
    R,
    C,
    hw,
    GATHER: tl.constexpr,
    TO_IMAGE: tl.constexpr,
    ACCUMULATE: tl.constexpr,
    ACC: tl.constexpr,
    BLOCK_R: tl.constexpr,
    BLOCK_C: tl.constexpr,
):
    """dest[r, c] (+)= sum over idx in [range_start[r], range_end[r]) of the source row idx, in
    order; one program per (block of BLOCK_R destination rows, block of BLOCK_C channels).

    GATHER: the source rows are sorted corner entries, row idx being
    ``weights[e] * values[b, c, target(e)]`` with e = order[idx] and values = grad_out
    (B, C, H, W); else ``values[idx, c]`` of a (rows, C) partial-sum buffer. TO_IMAGE: row r is
    pixel r = b*H*W + p of dest = grad_x (B, C, H, W); else a row of a (R, C) buffer. The host
    keeps every range at most a fixed piece long, so no program loops over a long list."""
    rs = tl.program_id(0) * BLOCK_R + tl.arange(0, BLOCK_R).to(tl.int64)
    r_ok = rs < R
    cs = tl.program_id(1) * BLOCK_C + tl.arange(0, BLOCK_C)
    c_ok = cs < C
    channel_at = cs.to(tl.int64)[:, None] * hw
    start = tl.load(range_start + rs, mask=r_ok, other=0)
    end = tl.load(range_end + rs, mask=r_ok, other=0)
    longest = tl.max(end - start, axis=0)
    acc = tl.zeros([BLOCK_C, BLOCK_R], dtype=ACC)
    for step in range(0, longest):
        idx = start + step
        ok = r_ok & (idx < end)
        both_ok = c_ok[:, None] & ok[None, :]
        if GATHER:
            entry = tl.load(order + idx, mask=ok, other=0)
            weight = tl.load(weights + entry, mask=ok, other=0.0)
            target = entry // 4
            at = ((target // hw) * C * hw + target % hw)[None, :] + channel_at
            acc += weight[None, :] * tl.load(values + at, mask=both_ok, other=0.0).to(ACC)
        else:
            at = idx[None, :] * C + cs[:, None]
            acc += tl.load(values + at, mask=both_ok, other=0.0).to(ACC)
    if TO_IMAGE:
        out_at = ((rs // hw) * C * hw + rs % hw)[None, :] + channel_at
    else:
        out_at = rs[None, :] * C + cs[:, None]
    out_ok = c_ok[:, None] & r_ok[None, :]
    if ACCUMULATE:
        acc += tl.load(dest + out_at, mask=out_ok, other=0.0).to(ACC)
    tl.store(dest + out_at, acc.to(dest.dtype.element_ty), mask=out_ok)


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
