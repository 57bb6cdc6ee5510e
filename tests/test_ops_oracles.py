"""Every CPU backend, the reference included, against the naive-loop oracles (``oracles.py``).

The other op tests compare a backend with ``flowdepth_ops.reference``, which for the reference
backend is the reference compared with itself. Here values and gradients of every backend are
checked against loops written from the op contracts, in float64 and float32, on small random
shapes with odd sizes, one-pixel sizes, other memory layouts and empty dimensions (batch,
channels, height or width 0: the C++ ops return empty results there, so every backend must).
"""

from __future__ import annotations

import oracles
import pytest
import torch
from ops_samples import make, make_masks

import flowdepth_ops
from flowdepth_ops.compat import spatial_correlation_sample

DTYPES = (torch.float64, torch.float32)
DTYPE_IDS = ("float64", "float32")
TOLERANCE = {
    torch.float64: {"rtol": 1e-10, "atol": 1e-12},
    torch.float32: {"rtol": 1e-5, "atol": 1e-5},
}
# (B, C, H, W) and the memory layout the inputs get
SHAPES = [
    ((2, 3, 5, 6), "contiguous"),
    ((1, 2, 4, 7), "channels_last"),
    ((2, 2, 3, 5), "strided"),
    ((1, 4, 1, 5), "contiguous"),
    ((2, 1, 6, 1), "contiguous"),
    ((1, 1, 1, 1), "contiguous"),
    ((0, 3, 4, 5), "contiguous"),
    ((1, 0, 4, 5), "contiguous"),
    ((1, 3, 0, 5), "contiguous"),
    ((2, 2, 4, 0), "channels_last"),
]
SHAPE_IDS = [f"{'x'.join(map(str, shape))}-{layout}" for shape, layout in SHAPES]


def check(op, oracle, tensors, args, dtype, seed=0):
    """``op(*tensors, *args)`` and its gradients equal the oracle's (weighted by a random
    output gradient)."""
    leaves = [t.detach().clone().requires_grad_(True) for t in tensors]
    out = op(*leaves, *args)
    weight = torch.randn(
        out.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(seed)
    )
    expected, expected_grads = oracle(*tensors, *args, weight)
    assert out.shape == expected.shape and out.dtype == dtype
    torch.testing.assert_close(out.detach().double(), expected, equal_nan=True, **TOLERANCE[dtype])
    if not out.requires_grad:
        assert out.numel() == 0, "a non-empty result lost its graph"
        return
    grads = torch.autograd.grad(out, leaves, weight.to(dtype), allow_unused=True)
    for index, (grad, expected_grad, leaf) in enumerate(
        zip(grads, expected_grads, leaves, strict=True)
    ):
        grad = torch.zeros_like(leaf) if grad is None else grad
        assert grad.shape == leaf.shape and grad.dtype == dtype
        torch.testing.assert_close(
            grad.double(),
            expected_grad,
            **TOLERANCE[dtype],
            msg=lambda m, i=index: f"grad {i}: {m}",
        )


# --- correlation ------------------------------------------------------------------------------

CORRELATION_ARGS = [(2, 1), (1, 2), (3, 1), (0, 1), (1, 1), (4, 2), (1, 1), (2, 1), (1, 3), (2, 2)]


@pytest.mark.parametrize("dtype", DTYPES, ids=DTYPE_IDS)
@pytest.mark.parametrize("case", range(len(SHAPES)), ids=SHAPE_IDS)
def test_correlation_matches_oracle(backend, dtype, case):
    (shape, layout), (max_displacement, dilation_patch) = SHAPES[case], CORRELATION_ARGS[case]
    f1 = make(shape, dtype=dtype, layout=layout, seed=case)
    f2 = make(shape, dtype=dtype, layout=layout, seed=case + 20)
    check(
        flowdepth_ops.correlation,
        oracles.correlation,
        [f1, f2],
        [max_displacement, dilation_patch],
        dtype,
        seed=case,
    )


