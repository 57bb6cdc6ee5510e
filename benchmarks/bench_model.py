"""Speed of FlowDepthNet variants I, V, VI on CPU: inference FPS, time shares, peak RSS, training step.

Run: ``pytest benchmarks/bench_model.py --benchmark-only -s``. Inference cases cover variant x
size (192x640, 320x1024) x mode x threads (1, 2):

- ``plain``: contiguous layout, ``predict(fast=False)`` (module by module, as trained);
- ``fast``: channels_last, ``predict`` (stacked estimators, see ``flowdepth.models.stacked``);
- ``sequence``: like ``fast`` through ``predict_sequence`` over 3 frames (each frame encoded
  once), time per pair;
- ``sequence-bf16``: ``sequence`` under ``torch.no_grad`` and ``torch.autocast("cpu",
  torch.bfloat16)`` (bfloat16 convolutions, float32 flows / cost volumes / warps). The other
  modes run under ``torch.inference_mode``.

Every case records FPS (median and best round, wall clock), the CPU time per pair, and the share
of the forward spent in flowdepth_ops and in convolutions, timed by wrapping the functions (the
profiler's per-op overhead inflates small ops). Denormals are flushed (docs/design.md §7). On a shared
machine the wall clock with 2 threads is unreliable; the 1-thread CPU time is the robust number.
Under ``--benchmark-disable`` (the CI smoke run) every case runs once on a tiny input.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import statistics
import subprocess
import sys
import time

import pytest
import torch
import torch.nn.functional as F

import flowdepth.models.baseline as baseline_module
import flowdepth.models.exchange as exchange_module
from flowdepth.inference import inference_precision
from flowdepth.models import FlowDepthNet, ModelConfig

SIZES = {"192x640": (192, 640), "320x1024": (320, 1024)}
SMOKE_SIZE = (64, 128)
VARIANTS = ("I", "V", "VI")
MODES = ("plain", "fast", "sequence", "sequence-bf16")
THREAD_COUNTS = (1, 2)
SEQUENCE_FRAMES = 3
# Table I, GPU, 1024x320 (variant I has no FPS in the paper)
PAPER_FPS = {"II": 12.8, "III": 11.9, "IV": 11.9, "V": 8.1, "VI": 7.7}
OP_NAMES = ("correlation", "dual_head_correlation", "dual_head_product", "backward_warp",
            "backward_warp_mask")  # fmt: skip
CONV_NAMES = ("conv2d", "conv_transpose2d")


def smoke(request) -> bool:
    return bool(request.config.getoption("benchmark_disable", False))


def image_size(request, size: str) -> tuple[int, int]:
    return SMOKE_SIZE if smoke(request) else SIZES[size]


@contextlib.contextmanager
def cpu_settings(threads: int):
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_num_threads(previous)
        torch.set_flush_denormal(False)


@contextlib.contextmanager
def timed_calls(totals: dict[str, float]):
    """Wrap the flowdepth_ops functions the model modules imported and ``F.conv2d`` /
    ``F.conv_transpose2d`` (what ``nn.Conv2d`` and the stacked estimators call), adding each
    one's wall time to ``totals[name]``."""
    targets = [(m, n) for m in (exchange_module, baseline_module) for n in OP_NAMES]
    targets += [(F, n) for n in CONV_NAMES]
    originals = []
    for module, name in targets:
        if not hasattr(module, name):
            continue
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
        for module, name, original in reversed(originals):
            setattr(module, name, original)


def build(variant: str, mode: str) -> FlowDepthNet:
    torch.manual_seed(0)
    model = FlowDepthNet(ModelConfig.variant(variant)).eval()
    if mode != "plain":
        model = model.to(memory_format=torch.channels_last)
    return model


def inference_region(mode: str):
    precision = "bfloat16" if mode == "sequence-bf16" else "float32"
    return inference_precision(precision, torch.device("cpu"))


def make_runner(model: FlowDepthNet, mode: str, height: int, width: int):
    """A callable running one measured unit (inside its no-grad / autocast region), and the
    number of pairs it predicts."""
    generator = torch.Generator().manual_seed(0)
    layout = torch.contiguous_format if mode == "plain" else torch.channels_last
    frames = [
        torch.rand(1, 3, height, width, generator=generator).contiguous(memory_format=layout)
        for _ in range(SEQUENCE_FRAMES)
    ]

    def run():
        with inference_region(mode):
            if mode.startswith("sequence"):
                return model.predict_sequence(frames)[-1]
            return model.predict(frames[0], frames[1], fast=mode == "fast")

    return run, SEQUENCE_FRAMES - 1 if mode.startswith("sequence") else 1


def time_shares(run) -> dict[str, float]:
    totals: dict[str, float] = {}
    with timed_calls(totals):
        start = time.perf_counter()
        run()
        total = time.perf_counter() - start
    ops = sum(v for k, v in totals.items() if k in OP_NAMES)
    convs = sum(v for k, v in totals.items() if k in CONV_NAMES)
    return {
        "flowdepth_ops_share": round(ops / total, 4),
        "conv_share": round(convs / total, 4),
        "share_by_call": {k: round(v / total, 4) for k, v in sorted(totals.items())},
    }


