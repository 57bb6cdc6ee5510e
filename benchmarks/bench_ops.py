"""flowdepth_ops on CPU: the C++ backend vs the pure-torch reference (and spatial-correlation-sampler
when importable) at the PWC-Net pyramid sizes of a 1024x320 input, batch 1 and 4.

``pytest benchmarks/bench_ops.py --benchmark-only --benchmark-json=ops.json`` runs them all;
``python benchmarks/report.py ops.json`` prints the markdown table. Under ``--benchmark-disable``
(CI smoke) only the small levels run, once each.

``extra_info`` of each case: op, level, batch, backend, pass, threads, the FLOP and byte counts
(correlation forward: 2*B*H*W*D^2*C FLOP; forward+backward counts 3 such passes), GFLOP/s and
GB/s of the median, and for correlation forward+backward the peak extra memory (measured in a
fresh process, see ``peak_extra_memory``) as bytes and as a ratio to inputs + output.
"""

from __future__ import annotations

import ctypes
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from machine import PWC_LEVELS, cpu_model

import flowdepth_ops  # noqa: F401 - registers the C++ implementations
from flowdepth_ops import _dispatch, reference

# The PWC-Net levels of a 1024x320 input, and "large": L2 of 2048x640.
LEVELS = {**PWC_LEVELS, "large": (32, 160, 512)}
CASES = [(level, batch) for level in LEVELS if level != "large" for batch in (1, 4)]
CASES.append(("large", 1))
SMOKE_CASES = {("L6", 1), ("L5", 1)}
MAX_DISPLACEMENT = 4
DISPLACEMENTS = (2 * MAX_DISPLACEMENT + 1) ** 2
PASSES = ["forward", "forward_backward"]
# Each timed case aims at about this many seconds of rounds (at least MIN_ROUNDS).
TARGET_SECONDS, MIN_ROUNDS, MAX_ROUNDS = 2.0, 3, 50


def case_id(case) -> str:
    level, batch = case
    return f"{level}-B{batch}"


def features(level: str, batch: int, channels: int | None = None, requires_grad=False, seed=0):
    """(B, C, H, W) standard-normal features of ``level`` (``channels`` overrides C)."""
    default_channels, height, width = LEVELS[level]
    generator = torch.Generator().manual_seed(seed)
    shape = (batch, channels or default_channels, height, width)
    return torch.randn(shape, generator=generator).requires_grad_(requires_grad)


def sampler_correlation():
    """spatial-correlation-sampler as ``correlation(f1, f2, md)`` (mean over C), or skip."""
    module = pytest.importorskip("spatial_correlation_sampler")
    sampler = module.SpatialCorrelationSampler(
        kernel_size=1, patch_size=2 * MAX_DISPLACEMENT + 1, stride=1, padding=0
    )

    def correlation(f1, f2, max_displacement):
        out = sampler(f1, f2)
        batch, _, _, height, width = out.shape
        return out.view(batch, -1, height, width) / f1.shape[1]

    return correlation


def correlation_impl(backend: str):
    if backend == "sampler":
        return sampler_correlation()
    if backend == "reference":
        return reference.correlation
    impl = _dispatch.CPP.implementation("correlation")
    if impl is None:
        pytest.skip("flowdepth_ops._C is not built")
    return impl


def callable_for(impl, args, differentiable, with_backward):
    """A no-argument function: ``impl(*args)`` under no_grad, or forward + backward."""
    if not with_backward:

        def forward():
            with torch.no_grad():
                return impl(*args)

        return forward
    weight = None

    def forward_backward():
        nonlocal weight
        out = impl(*args)
        if weight is None:
            weight = torch.ones_like(out)
        return torch.autograd.grad(out, differentiable, weight)

    return forward_backward


