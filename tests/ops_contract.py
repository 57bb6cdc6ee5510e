"""The cases every backend of flowdepth_ops must pass, written once (torchvision's
``RoIOpTester`` style).

A test module subclasses ``OpContract`` per backend, naming the backend (``backend_name``) and
the device its tensors live on. Each case calls the public ops with ``FLOWDEPTH_OPS_BACKEND``
forced through ``monkeypatch.setenv``, so a backend that cannot take a case fails it instead of
falling back, and compares values and gradients with ``flowdepth_ops.reference``. Sizes are tiny
(odd, with reaches beyond the image, batch 0, size-one dimensions): the Triton interpreter takes
a fraction of a second per launch.
"""

from __future__ import annotations

import pytest
import torch

import flowdepth_ops
from flowdepth_ops import _dispatch, reference

# (B, C, H, W, max_displacement, dilation_patch): odd sizes; a reach larger than the image so
# whole displacement planes are masked; max_displacement 0 (the F2D form).
CORRELATION_CASES = [
    (2, 3, 5, 7, 0, 1),
    (1, 3, 6, 9, 4, 1),
    (1, 2, 7, 5, 2, 2),
    (1, 2, 3, 4, 4, 2),
]
PADDING_MODES = ["zeros", "border"]


def assert_same_values_and_gradients(fast_fn, reference_fn, inputs, atol=1e-5, rtol=1e-4):
    """Forward of both functions and the gradients of one random cotangent must agree."""
    fast = fast_fn(*inputs)
    expected = reference_fn(*inputs)
    assert fast.shape == expected.shape and fast.dtype == expected.dtype
    torch.testing.assert_close(fast, expected, atol=atol, rtol=rtol)
    differentiable = [t for t in inputs if isinstance(t, torch.Tensor) and t.requires_grad]
    if not differentiable or not expected.requires_grad:
        return
    cotangent = torch.randn_like(expected)
    fast_grads = torch.autograd.grad(fast, differentiable, cotangent)
    expected_grads = torch.autograd.grad(expected, differentiable, cotangent)
    for got, want in zip(fast_grads, expected_grads, strict=True):
        torch.testing.assert_close(got, want, atol=atol, rtol=rtol)


