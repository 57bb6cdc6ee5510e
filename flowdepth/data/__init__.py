"""Data: image/flow/depth file formats, KITTI readers and the synthetic scene generator.

Submodules: ``images`` (frames of any format), ``png`` (PNG/PPM codec), ``flow_io`` (.flo, KITTI flow/depth PNG), ``calib``,
``splits``, ``velodyne``, ``augment``, ``kitti`` (datasets), ``synthetic`` (generator).
"""

from .errors import DataFileNotFoundError, DataFormatError
from .flow_io import (
    read_flo,
    read_kitti_depth,
    read_kitti_flow,
    write_flo,
    write_kitti_depth,
    write_kitti_flow,
)
from .images import read_image
from .kitti import (
    KITTI_NORMALISED_K,
    KittiFlowDataset,
    KittiRawDataset,
    load_gt_depths,
    scale_intrinsics,
)
from .png import read_png, read_ppm, write_png, write_ppm
from .splits import read_split, write_split
from .velodyne import generate_depth_map

__all__ = [
    "KITTI_NORMALISED_K",
    "DataFileNotFoundError",
    "DataFormatError",
    "KittiFlowDataset",
    "KittiRawDataset",
    "generate_depth_map",
    "load_gt_depths",
    "read_flo",
    "read_image",
    "read_kitti_depth",
    "read_kitti_flow",
    "read_png",
    "read_ppm",
    "read_split",
    "scale_intrinsics",
    "write_flo",
    "write_kitti_depth",
    "write_kitti_flow",
    "write_png",
    "write_ppm",
    "write_split",
]
