"""Triton backend of flowdepth_ops (CUDA tensors; CPU tensors under ``TRITON_INTERPRET=1``).

Importing this package never imports triton: the kernels and their ``torch.library.triton_op``
registrations (namespace ``flowdepth_ops_triton``) load on the first call of an op. The public
functions have the signatures of ``flowdepth_ops.reference`` and expect inputs the dispatcher
has already validated (4-D, same device and dtype); non-contiguous inputs are made contiguous.
Every backward is deterministic (gathers and per-pixel reductions, no atomics).

Modules: ``_correlation_kernels`` / ``_correlation`` (plain and fused dual-head cost volume),
``_warp_kernels`` / ``_warp`` (backward warp, its mask), ``_dual_head`` (Ψ = M ⊗ Φ),
``_runtime`` (launch, autotune configs, interpreter switch), ``_aot_check`` (compiles every
kernel variant for a CUDA target without a GPU: ``python -m flowdepth_ops.triton._aot_check``).
"""

from __future__ import annotations

import os

import torch

_import_error: str | None = None
_imported = False


def _triton_import_error() -> str | None:
    """None when triton imports, else why not (cached: importing is slow)."""
    global _import_error, _imported
    if not _imported:
        try:
            # Plain import statements (not importlib): torch.compile can trace through them
            # when the first call of an op happens inside a compiled function.
            import triton  # noqa: F401
            import triton.language  # noqa: F401
        except Exception as error:  # any failure (also a broken install) means unavailable
            _import_error = f"triton is not importable ({type(error).__name__}: {error})"
        _imported = True
    return _import_error


def interpreting() -> bool:
    """True when ``TRITON_INTERPRET`` is set: kernels then run on CPU tensors (slowly)."""
    return os.environ.get("TRITON_INTERPRET", "0").lower() not in ("", "0", "false", "off")


def torch_too_old() -> str | None:
    """None when this torch has the ``torch.library`` APIs the kernels register with
    (``triton_op`` and ``wrap_triton``, torch >= 2.6), else why not."""
    missing = [name for name in ("triton_op", "wrap_triton") if not hasattr(torch.library, name)]
    if not missing:
        return None
    return (
        f"torch {torch.__version__} is too old for the Triton backend (torch.library lacks "
        f"{' and '.join(missing)}; torch >= 2.6 has them)"
    )


def is_available() -> tuple[bool, str]:
    """Whether the Triton backend can run here, and if not, why (for the dispatcher's message).

    True needs a torch with ``torch.library.triton_op``, an importable triton and either a
    CUDA device or ``TRITON_INTERPRET=1``.
    """
    if not interpreting() and not torch.cuda.is_available():
        return False, "no CUDA device (and TRITON_INTERPRET is not set)"
    error = torch_too_old() or _triton_import_error()
    if error is not None:
        return False, error
    return True, "triton interpreter (CPU)" if interpreting() else "triton on CUDA"


def correlation(
    f1: torch.Tensor, f2: torch.Tensor, max_displacement: int = 4, dilation_patch: int = 1
) -> torch.Tensor:
    """f1, f2: (B, C, H, W) -> (B, D*D, H, W), D = 2*max_displacement + 1, divided by C."""
    from ._correlation import correlation as impl

    return impl(f1, f2, max_displacement, dilation_patch)


def dual_head_correlation(
    f1: torch.Tensor,
    m1: torch.Tensor,
    f2: torch.Tensor,
    m2: torch.Tensor,
    max_displacement: int = 4,
    dilation_patch: int = 1,
) -> torch.Tensor:
    """f1, f2: (B, C, H, W), m1, m2: (B, K, H, W) -> (B, D*D, H, W) =
    correlation(m1, m2) * correlation(f1, f2) (fused; K*C channels are never materialised)."""
    from ._correlation import dual_head_correlation as impl

    return impl(f1, m1, f2, m2, max_displacement, dilation_patch)


def backward_warp(x: torch.Tensor, flow: torch.Tensor, padding_mode: str = "zeros") -> torch.Tensor:
    """x: (B, C, H, W), flow: (B, 2, H, W) in pixels -> (B, C, H, W), bilinear, "zeros"/"border"."""
    from ._warp import backward_warp as impl

    return impl(x, flow, padding_mode)


def backward_warp_mask(flow: torch.Tensor) -> torch.Tensor:
    """flow: (B, 2, H, W) -> (B, 1, H, W) of flow's dtype: 1 where the sample is inside."""
    from ._warp import backward_warp_mask as impl

    return impl(flow)


def warp_correlation(
    f1: torch.Tensor,
    f2: torch.Tensor,
    flow: torch.Tensor,
    max_displacement: int = 4,
    dilation_patch: int = 1,
) -> torch.Tensor:
    """correlation(f1, backward_warp(f2, flow)) (composed, the warped f2 is materialised);
    f1, f2: (B, C, H, W), flow: (B, 2, H, W) -> (B, D*D, H, W)."""
    return correlation(f1, backward_warp(f2, flow), max_displacement, dilation_patch)


def dual_head_product(features: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
    """features (B, C, H, W), masks (B, K, H, W) -> (B, K*C, H, W), out[:, k*C+c] = m_k * f_c."""
    from ._dual_head import dual_head_product as impl

    return impl(features, masks)


def _register_with_the_dispatcher() -> None:
    from .._dispatch import TRITON

    for op in (
        correlation,
        dual_head_correlation,
        backward_warp,
        backward_warp_mask,
        warp_correlation,
        dual_head_product,
    ):
        TRITON.register(op.__name__, op)


_register_with_the_dispatcher()

__all__ = [
    "backward_warp",
    "backward_warp_mask",
    "correlation",
    "dual_head_correlation",
    "dual_head_product",
    "interpreting",
    "is_available",
    "torch_too_old",
    "warp_correlation",
]
