"""The paper's network: shared ResNet-18 encoder, depth and flow decoders, D2F/F2D exchange,
dual-head masks, EMA teacher, pose net and the separate baseline (variants I-VI)."""

from .depth_decoder import DepthDecoder, disp_to_depth
from .encoder import ResnetEncoder, load_torchvision_resnet18
from .net import FlowDepthNet, ModelConfig, count_parameters
from .outputs import FlowDepthOutput
from .pose import PoseNet, rot_from_axisangle, transformation_from_parameters

__all__ = [
    "DepthDecoder",
    "FlowDepthNet",
    "FlowDepthOutput",
    "ModelConfig",
    "PoseNet",
    "ResnetEncoder",
    "count_parameters",
    "disp_to_depth",
    "load_torchvision_resnet18",
    "rot_from_axisangle",
    "transformation_from_parameters",
]