@pytest.mark.parametrize("threads", THREAD_COUNTS)
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("size", list(SIZES))
@pytest.mark.parametrize("variant", VARIANTS)
def test_inference_fps(benchmark, request, variant, size, mode, threads):
    if smoke(request) and (size != "192x640" or threads != 1 or variant == "V"):
        pytest.skip("smoke run: variants I and VI, one tiny size, one thread")
    height, width = image_size(request, size)
    model = build(variant, mode)
    run, pairs = make_runner(model, mode, height, width)
    wall, cpu = [], []

    def measured():
        start_wall, start_cpu = time.perf_counter(), time.process_time()
        out = run()
        wall.append((time.perf_counter() - start_wall) / pairs)
        cpu.append((time.process_time() - start_cpu) / pairs)
        return out

    with cpu_settings(threads):
        run()  # warm-up: oneDNN primitive creation for every conv shape
        wall.clear(), cpu.clear()
        out = benchmark.pedantic(measured, rounds=3, iterations=1, warmup_rounds=0)
        shares = time_shares(run)
    assert tuple(out.flow[0].shape) == (1, 2, height, width)
    fps = 1.0 / statistics.median(wall)
    benchmark.extra_info.update(
        {
            "variant": variant,
            "size": f"{height}x{width}",
            "mode": mode,
            "threads": threads,
            "fps": round(fps, 3),
            "best_fps": round(1.0 / min(wall), 3),
            "cpu_ms_per_pair": round(1e3 * statistics.median(cpu), 1),
            "load_average_1min": round(os.getloadavg()[0], 2),
            "paper_gpu_fps": PAPER_FPS.get(variant),
            "backend": os.environ.get("FLOWDEPTH_OPS_BACKEND", "auto"),
            **shares,
        }
    )
    print(
        f"\nvariant {variant} {height}x{width} {mode} {threads} thr: {fps:.2f} FPS "
        f"(best {1.0 / min(wall):.2f}), CPU {1e3 * statistics.median(cpu):.0f} ms/pair, "
        f"ops {100 * shares['flowdepth_ops_share']:.1f}%, convs {100 * shares['conv_share']:.1f}%, "
        f"load {os.getloadavg()[0]:.1f}"
    )


PEAK_RSS_SCRIPT = """
import sys, torch
from flowdepth.models import FlowDepthNet, ModelConfig


def status_mib(field):
    # VmHWM is this process's own high-water mark; getrusage's ru_maxrss is not: Linux carries
    # it over from the parent through fork and exec, so it starts at pytest's peak
    with open("/proc/self/status") as status:
        line = next(line for line in status if line.startswith(field + ":"))
    return int(line.split()[1]) / 1024


variant, mode, height, width = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
torch.set_num_threads(1)
model = FlowDepthNet(ModelConfig.variant(variant)).eval()
if mode == "fast":
    model = model.to(memory_format=torch.channels_last)
images = [torch.rand(1, 3, height, width) for _ in range(2)]
parameters = sum(p.numel() * p.element_size() for p in model.parameters()) / 2**20
before = status_mib("VmRSS")
with torch.inference_mode():
    model.predict(*images, fast=mode == "fast")
print(before, status_mib("VmHWM"), parameters)
"""
# Far above the 627 MiB measured at 320x1024 (benchmarks/README.md): a leak or a runaway
# allocation fails the run instead of being recorded as a number.
PEAK_RSS_CEILING_MIB = 4096


@pytest.mark.parametrize("mode", ["plain", "fast"])
@pytest.mark.parametrize("size", list(SIZES))
@pytest.mark.parametrize("variant", VARIANTS)
def test_peak_rss(benchmark, request, variant, size, mode):
    """Peak resident memory of one ``predict`` in a fresh process (Linux ``VmHWM``), and the
    resident set just before it (model and images built)."""
    if smoke(request) and (size != "192x640" or variant != "VI"):
        pytest.skip("smoke run: one case")
    height, width = image_size(request, size)
    command = [sys.executable, "-c", PEAK_RSS_SCRIPT, variant, mode, str(height), str(width)]

    def measure():
        done = subprocess.run(command, capture_output=True, text=True, check=True, timeout=600)
        return [float(v) for v in done.stdout.split()]

    before, peak, parameters = benchmark.pedantic(measure, rounds=1, iterations=1)
    # The model's weights are resident before predict (the fields are read in the right
    # units), and predict touches memory of its own, within a plausible ceiling.
    assert 0 < parameters < before < peak < PEAK_RSS_CEILING_MIB, (parameters, before, peak)
    benchmark.extra_info.update(
        {
            "variant": variant,
            "size": f"{height}x{width}",
            "mode": mode,
            "peak_rss_mib": round(peak, 1),
            "rss_before_predict_mib": round(before, 1),
        }
    )
    print(f"\nvariant {variant} {height}x{width} {mode}: peak RSS {peak:.0f} MiB")


# Sum of the mean |output| of 8 sigmoid disparity maps (at most 1 each) and the flows of an
# untrained network (a few pixels): far below this unless the step diverged.
LOSS_CEILING = 1000.0


