"""The network a training run stored, rebuilt from its checkpoint for inference."""

from __future__ import annotations

from pathlib import Path

import torch

from ..models import FlowDepthNet
from .checkpoint import load_checkpoint
from .config import from_dict
from .trainer import build_networks

# Model options whose default changed after checkpoints were written without them: such a
# checkpoint's network was built (and trained) with the value here.
OPTIONS_BEFORE_THEY_EXISTED = {"cost_volume_norm": False, "mask_activation": "sigmoid"}


def load_trained_model(
    checkpoint: str | Path, device: str | torch.device = "cpu"
) -> tuple[FlowDepthNet, dict]:
    """The network stored in a training checkpoint, in eval mode on ``device``, and the run's
    config dict."""
    payload = load_checkpoint(checkpoint)
    stored = payload["config"]
    model_options = stored.get("model", {})
    missing = {k: v for k, v in OPTIONS_BEFORE_THEY_EXISTED.items() if k not in model_options}
    # the checkpoint holds the trained weights: no pretrained file is read (or needed) again
    stored = {**stored, "model": {**missing, **model_options, "pretrained_encoder": None}}
    config = from_dict(stored)
    model, _ = build_networks(config)
    model.load_state_dict(payload["model"])
    return model.to(device).eval(), payload["config"]
