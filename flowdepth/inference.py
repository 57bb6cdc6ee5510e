"""Running a trained network: where its inputs go, their size, and the precision it runs in.

Shared by evaluation, the ``predict`` app and the benchmarks; imports nothing of flowdepth.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
import torch.nn.functional as F

DEVICES = ("auto", "cpu", "cuda")


def resolve_device(name: str) -> torch.device:
    """``"auto"`` (CUDA when available, else the CPU), ``"cpu"``, ``"cuda"`` or ``"cuda:N"``;
    a CUDA device this torch cannot reach raises ``ValueError`` saying why."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda" or name.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise ValueError(
                f"--device {name}: CUDA is not available (torch {torch.__version__}, "
                f"built with CUDA {torch.version.cuda or 'none'})"
            )
        device = torch.device(name)
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"--device {name}: only {torch.cuda.device_count()} CUDA devices")
        return device
    raise ValueError(f"device must be one of {', '.join(DEVICES)} or cuda:N, got {name!r}")


def model_device(model: torch.nn.Module) -> torch.device:
    """The device of the model's parameters (inputs are moved there, outputs back to CPU)."""
    return next(model.parameters()).device


def network_input(image: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(B, 3, H0, W0) -> (B, 3, height, width), bilinear
    (``align_corners=False``); unchanged when it already has that size."""
    if image.shape[-2:] == (height, width):
        return image
    return F.interpolate(image, size=(height, width), mode="bilinear", align_corners=False)


PRECISIONS = ("float32", "bfloat16")


@contextlib.contextmanager
def inference_precision(precision: str, device: torch.device) -> Iterator[None]:
    """No gradients; with ``"bfloat16"`` also ``torch.autocast`` (bfloat16 convolutions, cost
    volumes and warps on bfloat16 features with float32 sums, float32 flows; fast on CPUs with
    AMX or AVX-512 BF16)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "float32":
        with torch.inference_mode():
            yield
        return
    # no_grad rather than inference_mode: autocast keeps the bfloat16 copy of a weight for the
    # rest of the region only for weights that require grad, and never under inference_mode
    with torch.no_grad(), torch.autocast(device.type, dtype=torch.bfloat16):
        yield
