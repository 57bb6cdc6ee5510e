"""backward_warp / backward_warp_mask: backends vs reference and grid_sample, real flow data."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from ops_samples import (
    CPP_BUILT,
    ISA_ORDER,
    assert_matches_reference,
    expected_kernel_isa,
    make,
    ran_check_code,
    require_cpp,
    run_python,
    use_backend,
)

import flowdepth_ops
from flowdepth.data import flow_io, images
from flowdepth_ops import reference


def grid_sample_warp(x, flow, padding_mode="zeros"):
    """Independent oracle: grid_sample with a normalised grid (H, W > 1)."""
    _, _, h, w = x.shape
    ys, xs = torch.meshgrid(
        torch.arange(h, dtype=x.dtype), torch.arange(w, dtype=x.dtype), indexing="ij"
    )
    grid = torch.stack(
        (2 * (xs + flow[:, 0]) / (w - 1) - 1, 2 * (ys + flow[:, 1]) / (h - 1) - 1), dim=-1
    )
    return F.grid_sample(x, grid, mode="bilinear", padding_mode=padding_mode, align_corners=True)


@pytest.mark.parametrize("padding_mode", ["zeros", "border"])
@pytest.mark.parametrize(
    "shape, layout",
    [
        ((1, 1, 7, 9), "contiguous"),
        ((3, 3, 6, 11), "contiguous"),
        ((2, 32, 5, 7), "channels_last"),
        ((2, 4, 9, 5), "strided"),
        ((0, 3, 4, 5), "contiguous"),
        ((1, 3, 1, 6), "contiguous"),
        ((2, 2, 5, 1), "contiguous"),
        ((1, 0, 4, 5), "contiguous"),
        ((1, 3, 0, 5), "contiguous"),  # no pixels: an empty result, not an error
        ((2, 2, 4, 0), "channels_last"),
    ],
)
def test_matches_reference(backend, shape, layout, padding_mode):
    b, c, h, w = shape
    x = make(shape, layout=layout, seed=c)
    flow = make((b, 2, h, w), layout=layout, seed=c + 1, scale=3.0)  # many points fall outside
    assert_matches_reference(
        flowdepth_ops.backward_warp, reference.backward_warp, (x, flow), (padding_mode,)
    )


@pytest.mark.parametrize("padding_mode", ["zeros", "border"])
def test_equals_grid_sample(backend, padding_mode):
    x = make((2, 3, 8, 10), seed=3)
    flow = make((2, 2, 8, 10), seed=4, scale=2.5)
    torch.testing.assert_close(
        flowdepth_ops.backward_warp(x, flow, padding_mode),
        grid_sample_warp(x, flow, padding_mode),
        rtol=1e-5,
        atol=1e-5,
    )


def test_integer_flow_shifts_exactly(backend):
    x = torch.arange(20.0).view(1, 1, 4, 5)
    flow = torch.zeros(1, 2, 4, 5)
    flow[:, 0], flow[:, 1] = -1.0, 1.0  # sample (x - 1, y + 1)
    out = flowdepth_ops.backward_warp(x, flow)
    expected = torch.zeros(1, 1, 4, 5)
    expected[0, 0, :3, 1:] = x[0, 0, 1:, :4]
    torch.testing.assert_close(out, expected)


@pytest.mark.parametrize("padding_mode", ["zeros", "border"])
def test_gradcheck_float64(backend, padding_mode):
    x = make((2, 3, 5, 6), dtype=torch.float64, seed=1, requires_grad=True)
    # Fractional flows well away from pixel boundaries, where the warp is differentiable.
    flow = (
        torch.rand(2, 2, 5, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
        * 0.8
        + 0.1
    )
    flow = (
        flow + torch.randint(-2, 3, flow.shape, generator=torch.Generator().manual_seed(3))
    ).requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda a, f: flowdepth_ops.backward_warp(a, f, padding_mode), (x, flow), fast_mode=True
    )


def test_mask_matches_reference_and_bounds(backend):
    flow = make((2, 2, 6, 7), seed=9, scale=3.0)
    flow[0, 0, 0, 0] = float("nan")
    flow[0, :, 1, 1] = torch.tensor([5.0, 4.0])  # lands exactly on the last pixel (6, 5): inside
    flow[0, :, 1, 2] = torch.tensor([5.0, 0.0])  # x = 7 > W - 1: outside
    mask = flowdepth_ops.backward_warp_mask(flow)
    assert mask.shape == (2, 1, 6, 7) and mask.dtype == flow.dtype and not mask.requires_grad
    torch.testing.assert_close(mask, reference.backward_warp_mask(flow))
    assert mask[0, 0, 0, 0] == 0 and mask[0, 0, 1, 1] == 1 and mask[0, 0, 1, 2] == 0


@pytest.mark.parametrize("padding_mode", ["zeros", "border"])
def test_non_finite_flow_does_not_crash(backend, padding_mode):
    x = make((1, 2, 4, 5), requires_grad=True)
    flow = torch.zeros(1, 2, 4, 5)
    flow[0, 0, 1, 2] = float("nan")
    flow[0, 1, 2, 3] = float("inf")
    flow[0, 0, 3, 4] = 1e30
    flow.requires_grad_(True)
    out = flowdepth_ops.backward_warp(x, flow, padding_mode)
    out.sum().backward()
    assert out[0, :, 1, 2].isnan().all()
    assert torch.isfinite(out[0, :, 2, 3]).all() and torch.isfinite(out[0, :, 3, 4]).all()
    assert torch.isfinite(x.grad).all() and torch.isfinite(flow.grad).all()


# --- real data, read with the data package's (separately tested) readers ---


def read_flo(path: Path) -> torch.Tensor:
    """Middlebury .flo -> (1, 2, H, W) float32; unknown values (> 1e9) become NaN."""
    flow = torch.from_numpy(flow_io.read_flo(path)).permute(2, 0, 1).unsqueeze(0)
    return torch.where(flow.abs() > 1e9, torch.nan, flow)


def read_image(path: Path) -> torch.Tensor:
    """PNG/PPM frame -> (1, 3, H, W) float32 in [0, 1]."""
    return torch.from_numpy(images.read_image(path)).permute(2, 0, 1).unsqueeze(0).float() / 255.0


PAIRS = {
    "tiny_pair": (
        "tiny_pair/00001_img1.ppm",
        "tiny_pair/00001_img2.ppm",
        "tiny_pair/00001_flow.flo",
    ),
    "flyingchairs": (
        "flyingchairs/0000000-img0.ppm",
        "flyingchairs/0000000-img1.ppm",
        "flyingchairs/0000000-gt.flo",
    ),
    "middlebury_rubberwhale": (
        "middlebury_rubberwhale/frame10.png",
        "middlebury_rubberwhale/frame11.png",
        "middlebury_rubberwhale/flow10.flo",
    ),
}


@pytest.mark.parametrize("pair", sorted(PAIRS))
def test_real_flow_reconstructs_first_frame(backend, shared_data, pair):
    first, second, flow_file = (shared_data / name for name in PAIRS[pair])
    frame1, frame2, flow = read_image(first), read_image(second), read_flo(flow_file)
    assert frame1.shape[-2:] == flow.shape[-2:] == frame2.shape[-2:]
    known = torch.isfinite(flow).all(1, keepdim=True)
    flow = torch.where(known, flow, 0.0)
    warped = flowdepth_ops.backward_warp(frame2, flow)
    valid = known & (flowdepth_ops.backward_warp_mask(flow) > 0)
    error_warped = ((warped - frame1).abs() * valid).sum() / valid.sum()
    error_identity = ((frame2 - frame1).abs() * valid).sum() / valid.sum()
    assert error_warped <= 0.6 * error_identity, (pair, error_warped.item(), error_identity.item())
    torch.testing.assert_close(warped, grid_sample_warp(frame2, flow), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("padding_mode", ["zeros", "border"])
def test_gradients_over_several_channel_blocks(backend, padding_mode):
    """19 channels span several backward channel blocks (the last one partial): gradients match
    the reference and are bitwise identical with 1 and 2 threads."""
    x = make((2, 19, 9, 13), seed=5)
    flow = make((2, 2, 9, 13), seed=6, scale=3.0)
    assert_matches_reference(
        flowdepth_ops.backward_warp, reference.backward_warp, (x, flow), (padding_mode,)
    )
    flow[1, :, 4, 6] = float("nan")
    grad = make((2, 19, 9, 13), seed=7)
    threads = torch.get_num_threads()
    results = []
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            xg, fg = x.clone().requires_grad_(True), flow.clone().requires_grad_(True)
            out = flowdepth_ops.backward_warp(xg, fg, padding_mode)
            results.append((out, *torch.autograd.grad(out, (xg, fg), grad)))
    finally:
        torch.set_num_threads(threads)
    for single, double in zip(*results, strict=True):
        torch.testing.assert_close(single, double, rtol=0, atol=0, equal_nan=True)


def test_cpp_point_exactly_one_pixel_outside_reads_no_tap():
    """The C++ kernel's documented choice at the -1 tie: a sample point at x = -1 (or y = -1)
    touches no pixel, so a NaN in the nearest column / row does not reach it (zeros padding).
    The grid_sample reference decides this tie by the rounding of its normalised grid."""
    if not CPP_BUILT:
        pytest.skip("flowdepth_ops._C is not built")
    x = torch.ones(1, 1, 4, 5)
    x[0, 0, :, 0] = float("nan")  # first column
    x[0, 0, 0, 1:] = float("nan")  # first row (off the first column)
    flow = torch.zeros(1, 2, 4, 5)
    flow[0, 0, 2, 1] = -2.0  # (y, x) = (2, 1) samples x = -1
    flow[0, 1, 1, 3] = -2.0  # (1, 3) samples y = -1
    with use_backend("cpp"):
        out = flowdepth_ops.backward_warp(x, flow, "zeros")
    assert out[0, 0, 2, 1].item() == 0.0 and out[0, 0, 1, 3].item() == 0.0
    assert out[0, 0, 2, 2].item() == 1.0  # an ordinary inside point next to them


@pytest.mark.parametrize("padding_mode", ["zeros", "border"])
def test_cpp_backward_computes_only_the_gradients_asked_for(padding_mode):
    """An image warped by a trained flow needs no grad_x, a warp by a detached flow no
    grad_flow: the C++ backward returns that gradient empty, the other one bitwise equal to
    the one both-gradient call gives (19 channels: several channel blocks)."""
    require_cpp()
    ops = torch.ops.flowdepth_ops
    x, flow = make((2, 19, 7, 9), seed=8), make((2, 2, 7, 9), seed=9, scale=3.0)
    grad = make((2, 19, 7, 9), seed=10)
    both = ops.backward_warp_backward(grad, x, flow, padding_mode, [True, True])
    only_x = ops.backward_warp_backward(grad, x, flow, padding_mode, [True, False])
    only_flow = ops.backward_warp_backward(grad, x, flow, padding_mode, [False, True])
    assert torch.equal(only_x[0], both[0]) and only_x[1].numel() == 0
    assert torch.equal(only_flow[1], both[1]) and only_flow[0].numel() == 0
    with use_backend("cpp"):
        image = x.requires_grad_(False)
        trained = flow.clone().requires_grad_(True)
        (grad * flowdepth_ops.backward_warp(image, trained, padding_mode)).sum().backward()
    assert torch.equal(trained.grad, both[1])


def bits(tensor: torch.Tensor) -> torch.Tensor:
    """The tensor's bytes, every NaN made the same NaN (kernels may differ in a NaN's sign)."""
    canonical = torch.where(tensor.isnan(), torch.full_like(tensor, float("nan")), tensor)
    return canonical.contiguous().view(torch.uint8)


def warp_with_nonfinite_inputs(shape, dtype, seed):
    """x, flow and grad of ``shape`` with about 5 % NaN and Inf among x and the flow."""
    b, _, h, w = shape
    x = make(shape, dtype=torch.float64, seed=seed)
    flow = make((b, 2, h, w), dtype=torch.float64, seed=seed + 1, scale=3.0)
    pick = torch.rand(b, 2, h, w, generator=torch.Generator().manual_seed(seed + 2))
    flow[pick < 0.03] = float("nan")
    flow[(pick > 0.97) & (pick < 0.985)] = float("inf")
    flow[pick > 0.985] = -float("inf")
    x[torch.rand(shape, generator=torch.Generator().manual_seed(seed + 3)) < 0.02] = float("inf")
    x[0, 0, 0, 0] = float("nan")
    grad = make(shape, dtype=torch.float64, seed=seed + 4)
    flow_dtype = torch.float32 if dtype == torch.bfloat16 else dtype
    return x.to(dtype), flow.to(flow_dtype), grad.to(dtype)


@pytest.mark.parametrize("isa", ISA_ORDER)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16], ids=str)
def test_cpp_grouped_and_planar_warp_kernels_give_the_same_bits(isa, dtype, monkeypatch):
    """The C++ warp runs grouped kernels (each block of 8 channels interleaved pixel by pixel)
    from 8 channels up and planar ones below; FLOWDEPTH_OPS_WARP_LAYOUT forces either. Both do
    the same arithmetic in the same order, so the forward and each gradient agree bit for bit:
    whole and partial channel blocks, widths with and without a remainder of 8 columns, one
    row or column, NaN and Inf in the image and the flow, both paddings, 1 and 2 threads, and
    every kernel build."""
    require_cpp()
    ops = torch.ops.flowdepth_ops
    monkeypatch.setenv("FLOWDEPTH_OPS_CPU_ISA", isa)
    shapes = [(2, 8, 6, 16), (1, 19, 7, 37), (2, 3, 5, 9), (1, 16, 1, 24), (1, 9, 10, 1)]
    threads = torch.get_num_threads()
    try:
        for index, shape in enumerate(shapes):
            x, flow, grad = warp_with_nonfinite_inputs(shape, dtype, seed=20 + 5 * index)
            for padding_mode in ("zeros", "border"):
                results = {}
                for layout in ("planes", "grouped"):
                    monkeypatch.setenv("FLOWDEPTH_OPS_WARP_LAYOUT", layout)
                    for n in (1, 2):
                        torch.set_num_threads(n)
                        out = ops.backward_warp_forward(x, flow, padding_mode)
                        grads = ops.backward_warp_backward(
                            grad, x, flow, padding_mode, [True, True]
                        )
                        results[layout, n] = [out, *grads]
                first = results["planes", 1]
                for key, got in results.items():
                    for want, value in zip(first, got, strict=True):
                        assert torch.equal(bits(value), bits(want)), (shape, padding_mode, key)
    finally:
        torch.set_num_threads(threads)


@pytest.mark.parametrize("isa", ISA_ORDER)
def test_every_warp_kernel_build_matches_reference(isa):
    """FLOWDEPTH_OPS_CPU_ISA caps the backward-warp kernel build (portable / AVX2 / AVX-512)
    as it does the correlation's: each matches the reference in float32 and float64, zeros and
    border padding, at odd widths with flows that leave the image, for the forward and each
    half of the backward, and a bfloat16 image at float32 points gives the float32 result
    rounded once; the extension reports the build that ran (the requested one, or the widest
    this CPU has)."""
    require_cpp()
    expected = expected_kernel_isa(isa)
    done = run_python(
        "        import torch, flowdepth_ops\n        from flowdepth_ops import reference\n"
        + textwrap.indent(ran_check_code(expected), " " * 8)
        + """
        torch.manual_seed(0)
        for dtype, tol in [(torch.float32, 1e-5), (torch.float64, 1e-12)]:
            for shape in [(2, 5, 7, 21), (1, 11, 9, 37)]:
                for mode in ("zeros", "border"):
                    x = torch.randn(*shape, dtype=dtype, requires_grad=True)
                    flow = (4 * torch.randn(shape[0], 2, *shape[2:], dtype=dtype)).requires_grad_()
                    out = flowdepth_ops.backward_warp(x, flow, mode)
                    ran()
                    want = reference.backward_warp(x, flow, mode)
                    torch.testing.assert_close(out, want, rtol=tol, atol=tol)
                    weight = torch.randn_like(out)
                    for inputs in [(x, flow), (x,), (flow,)]:
                        grads = torch.autograd.grad(out, inputs, weight, retain_graph=True)
                        ran()
                        wants = torch.autograd.grad(want, inputs, weight, retain_graph=True)
                        for g, w in zip(grads, wants):
                            torch.testing.assert_close(g, w, rtol=tol, atol=tol)
        for shape in [(2, 5, 7, 21), (1, 11, 9, 37)]:
            for mode in ("zeros", "border"):
                x = torch.randn(*shape).bfloat16()
                flow = 4 * torch.randn(shape[0], 2, *shape[2:])
                out = flowdepth_ops.backward_warp(x, flow, mode)
                ran()
                # float32 sample points, weights and sums: the float32 kernel's value, rounded once
                assert torch.equal(out, flowdepth_ops.backward_warp(x.float(), flow, mode).bfloat16())
        print("ok")
        """,
        env={"FLOWDEPTH_OPS_CPU_ISA": isa},
    )
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr[-2000:]


@pytest.mark.parametrize("padding_mode", ["zeros", "border"])
@pytest.mark.parametrize(
    "shape, layout",
    [
        ((2, 3, 6, 11), "contiguous"),
        ((2, 9, 5, 7), "channels_last"),
        ((2, 4, 9, 5), "strided"),
        ((0, 3, 4, 5), "contiguous"),
    ],
)
def test_bfloat16_image_at_float32_points_matches_reference(backend, shape, layout, padding_mode):
    """A bfloat16 x with a float32 flow (what a network under autocast hands the warp): the
    float32 warp of the same values rounded once, and gradients of the inputs' dtypes."""
    b, c, h, w = shape
    x = make(shape, layout=layout, seed=c + 3).bfloat16().requires_grad_(True)
    flow = make((b, 2, h, w), layout=layout, seed=c + 4, scale=3.0).requires_grad_(True)
    with use_backend(backend):
        out = flowdepth_ops.backward_warp(x, flow, padding_mode)
    assert out.dtype == torch.bfloat16 and out.shape == x.shape
    x32 = x.detach().float().requires_grad_(True)
    flow32 = flow.detach().clone().requires_grad_(True)
    want = reference.backward_warp(x32, flow32, padding_mode)
    # one bfloat16 rounding of values that agree to float32 round-off
    torch.testing.assert_close(out.float(), want, rtol=2**-8, atol=1e-6)
    weight = make(out.shape, seed=c + 5)
    grads = torch.autograd.grad(out, (x, flow), weight.bfloat16())
    wants = torch.autograd.grad(want, (x32, flow32), weight.bfloat16().float())
    assert grads[0].dtype == torch.bfloat16 and grads[1].dtype == torch.float32
    torch.testing.assert_close(grads[0].float(), wants[0], rtol=2**-8, atol=1e-5)
    # grad_flow reads the bfloat16 output's gradient: float32 sums of the same products
    torch.testing.assert_close(grads[1], wants[1], rtol=1e-4, atol=1e-4)


def test_mixed_dtypes_other_than_a_float32_flow_raise():
    x, flow = make((1, 2, 3, 4)), make((1, 2, 3, 4), seed=1)
    with pytest.raises(TypeError, match="flow must have the dtype of x"):
        flowdepth_ops.backward_warp(x, flow.bfloat16())  # a float32 image, a bfloat16 flow
    with pytest.raises(TypeError, match="flow must have the dtype of x"):
        flowdepth_ops.backward_warp(x.bfloat16(), flow.double())
