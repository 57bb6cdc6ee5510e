"""Inference speed of FlowDepthNet variants I, V, VI on CPU (2 threads), beside the paper's GPU FPS.

Run: ``pytest benchmarks/bench_model.py --benchmark-only``. Each case records in the JSON's
``extra_info``: FPS, the share of the forward spent inside flowdepth_ops (correlation, warps,
dual-head products; timed by wrapping the functions the model calls), threads, backend, CPU
and torch version. Denormals are flushed, as DESIGN §7 asks of CPU timings.
"""

from __future__ import annotations

import contextlib
import functools
import os
import platform
import time

import pytest
import torch

import flowdepth.models.baseline as baseline_module
import flowdepth.models.exchange as exchange_module
from flowdepth.models import FlowDepthNet, ModelConfig

THREADS = 2
SIZES = {"192x640": (192, 640), "320x1024": (320, 1024)}
VARIANTS = ("I", "V", "VI")
# channels_last lets oneDNN skip layout reorders around every conv (DESIGN §7: 1.2-1.9x)
LAYOUTS = {"contiguous": torch.contiguous_format, "channels_last": torch.channels_last}
# Table I, GPU, 1024x320 (variant I has no FPS in the paper; III/IV are 11.9)
PAPER_FPS = {"II": 12.8, "III": 11.9, "IV": 11.9, "V": 8.1, "VI": 7.7}
OP_NAMES = ("correlation", "dual_head_correlation", "dual_head_product", "backward_warp",
            "backward_warp_mask")  # fmt: skip


@pytest.fixture(scope="module", autouse=True)
def cpu_settings():
    threads = torch.get_num_threads()
    torch.set_flush_denormal(True)
    torch.set_num_threads(THREADS)
    yield
    torch.set_num_threads(threads)
    torch.set_flush_denormal(False)


@contextlib.contextmanager
def timed_ops(totals: dict[str, float]):
    """Wrap the flowdepth_ops functions the model modules imported, adding their wall time."""
    originals = []
    for module in (exchange_module, baseline_module):
        for name in OP_NAMES:
            if hasattr(module, name):
                original = getattr(module, name)

                @functools.wraps(original)
                def wrapper(*args, _original=original, _name=name, **kwargs):
                    start = time.perf_counter()
                    result = _original(*args, **kwargs)
                    totals[_name] = totals.get(_name, 0.0) + time.perf_counter() - start
                    return result

                originals.append((module, name, original))
                setattr(module, name, wrapper)
    try:
        yield
    finally:
        for module, name, original in originals:
            setattr(module, name, original)


def ops_share(model: FlowDepthNet, images) -> tuple[float, dict[str, float]]:
    totals: dict[str, float] = {}
    with torch.inference_mode(), timed_ops(totals):
        start = time.perf_counter()
        model.predict(*images)
        total = time.perf_counter() - start
    return sum(totals.values()) / total, {k: round(v / total, 4) for k, v in totals.items()}


@pytest.mark.parametrize("layout", list(LAYOUTS))
@pytest.mark.parametrize("size", list(SIZES))
@pytest.mark.parametrize("variant", VARIANTS)
def test_inference_fps(benchmark, variant, size, layout):
    height, width = SIZES[size]
    torch.manual_seed(0)
    model = FlowDepthNet(ModelConfig.variant(variant)).eval().to(memory_format=LAYOUTS[layout])
    generator = torch.Generator().manual_seed(0)
    images = tuple(
        torch.rand(1, 3, height, width, generator=generator).contiguous(
            memory_format=LAYOUTS[layout]
        )
        for _ in range(2)
    )

    def run():
        with torch.inference_mode():
            return model.predict(*images)

    run()  # warm-up: oneDNN primitive creation for every conv shape
    out = benchmark.pedantic(run, rounds=3, iterations=1, warmup_rounds=1)
    assert tuple(out.flow[0].shape) == (1, 2, height, width)
    share, per_op = ops_share(model, images)
    fps = 1.0 / benchmark.stats.stats.mean
    best_fps = 1.0 / benchmark.stats.stats.min  # the least disturbed round on a shared machine
    benchmark.extra_info.update(
        {
            "variant": variant,
            "size": size,
            "layout": layout,
            "fps": round(fps, 3),
            "best_fps": round(best_fps, 3),
            "paper_gpu_fps": PAPER_FPS.get(variant),
            "flowdepth_ops_share": round(share, 4),
            "flowdepth_ops_share_by_op": per_op,
            "threads": torch.get_num_threads(),
            "backend": os.environ.get("FLOWDEPTH_OPS_BACKEND", "auto"),
            "cpu": platform.processor() or platform.machine(),
            "torch": torch.__version__,
        }
    )
    print(
        f"\nvariant {variant} {size} {layout}: {fps:.2f} FPS (best round {best_fps:.2f}) on CPU "
        f"({THREADS} threads), "
        f"flowdepth_ops {100 * share:.1f}% of forward; paper GPU: {PAPER_FPS.get(variant, '-')}"
    )
