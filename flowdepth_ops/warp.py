"""``backward_warp`` and ``backward_warp_mask``: bilinear warping by a flow field."""

from __future__ import annotations

import torch

from . import _checks, _dispatch, _extension, reference
from ._autocast import LOW_PRECISION, autocast_policy
from ._autograd import check_fake_4d, register_autograd
from .correlation import _correlation_cpp, check_correlation_args

PADDING_MODES = ("zeros", "border")


def check_flow(flow: torch.Tensor) -> None:
    _checks.check_tensor(flow, "flow", layout="(B, 2, H, W)")
    if flow.shape[1] != 2:
        raise ValueError(f"flow must have 2 channels (u, v), got shape {tuple(flow.shape)}")


def sampled_at_float32_points(x: torch.Tensor, flow: torch.Tensor) -> bool:
    """A float16 / bfloat16 ``x`` with a float32 ``flow``: the one mix of dtypes the warps take."""
    return x.dtype in LOW_PRECISION and flow.dtype == torch.float32


def mixed_on_another_backend(op: str, impl, x: torch.Tensor, flow: torch.Tensor) -> bool:
    """A low-precision ``x`` with a float32 flow, on a backend other than C++: it runs on float32
    copies and rounds the result once, which is what the C++ kernels do in one pass."""
    return sampled_at_float32_points(x, flow) and impl is not _dispatch.CPP.implementation(op)


def check_warp_args(x: torch.Tensor, flow: torch.Tensor, padding_mode: str) -> None:
    _checks.check_tensor(x, "x")
    check_flow(flow)
    if sampled_at_float32_points(x, flow):
        _checks.check_same_device(flow, "flow", x, "x")
    else:
        _checks.check_like(flow, "flow", x, "x")
    _checks.check_batch_and_space(flow, "flow", x, "x")
    if not isinstance(padding_mode, str):
        raise TypeError(f"padding_mode must be a str, got {type(padding_mode).__name__}")
    if padding_mode not in PADDING_MODES:
        raise ValueError(f"padding_mode must be one of {PADDING_MODES}, got {padding_mode!r}")


@autocast_policy(flows=("flow",))
def backward_warp(x: torch.Tensor, flow: torch.Tensor, padding_mode: str = "zeros") -> torch.Tensor:
    """Bilinear backward warp: ``out[b, c, y, x] = x[b, c](x + u, y + v)``.

    Pixel centres sit at integer coordinates, so the values equal
    ``grid_sample(x, grid, mode="bilinear", align_corners=True)`` with the grid built from
    ``flow``. A NaN sample point gives a NaN output pixel (no gradient flows through it).
    Differentiable in ``x`` and ``flow``.

    Args:
        x: (B, C, H, W) float image or features to sample.
        flow: (B, 2, H, W) displacement in pixels, channel 0 = u (along W), 1 = v (along H);
            same dtype and device as ``x``, or float32 for a float16 / bfloat16 ``x``: then
            the sample points, weights and sums are float32 and each output is rounded once
            (a 100-pixel flow in bfloat16 is rounded to 0.5 px). On the C++ backend a
            bfloat16 ``x`` is always sampled so, also with a bfloat16 flow.
        padding_mode: ``"zeros"`` (outside pixels are 0) or ``"border"`` (clamped into the image).

    Returns:
        (B, C, H, W), dtype of ``x``.

    Example:
        >>> import torch, flowdepth_ops
        >>> x = torch.arange(6.0).view(1, 1, 2, 3)
        >>> flow = torch.zeros(1, 2, 2, 3); flow[:, 0] = 1.0  # sample one pixel to the right
        >>> flowdepth_ops.backward_warp(x, flow)[0, 0].tolist()
        [[1.0, 2.0, 0.0], [4.0, 5.0, 0.0]]
    """
    check_warp_args(x, flow, padding_mode)
    impl = _dispatch.select("backward_warp", x, flow)
    if mixed_on_another_backend("backward_warp", impl, x, flow):
        return impl(x.float(), flow, padding_mode).to(x.dtype)
    return impl(x, flow, padding_mode)


