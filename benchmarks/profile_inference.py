"""Where an inference pair spends its time, per op family, in float32 and bfloat16.

    python benchmarks/profile_inference.py [--variant VI] [--size 320x1024] [--threads 2]
        [--precision float32,bfloat16] [--frames 5]

Runs ``iter_predict_sequence`` over ``--frames`` random frames (batch 1, channels_last, as
``flowdepth predict`` on a folder does) in each precision: one unprofiled pass for the time per
pair, one under ``torch.profiler`` for each op family's share of the CPU time and the
convolutions' GFLOP per pair and rate. The same run's 2048³ matrix-product rates in float32 and
bfloat16 show how far the convolutions are from this machine's arithmetic limit, and the time
outside the convolutions is what any other speed-up can still take. Untrained weights: the
time of a pair does not depend on them. Run it on an idle machine.
"""

from __future__ import annotations

import argparse
import collections
import time

import torch
from machine import convolution_flops, cpu_model, matmul_gflops, op_family
from torch.profiler import ProfilerActivity, profile

from flowdepth.inference import PRECISIONS, inference_precision
from flowdepth.models import FlowDepthNet, ModelConfig


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--variant", default="VI")
    parser.add_argument("--size", default="320x1024", help="HxW, multiples of 32")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--precision", default="float32,bfloat16", help="comma list")
    parser.add_argument("--frames", type=int, default=5, help="frames per sequence (>= 2)")
    args = parser.parse_args(argv)
    args.precisions = [p.strip() for p in args.precision.split(",")]
    if set(args.precisions) - set(PRECISIONS) or args.frames < 2:
        parser.error(f"--precision takes a comma list of {PRECISIONS}; --frames >= 2")
    return args


def profile_precision(net: FlowDepthNet, frames: list[torch.Tensor], precision: str) -> None:
    pairs = len(frames) - 1
    device = frames[0].device
    with inference_precision(precision, device):
        list(net.iter_predict_sequence(frames[:2]))  # weight caches, oneDNN primitives
        started = time.perf_counter()
        list(net.iter_predict_sequence(frames))
        seconds = (time.perf_counter() - started) / pairs
        with profile(activities=[ProfilerActivity.CPU], with_flops=True) as profiler:
            list(net.iter_predict_sequence(frames))
    shares: collections.Counter[str] = collections.Counter()
    for event in profiler.key_averages():
        shares[op_family(event.key)] += event.self_cpu_time_total
    total = sum(shares.values())
    conv_seconds = shares["conv forward"] / 1e6 / pairs
    flops = convolution_flops(profiler) / pairs
    print(
        f"\n{precision}: {1e3 * seconds:.0f} ms per pair ({1e3 * total / 1e6 / pairs:.0f} profiled)"
    )
    for label, micros in shares.most_common():
        print(f"  {label:14s} {100 * micros / total:5.1f} %  {micros / 1e3 / pairs:6.1f} ms/pair")
    print(
        f"  convolutions: {flops / 1e9:.1f} GFLOP per pair, {1e3 * conv_seconds:.0f} ms, "
        f"{flops / 1e9 / conv_seconds:.0f} GFLOP/s"
    )


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # as `flowdepth predict` does
    torch.manual_seed(0)
    height, width = (int(v) for v in args.size.lower().split("x"))
    net = FlowDepthNet(ModelConfig.variant(args.variant)).eval()
    net = net.to(memory_format=torch.channels_last)
    frames = [
        torch.rand(1, 3, height, width).contiguous(memory_format=torch.channels_last)
        for _ in range(args.frames)
    ]
    print(
        f"variant {args.variant}, {height}x{width}, batch 1, {args.threads} threads, "
        f"{cpu_model()}, torch {torch.__version__}"
    )
    for precision in args.precisions:
        profile_precision(net, frames, precision)
    print(
        f"\nmatrix product 2048^3: {matmul_gflops(torch.float32):.0f} GFLOP/s float32, "
        f"{matmul_gflops(torch.bfloat16):.0f} GFLOP/s bfloat16"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