class OpContract:
    """Values, gradients, layouts and edge cases of every public op on one backend."""

    backend_name: str = ""
    device: str = "cpu"

    @pytest.fixture(autouse=True)
    def _force_backend(self, monkeypatch):
        monkeypatch.setenv(_dispatch.ENV_VAR, self.backend_name)

    def randn(self, *shape, dtype=torch.float32, scale=1.0):
        """A leaf (B, C, H, W) tensor on the backend's device that requires grad."""
        return (torch.randn(*shape, dtype=dtype) * scale).to(self.device).requires_grad_()

    def rand(self, *shape):
        """Masks in [0, 1) on the backend's device that require grad."""
        return torch.rand(*shape, device=self.device, requires_grad=True)

    # ---- correlation --------------------------------------------------------------------

    @pytest.mark.parametrize("case", CORRELATION_CASES, ids=str)
    def test_correlation_matches_reference(self, case):
        torch.manual_seed(0)
        batch, channels, height, width, displacement, dilation = case
        f1 = self.randn(batch, channels, height, width)
        f2 = self.randn(batch, channels, height, width)
        assert_same_values_and_gradients(
            flowdepth_ops.correlation, reference.correlation, (f1, f2, displacement, dilation)
        )

    def test_correlation_non_contiguous_float64(self):
        torch.manual_seed(1)
        f1 = torch.randn(1, 5, 4, 3, dtype=torch.float64).permute(0, 3, 2, 1)  # (1, 3, 4, 5)
        f2 = torch.randn(1, 3, 4, 5, dtype=torch.float64).to(memory_format=torch.channels_last)
        f1, f2 = (t.to(self.device).requires_grad_() for t in (f1, f2))
        assert not f1.is_contiguous() and not f2.is_contiguous()
        assert_same_values_and_gradients(
            flowdepth_ops.correlation,
            reference.correlation,
            (f1, f2, 1, 1),
            atol=1e-12,
            rtol=1e-10,
        )

    def test_correlation_empty_inputs(self):
        empty_batch = torch.randn(0, 3, 4, 5, device=self.device)
        assert flowdepth_ops.correlation(empty_batch, empty_batch, 2).shape == (0, 25, 4, 5)
        no_channels = torch.randn(2, 0, 4, 5, device=self.device)
        out = flowdepth_ops.correlation(no_channels, no_channels, 1)
        torch.testing.assert_close(out, reference.correlation(no_channels, no_channels, 1))

    def test_every_op_accepts_batch_zero(self):
        f, m, flow = (
            torch.randn(0, c, 3, 4, device=self.device, requires_grad=True) for c in (3, 2, 2)
        )
        outputs = [
            flowdepth_ops.correlation(f, f, 1),
            flowdepth_ops.dual_head_correlation(f, m, f, m, 1),
            flowdepth_ops.backward_warp(f, flow),
            flowdepth_ops.dual_head_product(f, m),
        ]
        shapes = [(0, 9, 3, 4), (0, 9, 3, 4), (0, 3, 3, 4), (0, 6, 3, 4)]
        assert [tuple(o.shape) for o in outputs] == shapes
        assert flowdepth_ops.backward_warp_mask(flow).shape == (0, 1, 3, 4)
        grads = torch.autograd.grad(sum(o.sum() for o in outputs), (f, m, flow))
        assert [tuple(g.shape) for g in grads] == [(0, 3, 3, 4), (0, 2, 3, 4), (0, 2, 3, 4)]

    # ---- dual head ----------------------------------------------------------------------

    @pytest.mark.parametrize("case", [(2, 3, 5, 6, 1, 1), (1, 4, 5, 7, 2, 2)], ids=str)
    def test_dual_head_correlation_matches_composition(self, case):
        torch.manual_seed(2)
        batch, channels, height, width, displacement, dilation = case
        f1, f2 = (
            self.randn(batch, channels, height, width),
            self.randn(batch, channels, height, width),
        )
        m1, m2 = self.rand(batch, 2, height, width), self.rand(batch, 2, height, width)
        assert_same_values_and_gradients(
            flowdepth_ops.dual_head_correlation,
            reference.dual_head_correlation,
            (f1, m1, f2, m2, displacement, dilation),
        )

    def test_dual_head_product_matches_reference(self):
        torch.manual_seed(3)
        features = torch.randn(2, 5, 7, 3, device=self.device).transpose(2, 3).requires_grad_()
        masks = self.rand(2, 3, 3, 7)  # K = 3 heads
        assert_same_values_and_gradients(
            flowdepth_ops.dual_head_product, reference.dual_head_product, (features, masks)
        )

    # ---- backward warp ------------------------------------------------------------------

    @pytest.mark.parametrize("padding_mode", PADDING_MODES)
    def test_backward_warp_matches_reference(self, padding_mode):
        torch.manual_seed(4)
        x = self.randn(2, 3, 5, 7)
        flow = self.randn(2, 2, 5, 7, scale=3.0)  # a good share of samples leaves the image
        assert_same_values_and_gradients(
            flowdepth_ops.backward_warp, reference.backward_warp, (x, flow, padding_mode)
        )

    @pytest.mark.parametrize("padding_mode", PADDING_MODES)
    def test_backward_warp_float64_gradcheck(self, padding_mode):
        """float64 end to end (float64 accumulation) and the gradient against finite
        differences."""
        torch.manual_seed(14)
        x = torch.randn(1, 2, 3, 4, dtype=torch.float64, device=self.device, requires_grad=True)
        # Non-integer sample points away from the border, where the bilinear map is smooth.
        offsets = torch.rand(1, 2, 3, 4, dtype=torch.float64) * 0.8 + 0.1
        signs = torch.tensor([1.0, -1.0], dtype=torch.float64).view(1, 2, 1, 1)
        shift = torch.tensor([-1.0, 1.0], dtype=torch.float64).view(1, 2, 1, 1)
        flow = (offsets * signs + shift).to(self.device).requires_grad_()
        inputs = (x, flow, padding_mode)
        assert torch.autograd.gradcheck(flowdepth_ops.backward_warp, inputs, fast_mode=True)
        assert_same_values_and_gradients(
            flowdepth_ops.backward_warp, reference.backward_warp, inputs, atol=1e-12, rtol=1e-10
        )

    def test_backward_warp_many_targets_per_source(self):
        """Flow that contracts the image onto a few pixels: long, uneven per-source lists."""
        torch.manual_seed(5)
        height, width = 6, 8
        ys, xs = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
        towards_centre = torch.stack((3.3 - xs, 2.6 - ys)).float() * 0.9
        flow = towards_centre + 0.2 * torch.randn(2, 2, height, width)
        flow = flow.to(self.device).requires_grad_()
        x = self.randn(2, 4, height, width)
        assert_same_values_and_gradients(
            flowdepth_ops.backward_warp, reference.backward_warp, (x, flow)
        )

    def test_backward_warp_border_piles_every_sample_on_one_pixel(self):
        """Border padding with a flow far out of the image sends every sample to a corner
        pixel (early training does this): one source pixel receives all H*W targets."""
        torch.manual_seed(9)
        height, width = 9, 11
        flow = torch.full((1, 2, height, width), -50.0) + 0.3 * torch.rand(1, 2, height, width)
        flow[:, :, :2] = torch.rand(1, 2, 2, width) * 3  # a few ordinary samples too
        flow = flow.to(self.device).requires_grad_()
        x = self.randn(1, 3, height, width)
        assert_same_values_and_gradients(
            flowdepth_ops.backward_warp, reference.backward_warp, (x, flow, "border")
        )

    @pytest.mark.parametrize("padding_mode", PADDING_MODES)
    def test_backward_warp_nan_flow_is_nan_like_the_reference(self, padding_mode):
        """A NaN flow makes its pixel's warp NaN (a diverging run stays visible), reads and
        receives nothing (no image gradient from it) and gets a zero flow gradient; an
        infinite flow is clamped to the border or reads zeros, as in grid_sample."""
        torch.manual_seed(15)
        flow = torch.randn(1, 2, 5, 6) * 2
        flow[0, 0, 1, 2] = flow[0, 1, 3, 4] = float("nan")
        flow[0, 0, 2, 5], flow[0, 1, 4, 0] = float("inf"), float("-inf")
        flow = flow.to(self.device).requires_grad_()
        x = self.randn(1, 3, 5, 6)
        fast = flowdepth_ops.backward_warp(x, flow, padding_mode)
        expected = reference.backward_warp(x, flow, padding_mode)
        assert fast[0, :, 1, 2].isnan().all() and fast[0, :, 3, 4].isnan().all()
        torch.testing.assert_close(fast, expected, equal_nan=True)
        cotangent = torch.randn_like(expected)
        fast_grads = torch.autograd.grad(fast, (x, flow), cotangent)
        expected_grads = torch.autograd.grad(expected, (x, flow), cotangent)
        for got, want in zip(fast_grads, expected_grads, strict=True):
            torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(
            flowdepth_ops.backward_warp_mask(flow), reference.backward_warp_mask(flow.detach())
        )

    @pytest.mark.parametrize("shape", [(1, 2, 1, 6), (1, 2, 4, 1)], ids=str)
    @pytest.mark.parametrize("padding_mode", PADDING_MODES)
    def test_backward_warp_size_one_dimension(self, shape, padding_mode):
        torch.manual_seed(6)
        x, flow = self.randn(*shape), self.randn(shape[0], 2, *shape[2:])
        assert_same_values_and_gradients(
            flowdepth_ops.backward_warp, reference.backward_warp, (x, flow, padding_mode)
        )

    @pytest.mark.parametrize("needed", ["x", "flow"])
    def test_backward_warp_gradient_of_one_input(self, needed):
        """An image warped by a trained flow (or a warp by a detached flow): the one gradient
        asked for matches the reference and equals, bit for bit, the one a call that wants
        both gradients gives (backends skip the other pass)."""
        torch.manual_seed(7)
        x, flow = self.randn(1, 3, 5, 6), self.randn(1, 2, 5, 6, scale=2.0)
        inputs = (x, flow.detach()) if needed == "x" else (x.detach(), flow)
        assert_same_values_and_gradients(
            flowdepth_ops.backward_warp, reference.backward_warp, inputs
        )
        cotangent = torch.randn(1, 3, 5, 6, device=self.device)
        leaf = x if needed == "x" else flow
        (alone,) = torch.autograd.grad(flowdepth_ops.backward_warp(*inputs), leaf, cotangent)
        both = torch.autograd.grad(flowdepth_ops.backward_warp(x, flow), (x, flow), cotangent)
        assert torch.equal(alone, both[0] if needed == "x" else both[1])

    def test_backward_warp_grad_is_reproducible(self):
        torch.manual_seed(8)
        x, flow = self.randn(1, 3, 5, 6), self.randn(1, 2, 5, 6, scale=2.0)
        cotangent = torch.randn(1, 3, 5, 6, device=self.device)
        first = torch.autograd.grad(flowdepth_ops.backward_warp(x, flow), (x, flow), cotangent)
        second = torch.autograd.grad(flowdepth_ops.backward_warp(x, flow), (x, flow), cotangent)
        for a, b in zip(first, second, strict=True):
            assert torch.equal(a, b)

    def test_backward_warp_mask_matches_reference_on_the_border(self):
        height, width = 4, 5
        ys, xs = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
        # Samples exactly on the first/last pixel centre (inside) and a hair beyond (outside).
        to_left_edge = torch.stack((-xs.float(), torch.zeros(height, width)))
        to_bottom_edge = torch.stack((torch.zeros(height, width), (height - 1 - ys).float()))
        beyond = to_left_edge - 1e-3
        flow = torch.stack(
            (to_left_edge, to_bottom_edge, beyond, 4 * torch.randn(2, height, width))
        ).to(self.device)
        mask = flowdepth_ops.backward_warp_mask(flow)
        torch.testing.assert_close(mask, reference.backward_warp_mask(flow), atol=0, rtol=0)
        assert mask[0].all() and mask[1].all() and not mask[2].any()

    def test_backward_warp_mask_is_not_differentiable(self):
        assert not flowdepth_ops.backward_warp_mask(self.randn(1, 2, 3, 4)).requires_grad

    def test_warp_correlation_matches_reference(self):
        torch.manual_seed(13)
        f1, f2 = self.randn(1, 3, 4, 6), self.randn(1, 3, 4, 6)
        flow = self.randn(1, 2, 4, 6, scale=2.0)
        assert_same_values_and_gradients(
            flowdepth_ops.warp_correlation, reference.warp_correlation, (f1, f2, flow, 1, 1)
        )

    # ---- tracing ------------------------------------------------------------------------

    def test_compile_fullgraph_forward_and_backward(self):
        """The public ops trace with fullgraph=True (aot_eager: no C++ compiler needed)."""
        torch.manual_seed(9)
        inputs = tuple(self.randn(1, 2, 4, 5) for _ in range(4))  # f1, f2, masks, flow

        def head(ops, a, b, m, flow):
            warped = ops.backward_warp(b, flow) * ops.backward_warp_mask(flow)
            cost = ops.correlation(a, warped, 1) + ops.dual_head_correlation(a, m, warped, m, 1)
            return cost.sum() + ops.dual_head_product(a, m).square().sum()

        compiled = torch.compile(
            lambda *t: head(flowdepth_ops, *t), fullgraph=True, backend="aot_eager"
        )
        got, want = compiled(*inputs), head(reference, *inputs)
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
        got_grads = torch.autograd.grad(got, inputs)
        for g, w in zip(got_grads, torch.autograd.grad(want, inputs), strict=True):
            torch.testing.assert_close(g, w, atol=1e-5, rtol=1e-4)
