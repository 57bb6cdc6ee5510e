"""Triton kernels of the cost volume (plain and fused dual-head), forward and gather-backward.

Layout: every tensor is contiguous NCHW; a displacement index ``ij = i * D + j`` has
``dy = (i - MAX_DISP) * DILATION`` and ``dx = (j - MAX_DISP) * DILATION``.

Indexing that must not wrap: a channel plane has H*W < 2**31 elements (the launcher checks),
but C*H*W or D*D*H*W may not, so every kernel walks its channel and displacement planes by
advancing 64-bit pointers, never by an int32 product ``c * H * W``. The scale 1/C is applied
as a division in the accumulator's dtype: a Python float argument would arrive as float32 in a
compiled kernel and round a float64 cost volume.
"""

from __future__ import annotations

import triton
import triton.language as tl

from ._runtime import autotune_configs

# Forward: one program per (block of BLOCK_W columns, row y, block of BLOCK_J displacements,
# batch b), the three folded into grid axis 0. Displacements are flattened (ij = i*D + j), so a
# block wastes at most BLOCK_J - 1 of D*D rows (a dx-only block padded D = 9 to 16). f1 is read
# once per (block, c) and the shifted f2 windows overlap in L1. BLOCK_J is chosen on the host
# for D (``displacement_block``); small W (coarse PWC levels) wants few warps.
_FORWARD_CONFIGS = autotune_configs(
    [
        {"BLOCK_W": 32, "num_warps": 2},
        {"BLOCK_W": 64, "num_warps": 4},
        {"BLOCK_W": 128, "num_warps": 4},
    ],
    interpreter_config={"BLOCK_W": 16, "num_warps": 1},
)

# Backward gather: one program per (block of BLOCK_W columns, row y, channel block; batch).
_BACKWARD_CONFIGS = autotune_configs(
    [
        {"BLOCK_W": 32, "BLOCK_C": 32, "num_warps": 4},
        {"BLOCK_W": 64, "BLOCK_C": 16, "num_warps": 4},
        {"BLOCK_W": 128, "BLOCK_C": 8, "num_warps": 4},
    ],
    interpreter_config={"BLOCK_W": 16, "BLOCK_C": 8, "num_warps": 1},
)


