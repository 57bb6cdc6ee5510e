"""compat: spatial-correlation-sampler drop-in against the reference and a direct loop."""

from __future__ import annotations

import itertools

import pytest
import torch
from ops_samples import make

from flowdepth_ops import reference
from flowdepth_ops.compat import SpatialCorrelationSampler, spatial_correlation_sample


def direct_loop(
    input1, input2, kernel_size=1, patch_size=1, stride=1, padding=0, dilation=1, dilation_patch=1
):
    """Independent, literal implementation of the package's definition (slow: tiny inputs only)."""
    pair = lambda v: (v, v) if isinstance(v, int) else tuple(v)  # noqa: E731
    (kh, kw), (ph_n, pw_n), (sh, sw) = pair(kernel_size), pair(patch_size), pair(stride)
    (pad_h, pad_w), (dh, dw), (dph, dpw) = pair(padding), pair(dilation), pair(dilation_patch)
    b, _, h, w = input1.shape
    out_h = (h + 2 * pad_h - ((kh - 1) * dh + 1)) // sh + 1
    out_w = (w + 2 * pad_w - ((kw - 1) * dw + 1)) // sw + 1
    out = input1.new_zeros(b, ph_n, pw_n, out_h, out_w)
    for p, q, oy, ox, i, j in itertools.product(
        range(ph_n), range(pw_n), range(out_h), range(out_w), range(kh), range(kw)
    ):
        y1, x1 = oy * sh - pad_h + i * dh, ox * sw - pad_w + j * dw
        y2, x2 = y1 + (p - (ph_n - 1) // 2) * dph, x1 + (q - (pw_n - 1) // 2) * dpw
        if 0 <= y1 < h and 0 <= x1 < w and 0 <= y2 < h and 0 <= x2 < w:
            out[:, p, q, oy, ox] += (input1[:, :, y1, x1] * input2[:, :, y2, x2]).sum(1)
    return out


@pytest.mark.parametrize(
    "patch_size, dilation_patch, padding", [(9, 1, 0), (5, 2, 0), (3, 1, 2), (7, 3, 1)]
)
def test_kernel_one_matches_reference_relaid(patch_size, dilation_patch, padding):
    f1, f2 = make((2, 6, 7, 9), seed=1), make((2, 6, 7, 9), seed=2)
    out = spatial_correlation_sample(f1, f2, patch_size=patch_size, dilation_patch=dilation_patch)
    d = patch_size // 2
    expected = reference.correlation(f1, f2, d, dilation_patch) * f1.shape[1]
    expected = expected.view(2, patch_size, patch_size, 7, 9)
    torch.testing.assert_close(out, expected, rtol=1e-4, atol=1e-4)
    padded = spatial_correlation_sample(
        f1, f2, patch_size=patch_size, padding=padding, dilation_patch=dilation_patch
    )
    assert padded.shape == (2, patch_size, patch_size, 7 + 2 * padding, 9 + 2 * padding)
    torch.testing.assert_close(padded[..., padding : padding + 7, padding : padding + 9], out)
    assert padded.abs().sum() == pytest.approx(out.abs().sum().item(), rel=1e-5)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(kernel_size=3, patch_size=5, stride=2, padding=1, dilation=2, dilation_patch=1),
        dict(kernel_size=3, patch_size=3, stride=2, padding=1, dilation=2, dilation_patch=2),
        dict(
            kernel_size=(1, 3),
            patch_size=(3, 1),
            stride=(1, 2),
            padding=(0, 1),
            dilation=(1, 2),
            dilation_patch=(1, 2),
        ),
        dict(
            kernel_size=1, patch_size=4, dilation_patch=2
        ),  # even patch: fast path, package's centring
        dict(kernel_size=1, patch_size=(1, 7)),  # stereo-like row: general path
        dict(kernel_size=2, patch_size=2, stride=3, padding=2, dilation=1, dilation_patch=3),
    ],
)
def test_matches_direct_loop(kwargs):
    f1, f2 = (
        make((2, 3, 7, 8), dtype=torch.float64, seed=3),
        make((2, 3, 7, 8), dtype=torch.float64, seed=4),
    )
    torch.testing.assert_close(
        spatial_correlation_sample(f1, f2, **kwargs), direct_loop(f1, f2, **kwargs)
    )


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(patch_size=5, dilation_patch=2),
        dict(kernel_size=3, patch_size=3, stride=2, padding=1, dilation=2),
    ],
)
def test_module_gradcheck_float64(kwargs):
    module = SpatialCorrelationSampler(**kwargs)
    f1 = make((1, 2, 6, 7), dtype=torch.float64, seed=5, requires_grad=True)
    f2 = make((1, 2, 6, 7), dtype=torch.float64, seed=6, requires_grad=True)
    assert torch.autograd.gradcheck(module, (f1, f2), fast_mode=True)


def test_output_shape_formula_and_empty_output():
    f = make((1, 2, 5, 6))
    assert spatial_correlation_sample(
        f, f, kernel_size=3, patch_size=(3, 5), stride=2, padding=1
    ).shape == (1, 3, 5, 3, 3)
    assert spatial_correlation_sample(f, f, kernel_size=6, patch_size=1).shape == (1, 1, 1, 0, 1)


@pytest.mark.parametrize(
    "kwargs, error, text",
    [
        (dict(kernel_size=0), ValueError, "kernel_size"),
        (dict(patch_size=(3, 0)), ValueError, "patch_size"),
        (dict(stride=-1), ValueError, "stride"),
        (dict(padding=-1), ValueError, "padding"),
        (dict(dilation=0), ValueError, "dilation"),
        (dict(dilation_patch=0), ValueError, "dilation_patch"),
        (dict(patch_size=(1, 2, 3)), ValueError, "patch_size"),
        (dict(kernel_size=1.5), TypeError, "kernel_size"),
        (dict(stride=True), TypeError, "stride"),
        (dict(kernel_size=9), ValueError, "kernel_size"),
    ],
)
def test_invalid_arguments_name_the_argument(kwargs, error, text):
    f = make((1, 2, 5, 6))
    with pytest.raises(error, match=text):
        spatial_correlation_sample(f, f, **kwargs)
    if "kernel_size" not in kwargs or kwargs["kernel_size"] != 9:
        with pytest.raises(error, match=text):
            SpatialCorrelationSampler(**kwargs)


def test_invalid_inputs():
    with pytest.raises(ValueError, match="input2"):
        spatial_correlation_sample(make((1, 2, 5, 6)), make((1, 2, 5, 7)))
    with pytest.raises(TypeError, match="input2"):
        spatial_correlation_sample(make((1, 2, 5, 6)), make((1, 2, 5, 6), dtype=torch.float64))
