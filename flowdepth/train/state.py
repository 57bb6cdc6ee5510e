"""Run bookkeeping shared by the trainer and its callers: schedule position, results, errors."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


class NonFiniteLossError(FloatingPointError, ValueError):
    """A loss term (or the gradient) became NaN/Inf; the message names step and term."""


@dataclass
class TrainState:
    """Position in the schedule after ``global_step`` completed optimiser steps."""

    stage_index: int = 0
    stage_step: int = 0
    epoch: int = 0
    batch_in_epoch: int = 0
    global_step: int = 0
    ema_updates: int = 0
    flow_steps: int = 0
    best_validation: float | None = None  # the best validation.metric so far (best.pt's)


@dataclass
class TrainResult:
    """What :meth:`Trainer.fit` returns (on every rank; files exist only on rank 0).

    ``losses``: total loss of each step this call ran (this rank's batch).
    ``final_terms``: every term of the last step. ``checkpoint``: the last file written.
    ``completed``: all stages finished (False when ``stop_after_steps`` cut the run short).
    """

    run_dir: Path
    global_step: int
    stage_index: int
    completed: bool
    checkpoint: Path | None
    losses: list[float] = field(default_factory=list)
    final_terms: dict[str, float] = field(default_factory=dict)


def resolve_resume_path(path: str | Path) -> Path:
    """A checkpoint file, or a run folder (its ``checkpoints/last.pt``)."""
    path = Path(path)
    if path.is_dir():
        for candidate in (path / "checkpoints" / "last.pt", path / "last.pt"):
            if candidate.is_file():
                return candidate
    return path
