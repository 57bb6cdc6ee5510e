"""dual_head_product and dual_head_correlation / warp_correlation against their compositions."""

from __future__ import annotations

import pytest
import torch
from ops_samples import (
    BFLOAT16_TOLERANCE,
    CPP_BUILT,
    assert_matches_reference,
    make,
    make_masks,
    use_backend,
)

import flowdepth_ops
from flowdepth_ops import reference


@pytest.mark.parametrize(
    "batch, channels, heads, layout",
    [
        (1, 1, 2, "contiguous"),
        (3, 3, 2, "contiguous"),
        (2, 32, 2, "channels_last"),
        (1, 196, 1, "strided"),
        (0, 4, 2, "contiguous"),
        (2, 5, 3, "contiguous"),
    ],
)
def test_product_matches_reference(backend, batch, channels, heads, layout):
    features = make((batch, channels, 5, 7), layout=layout, seed=channels)
    masks = make_masks((batch, heads, 5, 7), layout=layout, seed=heads)
    assert_matches_reference(
        flowdepth_ops.dual_head_product, reference.dual_head_product, (features, masks)
    )


def test_product_layout_is_head_major(backend):
    features = make((2, 3, 4, 5))
    masks = make_masks((2, 2, 4, 5), seed=1)
    out = flowdepth_ops.dual_head_product(features, masks)
    assert out.shape == (2, 6, 4, 5)
    torch.testing.assert_close(out[:, 1 * 3 + 2], masks[:, 1] * features[:, 2])


def test_product_gradcheck_float64(backend):
    features = make((2, 3, 4, 5), dtype=torch.float64, requires_grad=True)
    masks = make_masks((2, 2, 4, 5), dtype=torch.float64, seed=1, requires_grad=True)
    assert torch.autograd.gradcheck(
        flowdepth_ops.dual_head_product, (features, masks), fast_mode=True
    )


@pytest.mark.parametrize("max_displacement, dilation_patch", [(0, 1), (2, 1), (3, 2)])
@pytest.mark.parametrize("layout", ["contiguous", "channels_last"])
def test_dual_head_correlation_equals_composition(
    backend, max_displacement, dilation_patch, layout
):
    f1, f2 = make((2, 6, 7, 9), layout=layout, seed=1), make((2, 6, 7, 9), layout=layout, seed=2)
    m1, m2 = (
        make_masks((2, 2, 7, 9), layout=layout, seed=3),
        make_masks((2, 2, 7, 9), layout=layout, seed=4),
    )
    assert_matches_reference(
        flowdepth_ops.dual_head_correlation,
        reference.dual_head_correlation,
        (f1, m1, f2, m2),
        (max_displacement, dilation_patch),
    )


def test_dual_head_correlation_gradcheck_float64(backend):
    f1, f2 = (make((1, 3, 4, 5), dtype=torch.float64, seed=s, requires_grad=True) for s in (1, 2))
    m1, m2 = (
        make_masks((1, 2, 4, 5), dtype=torch.float64, seed=s, requires_grad=True) for s in (3, 4)
    )
    assert torch.autograd.gradcheck(
        lambda a, b, c, d: flowdepth_ops.dual_head_correlation(a, b, c, d, 1),
        (f1, m1, f2, m2),
        fast_mode=True,
    )


@pytest.mark.skipif(not CPP_BUILT, reason="flowdepth_ops._C is not built")
def test_cpp_dual_head_correlation_is_one_fused_op():
    """One kernel call: no dual_head_product, no separate correlation passes or multiply."""
    f1, f2 = make((1, 8, 6, 7), seed=1), make((1, 8, 6, 7), seed=2)
    m1, m2 = make_masks((1, 2, 6, 7), seed=3), make_masks((1, 2, 6, 7), seed=4)
    with use_backend("cpp"), torch.profiler.profile() as profile:
        flowdepth_ops.dual_head_correlation(f1, m1, f2, m2, 2)
    names = {event.name for event in profile.events()}
    assert "flowdepth_ops::dual_head_correlation_forward" in names
    assert not names & {
        "flowdepth_ops::dual_head_product_forward",
        "flowdepth_ops::correlation_forward",
        "aten::mul",
    }