def run_benchmark(benchmark, function, info: dict, flop: float, nbytes: float) -> None:
    """Times ``function`` with a round count sized by one warm-up call; fills extra_info."""
    if getattr(benchmark, "disabled", False):  # smoke run: once, no timing
        benchmark(function)
        return
    start = time.perf_counter()
    function()
    first = time.perf_counter() - start
    rounds = int(min(MAX_ROUNDS, max(MIN_ROUNDS, TARGET_SECONDS / max(first, 1e-6))))
    benchmark.pedantic(function, rounds=rounds, iterations=1, warmup_rounds=0)
    benchmark.extra_info.update(info)
    benchmark.extra_info.update(
        flop=flop, bytes=nbytes, threads=torch.get_num_threads(), cpu_model=cpu_model()
    )
    stats = getattr(benchmark, "stats", None)
    median = getattr(getattr(stats, "stats", None), "median", 0.0) if stats is not None else 0.0
    if median > 0:
        benchmark.extra_info["gflops"] = flop / median / 1e9
        benchmark.extra_info["gbytes_per_s"] = nbytes / median / 1e9


def correlation_counts(batch, channels, height, width, with_backward):
    """(FLOP, bytes) of one forward, or of forward + the two gradient passes."""
    pixels = batch * height * width
    flop = 2.0 * pixels * DISPLACEMENTS * channels
    nbytes = 4.0 * pixels * (2 * channels + DISPLACEMENTS)
    if with_backward:
        return 3 * flop, nbytes + 4.0 * pixels * (DISPLACEMENTS + 4 * channels)
    return flop, nbytes


def skip_unless_smoke_case(smoke: bool, case) -> None:
    if smoke and tuple(case) not in SMOKE_CASES:
        pytest.skip("benchmark smoke run (--benchmark-disable): small levels only")


@pytest.mark.parametrize("with_backward", [False, True], ids=PASSES)
@pytest.mark.parametrize("threads", [1, 2], ids=["1t", "2t"])
@pytest.mark.parametrize("backend", ["cpp", "reference", "sampler"])
@pytest.mark.parametrize("case", CASES, ids=case_id)
def test_correlation(benchmark, set_threads, smoke, case, backend, threads, with_backward):
    skip_unless_smoke_case(smoke, case)
    if threads == 1 and backend != "cpp":
        pytest.skip("1-thread runs only for the C++ backend (thread scaling)")
    set_threads(threads)
    level, batch = case
    impl = correlation_impl(backend)
    f1 = features(level, batch, requires_grad=with_backward, seed=0)
    f2 = features(level, batch, requires_grad=with_backward, seed=1)
    function = callable_for(impl, (f1, f2, MAX_DISPLACEMENT), (f1, f2), with_backward)
    channels, height, width = LEVELS[level]
    info = dict(op="correlation", level=level, batch=batch, backend=backend)
    info["pass"] = PASSES[with_backward]
    if with_backward and backend != "sampler" and threads == 2 and not smoke:
        info.update(peak_extra_memory("correlation", backend, level, batch))
    run_benchmark(
        benchmark,
        function,
        info,
        *correlation_counts(batch, channels, height, width, with_backward),
    )


@pytest.mark.parametrize("with_backward", [False, True], ids=PASSES)
@pytest.mark.parametrize("backend", ["cpp", "reference"])
@pytest.mark.parametrize("level", ["L5", "L3", "L2"])
def test_correlation_bfloat16(benchmark, two_threads, smoke, level, backend, with_backward):
    """bfloat16 inputs: the C++ op accumulates in float32; the reference runs in bfloat16."""
    if smoke and (level != "L5" or backend != "cpp"):
        pytest.skip("benchmark smoke run (--benchmark-disable): one C++ case only")
    if backend == "reference" and with_backward and level != "L5":
        pytest.skip("bfloat16 reference backward takes minutes per call at this size")
    impl = correlation_impl(backend)
    f1 = features(level, 1, seed=0).bfloat16().requires_grad_(with_backward)
    f2 = features(level, 1, seed=1).bfloat16().requires_grad_(with_backward)
    function = callable_for(impl, (f1, f2, MAX_DISPLACEMENT), (f1, f2), with_backward)
    channels, height, width = LEVELS[level]
    flop, nbytes = correlation_counts(1, channels, height, width, with_backward)
    info = dict(op="correlation_bfloat16", level=level, batch=1, backend=backend)
    info["pass"] = PASSES[with_backward]
    run_benchmark(benchmark, function, info, flop, nbytes / 2)


