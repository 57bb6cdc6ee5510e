"""Drop-in for the ``spatial-correlation-sampler`` package (FlowNetC-style correlation).

``spatial_correlation_sample`` and ``SpatialCorrelationSampler`` take the package's arguments
(each an int or an (H, W) pair) and return its layout and values: ``(B, PH, PW, oH, oW)``,
summed over channels and over the kernel window (not divided by C), with

    oH = (H + 2*padding - ((kernel_size - 1)*dilation + 1)) // stride + 1   (C-style division)

    out[b, ph, pw, h, w] = sum_{c, i, j} input1[b, c, y1, x1] * input2[b, c, y1 + dy, x1 + dx]
        y1 = h*stride - padding + i*dilation,  dy = (ph - (PH - 1)//2) * dilation_patch
        x1 = w*stride - padding + j*dilation,  dx = (pw - (PW - 1)//2) * dilation_patch

where a term with either sample outside its image counts 0. The displacement centring is the
one of the package's CPU kernel (and of its backward on CUDA). Its CUDA forward centres even
patch sizes with ``dilation_patch > 1`` differently (``ph*dilation_patch - dilation_patch*(PH-1)//2``,
e.g. PH=2, dilation_patch=3 gives dy in {-1, 2} there, {0, 3} here and on its CPU); that
forward disagrees with its own backward, so we follow the CPU kernel.

kernel_size=1, stride=1 with one dilation_patch runs on the fast ``flowdepth_ops.correlation``
backend; every other combination runs a slower pure-torch path. Both are differentiable.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from . import _checks
from ._autocast import float32_under_autocast
from .correlation import correlation

Pair = int | tuple[int, int]


def _pair(value: object, name: str, minimum: int) -> tuple[int, int]:
    """An int or a length-2 sequence of ints, each ``>= minimum``, as an (H, W) pair."""
    if isinstance(value, tuple | list):
        if len(value) != 2:
            raise ValueError(f"{name} must be an int or a pair of ints, got {value!r}")
        pair = (value[0], value[1])
    else:
        pair = (value, value)
    for item in pair:
        _checks.check_int(item, name, minimum)
    return pair  # type: ignore[return-value]


def _output_size(size: int, kernel: int, pad: int, stride: int, dilation: int) -> int:
    span = size + 2 * pad - ((kernel - 1) * dilation + 1)
    return int(span / stride) + 1  # truncation toward zero, as the package's C++ does


def _fast_path(input1, input2, patch, padding, dilation_patch) -> torch.Tensor:
    """kernel 1x1, stride 1: the normalised cost volume re-laid and re-scaled by C."""
    (ph_size, pw_size), (pad_h, pad_w) = patch, padding
    reach = max(ph_size // 2, pw_size // 2)
    size = 2 * reach + 1
    cost = correlation(input1, input2, reach, dilation_patch) * max(input1.shape[1], 1)
    cost = cost.view(input1.shape[0], size, size, *input1.shape[2:])
    top, left = reach - (ph_size - 1) // 2, reach - (pw_size - 1) // 2
    cost = cost[:, top : top + ph_size, left : left + pw_size]
    return F.pad(cost, (pad_w, pad_w, pad_h, pad_h)) if pad_h or pad_w else cost


def _general_path(input1, input2, kernel, patch, stride, padding, dilation, dilation_patch):
    """Any arguments: per displacement, the channel-summed product map, then a window sum."""
    (pad_h, pad_w), (ph_size, pw_size) = padding, patch
    shifts_y = [(p - (ph_size - 1) // 2) * dilation_patch[0] for p in range(ph_size)]
    shifts_x = [(p - (pw_size - 1) // 2) * dilation_patch[1] for p in range(pw_size)]
    reach_y, reach_x = max(map(abs, shifts_y)), max(map(abs, shifts_x))
    first = F.pad(input1, (pad_w, pad_w, pad_h, pad_h))
    second = F.pad(input2, (pad_w + reach_x, pad_w + reach_x, pad_h + reach_y, pad_h + reach_y))
    height, width = first.shape[-2:]
    products = [
        (
            first
            * second[
                :, :, reach_y + dy : reach_y + dy + height, reach_x + dx : reach_x + dx + width
            ]
        ).sum(1)
        for dy in shifts_y
        for dx in shifts_x
    ]
    batch = input1.shape[0]
    stacked = torch.stack(products, dim=1).reshape(batch * ph_size * pw_size, 1, height, width)
    # C-style truncation can give an output row whose window reaches past the padded input
    # (kernel larger than the image with stride > 1); those terms are out of image, i.e. 0.
    out_h = _output_size(input1.shape[-2], kernel[0], pad_h, stride[0], dilation[0])
    out_w = _output_size(input1.shape[-1], kernel[1], pad_w, stride[1], dilation[1])
    need_h = (out_h - 1) * stride[0] + (kernel[0] - 1) * dilation[0] + 1
    need_w = (out_w - 1) * stride[1] + (kernel[1] - 1) * dilation[1] + 1
    stacked = F.pad(stacked, (0, max(0, need_w - width), 0, max(0, need_h - height)))
    window = torch.ones((1, 1, *kernel), dtype=input1.dtype, device=input1.device)
    summed = F.conv2d(stacked, window, stride=stride, dilation=dilation)
    return summed.reshape(batch, ph_size, pw_size, *summed.shape[-2:])


@float32_under_autocast
def spatial_correlation_sample(
    input1: torch.Tensor,
    input2: torch.Tensor,
    kernel_size: Pair = 1,
    patch_size: Pair = 1,
    stride: Pair = 1,
    padding: Pair = 0,
    dilation: Pair = 1,
    dilation_patch: Pair = 1,
) -> torch.Tensor:
    """Correlation of ``input1`` windows with displaced ``input2`` windows (see module doc).

    Args:
        input1, input2: (B, C, H, W) float tensors, same shape, dtype and device.
        kernel_size, patch_size, stride, dilation, dilation_patch: int >= 1 or (H, W) pair.
        padding: int >= 0 or (H, W) pair (zero padding of both inputs).

    Returns:
        (B, PH, PW, oH, oW), not divided by C; oH, oW as in the module docstring.

    Example:
        >>> import torch
        >>> from flowdepth_ops.compat import spatial_correlation_sample
        >>> x = torch.ones(1, 2, 4, 4)
        >>> spatial_correlation_sample(x, x, patch_size=3).shape
        torch.Size([1, 3, 3, 4, 4])
    """
    _checks.check_tensor(input1, "input1")
    _checks.check_tensor(input2, "input2")
    _checks.check_like(input2, "input2", input1, "input1")
    _checks.check_same_shape(input2, "input2", input1, "input1")
    kernel = _pair(kernel_size, "kernel_size", 1)
    patch = _pair(patch_size, "patch_size", 1)
    strides = _pair(stride, "stride", 1)
    pads = _pair(padding, "padding", 0)
    dilations = _pair(dilation, "dilation", 1)
    patch_dilations = _pair(dilation_patch, "dilation_patch", 1)
    out_size = [
        _output_size(input1.shape[2 + d], kernel[d], pads[d], strides[d], dilations[d])
        for d in (0, 1)
    ]
    if min(out_size) < 0:
        raise ValueError(
            f"kernel_size {kernel} with dilation {dilations} does not fit the padded input "
            f"{tuple(input1.shape[2:])} + 2*padding {pads}: output size would be {tuple(out_size)}"
        )
    if min(out_size) == 0:
        return input1.new_zeros((input1.shape[0], *patch, *out_size))
    full_size = 2 * max(patch[0] // 2, patch[1] // 2) + 1
    fast = (
        kernel == (1, 1)
        and strides == (1, 1)
        and patch_dilations[0] == patch_dilations[1]
        and full_size * full_size <= 2 * patch[0] * patch[1]
    )
    if fast:
        return _fast_path(input1, input2, patch, pads, patch_dilations[0])
    return _general_path(input1, input2, kernel, patch, strides, pads, dilations, patch_dilations)


class SpatialCorrelationSampler(nn.Module):
    """Module form of :func:`spatial_correlation_sample` with the package's constructor."""

    def __init__(
        self,
        kernel_size: Pair = 1,
        patch_size: Pair = 1,
        stride: Pair = 1,
        padding: Pair = 0,
        dilation: Pair = 1,
        dilation_patch: Pair = 1,
    ) -> None:
        super().__init__()
        _pair(kernel_size, "kernel_size", 1)
        _pair(patch_size, "patch_size", 1)
        _pair(stride, "stride", 1)
        _pair(padding, "padding", 0)
        _pair(dilation, "dilation", 1)
        _pair(dilation_patch, "dilation_patch", 1)
        self.kernel_size = kernel_size
        self.patch_size = patch_size
        self.stride = stride
        self.padding = padding
        self.dilation = dilation
        self.dilation_patch = dilation_patch

    def forward(self, input1: torch.Tensor, input2: torch.Tensor) -> torch.Tensor:
        """input1, input2: (B, C, H, W) -> (B, PH, PW, oH, oW)."""
        return spatial_correlation_sample(
            input1,
            input2,
            self.kernel_size,
            self.patch_size,
            self.stride,
            self.padding,
            self.dilation,
            self.dilation_patch,
        )