@pytest.mark.skipif(not CPP_BUILT, reason="flowdepth_ops._C is not built")
@pytest.mark.parametrize("keep_feature_cost", [True, False])
def test_cpp_fused_op_gradcheck_with_and_without_saved_feature_cost(keep_feature_cost):
    f1, f2 = (make((1, 3, 4, 6), dtype=torch.float64, seed=s, requires_grad=True) for s in (1, 2))
    m1, m2 = (
        make_masks((1, 2, 4, 6), dtype=torch.float64, seed=s, requires_grad=True) for s in (3, 4)
    )

    def fused(a, b, c, d):
        out, feature_cost = torch.ops.flowdepth_ops.dual_head_correlation_forward(
            a, b, c, d, 1, 2, keep_feature_cost
        )
        assert feature_cost.numel() == (out.numel() if keep_feature_cost else 0)
        return out

    assert torch.autograd.gradcheck(fused, (f1, m1, f2, m2), fast_mode=True)
    out = fused(f1, m1, f2, m2)
    torch.testing.assert_close(out, reference.dual_head_correlation(f1, m1, f2, m2, 1, 2))


def fused_inputs():
    f1, f2 = (make((2, 3, 5, 7), seed=s, requires_grad=True) for s in (1, 2))
    m1, m2 = (make_masks((2, 2, 5, 7), seed=s, requires_grad=True) for s in (3, 4))
    return f1, m1, f2, m2


@pytest.mark.skipif(not CPP_BUILT, reason="flowdepth_ops._C is not built")
def test_cpp_fused_op_saves_the_feature_cost_by_rows():
    """The forward's second output is corr(f1, f2) with the D*D rows of each image row side by
    side in memory (a (B, H, D*D, W) block seen as (B, D*D, H, W)), as its fake says."""
    ops = torch.ops.flowdepth_ops
    f1, m1, f2, m2 = fused_inputs()
    out, feature_cost = ops.dual_head_correlation_forward(f1, m1, f2, m2, 2, 1, True)
    torch.testing.assert_close(feature_cost, ops.correlation_forward(f1, f2, 2, 1))
    assert feature_cost.shape == (2, 25, 5, 7)
    assert feature_cost.permute(0, 2, 1, 3).is_contiguous()
    torch.library.opcheck(ops.dual_head_correlation_forward, (f1, m1, f2, m2, 2, 1, True))


@pytest.mark.skipif(not CPP_BUILT, reason="flowdepth_ops._C is not built")
def test_cpp_fused_op_takes_no_gradient_for_the_saved_feature_cost():
    """The saved feature cost is not differentiable, so the backward runs without autograd first
    filling a cost volume of zeros as that output's gradient."""
    f1, m1, f2, m2 = fused_inputs()
    out, feature_cost = torch.ops.flowdepth_ops.dual_head_correlation_forward(
        f1, m1, f2, m2, 2, 1, True
    )
    assert out.requires_grad and not feature_cost.requires_grad
    grad = torch.randn_like(out)
    with torch.profiler.profile() as profile:
        out.backward(grad)
    ran = {event.name for event in profile.events()}
    assert "flowdepth_ops::dual_head_correlation_backward" in ran
    assert not ran & {"aten::zeros", "aten::zero_", "aten::fill_"}, ran
    expected = torch.autograd.grad(
        reference.dual_head_correlation(f1, m1, f2, m2, 2), (f1, m1, f2, m2), grad
    )
    for tensor, expected_grad in zip((f1, m1, f2, m2), expected, strict=True):
        torch.testing.assert_close(tensor.grad, expected_grad)


def test_no_mask_heads_give_a_zero_cost_volume_and_zero_gradients(backend):
    """With K = 0 heads the products have no channels: the cost volume is 0 everywhere, so no
    gradient reaches the features either."""
    f1, f2 = make((1, 3, 4, 5), seed=1), make((1, 3, 4, 5), seed=2)
    m1, m2 = torch.rand(1, 0, 4, 5), torch.rand(1, 0, 4, 5)
    assert_matches_reference(
        flowdepth_ops.dual_head_correlation,
        reference.dual_head_correlation,
        (f1, m1, f2, m2),
        (1, 1),
    )
    f1.requires_grad_(True)
    out = flowdepth_ops.dual_head_correlation(f1, m1, f2, m2, 1)
    (grad_f1,) = torch.autograd.grad(out, f1, torch.randn_like(out))
    assert torch.equal(out, torch.zeros_like(out))
    assert torch.equal(grad_f1, torch.zeros_like(grad_f1))


def test_warp_correlation_equals_composition(backend):
    f1, f2 = make((2, 4, 6, 8), seed=1), make((2, 4, 6, 8), seed=2)
    flow = make((2, 2, 6, 8), seed=3, scale=2.0)
    assert_matches_reference(
        flowdepth_ops.warp_correlation, reference.warp_correlation, (f1, f2, flow), (2, 1)
    )


