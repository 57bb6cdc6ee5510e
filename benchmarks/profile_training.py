"""Where a demo-sized training step spends its time, per stage and op family.

    python benchmarks/profile_training.py [--variant VI] [--precision float32] [--threads 2]
        [--steps 3] [--data DIR]

Renders (or reuses) synthetic data of the demo's size, builds a trainer at the demo's size
(64x192, batch 4, the default losses and stages), and for each of the three stages runs ``--steps`` unprofiled steps, then ``--steps`` steps under
``torch.profiler``. Prints seconds per step (unprofiled and profiled), each op family's share of
the profiled CPU time (convolution forward and backward, pooling, the custom ops, copies and
concatenations, the optimiser, data loading, the rest), the forward convolutions' GFLOP per
step and rate, and the same run's sgemm rate, so the distance to the machine's limit shows.
Run it on an idle machine: the shares are of CPU time, the rates of wall time.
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
from machine import cpu_model
from torch.profiler import ProfilerActivity, profile

from flowdepth.train.config import load_config
from flowdepth.train.demo_recipe import DemoSettings, synthetic_config
from flowdepth.train.trainer import Trainer

# The demo's data and size.
DEMO_DATA = synthetic_config(DemoSettings())

FAMILIES = [
    ("conv backward", ("convolution_backward",)),
    ("conv forward", ("mkldnn_convolution", "_convolution", "conv2d")),
    ("custom ops", ("flowdepth_ops",)),
    ("pooling", ("pool",)),
    ("copy / cat", ("aten::copy_", "aten::cat", "aten::clone", "contiguous")),
    ("optimiser", ("adam", "_foreach")),
    ("data loading", ("dataloader",)),
]


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--variant", default="VI")
    parser.add_argument("--precision", default="float32", choices=("float32", "bfloat16"))
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=3, help="profiled steps per stage")
    parser.add_argument(
        "--data",
        type=Path,
        default=None,
        help="demo data folder to reuse (rendered there when missing or empty)",
    )
    return parser.parse_args()


def family(name: str) -> str:
    lowered = name.lower()
    for label, needles in FAMILIES:
        if any(needle in lowered for needle in needles):
            return label
    return "other"


def sgemm_gflops() -> float:
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    for _ in range(2):
        a @ b
    start = time.perf_counter()
    for _ in range(5):
        a @ b
    return 2 * 2048**3 * 5 / (time.perf_counter() - start) / 1e9


def main() -> None:
    args = parse_args()
    torch.set_num_threads(args.threads)
    work = Path(tempfile.mkdtemp(prefix="profile_training_"))
    data = args.data or work / "data"
    if not data.is_dir() or not any(data.iterdir()):
        prepare_data(data, DEMO_DATA)
    raw = data / "raw" if (data / "raw").is_dir() else data
    overrides = [
        f"variant={args.variant}",
        f"data.root={json.dumps(str(raw))}",
        f"data.height={DEMO_DATA.height}",
        f"data.width={DEMO_DATA.width}",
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
    print(f"{cpu_model()}, {args.threads} threads, torch {torch.__version__}, {args.precision}")
    for stage in config.stages:
        started = time.perf_counter()
        trainer.fit(stop_after_steps=args.steps)
        plain = (time.perf_counter() - started) / args.steps
        with profile(activities=[ProfilerActivity.CPU], with_flops=True) as profiler:
            started = time.perf_counter()
            trainer.fit(stop_after_steps=args.steps)
            profiled = (time.perf_counter() - started) / args.steps
        shares: collections.Counter[str] = collections.Counter()
        flops = forward_conv_us = 0.0
        for event in profiler.key_averages():
            shares[family(event.key)] += event.self_cpu_time_total
            flops += event.flops or 0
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
    print(f"\nsgemm 2048^3: {sgemm_gflops():.0f} GFLOP/s")


if __name__ == "__main__":
    main()
