"""Triton kernels of the cost volume (plain and fused dual-head), forward and gather-backward.

Layout: every tensor is contiguous NCHW; a displacement index ``ij = i * D + j`` has
``dy = (i - MAX_DISP) * DILATION`` and ``dx = (j - MAX_DISP) * DILATION``.
"""

from __future__ import annotations

import triton
import triton.language as tl

from ._runtime import autotune_configs

# Forward: one program per (block of BLOCK_W columns, row y and displacement row i, batch b).
# It keeps a (BLOCK_J, BLOCK_W) accumulator holding every dx of that dy, so f1 is read once per
# (i, c) and the overlapping f2 windows hit L1. Small W (coarse PWC levels) wants few warps.
_FORWARD_CONFIGS = autotune_configs(
    [
        {"BLOCK_W": 32, "num_warps": 2},
        {"BLOCK_W": 64, "num_warps": 4},
        {"BLOCK_W": 128, "num_warps": 4},
    ],
    interpreter_config={"BLOCK_W": 16, "num_warps": 1},
)

# Backward gather: one program per (block of BLOCK_W columns, row y and channel block, batch).
_BACKWARD_CONFIGS = autotune_configs(
    [
        {"BLOCK_W": 32, "BLOCK_C": 32, "num_warps": 4},
        {"BLOCK_W": 64, "BLOCK_C": 16, "num_warps": 4},
        {"BLOCK_W": 128, "BLOCK_C": 8, "num_warps": 4},
    ],
    interpreter_config={"BLOCK_W": 16, "BLOCK_C": 8, "num_warps": 1},
)


@triton.autotune(configs=_FORWARD_CONFIGS, key=["C", "K", "W", "MAX_DISP"])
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
    inv_c,
    inv_k,
    MAX_DISP: tl.constexpr,
    DILATION: tl.constexpr,
    DUAL: tl.constexpr,
    STORE_FACTORS: tl.constexpr,
    ACC: tl.constexpr,
    BLOCK_J: tl.constexpr,
    BLOCK_W: tl.constexpr,
):
    """out[b, i*D+j, y, x] = inv_c * sum_c f1[b,c,y,x] * f2[b,c,y+dy,x+dx]  (f: (B, C, H, W)).

    DUAL: the fused dual-head form, also correlating the masks m1, m2 (B, K, H, W) and writing
    ``corr_f * corr_m``; STORE_FACTORS writes the two factors (for the backward) instead.
    """
    D: tl.constexpr = 2 * MAX_DISP + 1
    pid_x = tl.program_id(0)
    pid_yi = tl.program_id(1)
    b = tl.program_id(2).to(tl.int64)
    y = pid_yi // D
    i = pid_yi % D
    hw = H * W

    xs = pid_x * BLOCK_W + tl.arange(0, BLOCK_W)
    js = tl.arange(0, BLOCK_J)
    dx = (js - MAX_DISP) * DILATION
    y2 = y + (i - MAX_DISP) * DILATION
    x2 = xs[None, :] + dx[:, None]
    col_ok = xs < W
    # The row test is a scalar: broadcast it explicitly (the interpreter needs it).
    row_ok = tl.full([BLOCK_J, BLOCK_W], 1, tl.int1) & (y2 >= 0) & (y2 < H)
    valid = row_ok & (js[:, None] < D) & (x2 >= 0) & (x2 < W) & col_ok[None, :]
    at_p = y * W + xs
    at_shifted = y2 * W + x2

    acc_f = tl.zeros([BLOCK_J, BLOCK_W], dtype=ACC)
    f_base = b * C * hw
    for c in range(C):
        a = tl.load(f1 + f_base + c * hw + at_p, mask=col_ok, other=0.0).to(ACC)
        s = tl.load(f2 + f_base + c * hw + at_shifted, mask=valid, other=0.0).to(ACC)
        acc_f += a[None, :] * s
    acc_f = acc_f * inv_c

    out_at = (b * D * D + i * D + js[:, None]) * hw + at_p[None, :]
    store_ok = (js[:, None] < D) & col_ok[None, :]
    if DUAL:
        acc_m = tl.zeros([BLOCK_J, BLOCK_W], dtype=ACC)
        m_base = b * K * hw
        for k in range(K):
            a = tl.load(m1 + m_base + k * hw + at_p, mask=col_ok, other=0.0).to(ACC)
            s = tl.load(m2 + m_base + k * hw + at_shifted, mask=valid, other=0.0).to(ACC)
            acc_m += a[None, :] * s
        acc_m = acc_m * inv_k
        if STORE_FACTORS:
            tl.store(factor_f + out_at, acc_f.to(factor_f.dtype.element_ty), mask=store_ok)
            tl.store(factor_m + out_at, acc_m.to(factor_m.dtype.element_ty), mask=store_ok)
        else:
            tl.store(out + out_at, (acc_f * acc_m).to(out.dtype.element_ty), mask=store_ok)
    else:
        tl.store(out + out_at, acc_f.to(out.dtype.element_ty), mask=store_ok)


