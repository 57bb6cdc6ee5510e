"""Synthetic driving scenes with exact ground truth, written in the KITTI layouts.

``generate_dataset(out_dir, SyntheticConfig(...))`` renders seeded street scenes (textured
road and sidewalk, buildings, poles, signs, parked and moving cars, sky) seen from a camera
driving forward with small turns and bumps, and writes images, depth, poses, intrinsics,
split files and KITTI-2015-style flow pairs; see :mod:`flowdepth.data.synthetic.write`
for the layout. ``flowdepth generate --out DIR`` does the same from the command line.
"""

from .config import SyntheticConfig
from .write import DatasetSummary, drive_folder, generate_dataset, holds_dataset

__all__ = [
    "DatasetSummary",
    "SyntheticConfig",
    "drive_folder",
    "generate_dataset",
    "holds_dataset",
]
