"""The arguments of ``flowdepth train`` (also ``torchrun ... -m flowdepth train`` on every rank).

Usage::

    flowdepth train --config run.json stages.0.max_steps=100 batch_size=2
    flowdepth train --resume runs/train            # continue the run in that folder
    torchrun --nproc_per_node 2 -m flowdepth train --config run.json

Positional ``key=value`` arguments override the file (see :mod:`flowdepth.train.config`).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence

from .config import TrainConfig, load_config


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="flowdepth train",
        description="Three-stage training of the depth + flow network (paper Sec. III-D).",
    )
    parser.add_argument("--config", help="JSON (or YAML, with PyYAML) config file")
    parser.add_argument("--resume", help="checkpoint file, or a run folder to continue")
    parser.add_argument("--output-dir", help="run folder (config, metrics.jsonl, checkpoints/)")
    parser.add_argument("--variant", help="model variant I..VI")
    parser.add_argument("--device", help="auto (CUDA when available), cpu or cuda")
    parser.add_argument(
        "--precision",
        choices=("float32", "bfloat16", "auto"),
        help="bfloat16: autocast networks, float32 weights and losses; auto: bfloat16 on CPUs "
        "with AMX/AVX-512 BF16 and bf16-capable GPUs, else float32 (default float32)",
    )
    parser.add_argument(
        "--print-config", action="store_true", help="print the resolved config as JSON and exit"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar (progress=false)")
    parser.add_argument(
        "overrides", nargs="*", metavar="key=value", help="config overrides, e.g. stages.0.epochs=1"
    )
    return parser


def config_from_args(argv: Sequence[str] | None = None) -> tuple[TrainConfig, bool]:
    """The resolved config and whether only printing it was asked for."""
    args = build_parser().parse_args(argv)
    overrides = list(args.overrides)
    # json.dumps keeps these strings even when they look like numbers.
    for key, value in (
        ("resume", args.resume),
        ("output_dir", args.output_dir),
        ("variant", args.variant),
        ("device", args.device),
        ("precision", args.precision),
    ):
        if value is not None:
            overrides.append(f"{key}={json.dumps(value)}")
    if args.quiet:
        overrides.append("progress=false")
    return load_config(args.config, overrides), args.print_config


def run_training(config: TrainConfig):
    """Train with ``config`` (joins torchrun's process group when launched by it)."""
    from .distributed import shutdown_distributed
    from .trainer import Trainer

    trainer = Trainer(config)
    if trainer.context.is_main and config.precision != trainer.precision:
        print(f"flowdepth train: precision {config.precision} -> {trainer.precision}")
    try:
        result = trainer.fit()
    finally:
        shutdown_distributed(trainer.context)
    if trainer.context.is_main:
        terms = ", ".join(
            f"{k}={result.final_terms[k]:.4g}"
            for k in ("loss", "depth", "flow")
            if k in result.final_terms
        )
        print(f"flowdepth train: {result.global_step} steps, final {terms or '-'}")
        print(f"flowdepth train: checkpoint {result.checkpoint}")
    return result


def main(argv: Sequence[str] | None = None):
    """Parse ``argv`` (default ``sys.argv[1:]``), train, return the ``TrainResult``.

    Raises the training errors (``ConfigError``, ``CheckpointError``, ``NonFiniteLossError``,
    all ``ValueError`` subclasses) for the caller to report; ``flowdepth train`` prints
    them as one line.
    """
    config, print_only = config_from_args(argv)
    if print_only:
        print(json.dumps(config.to_dict(), indent=2))
        return None
    return run_training(config)
