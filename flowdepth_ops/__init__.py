"""flowdepth_ops: correlation, backward warping and dual-head products for PyTorch.

Every op checks its arguments, then runs on the fastest backend that takes the inputs
(C++/OpenMP on CPU, Triton on CUDA, the pure-torch reference otherwise); set
``FLOWDEPTH_OPS_BACKEND=reference|cpp|triton`` to force one. ``flowdepth_ops.compat`` is a
drop-in for the ``spatial-correlation-sampler`` package.
"""

from . import compat
from ._dispatch import available_backends
from .correlation import correlation
from .dual_head import dual_head_correlation, dual_head_product
from .warp import backward_warp, backward_warp_mask, warp_correlation

__all__ = [
    "available_backends",
    "backward_warp",
    "backward_warp_mask",
    "compat",
    "correlation",
    "dual_head_correlation",
    "dual_head_product",
    "warp_correlation",
]