def warp_impl(backend: str):
    if backend == "reference":
        return reference.backward_warp
    impl = _dispatch.CPP.implementation("backward_warp")
    if impl is None:
        pytest.skip("flowdepth_ops._C is not built")
    return impl


@pytest.mark.parametrize("with_backward", [False, True], ids=PASSES)
@pytest.mark.parametrize("backend", ["cpp", "reference"])
@pytest.mark.parametrize("case", CASES, ids=case_id)
def test_backward_warp(benchmark, two_threads, smoke, case, backend, with_backward):
    """PWC-Net's warp of the level's f2 features by the upsampled flow (C channels)."""
    skip_unless_smoke_case(smoke, case)
    level, batch = case
    x = features(level, batch, requires_grad=with_backward, seed=1)
    flow = (3.0 * features(level, batch, channels=2, seed=2)).requires_grad_(with_backward)
    function = callable_for(warp_impl(backend), (x, flow), (x, flow), with_backward)
    channels, height, width = LEVELS[level]
    pixels = batch * height * width
    flop, nbytes = 8.0 * pixels * channels, 4.0 * pixels * (2 * channels + 2)
    if with_backward:
        flop, nbytes = 3 * flop, 3 * nbytes
    info = dict(op="backward_warp", level=level, batch=batch, backend=backend)
    info["pass"] = PASSES[with_backward]
    run_benchmark(benchmark, function, info, flop, nbytes)


def dual_head_impl(variant: str):
    """``fused``: the C++ fused op; ``materialised``: C++ correlation of C++ dual_head_products;
    ``reference``: the pure-torch composition."""
    if variant == "reference":
        return reference.dual_head_correlation
    fused = _dispatch.CPP.implementation("dual_head_correlation")
    if fused is None:
        pytest.skip("flowdepth_ops._C is not built")
    if variant == "fused":
        return fused
    correlation = _dispatch.CPP.implementation("correlation")
    product = _dispatch.CPP.implementation("dual_head_product")

    def materialised(f1, m1, f2, m2, max_displacement):
        return correlation(product(f1, m1), product(f2, m2), max_displacement)

    return materialised


@pytest.mark.parametrize("with_backward", [False, True], ids=PASSES)
@pytest.mark.parametrize("variant", ["fused", "materialised", "reference"])
@pytest.mark.parametrize(
    "case", [("L5", 1), ("L3", 1), ("L3", 4), ("L2", 1), ("L2", 4)], ids=case_id
)
def test_dual_head_correlation(benchmark, two_threads, smoke, case, variant, with_backward):
    """K = 2 heads (rigid / non-rigid masks)."""
    if smoke and case != ("L5", 1):
        pytest.skip("benchmark smoke run (--benchmark-disable): one case only")
    level, batch = case
    f1 = features(level, batch, requires_grad=with_backward, seed=0)
    f2 = features(level, batch, requires_grad=with_backward, seed=1)
    m1 = torch.sigmoid(features(level, batch, channels=2, seed=2)).requires_grad_(with_backward)
    m2 = torch.sigmoid(features(level, batch, channels=2, seed=3)).requires_grad_(with_backward)
    args = (f1, m1, f2, m2, MAX_DISPLACEMENT)
    function = callable_for(dual_head_impl(variant), args, args[:4], with_backward)
    channels, height, width = LEVELS[level]
    # Counted as the fused op's work: C + K channels per displacement.
    flop, nbytes = correlation_counts(batch, channels + 2, height, width, with_backward)
    info = dict(op="dual_head_correlation", level=level, batch=batch, backend=variant)
    info["pass"] = PASSES[with_backward]
    run_benchmark(benchmark, function, info, flop, nbytes)


def peak_extra_memory(op: str, backend: str, level: str, batch: int) -> dict:
    """Peak memory of one forward+backward beyond the inputs and the incoming gradient.

    Runs in a fresh interpreter (so memory cached from earlier cases cannot hide the peak): the
    resident-set high-water mark (VmHWM, reset just before the call) minus the resident set
    just before it.
    """
    command = [sys.executable, __file__, "--peak-memory", op, backend, level, str(batch)]
    env = {**os.environ, "OMP_NUM_THREADS": "2"}
    done = subprocess.run(command, capture_output=True, text=True, timeout=600, env=env)
    if done.returncode != 0:
        return {"peak_memory_error": done.stderr[-500:]}
    return json.loads(done.stdout.strip().splitlines()[-1])