@triton.autotune(configs=_BACKWARD_CONFIGS, key=["C", "W", "MAX_DISP"])
@triton.jit
def correlation_backward_kernel(
    grad_out,
    scale,
    other,
    grad_in,
    C,
    H,
    W,
    inv_c,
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
      FOR_SECOND=False: grad_f1[b,c,p] = inv_c * sum_d g[b,d,p] * f2[b,c,p+d]      (other = f2)
      FOR_SECOND=True:  grad_f2[b,c,p] = inv_c * sum_d g[b,d,p-d] * f1[b,c,p-d]    (other = f1)
    where terms whose shifted position leaves the image are 0.
    """
    D: tl.constexpr = 2 * MAX_DISP + 1
    pid_x = tl.program_id(0)
    pid_yc = tl.program_id(1)
    b = tl.program_id(2).to(tl.int64)
    c_blocks = tl.cdiv(C, BLOCK_C)
    y = pid_yc // c_blocks
    cs = (pid_yc % c_blocks) * BLOCK_C + tl.arange(0, BLOCK_C)
    xs = pid_x * BLOCK_W + tl.arange(0, BLOCK_W)
    hw = H * W
    col_ok = xs < W
    c_ok = cs < C
    other_base = other + b * C * hw + cs[:, None] * hw
    g_base = b * D * D * hw

    acc = tl.zeros([BLOCK_C, BLOCK_W], dtype=ACC)
    for i in range(D):
        dy = (i - MAX_DISP) * DILATION
        for j in range(D):
            dx = (j - MAX_DISP) * DILATION
            if FOR_SECOND:
                qy = y - dy
                qx = xs - dx
                g_y = qy
                g_x = qx
            else:
                qy = y + dy
                qx = xs + dx
                g_y = y
                g_x = xs
            ok = (
                col_ok
                & (qx >= 0)
                & (qx < W)
                & (tl.full([BLOCK_W], 1, tl.int1) & (qy >= 0) & (qy < H))
            )
            g_at = g_base + (i * D + j) * hw + g_y * W + g_x
            g = tl.load(grad_out + g_at, mask=ok, other=0.0).to(ACC)
            if HAS_SCALE:
                g = g * tl.load(scale + g_at, mask=ok, other=0.0).to(ACC)
            o = tl.load(
                other_base + qy * W + qx[None, :], mask=c_ok[:, None] & ok[None, :], other=0.0
            ).to(ACC)
            acc += g[None, :] * o

    at = b * C * hw + cs[:, None] * hw + y * W + xs[None, :]
    tl.store(
        grad_in + at,
        (acc * inv_c).to(grad_in.dtype.element_ty),
        mask=c_ok[:, None] & col_ok[None, :],
    )
