"""Learning check: a short staged run on the synthetic data must beat the untrained network.

``python -m flowdepth.train.learning_check --out runs/learning_check`` renders the default
synthetic dataset (if missing), evaluates the freshly initialised network, trains it through
the three stages for a few hundred steps at a small size, evaluates again and writes
``learning_check.json``. Metrics: depth abs rel (Eigen protocol, median scaling) on the
``eigen`` test split and flow EPE on the KITTI-2015-style pairs, beside the zero-flow EPE.

Pass rule (:func:`failed_criteria`): flow EPE at most ``EPE_RATIO`` of the zero-flow EPE on
the same pixels, the mean predicted flow magnitude within ``MAGNITUDE_BAND`` of the ground
truth's, and depth abs rel at least ``ABS_REL_GAIN`` below the untrained network's.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from .config import TrainConfig, load_config

ABS_REL_GAIN = 0.10
EPE_RATIO = 0.85
MAGNITUDE_BAND = (0.5, 2.0)


def failed_criteria(untrained: dict, trained: dict) -> list[str]:
    """The pass rule's failed criteria, each as a sentence; empty when the run learned.

    Args:
        untrained, trained: evaluation rows (``abs_rel``, ``epe``, ``zero_flow_epe`` and,
            when present, ``flow_magnitude`` / ``gt_flow_magnitude``) before and after.
    """
    failures = []
    values = {k: trained.get(k) for k in ("abs_rel", "epe", "zero_flow_epe")}
    if not all(isinstance(v, int | float) and math.isfinite(v) for v in values.values()):
        return [f"non-finite metrics: {values}"]
    ratio = trained["epe"] / trained["zero_flow_epe"]
    if ratio > EPE_RATIO:
        failures.append(
            f"EPE {trained['epe']:.3f} is {ratio:.2f}x the zero flow's "
            f"{trained['zero_flow_epe']:.3f} (need <= {EPE_RATIO})"
        )
    magnitude, gt_magnitude = trained.get("flow_magnitude"), trained.get("gt_flow_magnitude")
    if magnitude is not None and gt_magnitude:
        low, high = MAGNITUDE_BAND
        if not low * gt_magnitude <= magnitude <= high * gt_magnitude:
            failures.append(
                f"mean |flow| {magnitude:.2f} px is outside {low}-{high}x the ground truth's "
                f"{gt_magnitude:.2f} px"
            )
    if trained["abs_rel"] > (1 - ABS_REL_GAIN) * untrained["abs_rel"]:
        failures.append(
            f"abs rel {trained['abs_rel']:.3f} is not {100 * ABS_REL_GAIN:.0f} % below the "
            f"untrained {untrained['abs_rel']:.3f}"
        )
    return failures


def evaluate_synthetic(model: nn.Module, data_dir: str | Path, height: int, width: int) -> dict:
    """Depth and flow metrics of ``model`` (the inference network and, with EMA, the student:
    ``student_epe``...) on the synthetic test data, as ``flowdepth evaluate`` reports them."""
    from flowdepth.apps.evaluation import evaluate_model

    return evaluate_model(model, data_dir, height, width, fps_iters=0)


def learning_check_config(
    out_dir: str | Path, data_dir: str | Path, overrides: Sequence[str] = ()
) -> TrainConfig:
    """The check's training config: VI at 64x192, batch 4, the demo's 150 / 250 / 40 steps."""
    return load_config(
        None,
        [
            "variant=VI",
            f"data.root={json.dumps(str(Path(data_dir) / 'raw'))}",
            f"output_dir={json.dumps(str(Path(out_dir) / 'run'))}",
            "data.height=64",
            "data.width=192",
            "batch_size=4",
            "stages.0.max_steps=150",
            "stages.1.max_steps=250",
            "stages.2.max_steps=40",
            "log_every=10",
            *overrides,
        ],
    )


def run_learning_check(
    out_dir: str | Path, data_dir: str | Path | None = None, overrides: Sequence[str] = ()
) -> dict[str, Any]:
    """Evaluate untrained, train, evaluate trained; write and return the report."""
    from .data import ensure_synthetic_data
    from .distributed import init_distributed
    from .trainer import Trainer

    out_dir = Path(out_dir)
    data_dir = Path(data_dir) if data_dir is not None else out_dir / "synthetic"
    config = learning_check_config(out_dir, data_dir, overrides)
    ensure_synthetic_data(config.data, init_distributed("cpu"))
    height, width = config.data.height, config.data.width

    trainer = Trainer(config)
    before = evaluate_synthetic(trainer.model, data_dir, height, width)
    start = time.perf_counter()
    result = trainer.fit()
    seconds = time.perf_counter() - start
    after = evaluate_synthetic(trainer.model, data_dir, height, width)

    failures = failed_criteria(before, after)
    report = {
        "config": config.to_dict(),
        "steps": result.global_step,
        "train_seconds": seconds,
        "threads": torch.get_num_threads(),
        "untrained": before,
        "trained": after,
        "failed_criteria": failures,
        "passed": not failures,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "learning_check.json").write_text(json.dumps(report, indent=2) + "\n")
    return report


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m flowdepth.train.learning_check")
    parser.add_argument("--out", default="runs/learning_check")
    parser.add_argument(
        "--data", default=None, help="synthetic dataset folder (default OUT/synthetic)"
    )
    parser.add_argument("overrides", nargs="*", metavar="key=value")
    args = parser.parse_args(argv)
    report = run_learning_check(args.out, args.data, args.overrides)
    before, after = report["untrained"], report["trained"]
    print(f"{'':10s} {'abs_rel':>8s} {'EPE':>8s} {'EPE-noc':>8s} {'Fl-all':>8s}")
    for name, row in (("untrained", before), ("trained", after)):
        print(
            f"{name:10s} {row['abs_rel']:8.4f} {row['epe']:8.3f} {row['epe_noc']:8.3f} {row['fl_all']:8.2f}"
        )
    if after.get("student_epe") is not None:
        print(
            f"{'student':10s} {'':8s} {after['student_epe']:8.3f} {after['student_epe_noc']:8.3f} "
            f"{after['student_fl_all']:8.2f}"
        )
    print(
        f"zero-flow EPE {after['zero_flow_epe']:.3f}; {report['steps']} steps in {report['train_seconds']:.0f} s"
    )
    for failure in report["failed_criteria"]:
        print(f"  failed: {failure}")
    print("PASS" if report["passed"] else "FAIL")
    return 0 if report["passed"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