def _status_bytes(field: str) -> int:
    """A ``/proc/self/status`` memory field (``VmRSS``, ``VmHWM``) in bytes."""
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    raise RuntimeError(f"{field} not in /proc/self/status")


def _release_free_memory() -> None:
    """glibc ``malloc_trim(0)``: returns freed heap memory to the OS (no-op elsewhere)."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def _reset_peak_rss() -> None:
    """Sets the high-water mark to the current RSS (Linux >= 4.0), else leaves it."""
    try:
        with open("/proc/self/clear_refs", "w") as clear_refs:
            clear_refs.write("5")
    except OSError:
        pass


def _measure_peak_memory(op: str, backend: str, level: str, batch: int) -> dict:
    torch.set_num_threads(2)
    impl = correlation_impl(backend)
    f1 = features(level, batch, requires_grad=True, seed=0)
    f2 = features(level, batch, requires_grad=True, seed=1)
    channels, height, width = LEVELS[level]
    weight = torch.ones(batch, DISPLACEMENTS, height, width)
    # Warm up on the same case first (thread pools, per-thread malloc arenas and lazy
    # initialisation take tens of MB once per process), then hand freed memory back to the
    # OS so that the measured call has to touch fresh pages for everything it allocates.
    torch.autograd.grad(impl(f1, f2, MAX_DISPLACEMENT), (f1, f2), weight)
    _release_free_memory()
    _reset_peak_rss()
    before = _status_bytes("VmRSS")
    out = impl(f1, f2, MAX_DISPLACEMENT)
    grads = torch.autograd.grad(out, (f1, f2), weight)
    peak = _status_bytes("VmHWM") - before
    del grads
    io_bytes = 4 * batch * height * width * (2 * channels + DISPLACEMENTS)
    return {"peak_extra_bytes": peak, "peak_extra_ratio": peak / io_bytes}


if __name__ == "__main__" and len(sys.argv) == 6 and sys.argv[1] == "--peak-memory":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    _, _, op_name, backend_name, level_name, batch_size = sys.argv
    print(json.dumps(_measure_peak_memory(op_name, backend_name, level_name, int(batch_size))))


def test_quick_ratios_script_runs(tmp_path, capsys):
    """``quick_ratios.py`` (the short interleaved re-check) runs and prints its table."""
    if _dispatch.CPP.implementation("correlation") is None:
        pytest.skip("flowdepth_ops._C is not built")
    import quick_ratios

    threads = torch.get_num_threads()
    try:
        assert (
            quick_ratios.main(
                ["--rounds", "1", "--cases", "L3B1", "--json", str(tmp_path / "q.json")]
            )
            == 0
        )
    finally:
        torch.set_num_threads(threads)
    printed = capsys.readouterr().out
    assert "| L3 B=1 |" in printed
    assert len(json.loads((tmp_path / "q.json").read_text())["rows"]) == 1


def test_roofline_script_runs(tmp_path, capsys):
    """``roofline.py`` runs every op and pass with its floors and writes the rows."""
    if _dispatch.CPP.implementation("correlation") is None:
        pytest.skip("flowdepth_ops._C is not built")
    import roofline

    threads = torch.get_num_threads()
    out = tmp_path / "roofline.json"
    try:
        arguments = ["--levels", "L6", "--batches", "1", "--seconds", "0.001", "--json", str(out)]
        assert roofline.main(arguments) == 0
    finally:
        torch.set_num_threads(threads)
    assert "| correlation | forward | L6 | 1 |" in capsys.readouterr().out
    rows = json.loads(out.read_text())["rows"]
    ops = {row["op"] for row in rows}
    assert {"correlation", "backward_warp", "dual_head_correlation", "warp_correlation"} <= ops
    assert all(row["times_floor"] > 0 and row["bytes"] > 0 for row in rows)
