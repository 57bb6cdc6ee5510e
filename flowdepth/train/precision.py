"""The precision a training run computes in: float32, or bfloat16 autocast with float32 masters.

``bfloat16`` runs the networks' forward (and so their backward) under ``torch.autocast``:
convolutions and matrix products in bfloat16, the weights, gradients and Adam state stay
float32 (autocast casts a copy per step; no loss scaling is needed with bfloat16's range). The
custom ops (cost volume, warps) run in float32 wherever a gradient can be asked for (the EMA
teacher, run without gradients, takes their bfloat16 kernels), the flows leave every decoder
level in float32 (``models.layers.float32_flow``), and every network output is cast to float32
before the losses, so photometric error, SSIM, smoothness and the occlusion check are
computed exactly as in a float32 run. ``auto`` picks bfloat16 where it is fast: a CPU with AMX
or AVX-512 BF16, or a CUDA device that supports it; elsewhere (AVX2 CPUs emulate bfloat16
convolutions, 30x slower than float32 on the AMD EPYC VM of benchmarks/README.md) float32.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Iterator
from typing import Any

import torch

TRAIN_PRECISIONS = ("float32", "bfloat16", "auto")


def cpu_has_fast_bfloat16() -> bool:
    """AMX tiles or AVX-512 BF16 on this CPU (torch's own probes; False where it has none)."""
    probes = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
    return any(getattr(torch.cpu, name, lambda: False)() for name in probes)


def resolve_precision(precision: str, device: torch.device) -> str:
    """``"float32"`` or ``"bfloat16"`` for a configured precision on ``device``."""
    if precision not in TRAIN_PRECISIONS:
        raise ValueError(f"precision must be one of {TRAIN_PRECISIONS}, got {precision!r}")
    if precision != "auto":
        return precision
    if device.type == "cuda":
        return "bfloat16" if torch.cuda.is_bf16_supported() else "float32"
    return "bfloat16" if device.type == "cpu" and cpu_has_fast_bfloat16() else "float32"


@contextlib.contextmanager
def network_autocast(precision: str, device: torch.device) -> Iterator[None]:
    """The region a network's forward runs in: bfloat16 autocast, or nothing for float32."""
    if precision == "float32":
        yield
        return
    with torch.autocast(device.type, dtype=torch.bfloat16):
        yield


def as_float32(value: Any) -> Any:
    """``value`` with every low-precision floating tensor cast to float32, through lists,
    tuples, dicts and dataclasses (a network's output); everything else as it is."""
    if isinstance(value, torch.Tensor):
        return value.float() if value.dtype in (torch.bfloat16, torch.float16) else value
    if isinstance(value, (list, tuple)):
        return type(value)(as_float32(v) for v in value)
    if isinstance(value, dict):
        return {k: as_float32(v) for k, v in value.items()}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        fields = {f.name: as_float32(getattr(value, f.name)) for f in dataclasses.fields(value)}
        return dataclasses.replace(value, **fields)
    return value
