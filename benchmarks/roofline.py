"""How far each C++ op is from what the machine allows: a roofline table, measured in one run.

    python benchmarks/roofline.py [--threads 2] [--levels L6,L5,L4,L3,L2] [--batches 1,4]
        [--seconds 0.4] [--json roofline.json]

For every op and pass at the PWC-Net levels of a 1024x320 input (batch 1 and 4) it prints the
median time, the bytes the op must move at least (inputs read once, outputs written once,
float32) and its FLOPs, the achieved GB/s and GFLOP/s, and two floors measured in the same run:

- the memory floor: a ``copy_`` of the same number of bytes (half read, half written), so the
  floor sits in the same cache level as the op's data (the footer adds the main-memory copy
  rate, the floor for data that does not stay in cache);
- the compute floor: the FLOPs at the rate of a float32 matmul (sgemm) of this run.

``× copy`` is the time over the memory floor, ``× floor`` over the larger of the two floors:
1.0 is the limit of this machine.
spatial-correlation-sampler, when importable, gets rows of its own. Ops and passes:
``correlation`` (max displacement 4), ``backward_warp`` (C channels, flow ~ 3 px),
``dual_head_correlation`` (K = 2), ``warp_correlation`` (PWC-Net's warp then correlate),
each forward and forward + backward.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from collections.abc import Callable

import torch
from machine import PWC_LEVELS, cpu_model

import flowdepth_ops  # noqa: F401 - registers the C++ implementations
from flowdepth_ops import _dispatch

LEVELS = PWC_LEVELS
MAX_DISPLACEMENT = 4
D2 = (2 * MAX_DISPLACEMENT + 1) ** 2
HEADS = 2
FLOAT = 4  # bytes


def counts(op: str, backward: bool, batch: int, channels: int, height: int, width: int):
    """(bytes, FLOP) an op must at least move and compute: every input read once, every
    output written once; the backward reads the incoming gradient and the forward's inputs
    and writes one gradient per differentiable input."""
    pixels = batch * height * width
    if op in ("correlation", "sampler"):
        inputs, outputs, flop = 2 * channels, D2, 2 * D2 * channels
    elif op == "backward_warp":
        inputs, outputs, flop = channels + 2, channels, 8 * channels
    elif op == "dual_head_correlation":
        inputs, outputs = 2 * (channels + HEADS), D2
        flop = D2 * (2 * channels + 2 * HEADS + 1)  # feature dot, mask dot, their product
    elif op == "warp_correlation":
        inputs, outputs, flop = 2 * channels + 2, D2, 2 * D2 * channels + 8 * channels
    else:
        raise ValueError(f"unknown op {op}")
    nbytes, total = (inputs + outputs) * pixels * FLOAT, flop * pixels
    if backward:  # + read grad_output and the inputs, write the input gradients
        nbytes += (outputs + 2 * inputs) * pixels * FLOAT
        total *= 3
    return float(nbytes), float(total)


def median_seconds(function: Callable[[], object], seconds: float) -> float:
    """Median wall time of ``function`` over about ``seconds`` of calls (at least 5)."""
    function()
    start = time.perf_counter()
    function()
    first = max(time.perf_counter() - start, 1e-6)
    times = []
    for _ in range(max(5, min(200, int(seconds / first)))):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def copy_floor(nbytes: float, seconds: float) -> float:
    """Seconds of a ``copy_`` that reads nbytes / 2 and writes nbytes / 2."""
    elements = max(1, int(nbytes / 2 / FLOAT))
    source, target = torch.randn(elements), torch.empty(elements)
    return median_seconds(lambda: target.copy_(source), seconds)


def dram_copy_rate(seconds: float) -> float:
    """Bytes/s (read + written) of a 128 MB -> 128 MB ``copy_``: main-memory bandwidth."""
    elements = 32 * 2**20
    source, target = torch.randn(elements), torch.empty(elements)
    return 2 * FLOAT * elements / median_seconds(lambda: target.copy_(source), seconds)


def sgemm_rate(seconds: float) -> float:
    """FLOP/s of a float32 1024 x 1024 x 1024 matmul (torch's BLAS)."""
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    return 2 * 1024**3 / median_seconds(lambda: a @ b, seconds)


def inputs_of(op: str, batch: int, channels: int, height: int, width: int, grad: bool):
    generator = torch.Generator().manual_seed(0)

    def tensor(c, scale=1.0, positive=False):
        draw = torch.rand if positive else torch.randn
        return (scale * draw(batch, c, height, width, generator=generator)).requires_grad_(grad)

    if op in ("correlation", "sampler"):
        return (tensor(channels), tensor(channels))
    if op == "backward_warp":
        return (tensor(channels), tensor(2, 3.0))
    if op == "dual_head_correlation":  # f1, m1, f2, m2
        masks = (tensor(HEADS, positive=True), tensor(HEADS, positive=True))
        return (tensor(channels), masks[0], tensor(channels), masks[1])
    return (tensor(channels), tensor(channels), tensor(2, 3.0))


def op_call(op: str) -> Callable | None:
    """The C++ op (or the peer) as ``f(*inputs)``; None when it is not available."""
    if op == "sampler":
        try:
            from spatial_correlation_sampler import SpatialCorrelationSampler
        except ImportError:
            return None
        sampler = SpatialCorrelationSampler(1, 2 * MAX_DISPLACEMENT + 1, 1, 0, 1)
        return lambda f1, f2: sampler(f1, f2).flatten(1, 2) / f1.shape[1]
    implementation = _dispatch.CPP.implementation(op)
    if implementation is None:
        return None
    if op in ("correlation", "dual_head_correlation"):
        return lambda *inputs: implementation(*inputs, MAX_DISPLACEMENT)
    if op == "warp_correlation":
        return lambda f1, f2, flow: implementation(f1, f2, flow, MAX_DISPLACEMENT)
    return implementation


def timed_call(call: Callable, inputs: tuple, backward: bool) -> Callable[[], object]:
    if not backward:

        def forward():
            with torch.no_grad():
                return call(*inputs)

        return forward
    weight = torch.ones_like(call(*inputs))
    return lambda: torch.autograd.grad(call(*inputs), inputs, weight)


def measure(levels, batches, seconds: float) -> tuple[list[dict], float]:
    """One row per op, pass, level and batch; and this run's sgemm rate (FLOP/s)."""
    rate = sgemm_rate(seconds)
    rows = []
    ops = ["correlation", "sampler", "backward_warp", "dual_head_correlation", "warp_correlation"]
    for op in ops:
        call = op_call(op)
        if call is None:
            continue
        for level in levels:
            channels, height, width = LEVELS[level]
            for batch in batches:
                for backward in (False, True):
                    inputs = inputs_of(op, batch, channels, height, width, backward)
                    op_seconds = median_seconds(timed_call(call, inputs, backward), seconds)
                    nbytes, flop = counts(op, backward, batch, channels, height, width)
                    memory = copy_floor(nbytes, seconds)
                    compute = flop / rate
                    rows.append(
                        {
                            "op": op,
                            "pass": "forward+backward" if backward else "forward",
                            "level": level,
                            "batch": batch,
                            "seconds": op_seconds,
                            "bytes": nbytes,
                            "flop": flop,
                            "copy_seconds": memory,
                            "compute_seconds": compute,
                            "times_copy_floor": op_seconds / memory,
                            "times_floor": op_seconds / max(memory, compute),
                        }
                    )
    return rows, rate


def markdown(rows: list[dict]) -> str:
    lines = [
        "| op | pass | level | B | ms | MB | MFLOP | GB/s | GFLOP/s | copy floor ms "
        "| × copy | compute floor ms | × floor |",
        "|" + "---|" * 13,
    ]
    for r in rows:
        lines.append(
            f"| {r['op']} | {r['pass']} | {r['level']} | {r['batch']} "
            f"| {1e3 * r['seconds']:.3f} | {r['bytes'] / 1e6:.2f} | {r['flop'] / 1e6:.0f} "
            f"| {r['bytes'] / r['seconds'] / 1e9:.1f} | {r['flop'] / r['seconds'] / 1e9:.1f} "
            f"| {1e3 * r['copy_seconds']:.3f} | {r['times_copy_floor']:.1f} "
            f"| {1e3 * r['compute_seconds']:.3f} "
            f"| {r['times_floor']:.1f} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--levels", default=",".join(LEVELS))
    parser.add_argument("--batches", default="1,4")
    parser.add_argument("--seconds", type=float, default=0.4, help="timing per measurement")
    parser.add_argument("--json", help="also write the rows here")
    args = parser.parse_args(argv)
    if _dispatch.CPP.implementation("correlation") is None:
        raise SystemExit("flowdepth_ops._C is not built")
    torch.set_num_threads(args.threads)
    levels = [level for level in args.levels.split(",") if level]
    unknown = sorted(set(levels) - set(LEVELS))
    if unknown:
        raise SystemExit(f"unknown levels {unknown}; choose from {list(LEVELS)}")
    batches = [int(b) for b in args.batches.split(",")]
    rows, rate = measure(levels, batches, args.seconds)
    dram = dram_copy_rate(args.seconds)
    load = os.getloadavg()
    print(markdown(rows))
    print(
        f"\n{cpu_model()}, {args.threads} threads, torch {torch.__version__}, sgemm "
        f"{rate / 1e9:.0f} GFLOP/s, main-memory copy {dram / 1e9:.1f} GB/s, load average "
        f"{load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f}"
    )
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(
                {"rows": rows, "sgemm_flops": rate, "dram_copy_bytes_per_s": dram, "loadavg": load},
                handle,
                indent=1,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
