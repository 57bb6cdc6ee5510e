"""``flowdepth export``: a training checkpoint's network as a plain weights file.

The file (``.safetensors``, or ``.pt``/``.pth``) holds the network's state dict and its model
config, not the optimiser, pose network or training state; load it with
``FlowDepthNet.from_pretrained(path)`` or ``torch.hub.load(CLONE, "flowdepth", source="local",
weights=path)``.
"""

from __future__ import annotations

from pathlib import Path

from ..models.weights import save_weights
from ..train.trained_model import load_trained_model


def export_weights(checkpoint: str | Path, out: str | Path) -> Path:
    """Write the network of ``checkpoint`` to ``out``; returns the written path."""
    model, config = load_trained_model(checkpoint)
    path = save_weights(model, out)
    size = path.stat().st_size / 2**20
    print(f"variant {config['variant']} weights -> {path} ({size:.1f} MiB)")
    return path
