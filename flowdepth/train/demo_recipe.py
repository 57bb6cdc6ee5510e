"""The demo's recipe: data sizes, stage lengths and rates of a run sized for a 2-core CPU.

``flowdepth demo`` trains it, ``flowdepth ablation`` trains it once per variant and seed, and
the benchmarks (``benchmarks/precision_curves.py``, ``profile_training.py``) measure it; they
all read :class:`DemoSettings` here, so there is one copy of the recipe.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from ..data.synthetic import SyntheticConfig
from ..progress import progress_enabled
from .config import DataConfig, OptimizerConfig, TrainConfig, paper_stages


@dataclass(frozen=True)
class DemoSettings:
    """Sizes of the demo run (the defaults take 9-21 minutes on 2 CPU cores).

    12 rendered sequences, the last 2 held out for testing: with the earlier 3 training
    sequences the network fitted its few scenes and predicted nearly zero flow on the test
    scene, while rendering costs seconds.
    """

    height: int = 64
    width: int = 192
    sequences: int = 12
    test_sequences: int = 2
    frames_per_sequence: int = 24
    batch_size: int = 4
    # 200 flow steps, not 250: the matching term makes a flow step ~1.3x as long, and this
    # keeps the demo's wall time (docs/training.md has the step costs).
    steps: tuple[int, int, int] = (150, 200, 40)  # depth, flow, f2d stages
    # The paper's stage rates (the flow stage's scales then speed up the flow branch). A 2x
    # stage rate, once used to make up for the short run, ended variant II trained on its
    # own test frames at 0.94x the zero-flow EPE instead of 0.65x (docs/training.md).
    learning_rates: tuple[float, float, float] = (1e-4, 1e-4, 1e-5)
    warmup_steps: int = 50
    variant: str = "VI"
    seed: int = 0
    panels: int = 3
    # "float32", "bfloat16" or "auto" (flowdepth.train.precision): bfloat16 autocast for the
    # networks, float32 weights, losses, warps and cost volumes.
    precision: str = "float32"


def synthetic_config(settings: DemoSettings) -> SyntheticConfig:
    """The synthetic scenes a demo-sized run trains and is evaluated on."""
    return SyntheticConfig(
        height=settings.height,
        width=settings.width,
        num_sequences=settings.sequences,
        num_test_sequences=settings.test_sequences,
        frames_per_sequence=settings.frames_per_sequence,
        seed=settings.seed,
    )


def train_config(
    settings: DemoSettings, raw_root: Path, run_dir: Path, threads: int | None
) -> TrainConfig:
    """The :class:`TrainConfig` of a demo-sized run of ``settings.variant`` on the KITTI-raw
    layout at ``raw_root`` (the rendered data's ``raw`` folder)."""
    # the paper's stages and their rate scales, at the demo's rates and lengths
    stages = [
        dataclasses.replace(stage, epochs=10_000, lr=lr, max_steps=steps)
        for stage, steps, lr in zip(
            paper_stages(), settings.steps, settings.learning_rates, strict=True
        )
    ]
    return TrainConfig(
        variant=settings.variant,
        data=DataConfig(
            root=str(raw_root),
            height=settings.height,
            width=settings.width,
            generate_if_missing=False,
        ),
        stages=stages,
        optimizer=OptimizerConfig(warmup_steps=settings.warmup_steps),
        batch_size=settings.batch_size,
        seed=settings.seed,
        precision=settings.precision,
        threads=threads,
        output_dir=str(run_dir),
        log_every=10,
        progress=progress_enabled(),  # flowdepth --quiet turns the trainer's bar off too
    )