@pytest.mark.parametrize("threads", THREAD_COUNTS)
@pytest.mark.parametrize("variant", VARIANTS)
def test_training_step(benchmark, request, variant, threads):
    """One training step at 192x640, B=1: ``forward(backward=True)`` (student, and the EMA
    teacher where present), a loss touching every output, backward, Adam, EMA update. The real
    photometric losses add to this; the network's part is what is measured."""
    if smoke(request) and (variant != "VI" or threads != 1):
        pytest.skip("smoke run: one case")
    height, width = image_size(request, "192x640")
    torch.manual_seed(0)
    model = FlowDepthNet(ModelConfig.variant(variant)).train()
    parameters = [p for group in model.parameter_groups().values() for p in group]
    optimiser = torch.optim.Adam(parameters, lr=1e-4)
    generator = torch.Generator().manual_seed(0)
    images = [torch.rand(1, 3, height, width, generator=generator) for _ in range(2)]
    steps = [0]

    def step():
        out = model(*images, backward=True)
        tensors = out.disp_t + out.disp_t1 + out.flow + out.flow_backward
        loss = sum(t.abs().mean() for t in tensors)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        model.update_teacher(steps[0])
        steps[0] += 1
        return loss.item()

    with cpu_settings(threads):
        first_loss = step()  # warm-up
        weights = [p.detach().clone() for p in parameters]
        start = time.perf_counter()
        loss = benchmark.pedantic(step, rounds=2, iterations=1)
        seconds = (time.perf_counter() - start) / 2
    # A real step: a finite, positive loss of the size of the network's outputs (disparities
    # in (0, 1), small flows at initialisation), and Adam moved the weights.
    assert math.isfinite(loss) and 0 < loss < LOSS_CEILING, (first_loss, loss)
    assert math.isfinite(first_loss) and 0 < first_loss < LOSS_CEILING, first_loss
    assert any(not torch.equal(w, p.detach()) for w, p in zip(weights, parameters, strict=True))
    assert math.isfinite(seconds) and seconds > 0
    benchmark.extra_info.update(
        {
            "variant": variant,
            "size": f"{height}x{width}",
            "threads": threads,
            "step_s": round(seconds, 3),
            "load_average_1min": round(os.getloadavg()[0], 2),
        }
    )
    print(
        f"\nvariant {variant} training step {height}x{width} {threads} thr: {seconds:.2f} s "
        f"(load {os.getloadavg()[0]:.1f})"
    )


def test_quick_network_script_runs(capsys):
    """``quick_network.py`` (variants I and VI side by side) runs and prints its table."""
    import quick_network

    threads = torch.get_num_threads()
    try:
        assert quick_network.main(["--size", "64x128", "--rounds", "1", "--threads", "1"]) == 0
    finally:
        torch.set_num_threads(threads)
        torch.set_flush_denormal(False)
    printed = capsys.readouterr().out
    assert "| VI sequence |" in printed and "| I plain |" in printed


def test_profile_inference_script_runs(capsys):
    """``profile_inference.py`` profiles a pair in both precisions and prints the families."""
    import profile_inference

    threads = torch.get_num_threads()
    try:
        argv = ["--size", "64x128", "--frames", "2", "--threads", "1"]
        assert profile_inference.main(argv) == 0
    finally:
        torch.set_num_threads(threads)
        torch.set_flush_denormal(False)
    printed = capsys.readouterr().out
    assert "float32:" in printed and "bfloat16:" in printed and "conv forward" in printed


def test_report_model_renders_every_table(tmp_path):
    """``report_model.py`` turns this file's JSON rows into the README tables."""
    import json

    import report_model

    def inference(variant, mode, fps):
        info = {"variant": variant, "size": "192x640", "threads": 2, "mode": mode, "fps": fps}
        info.update(best_fps=fps * 1.1, cpu_ms_per_pair=900.0, conv_share=0.8)
        return {"extra_info": dict(info, flowdepth_ops_share=0.02)}

    rows = [inference("I", "plain", 2.0), inference("VI", "plain", 1.5)]
    rows.append(inference("VI", "sequence", 3.0))
    rows.append({"extra_info": {"variant": "VI", "size": "192x640", "mode": "fast",
                                "peak_rss_mib": 900.0, "rss_before_predict_mib": 300.0}})  # fmt: skip
    rows.append({"extra_info": {"variant": "VI", "size": "192x640", "threads": 1, "step_s": 2.5}})
    path = tmp_path / "model.json"
    path.write_text(json.dumps({"benchmarks": rows, "machine_info": {"cpu_model": "test CPU"}}))
    output = tmp_path / "tables.md"
    assert report_model.main([str(path), "-o", str(output)]) == 0
    text = output.read_text()
    assert "| 192x640 | 2 | plain | 2.00 (2.20) |  | 1.50 (1.65) | 0.75 | 0.75 |" in text
    assert "| 192x640 | 2 | sequence |  |  | 3.00 (3.30) |  | 1.50 |" in text
    assert "| VI | 192x640 | fast | 900 | 300 |" in text and "| VI | 192x640 | 1 | 2.50 |" in text
    assert "test CPU" in text
