"""A network's weights without a training checkpoint: save them, load them into a new network.

Two file forms, chosen by the suffix:

- ``.safetensors`` (the ``safetensors`` format: no pickle, memory-mapped): the state dict, with
  the :class:`ModelConfig` as JSON in the file's metadata under ``flowdepth_model_config``;
- ``.pt`` / ``.pth``: ``{"model_config": {...}, "state_dict": {...}}`` through ``torch.save``;
  a plain state dict (name -> tensor, as other tools write it) loads too when the config is
  given.

``pretrained_encoder_path`` is never stored: the weights replace what it would load.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import torch

from .config import ModelConfig

CONFIG_KEY = "flowdepth_model_config"
SUFFIXES = (".safetensors", ".pt", ".pth")


def save_weights(model: torch.nn.Module, path: str | Path) -> Path:
    """Write ``model``'s (a :class:`FlowDepthNet`) state dict and config to ``path``."""
    path = Path(path)
    suffix = _suffix(path)
    config = _config_dict(model.config)
    state = {
        name: tensor.detach().cpu().contiguous() for name, tensor in model.state_dict().items()
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".safetensors":
        from safetensors.torch import save_file

        # clones: safetensors refuses tensors that share storage
        save_file(
            {k: v.clone() for k, v in state.items()}, str(path), {CONFIG_KEY: json.dumps(config)}
        )
    else:
        torch.save({"model_config": config, "state_dict": state}, path)
    return path


def load_weights(
    path: str | Path, config: ModelConfig | str | None = None, map_location: Any = "cpu"
) -> torch.nn.Module:
    """A :class:`FlowDepthNet` built from the config stored with the weights (or ``config``:
    a :class:`ModelConfig` or a variant name, required for a plain state dict) and loaded
    with them, in eval mode.

    Raises:
        FileNotFoundError: no file at ``path``; ValueError: an unknown suffix, no config, or
            weights that do not fit the network (the message names the keys).
    """
    from .net import FlowDepthNet

    path = Path(path)
    _suffix(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights file not found: {path}")
    state, stored = _read(path, map_location)
    if isinstance(config, str):
        config = ModelConfig.variant(config)
    if config is None:
        if stored is None:
            raise ValueError(
                f"{path} holds a plain state dict without a model config: pass config= "
                "(a ModelConfig or a variant name)"
            )
        config = ModelConfig(**stored)
    model = FlowDepthNet(config)
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise ValueError(
            f"{path} does not fit a {config.name or 'custom'} network: missing keys "
            f"{sorted(missing)[:8]}, unexpected keys {sorted(unexpected)[:8]}"
        )
    return model.to(map_location).eval()


def _read(path: Path, map_location: Any) -> tuple[dict[str, torch.Tensor], dict | None]:
    if _suffix(path) == ".safetensors":
        from safetensors import safe_open
        from safetensors.torch import load_file

        with safe_open(str(path), framework="pt") as handle:
            metadata = handle.metadata() or {}
        stored = json.loads(metadata[CONFIG_KEY]) if CONFIG_KEY in metadata else None
        return load_file(str(path), device=str(map_location)), stored
    payload = torch.load(path, map_location=map_location, weights_only=True)
    if isinstance(payload, dict) and "state_dict" in payload:
        return payload["state_dict"], payload.get("model_config")
    if isinstance(payload, dict) and all(isinstance(v, torch.Tensor) for v in payload.values()):
        return payload, None
    raise ValueError(f"{path} holds neither flowdepth weights nor a plain state dict")


def _suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise ValueError(f"weights file must end in {', '.join(SUFFIXES)}, got {path.name}")
    return suffix


def _config_dict(config: ModelConfig) -> dict[str, Any]:
    values = dataclasses.asdict(config)
    values["pretrained_encoder_path"] = None
    values["fused_channels"] = list(values["fused_channels"])
    return values