@autocast_policy(flows=("flow",))
def backward_warp_mask(flow: torch.Tensor) -> torch.Tensor:
    """Validity of each backward-warp sample (what PWC-Net multiplies warped features by).

    Args:
        flow: (B, 2, H, W) float displacement in pixels.

    Returns:
        (B, 1, H, W) of flow's dtype, not differentiable: 1 where ``0 <= x + u <= W - 1`` and
        ``0 <= y + v <= H - 1``, else 0 (also 0 for a NaN sample point).
    """
    check_flow(flow)
    impl = _dispatch.select("backward_warp_mask", flow)
    return impl(flow)


@autocast_policy(flows=("flow",))
def warp_correlation(
    f1: torch.Tensor,
    f2: torch.Tensor,
    flow: torch.Tensor,
    max_displacement: int = 4,
    dilation_patch: int = 1,
) -> torch.Tensor:
    """``correlation(f1, backward_warp(f2, flow))`` (zeros padding): PWC-Net's warped cost volume.

    Composed from the two ops for now (the warped f2 is materialised).

    Args:
        f1, f2: (B, C, H, W) float features; flow: (B, 2, H, W) in pixels; one dtype and device
            (or a float32 flow with float16 / bfloat16 features, as in :func:`backward_warp`).
        max_displacement, dilation_patch: as in :func:`flowdepth_ops.correlation`.

    Returns:
        (B, D*D, H, W), D = 2*max_displacement + 1.
    """
    check_correlation_args(f1, f2, max_displacement, dilation_patch)
    check_warp_args(f2, flow, "zeros")
    impl = _dispatch.select("warp_correlation", f1, f2, flow)
    if mixed_on_another_backend("warp_correlation", impl, f2, flow):
        return impl(f1.float(), f2.float(), flow, max_displacement, dilation_patch).to(f1.dtype)
    return impl(f1, f2, flow, max_displacement, dilation_patch)


def _warp_correlation_cpp(f1, f2, flow, max_displacement=4, dilation_patch=1):
    return _correlation_cpp(f1, _backward_warp_cpp(f2, flow), max_displacement, dilation_patch)


def _backward_warp_cpp(
    x: torch.Tensor, flow: torch.Tensor, padding_mode: str = "zeros"
) -> torch.Tensor:
    return torch.ops.flowdepth_ops.backward_warp_forward(x, flow, padding_mode)


def _backward_warp_mask_cpp(flow: torch.Tensor) -> torch.Tensor:
    return torch.ops.flowdepth_ops.backward_warp_mask(flow.detach())


def _register_cpp_op() -> None:
    @torch.library.register_fake("flowdepth_ops::backward_warp_forward")
    def _(x, flow, padding_mode):
        check_fake_4d(x=x, flow=flow)
        torch._check(flow.shape[1] == 2, lambda: "flow must have 2 channels")
        return x.new_empty(x.shape)

    @torch.library.register_fake("flowdepth_ops::backward_warp_backward")
    def _(grad_output, x, flow, padding_mode, needs):
        check_fake_4d(grad_output=grad_output, x=x, flow=flow)
        return tuple(
            t.new_empty(t.shape if need else (0,)) for t, need in zip((x, flow), needs, strict=True)
        )

    @torch.library.register_fake("flowdepth_ops::backward_warp_mask")
    def _(flow):
        check_fake_4d(flow=flow)
        return flow.new_empty((flow.shape[0], 1, flow.shape[2], flow.shape[3]))

    def backward(grad, tensors, args, needs):
        # one pass computes what `needs` asks for (grad_x is a scatter, grad_flow its gather)
        return torch.ops.flowdepth_ops.backward_warp_backward(grad, *tensors, *args, list(needs))

    register_autograd("flowdepth_ops::backward_warp_forward", backward, num_tensors=2)
    # bfloat16 images are sampled at float32 points (backward_warp.cpp)
    _dispatch.CPP.register(
        "backward_warp", _backward_warp_cpp, _dispatch.CPP_DTYPES | {torch.bfloat16}
    )
    _dispatch.CPP.register("backward_warp_mask", _backward_warp_mask_cpp, _dispatch.CPP_DTYPES)
    _dispatch.CPP.register(
        "warp_correlation", _warp_correlation_cpp, _dispatch.CPP_DTYPES | {torch.bfloat16}
    )


_dispatch.REFERENCE.register("backward_warp", reference.backward_warp)
_dispatch.REFERENCE.register("backward_warp_mask", reference.backward_warp_mask)
_dispatch.REFERENCE.register("warp_correlation", reference.warp_correlation)
if _extension.LOADED:
    _register_cpp_op()
