"""Training losses: monodepth2 depth loss, unsupervised and supervised flow losses."""

from .depth import depth_loss
from .flow import epe, occlusion_mask, supervised_flow_loss, unsupervised_flow_loss
from .photometric import census_error, photometric_error, ssim
from .smoothness import edge_aware_smoothness, second_order_flow_smoothness

__all__ = [
    "census_error",
    "depth_loss",
    "edge_aware_smoothness",
    "epe",
    "occlusion_mask",
    "photometric_error",
    "second_order_flow_smoothness",
    "ssim",
    "supervised_flow_loss",
    "unsupervised_flow_loss",
]
