"""Where a training step spends its time, per stage and op family.

    python benchmarks/profile_training.py [--variant VI] [--precision float32] [--threads 2]
        [--steps 3] [--size 64x192] [--data DIR]

Renders (or reuses) synthetic data of the demo's size, builds a trainer at ``--size`` (the
demo's 64x192 unless given; other sizes resize the demo's frames), batch 4, the default losses
and stages, and for each of the three stages runs ``--steps`` unprofiled steps, then ``--steps``
steps under ``torch.profiler``. Prints seconds per step (unprofiled and profiled), each op
family's share of the profiled CPU time (``machine.OP_FAMILIES``), the forward convolutions'
GFLOP per step and rate, and the same run's float32 and bfloat16 matrix-product rates, so the
distance to the machine's limit shows. Denormals are flushed, as the demo trains. Run it on an
idle machine: the shares are of CPU time, the rates of wall time.
"""

from __future__ import annotations

import argparse
import collections
import json
import tempfile
import time
from pathlib import Path

import torch
from learning_curve import prepare_data
from machine import convolution_flops, cpu_model, matmul_gflops, op_family
from torch.profiler import ProfilerActivity, profile

from flowdepth.train.config import load_config
from flowdepth.train.demo_recipe import DemoSettings, synthetic_config
from flowdepth.train.trainer import Trainer

# The demo's data and size.
DEMO_DATA = synthetic_config(DemoSettings())


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--variant", default="VI")
    parser.add_argument("--precision", default="float32", choices=("float32", "bfloat16"))
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=3, help="profiled steps per stage")
    parser.add_argument(
        "--size",
        default=f"{DEMO_DATA.height}x{DEMO_DATA.width}",
        help="HxW to train at (the demo's frames are resized to it)",
    )
    parser.add_argument(
        "--data",
        type=Path,
        default=None,
        help="demo data folder to reuse (rendered there when missing or empty)",
    )
    return parser.parse_args()


def main() -> None:
    args = parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # as the demo trains
    # The run's checkpoints take about 470 MB: removed when the profile ends.
    with tempfile.TemporaryDirectory(prefix="profile_training_") as work:
        profile_stages(args, Path(work))


def profile_stages(args: argparse.Namespace, work: Path) -> None:
    """Trains each stage for ``args.steps`` steps, then profiles as many; ``work`` holds the data
    (unless ``args.data``) and the run."""
    height, width = (int(v) for v in args.size.lower().split("x"))
    data = args.data or work / "data"
    if not data.is_dir() or not any(data.iterdir()):
        prepare_data(data, DEMO_DATA)
    raw = data / "raw" if (data / "raw").is_dir() else data
    overrides = [
        f"variant={args.variant}",
        f"data.root={json.dumps(str(raw))}",
        f"data.height={height}",
        f"data.width={width}",
        "data.generate_if_missing=false",
        "batch_size=4",
        f"threads={args.threads}",
        f"precision={args.precision}",
        f"output_dir={json.dumps(str(work / 'run'))}",
        "progress=false",
        *(f"stages.{i}.max_steps={2 * args.steps}" for i in range(3)),
    ]
    config = load_config(None, overrides)
    trainer = Trainer(config)
    print(
        f"{cpu_model()}, {args.threads} threads, torch {torch.__version__}, {args.precision}, "
        f"{height}x{width}"
    )
    for stage in config.stages:
        started = time.perf_counter()
        trainer.fit(stop_after_steps=args.steps)
        plain = (time.perf_counter() - started) / args.steps
        with profile(activities=[ProfilerActivity.CPU], with_flops=True) as profiler:
            started = time.perf_counter()
            trainer.fit(stop_after_steps=args.steps)
            profiled = (time.perf_counter() - started) / args.steps
        shares: collections.Counter[str] = collections.Counter()
        forward_conv_us = 0.0
        flops = convolution_flops(profiler)
        for event in profiler.key_averages():
            shares[op_family(event.key)] += event.self_cpu_time_total
            if event.key == "aten::mkldnn_convolution":
                forward_conv_us += event.self_cpu_time_total
        total = sum(shares.values())
        print(f"\nstage {stage.name}: {plain:.2f} s/step ({profiled:.2f} profiled)")
        for label, micros in shares.most_common():
            print(f"  {label:14s} {100 * micros / total:5.1f} %")
        if forward_conv_us:
            rate = flops / 1e9 / (forward_conv_us / 1e6)
            print(
                f"  forward convolutions: {flops / 1e9 / args.steps:.1f} GFLOP/step, {rate:.0f} GFLOP/s"
            )
    print(
        f"\nmatrix product 2048^3: {matmul_gflops(torch.float32):.0f} GFLOP/s float32, "
        f"{matmul_gflops(torch.bfloat16):.0f} GFLOP/s bfloat16"
    )


if __name__ == "__main__":
    main()
