"""``flowdepth ablation``: variants I-VI trained with one budget, evaluated, as Table I.

Writes ``ablation.md`` / ``ablation.csv`` / ``ablation.json`` (params, FPS, 7 depth metrics,
EPE, EPE-noc, Fl-all) and, when matplotlib is installed, ``bubble_chart.png``.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import torch

from ..evaluate import format_table, write_csv, write_json
from .demo import DemoSettings, prepare_synthetic_data, train_config
from .evaluation import evaluate_model

DESCRIPTIONS = {
    "I": "baseline (monodepth2 + PWC-Net)",
    "II": "I + shared encoder + D2F",
    "III": "II + F2D",
    "IV": "III + EMA",
    "V": "II + dual-head",
    "VI": "IV + dual-head",
}
QUICK_STEPS = (20, 20, 10)
FULL_STEPS = (150, 150, 50)


def run_ablation(
    out_dir: str | Path = "ablation_output",
    *,
    quick: bool = False,
    variants: list[str] | None = None,
    steps: int | None = None,
) -> list[dict]:
    """Train + evaluate each variant with the same data, seed and step budget."""
    variants = [v.strip().upper() for v in (variants or list(DESCRIPTIONS))]
    unknown = [v for v in variants if v not in DESCRIPTIONS]
    if unknown:
        raise ValueError(f"unknown variants {unknown}; choose from {list(DESCRIPTIONS)}")
    budget = QUICK_STEPS if quick else FULL_STEPS
    if steps is not None:
        budget = (steps, steps, max(1, steps // 3))
    torch.set_flush_denormal(True)
    out = Path(out_dir)
    base = DemoSettings(steps=budget)
    data_dir = prepare_synthetic_data(out / "data", base)
    rows = []
    for variant in variants:
        from ..train.trainer import Trainer

        started = time.perf_counter()
        settings = dataclasses.replace(base, variant=variant)
        print(f"== variant {variant}: {DESCRIPTIONS[variant]} ({sum(budget)} steps)")
        trainer = Trainer(train_config(settings, data_dir / "raw", out / f"run_{variant}", None))
        trainer.fit()
        metrics = evaluate_model(trainer.model, data_dir, settings.height, settings.width)
        rows.append(
            {
                "model": variant,
                "description": DESCRIPTIONS[variant],
                **metrics,
                "train_minutes": (time.perf_counter() - started) / 60,
            }
        )
        write_json(out / "ablation.json", {"steps": budget, "rows": rows})
    table = format_table(rows)
    (out / "ablation.md").write_text(
        f"Synthetic data at {base.height}x{base.width}, steps per stage {budget}, "
        f"batch {base.batch_size}, seed {base.seed}.\n\n{table}\n"
    )
    write_csv(out / "ablation.csv", rows)
    print(table)
    try:
        from ..viz import bubble_chart

        bubble_chart(rows, out / "bubble_chart.png")
        print(f"bubble chart: {out / 'bubble_chart.png'}")
    except ImportError as error:
        print(f"no bubble chart: {error}")
    return rows
