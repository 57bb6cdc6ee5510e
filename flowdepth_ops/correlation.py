"""``correlation``: the PWC-Net cost volume, its C++ op registration and autograd."""

from __future__ import annotations

import torch

from . import _checks, _dispatch, _extension, reference
from ._autocast import autocast_policy
from ._autograd import check_fake_4d, fake_like, register_autograd


def check_correlation_args(
    f1: torch.Tensor, f2: torch.Tensor, max_displacement: int, dilation_patch: int
) -> None:
    _checks.check_tensor(f1, "f1")
    _checks.check_tensor(f2, "f2")
    _checks.check_like(f2, "f2", f1, "f1")
    _checks.check_same_shape(f2, "f2", f1, "f1")
    _checks.check_int(max_displacement, "max_displacement", minimum=0)
    _checks.check_int(dilation_patch, "dilation_patch", minimum=1)


@autocast_policy()
def correlation(
    f1: torch.Tensor, f2: torch.Tensor, max_displacement: int = 4, dilation_patch: int = 1
) -> torch.Tensor:
    """PWC-Net cost volume, averaged over channels.

    ``out[b, i*D + j, y, x] = (1/C) sum_c f1[b, c, y, x] * f2[b, c, y + dy, x + dx]`` with
    ``D = 2*max_displacement + 1``, ``dy = (i - max_displacement) * dilation_patch`` and
    ``dx = (j - max_displacement) * dilation_patch``; an ``f2`` sample outside the image is 0.
    Displacements are row-major over (dy, dx): PWC-Net's 81-channel layout for
    ``max_displacement=4``. Differentiable in ``f1`` and ``f2``.

    Args:
        f1: (B, C, H, W) float features of the first frame (any strides).
        f2: (B, C, H, W) features of the second frame; same dtype and device as ``f1``.
        max_displacement: int >= 0, the largest displacement in steps of ``dilation_patch``.
        dilation_patch: int >= 1, pixels between neighbouring displacements.

    Returns:
        (B, D*D, H, W), dtype of ``f1``, contiguous. On the C++ backend bfloat16 inputs are
        summed in float32 and only the result is rounded to bfloat16.

    Example:
        >>> import torch, flowdepth_ops
        >>> f = torch.ones(1, 3, 5, 6)
        >>> out = flowdepth_ops.correlation(f, f, max_displacement=1)
        >>> tuple(out.shape), out[0, 4].min().item(), out[0, 0, 0, 0].item()
        ((1, 9, 5, 6), 1.0, 0.0)
    """
    check_correlation_args(f1, f2, max_displacement, dilation_patch)
    impl = _dispatch.select("correlation", f1, f2)
    return impl(f1, f2, max_displacement, dilation_patch)


def _correlation_cpp(
    f1: torch.Tensor, f2: torch.Tensor, max_displacement: int = 4, dilation_patch: int = 1
) -> torch.Tensor:
    return torch.ops.flowdepth_ops.correlation_forward(f1, f2, max_displacement, dilation_patch)


def _register_cpp_op() -> None:
    @torch.library.register_fake("flowdepth_ops::correlation_forward")
    def _(f1, f2, max_displacement, dilation_patch):
        check_fake_4d(f1=f1, f2=f2)
        torch._check(f1.shape == f2.shape, lambda: "f1 and f2 must have one shape")
        size = 2 * max_displacement + 1
        return f1.new_empty((f1.shape[0], size * size, f1.shape[2], f1.shape[3]))

    @torch.library.register_fake("flowdepth_ops::correlation_backward")
    def _(grad_output, f1, f2, max_displacement, dilation_patch):
        check_fake_4d(grad_output=grad_output, f1=f1, f2=f2)
        return fake_like(f1, f2)

    def backward(grad, tensors, args, needs):
        return torch.ops.flowdepth_ops.correlation_backward(grad, *tensors, *args)

    register_autograd("flowdepth_ops::correlation_forward", backward, num_tensors=2)
    # bfloat16 inputs are summed in float32 (correlation_kernels.inc)
    _dispatch.CPP.register("correlation", _correlation_cpp, _dispatch.CPP_DTYPES | {torch.bfloat16})


_dispatch.REFERENCE.register("correlation", reference.correlation)
if _extension.LOADED:
    _register_cpp_op()
