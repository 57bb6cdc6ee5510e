"""What the benchmarks share (the scripts and ``conftest.py``, so that no benchmark module
imports another): the machine they ran on, its arithmetic rate, the sizes they run at and the
op families the profiles group time by."""

from __future__ import annotations

import platform
import time

import torch


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (``platform.processor()`` elsewhere)."""
    try:
        with open("/proc/cpuinfo") as info:
            for line in info:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


# PWC-Net feature pyramid of a 1024x320 input: level -> (C, H, W).
PWC_LEVELS = {
    "L6": (196, 5, 16),
    "L5": (128, 10, 32),
    "L4": (96, 20, 64),
    "L3": (64, 40, 128),
    "L2": (32, 80, 256),
}


def matmul_gflops(dtype: torch.dtype = torch.float32, size: int = 2048, repeats: int = 5) -> float:
    """This machine's rate for one ``size``-cubed matrix product in ``dtype`` (GFLOP/s, wall
    time, the threads torch is set to): the arithmetic limit the profiles compare against."""
    a, b = torch.randn(size, size).to(dtype), torch.randn(size, size).to(dtype)
    for _ in range(2):
        a @ b
    start = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2 * size**3 * repeats / (time.perf_counter() - start) / 1e9


# Profiler op families, by a substring of the op's name; the first family that matches wins.
OP_FAMILIES = [
    ("conv backward", ("convolution_backward",)),
    ("conv forward", ("mkldnn_convolution", "_convolution", "conv2d")),
    ("custom ops", ("flowdepth_ops",)),
    ("pooling", ("pool",)),
    ("copy / cat", ("aten::copy_", "aten::cat", "aten::clone", "contiguous")),
    ("padding", ("pad",)),
    ("activations", ("elu", "leaky_relu", "relu", "clamp_min", "sigmoid", "softmax")),
    ("resampling", ("upsample", "pixel_shuffle")),
    ("norms", ("batch_norm", "vector_norm")),
    ("optimiser", ("adam", "_foreach")),
    ("data loading", ("dataloader",)),
]


def op_family(name: str) -> str:
    """The :data:`OP_FAMILIES` label of a profiler op name, ``"other"`` when none matches."""
    lowered = name.lower()
    for label, needles in OP_FAMILIES:
        if any(needle in lowered for needle in needles):
            return label
    return "other"


def convolution_flops(profiler) -> float:
    """FLOPs of the outermost ``aten::conv2d`` calls of a ``torch.profiler.profile`` run with
    ``with_flops=True`` (under autocast conv2d re-enters itself, which would count twice)."""
    total = 0.0
    for event in profiler.events():
        if event.name != "aten::conv2d" or not event.flops:
            continue
        parent = event.cpu_parent
        while parent is not None and parent.name != "aten::conv2d":
            parent = parent.cpu_parent
        if parent is None:
            total += event.flops
    return total