def test_correlation_oracle_layout_on_a_hand_made_case():
    """The oracle itself, on the case worked out by hand in test_ops_correlation."""
    f1, f2 = torch.zeros(1, 2, 3, 4), torch.zeros(1, 2, 3, 4)
    f1[0, :, 1, 1] = torch.tensor([1.0, 3.0])
    f2[0, :, 2, 3] = torch.tensor([2.0, 4.0])  # dy = +1, dx = +2 from (1, 1)
    out, _ = oracles.correlation(f1, f2, 2, 1, torch.zeros(1, 25, 3, 4))
    expected = torch.zeros(1, 25, 3, 4, dtype=torch.float64)
    expected[0, (1 + 2) * 5 + (2 + 2), 1, 1] = (1 * 2 + 3 * 4) / 2
    torch.testing.assert_close(out, expected)


# --- backward_warp and its mask ---------------------------------------------------------------


@pytest.mark.parametrize("padding_mode", ["zeros", "border"])
@pytest.mark.parametrize("dtype", DTYPES, ids=DTYPE_IDS)
@pytest.mark.parametrize("case", range(len(SHAPES)), ids=SHAPE_IDS)
def test_backward_warp_and_mask_match_oracle(backend, dtype, case, padding_mode):
    (b, c, h, w), layout = SHAPES[case]
    x = make((b, c, h, w), dtype=dtype, layout=layout, seed=case)
    # scale 2.5: many sample points fall outside the image, some off it by less than a pixel
    flow = make((b, 2, h, w), dtype=dtype, layout=layout, seed=case + 40, scale=2.5)
    check(flowdepth_ops.backward_warp, oracles.backward_warp, [x, flow], [padding_mode], dtype)
    mask = flowdepth_ops.backward_warp_mask(flow)
    assert mask.dtype == dtype and not mask.requires_grad
    torch.testing.assert_close(mask.double(), oracles.backward_warp_mask(flow), rtol=0, atol=0)


@pytest.mark.parametrize("padding_mode", ["zeros", "border"])
def test_backward_warp_non_finite_flow_matches_oracle(backend, padding_mode):
    x = make((1, 2, 4, 5), dtype=torch.float64, seed=3)
    flow = make((1, 2, 4, 5), dtype=torch.float64, seed=4, scale=1.5)
    flow[0, 0, 1, 2] = float("nan")  # NaN everywhere in that pixel, no gradient
    flow[0, 1, 2, 3] = float("inf")  # infinitely far: 0 (zeros) or the clamped border row
    flow[0, 0, 3, 1] = -float("inf")
    flow[0, :, 0, 4] = torch.tensor([40.0, -0.25])  # far right
    check(
        flowdepth_ops.backward_warp, oracles.backward_warp, [x, flow], [padding_mode], torch.float64
    )
    torch.testing.assert_close(
        flowdepth_ops.backward_warp_mask(flow).double(), oracles.backward_warp_mask(flow)
    )


def test_warp_oracle_on_a_hand_made_case():
    """The oracle itself: a quarter-pixel shift reads 3/4 of one pixel and 1/4 of the next;
    border padding clamps a point beyond the last column onto it."""
    x = torch.tensor([[[[0.0, 4.0, 8.0]]]])
    flow = torch.zeros(1, 2, 1, 3)
    flow[0, 0] = torch.tensor([0.25, 0.5, 1.5])
    weight = torch.ones(1, 1, 1, 3)
    zeros, _ = oracles.backward_warp(x, flow, "zeros", weight)
    border, _ = oracles.backward_warp(x, flow, "border", weight)
    assert zeros.flatten().tolist() == [1.0, 6.0, 0.0]
    assert border.flatten().tolist() == [1.0, 6.0, 8.0]
    mask = oracles.backward_warp_mask(flow)
    assert mask.flatten().tolist() == [1.0, 1.0, 0.0]


# --- dual-head ops ----------------------------------------------------------------------------