@triton.autotune(configs=_FORWARD_CONFIGS, key=["C", "K", "W_CLASS", "MAX_DISP"])
@triton.jit
def correlation_forward_kernel(
    f1,
    f2,
    m1,
    m2,
    out,
    factor_f,
    factor_m,
    C,
    K,
    H,
    W,
    W_CLASS,
    MAX_DISP: tl.constexpr,
    DILATION: tl.constexpr,
    DUAL: tl.constexpr,
    STORE_FACTORS: tl.constexpr,
    ACC: tl.constexpr,
    BLOCK_J: tl.constexpr,
    BLOCK_W: tl.constexpr,
):
    """out[b, i*D+j, y, x] = sum_c f1[b,c,y,x] * f2[b,c,y+dy,x+dx] / C  (f: (B, C, H, W)).

    DUAL: the fused dual-head form, also correlating the masks m1, m2 (B, K, H, W) and writing
    ``corr_f * corr_m``; STORE_FACTORS writes the two factors (for the backward) instead.
    W_CLASS (the power of two above W) is only the autotuner's key: one tuning per size class.
    Grid: (column blocks * H * displacement blocks, B).
    """
    D: tl.constexpr = 2 * MAX_DISP + 1
    DD: tl.constexpr = D * D
    J_BLOCKS: tl.constexpr = (DD + BLOCK_J - 1) // BLOCK_J
    pid = tl.program_id(0)
    b = tl.program_id(1).to(tl.int64)
    x_blocks = tl.cdiv(W, BLOCK_W)
    pid_x = pid % x_blocks
    rest = pid // x_blocks
    pid_j = rest % J_BLOCKS
    y = rest // J_BLOCKS
    hw = H * W

    xs = pid_x * BLOCK_W + tl.arange(0, BLOCK_W)
    ijs = pid_j * BLOCK_J + tl.arange(0, BLOCK_J)
    j_ok = ijs < DD
    y2 = y + (ijs // D - MAX_DISP) * DILATION
    x2 = xs[None, :] + ((ijs % D - MAX_DISP) * DILATION)[:, None]
    col_ok = xs < W
    row_ok = j_ok & (y2 >= 0) & (y2 < H)
    valid = row_ok[:, None] & (x2 >= 0) & (x2 < W) & col_ok[None, :]
    at_p = y * W + xs
    at_shifted = y2[:, None] * W + x2

    acc_f = tl.zeros([BLOCK_J, BLOCK_W], dtype=ACC)
    f1_plane = f1 + b * C * hw
    f2_plane = f2 + b * C * hw
    for _ in range(C):
        a = tl.load(f1_plane + at_p, mask=col_ok, other=0.0).to(ACC)
        s = tl.load(f2_plane + at_shifted, mask=valid, other=0.0).to(ACC)
        acc_f += a[None, :] * s
        f1_plane += hw
        f2_plane += hw
    acc_f = acc_f / C

    out_at = (b * DD + ijs[:, None]) * hw + at_p[None, :]
    store_ok = j_ok[:, None] & col_ok[None, :]
    if DUAL:
        acc_m = tl.zeros([BLOCK_J, BLOCK_W], dtype=ACC)
        m1_plane = m1 + b * K * hw
        m2_plane = m2 + b * K * hw
        for _ in range(K):
            a = tl.load(m1_plane + at_p, mask=col_ok, other=0.0).to(ACC)
            s = tl.load(m2_plane + at_shifted, mask=valid, other=0.0).to(ACC)
            acc_m += a[None, :] * s
            m1_plane += hw
            m2_plane += hw
        acc_m = acc_m / K
        if STORE_FACTORS:
            tl.store(factor_f + out_at, acc_f.to(factor_f.dtype.element_ty), mask=store_ok)
            tl.store(factor_m + out_at, acc_m.to(factor_m.dtype.element_ty), mask=store_ok)
        else:
            tl.store(out + out_at, (acc_f * acc_m).to(out.dtype.element_ty), mask=store_ok)
    else:
        tl.store(out + out_at, acc_f.to(out.dtype.element_ty), mask=store_ok)


@triton.autotune(configs=_BACKWARD_CONFIGS, key=["C", "W_CLASS", "MAX_DISP"])
@triton.jit
def correlation_backward_kernel(
    grad_out,
    scale,
    other,
    grad_in,
    C,
    H,
    W,
    W_CLASS,
    MAX_DISP: tl.constexpr,
    DILATION: tl.constexpr,
    FOR_SECOND: tl.constexpr,
    HAS_SCALE: tl.constexpr,
    ACC: tl.constexpr,
    BLOCK_C: tl.constexpr,
    BLOCK_W: tl.constexpr,
):
    """Gradient of one correlation input, as a gather (deterministic, no atomics).

    With g = grad_out (* scale when HAS_SCALE), both (B, D*D, H, W):
      FOR_SECOND=False: grad_f1[b,c,p] = sum_d g[b,d,p] * f2[b,c,p+d] / C      (other = f2)
      FOR_SECOND=True:  grad_f2[b,c,p] = sum_d g[b,d,p-d] * f1[b,c,p-d] / C    (other = f1)
    where terms whose shifted position leaves the image are 0.
    Grid: (column blocks * H * channel blocks, B).
    """
    D: tl.constexpr = 2 * MAX_DISP + 1
    pid = tl.program_id(0)
    b = tl.program_id(1).to(tl.int64)
    x_blocks = tl.cdiv(W, BLOCK_W)
    c_blocks = tl.cdiv(C, BLOCK_C)
    pid_x = pid % x_blocks
    rest = pid // x_blocks
    cs = (rest % c_blocks) * BLOCK_C + tl.arange(0, BLOCK_C)
    y = rest // c_blocks
    xs = pid_x * BLOCK_W + tl.arange(0, BLOCK_W)
    hw = H * W
    col_ok = xs < W
    c_ok = cs < C
    other_base = other + b * C * hw + cs.to(tl.int64)[:, None] * hw
    g_plane = grad_out + b * D * D * hw
    s_plane = scale + b * D * D * hw

    acc = tl.zeros([BLOCK_C, BLOCK_W], dtype=ACC)
    for i in range(D):
        dy = (i - MAX_DISP) * DILATION
        for j in range(D):
            dx = (j - MAX_DISP) * DILATION
            if FOR_SECOND:
                qy = y - dy
                qx = xs - dx
                g_at = qy * W + qx
            else:
                qy = y + dy
                qx = xs + dx
                g_at = y * W + xs
            ok = (
                col_ok
                & (qx >= 0)
                & (qx < W)
                & (tl.full([BLOCK_W], 1, tl.int1) & (qy >= 0) & (qy < H))
            )
            g = tl.load(g_plane + g_at, mask=ok, other=0.0).to(ACC)
            if HAS_SCALE:
                g = g * tl.load(s_plane + g_at, mask=ok, other=0.0).to(ACC)
            o = tl.load(
                other_base + qy * W + qx[None, :], mask=c_ok[:, None] & ok[None, :], other=0.0
            ).to(ACC)
            acc += g[None, :] * o
            g_plane += hw
            s_plane += hw

    at = b * C * hw + cs.to(tl.int64)[:, None] * hw + y * W + xs[None, :]
    tl.store(
        grad_in + at,
        (acc / C).to(grad_in.dtype.element_ty),
        mask=c_ok[:, None] & col_ok[None, :],
    )
