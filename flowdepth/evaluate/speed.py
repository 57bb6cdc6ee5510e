"""Inference speed: frames per second of a callable at a stated size, device and thread count."""

from __future__ import annotations

import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch


def cpu_model_name() -> str:
    """The CPU's marketing name (``/proc/cpuinfo`` on Linux, ``platform`` elsewhere)."""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text(errors="replace").splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine() or "unknown"


def measure_fps(
    fn: Callable[[], Any],
    *,
    warmup: int = 3,
    iters: int = 10,
    device: str | torch.device = "cpu",
    input_size: tuple[int, int] | None = None,
) -> dict[str, Any]:
    """Time ``fn()`` (one forward pass = one frame pair) and report the median.

    ``warmup`` untimed calls come first (allocator, oneDNN kernel selection, Triton compile);
    then ``iters`` timed calls. On a CUDA ``device`` the GPU is synchronised around each call so
    the time is the kernel time, not the launch time.

    Args:
        fn: the work of one frame, no arguments (wrap the model call in a lambda under
            ``torch.inference_mode()``).
        device: where ``fn`` runs; reported, and used for CUDA synchronisation.
        input_size: (H, W) of the input, reported as ``input_size`` for the table note.

    Returns:
        ``median_ms``, ``mean_ms``, ``min_ms``, ``fps`` (1000 / median_ms), ``iters``,
        ``threads`` (``torch.get_num_threads()``), ``device``, ``cpu_model``, ``input_size``.
    """
    if iters < 1:
        raise ValueError(f"iters must be >= 1, got {iters}")
    if warmup < 0:
        raise ValueError(f"warmup must be >= 0, got {warmup}")
    device = torch.device(device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)

    for _ in range(warmup):
        fn()
    sync()
    times_ms = []
    for _ in range(iters):
        start = time.perf_counter()
        fn()
        sync()
        times_ms.append((time.perf_counter() - start) * 1000.0)

    median_ms = statistics.median(times_ms)
    device_name = str(device)
    if device.type == "cuda":
        device_name = f"{device} ({torch.cuda.get_device_name(device)})"
    return {
        "median_ms": median_ms,
        "mean_ms": statistics.fmean(times_ms),
        "min_ms": min(times_ms),
        "fps": 1000.0 / median_ms if median_ms > 0 else float("inf"),
        "iters": iters,
        "threads": torch.get_num_threads(),
        "device": device_name,
        "cpu_model": cpu_model_name(),
        "input_size": list(input_size) if input_size is not None else None,
    }
