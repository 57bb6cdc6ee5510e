"""Naive-loop oracles of the flowdepth_ops contracts, for tiny inputs.

Each oracle is the op's docstring formula written as plain Python loops over Python floats
(double precision); torch only carries the values in and out. They share no code with
``flowdepth_ops.reference`` or any backend, so a mistake that the reference and a fast backend
make alike (the layout of the displacement channels, the 1/C, the pixel-centre convention of
the warp, the padding) shows up as a mismatch here, which the backend-vs-reference tests
cannot see.

Every oracle takes ``weight`` (a tensor of the output's shape) and returns ``(out, grads)``:
the forward value and the gradients of ``sum(out * weight)`` with respect to each tensor
input, written as the adjoint of the same loops.
"""

from __future__ import annotations

import itertools
import math

import torch


def _values(tensor: torch.Tensor) -> list:
    return tensor.detach().to(torch.float64).tolist()


def _zeros(*shape: int):
    if len(shape) == 1:
        return [0.0] * shape[0]
    return [_zeros(*shape[1:]) for _ in range(shape[0])]


def _tensor(nested, shape) -> torch.Tensor:
    return torch.tensor(nested, dtype=torch.float64).reshape(shape)


def correlation(f1, f2, max_displacement, dilation_patch, weight):
    """``out[b, i*D + j, y, x] = (1/C) sum_c f1[b, c, y, x] * f2[b, c, y + dy, x + dx]``,
    ``dy = (i - d) * dilation_patch``, ``dx = (j - d) * dilation_patch``; an ``f2`` sample
    outside the image is 0 (C = 0 gives 0)."""
    batch, channels, height, width = f1.shape
    d, step = max_displacement, dilation_patch
    size = 2 * d + 1
    a, b, w = _values(f1), _values(f2), _values(weight)
    out = _zeros(batch, size * size, height, width)
    grad_a, grad_b = _zeros(batch, channels, height, width), _zeros(batch, channels, height, width)
    scale = 1.0 / channels if channels else 0.0
    for n, i, j, y, x in itertools.product(
        range(batch), range(size), range(size), range(height), range(width)
    ):
        y2, x2 = y + (i - d) * step, x + (j - d) * step
        inside = 0 <= y2 < height and 0 <= x2 < width
        total = 0.0
        for c in range(channels):
            total += a[n][c][y][x] * (b[n][c][y2][x2] if inside else 0.0)
        out[n][i * size + j][y][x] = total * scale
        g = w[n][i * size + j][y][x] * scale
        if inside:
            for c in range(channels):
                grad_a[n][c][y][x] += g * b[n][c][y2][x2]
                grad_b[n][c][y2][x2] += g * a[n][c][y][x]
    shape = (batch, channels, height, width)
    return _tensor(out, (batch, size * size, height, width)), [
        _tensor(grad_a, shape),
        _tensor(grad_b, shape),
    ]


def _clamp(value: float, low: float, high: float) -> tuple[float, bool]:
    """``value`` clamped into [low, high], and whether it moved (no gradient then)."""
    if value < low:
        return low, True
    if value > high:
        return high, True
    return value, False