def test_warp_correlation_gradcheck_float64(backend):
    f1, f2 = (make((1, 2, 4, 5), dtype=torch.float64, seed=s, requires_grad=True) for s in (1, 2))
    # fractional flow away from pixel boundaries, where the bilinear warp is differentiable
    flow = (
        torch.full((1, 2, 4, 5), 0.3, dtype=torch.float64)
        + make((1, 2, 4, 5), dtype=torch.float64, seed=3).round()
    )
    flow.requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda a, b, f: flowdepth_ops.warp_correlation(a, b, f, 1), (f1, f2, flow), fast_mode=True
    )


@pytest.mark.skipif(not CPP_BUILT, reason="flowdepth_ops._C is not built")
@pytest.mark.parametrize("keep_feature_cost", [True, False])
# channel counts around the kernels' blocks of 4 (partial blocks of 1-3), heads 1-3
@pytest.mark.parametrize("channels, heads", [(5, 2), (1, 1), (2, 3), (3, 2), (8, 1), (6, 3)])
def test_cpp_dual_head_backward_equals_weighted_correlation_backward(
    keep_feature_cost, channels, heads
):
    """The fused backward op equals two plain correlation backwards of the weighted gradient:
    (grad * mask cost) for the features, (grad * feature cost) for the masks."""
    ops = torch.ops.flowdepth_ops
    torch.manual_seed(11 + channels + 7 * heads)
    f1 = torch.randn(2, channels, 7, 19, dtype=torch.float64)
    f2 = torch.randn(2, channels, 7, 19, dtype=torch.float64)
    m1, m2 = (torch.rand(2, heads, 7, 19, dtype=torch.float64) for _ in range(2))
    grad = torch.randn(2, 25, 7, 19, dtype=torch.float64).transpose(2, 3).contiguous()
    grad = grad.transpose(2, 3)  # non-contiguous incoming gradient
    feature_cost = ops.correlation_forward(f1, f2, 2, 1)
    mask_cost = ops.correlation_forward(m1, m2, 2, 1)
    saved = feature_cost if keep_feature_cost else f1.new_empty(0)
    grads = ops.dual_head_correlation_backward(grad, f1, m1, f2, m2, saved, 2, 1)
    grad_f1, grad_f2 = ops.correlation_backward(grad * mask_cost, f1, f2, 2, 1)
    grad_m1, grad_m2 = ops.correlation_backward(grad * feature_cost, m1, m2, 2, 1)
    for got, expected in zip(grads, (grad_f1, grad_m1, grad_f2, grad_m2), strict=True):
        torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="feature_cost must be empty or have shape"):
        ops.dual_head_correlation_backward(grad, f1, m1, f2, m2, feature_cost[:, :3], 2, 1)


@pytest.mark.parametrize(
    "channels, heads, layout, max_displacement",
    [
        (3, 2, "contiguous", 1),
        (32, 2, "channels_last", 4),
        (196, 1, "strided", 2),
        (5, 3, "contiguous", 2),
    ],
)
def test_cpp_bfloat16_dual_head_ops_match_float32_reference(
    channels, heads, layout, max_displacement
):
    """bfloat16 features and masks on the C++ backend: float32 sums rounded once, forward and
    gradients (of the inputs' dtype). The reference computes in bfloat16 itself, with bfloat16
    running sums, and is no oracle for that."""
    if not CPP_BUILT:
        pytest.skip("flowdepth_ops._C is not built")
    low = dict(layout=layout, requires_grad=True, dtype=torch.bfloat16)
    f1, f2 = (
        make((2, channels, 6, 11), seed=channels, **low),
        make((2, channels, 6, 11), seed=1, **low),
    )
    m1 = make_masks((2, heads, 6, 11), seed=2, **low)
    m2 = make_masks((2, heads, 6, 11), seed=3, **low)
    inputs = (f1, m1, f2, m2)
    with use_backend("cpp"):
        cost = flowdepth_ops.dual_head_correlation(*inputs, max_displacement)
        product = flowdepth_ops.dual_head_product(f1, m1)
    wide = [t.detach().float().requires_grad_(True) for t in inputs]
    want_cost = reference.dual_head_correlation(*wide, max_displacement)
    want_product = reference.dual_head_product(wide[0], wide[1])
    assert cost.dtype == product.dtype == torch.bfloat16
    torch.testing.assert_close(product.float(), want_product, rtol=2**-8, atol=0)
    scale = want_cost.abs().max()
    torch.testing.assert_close(cost.float() / scale, want_cost / scale, **BFLOAT16_TOLERANCE)
    weight = make(cost.shape, seed=9).bfloat16()
    grads = torch.autograd.grad(cost, inputs, weight)
    wants = torch.autograd.grad(want_cost, wide, weight.float())
    for grad, want in zip(grads, wants, strict=True):
        assert grad.dtype == torch.bfloat16
        torch.testing.assert_close(
            grad.float() / want.abs().max(), want / want.abs().max(), **BFLOAT16_TOLERANCE
        )
