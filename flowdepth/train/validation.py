"""Validation during training: Eigen-protocol depth metrics on the split's ``val_files.txt``.

Each validation frame t is paired with t+1 (the network takes a pair), its disparity is
scored against the frame's ground-truth depth (``proj_depth/groundtruth`` or the velodyne scan,
as :class:`flowdepth.data.KittiRawDataset` finds it) with per-image median scaling. Frames
without ground truth are skipped. The trainer keeps the checkpoint with the lowest
``validation.metric`` as ``best.pt``.
"""

from __future__ import annotations

from pathlib import Path

import torch

from ..data.kitti import KittiRawDataset
from ..evaluate import evaluate_depth
from .config import ConfigError, TrainConfig

VAL_FILE = "val_files.txt"
HIGHER_IS_BETTER = ("a1", "a2", "a3")  # the other depth metrics are errors


def validation_dataset(config: TrainConfig) -> KittiRawDataset:
    """The (frame t, frame t+1) pairs of ``<root>/splits/<split>/val_files.txt``."""
    path = Path(config.data.root) / "splits" / config.data.split / VAL_FILE
    if not path.is_file() or not path.read_text().strip():
        raise ConfigError(f"validation.every is set but there are no validation frames in {path}")
    return KittiRawDataset(
        config.data.root,
        path,
        config.data.height,
        config.data.width,
        frame_offsets=(0, 1),
        img_ext=config.data.img_ext,
    )


@torch.no_grad()
def validate(model: torch.nn.Module, dataset: KittiRawDataset, max_images: int | None) -> dict:
    """Depth metrics (``abs_rel``, ``sq_rel``, ``rmse``, ``rmse_log``, ``a1``..``a3``) of
    ``model`` on up to ``max_images`` frames of ``dataset`` that have ground truth, and their
    count (``images``); the model is in eval mode for the pass and restored after."""
    device = next(model.parameters()).device
    was_training = model.training
    model.eval()
    disps, depths = [], []
    try:
        for index in range(len(dataset)):
            if max_images is not None and len(disps) >= max_images:
                break
            item = dataset[index]
            if "depth_gt" not in item:
                continue
            color = item["color"][None].to(device)  # (1, 2, 3, H, W)
            out = model.predict(color[:, 0], color[:, 1])
            disps.append(out.disp_t[0][0, 0].float().cpu().numpy())
            depths.append(item["depth_gt"][0].numpy())
    finally:
        model.train(was_training)
    if not disps:
        raise ValueError("no validation frame has ground-truth depth")
    result = evaluate_depth(
        disps,
        depths,
        pred_type="sigmoid_disp",
        disp_min_depth=model.config.min_depth,
        disp_max_depth=model.config.max_depth,
    )
    return {**result.metrics, "images": len(disps)}