@pytest.mark.parametrize("heads", [1, 2, 3])
@pytest.mark.parametrize("dtype", DTYPES, ids=DTYPE_IDS)
@pytest.mark.parametrize("case", range(len(SHAPES)), ids=SHAPE_IDS)
def test_dual_head_product_matches_oracle(backend, dtype, case, heads):
    (b, c, h, w), layout = SHAPES[case]
    features = make((b, c, h, w), dtype=dtype, layout=layout, seed=case)
    masks = make_masks((b, heads, h, w), dtype=dtype, layout=layout, seed=case + 60)
    check(flowdepth_ops.dual_head_product, oracles.dual_head_product, [features, masks], [], dtype)


@pytest.mark.parametrize("dtype", DTYPES, ids=DTYPE_IDS)
@pytest.mark.parametrize("case", range(len(SHAPES)), ids=SHAPE_IDS)
def test_dual_head_correlation_matches_oracle(backend, dtype, case):
    (b, c, h, w), layout = SHAPES[case]
    max_displacement, dilation_patch = CORRELATION_ARGS[case]
    heads = 1 + case % 2
    f1 = make((b, c, h, w), dtype=dtype, layout=layout, seed=case)
    f2 = make((b, c, h, w), dtype=dtype, layout=layout, seed=case + 20)
    m1 = make_masks((b, heads, h, w), dtype=dtype, layout=layout, seed=case + 60)
    m2 = make_masks((b, heads, h, w), dtype=dtype, layout=layout, seed=case + 80)
    check(
        flowdepth_ops.dual_head_correlation,
        oracles.dual_head_correlation,
        [f1, m1, f2, m2],
        [max_displacement, dilation_patch],
        dtype,
        seed=case,
    )


@pytest.mark.parametrize("dtype", DTYPES, ids=DTYPE_IDS)
@pytest.mark.parametrize("case", range(len(SHAPES)), ids=SHAPE_IDS)
def test_warp_correlation_matches_oracle(backend, dtype, case):
    (b, c, h, w), layout = SHAPES[case]
    max_displacement, dilation_patch = CORRELATION_ARGS[case]
    f1 = make((b, c, h, w), dtype=dtype, layout=layout, seed=case)
    f2 = make((b, c, h, w), dtype=dtype, layout=layout, seed=case + 20)
    flow = make((b, 2, h, w), dtype=dtype, layout=layout, seed=case + 40, scale=2.5)
    check(
        flowdepth_ops.warp_correlation,
        oracles.warp_correlation,
        [f1, f2, flow],
        [max_displacement, dilation_patch],
        dtype,
        seed=case,
    )


# --- the spatial-correlation-sampler shim -----------------------------------------------------

COMPAT_CASES = [
    dict(patch_size=5),  # kernel 1, stride 1: the fast path through correlation
    dict(patch_size=3, dilation_patch=2, padding=1),
    dict(patch_size=4, dilation_patch=2),  # even patch: the package's centring
    dict(patch_size=(3, 5), dilation_patch=(1, 2)),
    dict(kernel_size=3, patch_size=3, stride=2, padding=1, dilation=2),
    dict(kernel_size=(1, 3), patch_size=(3, 1), stride=(1, 2), padding=(0, 1), dilation=(1, 2)),
    dict(kernel_size=2, patch_size=2, stride=3, padding=2, dilation_patch=3),
    dict(kernel_size=5, stride=2),  # the window reaches past the input (C-style truncation)
]


@pytest.mark.parametrize("dtype", DTYPES, ids=DTYPE_IDS)
@pytest.mark.parametrize("case", range(len(COMPAT_CASES)))
def test_spatial_correlation_sample_matches_oracle(backend, dtype, case):
    kwargs = {
        "kernel_size": 1,
        "patch_size": 1,
        "stride": 1,
        "padding": 0,
        "dilation": 1,
        "dilation_patch": 1,
        **COMPAT_CASES[case],
    }
    shape = [(2, 3, 5, 6), (1, 2, 4, 4), (1, 1, 3, 7)][case % 3]
    input1 = make(shape, dtype=dtype, layout=["contiguous", "channels_last"][case % 2], seed=case)
    input2 = make(shape, dtype=dtype, seed=case + 30)
    check(
        spatial_correlation_sample,
        oracles.spatial_correlation_sample,
        [input1, input2],
        list(kwargs.values()),
        dtype,
        seed=case,
    )
