"""Argument checks shared by the public ops; every error names the argument.

Wrong types raise ``TypeError``, wrong values or shapes ``ValueError``. Every check takes the
tensor checked and its name first, then what it is checked against and that name (the loss
checks and csrc/cpu/common.h follow the same order).
"""

from __future__ import annotations

import torch


def check_int(value: object, name: str, minimum: int) -> None:
    """``value`` must be an int (not a bool) that is ``>= minimum``."""
    if isinstance(value, bool) or not isinstance(value, int | torch.SymInt):
        raise TypeError(f"{name} must be an int, got {type(value).__name__} {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")


def check_tensor(tensor: object, name: str, layout: str = "(B, C, H, W)") -> None:
    """``tensor`` must be a 4-D floating-point tensor."""
    if not isinstance(tensor, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor {layout}, got {type(tensor).__name__}")
    if tensor.dim() != 4:
        raise ValueError(
            f"{name} must be a 4-D {layout} tensor, got {tensor.dim()}-D shape {tuple(tensor.shape)}"
        )
    if not tensor.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {tensor.dtype}")


def check_like(tensor: torch.Tensor, name: str, ref: torch.Tensor, ref_name: str) -> None:
    """``tensor`` must share ``ref``'s dtype and device."""
    if tensor.dtype != ref.dtype:
        raise TypeError(
            f"{name} must have the dtype of {ref_name} ({ref.dtype}), got {tensor.dtype}"
        )
    check_same_device(tensor, name, ref, ref_name)


def check_same_device(tensor: torch.Tensor, name: str, ref: torch.Tensor, ref_name: str) -> None:
    if tensor.device != ref.device:
        raise ValueError(
            f"{name} must be on the device of {ref_name} ({ref.device}), got {tensor.device}"
        )


def check_same_shape(tensor: torch.Tensor, name: str, ref: torch.Tensor, ref_name: str) -> None:
    if tensor.shape != ref.shape:
        raise ValueError(
            f"{name} must have the shape of {ref_name} {tuple(ref.shape)}, got {tuple(tensor.shape)}"
        )


def check_batch_and_space(
    tensor: torch.Tensor, name: str, ref: torch.Tensor, ref_name: str
) -> None:
    """``tensor`` must match ``ref`` in batch size and H, W (channels may differ)."""
    if (tensor.shape[0], *tensor.shape[2:]) != (ref.shape[0], *ref.shape[2:]):
        raise ValueError(
            f"{name} must match the batch and spatial size (B, *, H, W) of {ref_name} "
            f"{tuple(ref.shape)}, got {tuple(tensor.shape)}"
        )
