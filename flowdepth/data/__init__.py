"""Data: image/flow/depth file formats, KITTI readers and the synthetic scene generator."""

from .errors import DataFileNotFoundError, DataFormatError
from .flow_io import (
    read_flo,
    read_kitti_depth,
    read_kitti_flow,
    write_flo,
    write_kitti_depth,
    write_kitti_flow,
)
from .png import read_image, read_png, read_ppm, write_png, write_ppm

__all__ = [
    "DataFileNotFoundError",
    "DataFormatError",
    "read_flo",
    "read_image",
    "read_kitti_depth",
    "read_kitti_flow",
    "read_png",
    "read_ppm",
    "write_flo",
    "write_kitti_depth",
    "write_kitti_flow",
    "write_png",
    "write_ppm",
]
