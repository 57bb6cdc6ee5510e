"""flowdepth_ops: correlation, backward warping and dual-head products for PyTorch.

PROVISIONAL: only the reference backend is wired in; the C++/Triton dispatch lands with issue 2.
"""

from .reference import (
    backward_warp,
    backward_warp_mask,
    correlation,
    dual_head_correlation,
    dual_head_product,
    warp_correlation,
)

__all__ = [
    "backward_warp",
    "backward_warp_mask",
    "correlation",
    "dual_head_correlation",
    "dual_head_product",
    "warp_correlation",
]