def backward_warp(image, flow, padding_mode, weight):
    """``out[b, c, y, x] = image[b, c](x + u, y + v)``, bilinear, pixel centres at integer
    coordinates (``grid_sample(align_corners=True)``). ``zeros``: each of the four taps outside
    the image reads 0; ``border``: the sample point is clamped into ``[0, W-1] x [0, H-1]``
    first (no gradient to a clamped coordinate). A NaN point gives NaN in every channel and no
    gradient; an infinite one reads nothing under ``zeros``."""
    batch, channels, height, width = image.shape
    img, fl, w = _values(image), _values(flow), _values(weight)
    out = _zeros(batch, channels, height, width)
    grad_img = _zeros(batch, channels, height, width)
    grad_flow = _zeros(batch, 2, height, width)
    for n, y, x in itertools.product(range(batch), range(height), range(width)):
        px, py = x + fl[n][0][y][x], y + fl[n][1][y][x]
        if math.isnan(px) or math.isnan(py):
            for c in range(channels):
                out[n][c][y][x] = math.nan
            continue
        fixed_x = fixed_y = False
        if padding_mode == "border":
            px, fixed_x = _clamp(px, 0.0, width - 1.0)
            py, fixed_y = _clamp(py, 0.0, height - 1.0)
        elif math.isinf(px) or math.isinf(py):
            continue  # infinitely far outside: every tap reads 0
        x0, y0 = math.floor(px), math.floor(py)
        tx, ty = px - x0, py - y0
        # (row, column, weight, d weight / d px, d weight / d py) of the four taps
        taps = [
            (y0, x0, (1 - ty) * (1 - tx), -(1 - ty), -(1 - tx)),
            (y0, x0 + 1, (1 - ty) * tx, 1 - ty, -tx),
            (y0 + 1, x0, ty * (1 - tx), -ty, 1 - tx),
            (y0 + 1, x0 + 1, ty * tx, ty, tx),
        ]
        for c in range(channels):
            g = w[n][c][y][x]
            value = d_px = d_py = 0.0
            for row, column, tap_weight, d_weight_x, d_weight_y in taps:
                if 0 <= row < height and 0 <= column < width:
                    pixel = img[n][c][row][column]
                    value += tap_weight * pixel
                    d_px += d_weight_x * pixel
                    d_py += d_weight_y * pixel
                    grad_img[n][c][row][column] += g * tap_weight
            out[n][c][y][x] = value
            if not fixed_x:
                grad_flow[n][0][y][x] += g * d_px
            if not fixed_y:
                grad_flow[n][1][y][x] += g * d_py
    return _tensor(out, image.shape), [
        _tensor(grad_img, image.shape),
        _tensor(grad_flow, flow.shape),
    ]


def backward_warp_mask(flow):
    """1 where ``0 <= x + u <= W - 1`` and ``0 <= y + v <= H - 1``, else 0 (NaN: 0)."""
    batch, _, height, width = flow.shape
    fl = _values(flow)
    out = _zeros(batch, 1, height, width)
    for n, y, x in itertools.product(range(batch), range(height), range(width)):
        px, py = x + fl[n][0][y][x], y + fl[n][1][y][x]
        out[n][0][y][x] = float(0 <= px <= width - 1 and 0 <= py <= height - 1)
    return _tensor(out, (batch, 1, height, width))


def dual_head_product(features, masks, weight):
    """``out[:, k*C + c] = masks[:, k] * features[:, c]``."""
    batch, channels, height, width = features.shape
    heads = masks.shape[1]
    f, m, w = _values(features), _values(masks), _values(weight)
    out = _zeros(batch, heads * channels, height, width)
    grad_f = _zeros(batch, channels, height, width)
    grad_m = _zeros(batch, heads, height, width)
    for n, k, c, y, x in itertools.product(
        range(batch), range(heads), range(channels), range(height), range(width)
    ):
        out[n][k * channels + c][y][x] = m[n][k][y][x] * f[n][c][y][x]
        g = w[n][k * channels + c][y][x]
        grad_f[n][c][y][x] += g * m[n][k][y][x]
        grad_m[n][k][y][x] += g * f[n][c][y][x]
    return _tensor(out, (batch, heads * channels, height, width)), [
        _tensor(grad_f, features.shape),
        _tensor(grad_m, masks.shape),
    ]


def dual_head_correlation(f1, m1, f2, m2, max_displacement, dilation_patch, weight):
    """The correlation of the K*C-channel products ``m1[k] * f1[c]`` and ``m2[k] * f2[c]``:
    ``(1/(K*C)) sum_{k, c} m1[k] f1[c] (y, x) * m2[k] f2[c] (y + dy, x + dx)``, 0 outside."""
    batch, channels, height, width = f1.shape
    heads = m1.shape[1]
    d, step = max_displacement, dilation_patch
    size = 2 * d + 1
    a, ma, b, mb, w = (_values(t) for t in (f1, m1, f2, m2, weight))
    out = _zeros(batch, size * size, height, width)
    grads = [_zeros(*t.shape) for t in (f1, m1, f2, m2)]
    grad_a, grad_ma, grad_b, grad_mb = grads
    scale = 1.0 / (heads * channels) if heads * channels else 0.0
    for n, i, j, y, x in itertools.product(
        range(batch), range(size), range(size), range(height), range(width)
    ):
        y2, x2 = y + (i - d) * step, x + (j - d) * step
        if not (0 <= y2 < height and 0 <= x2 < width):
            continue
        g = w[n][i * size + j][y][x] * scale
        total = 0.0
        for k, c in itertools.product(range(heads), range(channels)):
            left, right = ma[n][k][y][x] * a[n][c][y][x], mb[n][k][y2][x2] * b[n][c][y2][x2]
            total += left * right
            grad_a[n][c][y][x] += g * ma[n][k][y][x] * right
            grad_ma[n][k][y][x] += g * a[n][c][y][x] * right
            grad_b[n][c][y2][x2] += g * mb[n][k][y2][x2] * left
            grad_mb[n][k][y2][x2] += g * b[n][c][y2][x2] * left
        out[n][i * size + j][y][x] = total * scale
    return _tensor(out, (batch, size * size, height, width)), [
        _tensor(grad, t.shape) for grad, t in zip(grads, (f1, m1, f2, m2), strict=True)
    ]


