"""``dual_head_product`` (Psi = M (x) Phi) and the fused ``dual_head_correlation``."""

from __future__ import annotations

import torch

from . import _checks, _dispatch, _extension, reference
from ._autocast import autocast_policy
from ._autograd import check_fake_4d, fake_like, register_autograd
from .correlation import check_correlation_args


def check_dual_head_args(features: torch.Tensor, masks: torch.Tensor, names=("features", "masks")):
    features_name, masks_name = names
    _checks.check_tensor(features, features_name)
    _checks.check_tensor(masks, masks_name, layout="(B, K, H, W)")
    _checks.check_like(masks, masks_name, features, features_name)
    _checks.check_batch_and_space(masks, masks_name, features, features_name)


@autocast_policy()
def dual_head_product(features: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
    """Masked dual-head product Ψ = M ⊗ Φ (paper Eq. 2), head-major channels.

    Args:
        features: (B, C, H, W) float features Φ.
        masks: (B, K, H, W) head masks M (K = 2: rigid / non-rigid); same dtype and device.

    Returns:
        (B, K*C, H, W) with ``out[:, k*C + c] = masks[:, k] * features[:, c]``.
        Differentiable in both inputs.

    Example:
        >>> import torch, flowdepth_ops
        >>> f, m = torch.full((1, 3, 2, 2), 2.0), torch.stack([torch.ones(1, 2, 2), torch.zeros(1, 2, 2)], 1)
        >>> flowdepth_ops.dual_head_product(f, m)[0, :, 0, 0].tolist()
        [2.0, 2.0, 2.0, 0.0, 0.0, 0.0]
    """
    check_dual_head_args(features, masks)
    impl = _dispatch.select("dual_head_product", features, masks)
    return impl(features, masks)


@autocast_policy()
def dual_head_correlation(
    f1: torch.Tensor,
    m1: torch.Tensor,
    f2: torch.Tensor,
    m2: torch.Tensor,
    max_displacement: int = 4,
    dilation_patch: int = 1,
) -> torch.Tensor:
    """``correlation(dual_head_product(f1, m1), dual_head_product(f2, m2))`` without the K*C channels.

    Uses the exact identity ``correlation(m1, m2) * correlation(f1, f2)`` (each normalised by
    its own channel count): the C++ backend computes both sums in one fused pass over the rows
    (C + K instead of K*C multiply-adds per entry), so no (B, K*C, H, W) tensor is allocated.

    Args:
        f1, f2: (B, C, H, W) float features; m1, m2: (B, K, H, W) masks; one dtype and device.
        max_displacement, dilation_patch: as in :func:`flowdepth_ops.correlation`.

    Returns:
        (B, D*D, H, W), D = 2*max_displacement + 1, dtype of ``f1``. On the C++ backend
        bfloat16 inputs are summed in float32 and only the result is rounded to bfloat16.
    """
    check_dual_head_args(f1, m1, ("f1", "m1"))
    check_dual_head_args(f2, m2, ("f2", "m2"))
    check_correlation_args(f1, f2, max_displacement, dilation_patch)
    _checks.check_same_shape(m2, "m2", m1, "m1")
    impl = _dispatch.select("dual_head_correlation", f1, m1, f2, m2)
    return impl(f1, m1, f2, m2, max_displacement, dilation_patch)


def _dual_head_product_cpp(features: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
    return torch.ops.flowdepth_ops.dual_head_product_forward(features, masks)


def _dual_head_correlation_cpp(f1, m1, f2, m2, max_displacement=4, dilation_patch=1):
    # The backward needs correlation(f1, f2); keep it only when a gradient can be asked for
    # (and not in bfloat16: that backward recomputes it in float32).
    keep = (
        f1.dtype != torch.bfloat16
        and torch.is_grad_enabled()
        and any(t.requires_grad for t in (f1, m1, f2, m2))
    )
    out, _ = torch.ops.flowdepth_ops.dual_head_correlation_forward(
        f1, m1, f2, m2, max_displacement, dilation_patch, keep
    )
    return out


def _register_cpp_op() -> None:
    @torch.library.register_fake("flowdepth_ops::dual_head_product_forward")
    def _(features, masks):
        check_fake_4d(features=features, masks=masks)
        batch, channels, height, width = features.shape
        return features.new_empty((batch, masks.shape[1] * channels, height, width))

    @torch.library.register_fake("flowdepth_ops::dual_head_product_backward")
    def _(grad_output, features, masks):
        check_fake_4d(grad_output=grad_output, features=features, masks=masks)
        return fake_like(features, masks)

    def backward(grad, tensors, args, needs):
        return torch.ops.flowdepth_ops.dual_head_product_backward(grad, *tensors)

    register_autograd("flowdepth_ops::dual_head_product_forward", backward, num_tensors=2)
    _register_fused_correlation()
    _dispatch.CPP.register(
        "dual_head_product", _dual_head_product_cpp, _dispatch.CPP_DTYPES | {torch.bfloat16}
    )
    # bfloat16 inputs are summed in float32 (correlation_kernels.inc)
    _dispatch.CPP.register(
        "dual_head_correlation", _dual_head_correlation_cpp, _dispatch.CPP_DTYPES | {torch.bfloat16}
    )


def _register_fused_correlation() -> None:
    @torch.library.register_fake("flowdepth_ops::dual_head_correlation_forward")
    def _(f1, m1, f2, m2, max_displacement, dilation_patch, keep_feature_cost):
        check_fake_4d(f1=f1, m1=m1, f2=f2, m2=m2)
        size = 2 * max_displacement + 1
        batch, _, height, width = f1.shape
        out = f1.new_empty((batch, size * size, height, width))
        if not keep_feature_cost:
            return out, f1.new_empty((0,))
        # the saved feature cost is laid out by rows (B, H, D*D, W), seen as (B, D*D, H, W)
        return out, f1.new_empty((batch, height, size * size, width)).permute(0, 2, 1, 3)

    @torch.library.register_fake("flowdepth_ops::dual_head_correlation_backward")
    def _(grad_output, f1, m1, f2, m2, feature_cost, max_displacement, dilation_patch):
        check_fake_4d(grad_output=grad_output, f1=f1, m1=m1, f2=f2, m2=m2)
        return fake_like(f1, m1, f2, m2)

    def backward(grad, tensors, args, needs):
        # d(cf * cm) = cm * d(cf) + cf * d(cm): one C++ op runs both correlation backward passes
        # with the gradient weighted by the other factor's cost volume as it is read; the
        # forward kept correlation(f1, f2) (its second output) when a gradient could be asked.
        f1, m1, f2, m2, feature_cost = tensors
        max_displacement, dilation_patch, _keep = args
        return torch.ops.flowdepth_ops.dual_head_correlation_backward(
            grad, f1, m1, f2, m2, feature_cost, max_displacement, dilation_patch
        )

    register_autograd(
        "flowdepth_ops::dual_head_correlation_forward", backward, num_tensors=4, saved_outputs=(1,)
    )


_dispatch.REFERENCE.register("dual_head_product", reference.dual_head_product)
_dispatch.REFERENCE.register("dual_head_correlation", reference.dual_head_correlation)
if _extension.LOADED:
    _register_cpp_op()
