"""Shared benchmark settings: the thread count, denormal flushing and run metadata."""

from __future__ import annotations

import platform

import pytest
import torch

THREADS = 2


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as info:
            for line in info:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def pytest_benchmark_update_machine_info(config, machine_info):
    import flowdepth_ops

    machine_info["cpu_model"] = cpu_model()
    machine_info["torch_version"] = torch.__version__
    machine_info["torch_threads"] = THREADS
    machine_info["flowdepth_ops_backends"] = {
        name: {"available": ok, "why": why}
        for name, (ok, why) in flowdepth_ops.available_backends().items()
    }


@pytest.fixture
def two_threads():
    """Runs the benchmark with ``THREADS`` intra-op threads and denormals flushed."""
    threads = torch.get_num_threads()
    torch.set_num_threads(THREADS)
    torch.set_flush_denormal(True)
    yield THREADS
    torch.set_num_threads(threads)
    torch.set_flush_denormal(False)