def warp_correlation(f1, f2, flow, max_displacement, dilation_patch, weight):
    """``correlation(f1, backward_warp(f2, flow, "zeros"))``, the gradients by the chain rule
    through the two loop oracles above."""
    warped, _ = backward_warp(f2, flow, "zeros", torch.zeros(f2.shape, dtype=torch.float64))
    out, (grad_f1, grad_warped) = correlation(f1, warped, max_displacement, dilation_patch, weight)
    _, (grad_f2, grad_flow) = backward_warp(f2, flow, "zeros", grad_warped)
    return out, [grad_f1, grad_f2, grad_flow]


def _pair(value) -> tuple[int, int]:
    return (value, value) if isinstance(value, int) else tuple(value)


def spatial_correlation_sample(
    input1, input2, kernel_size, patch_size, stride, padding, dilation, dilation_patch, weight
):
    """The spatial-correlation-sampler definition (``flowdepth_ops.compat``): (B, PH, PW, oH, oW),
    ``oH = trunc((H + 2*pad - ((k - 1)*dilation + 1)) / stride) + 1`` (C-style division), and
    ``out[b, ph, pw, h, w] = sum_{c, i, j} in1[b, c, y1, x1] * in2[b, c, y1 + dy, x1 + dx]`` with
    ``y1 = h*stride - pad + i*dilation``, ``dy = (ph - (PH - 1)//2) * dilation_patch``; a term
    with either sample outside its image is 0. Not divided by C."""
    (kh, kw), (ph_n, pw_n) = _pair(kernel_size), _pair(patch_size)
    (sh, sw), (pad_h, pad_w) = _pair(stride), _pair(padding)
    (dh, dw), (dph, dpw) = _pair(dilation), _pair(dilation_patch)
    batch, channels, height, width = input1.shape
    out_h = int((height + 2 * pad_h - ((kh - 1) * dh + 1)) / sh) + 1
    out_w = int((width + 2 * pad_w - ((kw - 1) * dw + 1)) / sw) + 1
    a, b, w = _values(input1), _values(input2), _values(weight)
    out = _zeros(batch, ph_n, pw_n, out_h, out_w)
    grad_a, grad_b = _zeros(*input1.shape), _zeros(*input2.shape)
    for n, p, q, oy, ox in itertools.product(
        range(batch), range(ph_n), range(pw_n), range(out_h), range(out_w)
    ):
        dy, dx = (p - (ph_n - 1) // 2) * dph, (q - (pw_n - 1) // 2) * dpw
        g = w[n][p][q][oy][ox]
        total = 0.0
        for i, j in itertools.product(range(kh), range(kw)):
            y1, x1 = oy * sh - pad_h + i * dh, ox * sw - pad_w + j * dw
            y2, x2 = y1 + dy, x1 + dx
            if 0 <= y1 < height and 0 <= x1 < width and 0 <= y2 < height and 0 <= x2 < width:
                for c in range(channels):
                    total += a[n][c][y1][x1] * b[n][c][y2][x2]
                    grad_a[n][c][y1][x1] += g * b[n][c][y2][x2]
                    grad_b[n][c][y2][x2] += g * a[n][c][y1][x1]
        out[n][p][q][oy][ox] = total
    return _tensor(out, (batch, ph_n, pw_n, out_h, out_w)), [
        _tensor(grad_a, input1.shape),
        _tensor(grad_b, input2.shape),
    ]
