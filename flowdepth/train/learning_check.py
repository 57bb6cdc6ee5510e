"""Learning check: a short staged run on the synthetic data must beat the untrained network.

``python -m flowdepth.train.learning_check --out runs/learning_check`` renders the default
synthetic dataset (if missing), evaluates the freshly initialised network, trains it through
the three stages for a few hundred steps at a small size, evaluates again and writes
``learning_check.json``. Metrics: depth abs rel (Eigen protocol, median scaling) on the
``eigen`` test split and flow EPE on the KITTI-2015-style pairs, beside the zero-flow EPE.

Pass criteria (issue 6): abs rel at least 25 % lower than untrained, EPE at least 40 %
lower, and EPE below the zero-flow baseline.
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from .config import TrainConfig, load_config

ABS_REL_GAIN = 0.25
EPE_GAIN = 0.40


@torch.no_grad()
def evaluate_synthetic(
    model: nn.Module,
    data_dir: str | Path,
    height: int,
    width: int,
    device: torch.device | str = "cpu",
) -> dict[str, float]:
    """Depth abs rel and flow EPE of ``model`` (in eval mode: the EMA teacher runs).

    Args:
        model: a ``FlowDepthNet`` (on ``device``; inputs follow the model's device).
        data_dir: the synthetic dataset folder (holds ``raw/`` and ``flow/``).
        height, width: network input size (multiples of 32).

    Returns:
        ``{"abs_rel", "epe", "epe_noc", "fl_all", "zero_flow_epe"}``.
    """
    from flowdepth.apps.evaluation import evaluate_model

    row = evaluate_model(model, data_dir, height, width, fps_iters=0)
    return {
        key: float(row[key]) for key in ("abs_rel", "epe", "epe_noc", "fl_all", "zero_flow_epe")
    }


def _student_as_teacher(model: nn.Module) -> nn.Module | None:
    """A copy of ``model`` whose EMA teacher holds the student's weights (None without EMA).

    Inference runs the teacher; after a short run the teacher (an average over the whole
    short history) lags the student, so the check reports both.
    """
    teacher = getattr(model, "teacher", None)
    if teacher is None:
        return None
    clone = copy.deepcopy(model)
    clone.teacher.teacher.load_state_dict(clone.flow_branch.state_dict())
    return clone


def learning_check_config(
    out_dir: str | Path, data_dir: str | Path, overrides: Sequence[str] = ()
) -> TrainConfig:
    """The check's training config: VI at 64x192, batch 4, 150 / 150 / 30 steps."""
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
            "stages.1.max_steps=150",
            "stages.2.max_steps=30",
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
    before = evaluate_synthetic(trainer.model, data_dir, height, width, trainer.device)
    start = time.perf_counter()
    result = trainer.fit()
    seconds = time.perf_counter() - start
    after = evaluate_synthetic(trainer.model, data_dir, height, width, trainer.device)
    student = _student_as_teacher(trainer.model)
    after_student = (
        None
        if student is None
        else evaluate_synthetic(student, data_dir, height, width, trainer.device)
    )

    abs_rel_gain = 1.0 - after["abs_rel"] / before["abs_rel"]
    epe_gain = 1.0 - after["epe"] / before["epe"]
    report = {
        "config": config.to_dict(),
        "steps": result.global_step,
        "train_seconds": seconds,
        "threads": torch.get_num_threads(),
        "untrained": before,
        "trained": after,
        "trained_student_flow": after_student,
        "abs_rel_reduction": abs_rel_gain,
        "epe_reduction": epe_gain,
        "passed": bool(
            abs_rel_gain >= ABS_REL_GAIN
            and epe_gain >= EPE_GAIN
            and after["epe"] < after["zero_flow_epe"]
        ),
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
    if report["trained_student_flow"] is not None:
        row = report["trained_student_flow"]
        print(
            f"{'student':10s} {row['abs_rel']:8.4f} {row['epe']:8.3f} {row['epe_noc']:8.3f} {row['fl_all']:8.2f}"
        )
    print(
        f"zero-flow EPE {after['zero_flow_epe']:.3f}; {report['steps']} steps in {report['train_seconds']:.0f} s"
    )
    print(
        f"abs rel -{100 * report['abs_rel_reduction']:.1f} % (need {100 * ABS_REL_GAIN:.0f}), "
        f"EPE -{100 * report['epe_reduction']:.1f} % (need {100 * EPE_GAIN:.0f}): "
        f"{'PASS' if report['passed'] else 'FAIL'}"
    )
    return 0 if report["passed"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
