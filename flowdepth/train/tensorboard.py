"""TensorBoard logging of a training run (``logging.tensorboard=true``; the ``[tensorboard]``
extra): every metrics row as scalars, and every ``logging.image_every`` steps the prediction
panel of the step's first sample.

Event files go to ``<run_dir>/tensorboard``; view them with ``tensorboard --logdir RUN_DIR``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..viz import prediction_panel
from .config import ConfigError

# Bookkeeping columns of a metrics row that are not curves.
_NOT_SCALARS = {"step", "stage", "stage_index", "epoch"}


class TensorBoardLog:
    """A ``SummaryWriter`` in ``log_dir`` (call only on rank 0)."""

    def __init__(self, log_dir: str | Path) -> None:
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError as error:
            raise ConfigError(
                "logging.tensorboard=true needs TensorBoard: pip install 'flowdepth[tensorboard]'"
                f" ({error})"
            ) from error
        self.log_dir = Path(log_dir)
        self.writer = SummaryWriter(log_dir=str(self.log_dir))

    def scalars(self, row: dict[str, Any], group: str = "train") -> None:
        """Each number of a metrics row as ``<group>/<name>`` at ``row["step"]``."""
        for name, value in row.items():
            if name in _NOT_SCALARS or not isinstance(value, (int, float)):
                continue
            if math.isfinite(value):
                self.writer.add_scalar(f"{group}/{name}", value, row["step"])

    def panel(self, step: int, panel: np.ndarray) -> None:
        """An (H, W, 3) uint8 picture as the ``prediction`` image at ``step``."""
        self.writer.add_image("prediction", panel, step, dataformats="HWC")

    def close(self) -> None:
        self.writer.close()


@torch.no_grad()
def training_panel(
    model: torch.nn.Module, batch: dict[str, Any], frame_offsets: tuple[int, ...]
) -> np.ndarray:
    """The prediction panel (image | disparity | flow [| GT flow | error] [| masks]) of the
    first sample of a training batch (``color``: (B, T, 3, H, W), frames in ``frame_offsets``
    order), with the model in eval mode for that one forward."""
    color = batch["color"][:1].to(next(model.parameters()).device)
    image1, image2 = color[:, frame_offsets.index(0)], color[:, frame_offsets.index(1)]
    was_training = model.training
    model.eval()
    try:
        out = model(image1, image2)
    finally:
        model.train(was_training)
    gt_flow = batch.get("flow_gt")
    gt_valid = batch.get("flow_valid")
    return prediction_panel(
        image1[0],
        out.disp_t[0][0, 0].float(),
        out.flow[0][0].float(),
        None if gt_flow is None else gt_flow[0],
        None if gt_valid is None else gt_valid[0].reshape(gt_valid.shape[-2:]).bool().cpu().numpy(),
        masks=None if out.masks_t is None else out.masks_t[0][0],
    )
