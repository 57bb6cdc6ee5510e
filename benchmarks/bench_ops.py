"""flowdepth_ops on CPU: C++ backend vs the pure-torch reference at PWC-Net pyramid sizes.

Run ``pytest benchmarks/bench_ops.py --benchmark-only``; under ``--benchmark-disable`` (CI) each
case runs once as a smoke test. ``extra_info`` holds the FLOP and byte counts of a forward
(correlation: 2*B*H*W*D^2*C FLOP) and, when timed, GFLOP/s and GB/s of the median.
"""

from __future__ import annotations

import pytest
import torch

import flowdepth_ops  # noqa: F401 - registers the C++ implementations
from flowdepth_ops import _dispatch, reference

# PWC-Net feature pyramid of a 1024x320 input: level -> (C, H, W)
LEVELS = {
    "L6": (196, 5, 16),
    "L5": (128, 10, 32),
    "L4": (96, 20, 64),
    "L3": (64, 40, 128),
    "L2": (32, 80, 256),
}
MAX_DISPLACEMENT = 4


def inputs(level: str, batch: int, requires_grad: bool):
    channels, height, width = LEVELS[level]
    generator = torch.Generator().manual_seed(0)

    def make(c):
        return torch.randn(batch, c, height, width, generator=generator).requires_grad_(
            requires_grad
        )

    return make(channels), make(channels), make(2)


def record_rates(benchmark, flop: float, nbytes: float) -> None:
    benchmark.extra_info.update(flop=flop, bytes=nbytes, threads=torch.get_num_threads())
    stats = getattr(benchmark, "stats", None)
    if stats is not None and getattr(stats, "stats", None) is not None and stats.stats.median > 0:
        benchmark.extra_info["gflops"] = flop / stats.stats.median / 1e9
        benchmark.extra_info["gbytes_per_s"] = nbytes / stats.stats.median / 1e9


def run(op: str, backend: str, level: str, batch: int, with_backward: bool):
    """The timed callable and its inputs ``(f1, f2, flow)``."""
    impl = _dispatch.CPP.implementation(op) if backend == "cpp" else getattr(reference, op)
    if impl is None:
        pytest.skip("flowdepth_ops._C is not built")
    f1, f2, flow = inputs(level, batch, with_backward)
    args = (f1, f2, MAX_DISPLACEMENT) if op == "correlation" else (f2, flow)

    def forward():
        with torch.no_grad():
            return impl(*args)

    def forward_backward():
        out = impl(*args)
        return torch.autograd.grad(out, args[:2], torch.ones_like(out))

    return (forward_backward if with_backward else forward), (f1, f2, flow)


@pytest.mark.parametrize("with_backward", [False, True], ids=["forward", "forward_backward"])
@pytest.mark.parametrize("backend", ["cpp", "reference"])
@pytest.mark.parametrize("level", ["L3", "L2"])
def test_correlation(benchmark, two_threads, level, backend, with_backward):
    function, (f1, _, _) = run("correlation", backend, level, 1, with_backward)
    benchmark(function)
    batch, channels, height, width = f1.shape
    displacements = (2 * MAX_DISPLACEMENT + 1) ** 2
    record_rates(benchmark, 2.0 * batch * height * width * displacements * channels,
                 4.0 * batch * height * width * (2 * channels + displacements))  # fmt: skip


@pytest.mark.parametrize("with_backward", [False, True], ids=["forward", "forward_backward"])
@pytest.mark.parametrize("backend", ["cpp", "reference"])
@pytest.mark.parametrize("level", ["L3", "L2"])
def test_backward_warp(benchmark, two_threads, level, backend, with_backward):
    function, (f1, _, _) = run("backward_warp", backend, level, 1, with_backward)
    benchmark(function)
    batch, channels, height, width = f1.shape
    record_rates(benchmark, 8.0 * batch * height * width * channels,
                 4.0 * batch * height * width * (2 * channels + 2))  # fmt: skip
