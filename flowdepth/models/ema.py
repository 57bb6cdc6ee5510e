"""Mean-teacher EMA copy of a module (paper Sec. III-B).

The teacher starts as an exact copy of the student; after every optimiser step
``teacher <- a * teacher + (1 - a) * student`` with
``a = min(1 - 1/(1 + window * step), decay)``. An EMA with coefficient ``a`` averages about
the last ``1 / (1 - a)`` students, so until ``decay`` caps it the teacher averages the last
``window`` fraction of the steps taken so far. ``window = 1`` is the mean-teacher ramp
``1 - 1/(step + 1)`` (the uniform mean of the whole history); the default 0.1 keeps a short
run's teacher close to its recent students instead of to the untrained start. Teacher
parameters have ``requires_grad=False``; they never reach an optimiser.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

DEFAULT_WINDOW = 0.1


def ema_coefficient(step: int, decay: float, window: float = DEFAULT_WINDOW) -> float:
    """``min(1 - 1/(1 + window * step), decay)``: the weight kept on the old teacher at
    ``step`` (from 0); see the module docstring."""
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    if not 0.0 < window <= 1.0:
        raise ValueError(f"ema window must be in (0, 1], got {window}")
    return min(1.0 - 1.0 / (1.0 + window * step), decay)


class EMATeacher(nn.Module):
    """Holds ``teacher``, a frozen EMA copy of a student module.

    Args:
        student: the module to copy (not stored here, pass it to :meth:`update`).
        decay: upper bound of the EMA coefficient, in [0, 1).
        window: fraction of the steps so far that the teacher averages (module docstring).
    """

    def __init__(self, student: nn.Module, decay: float = 0.999, window: float = DEFAULT_WINDOW):
        super().__init__()
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"ema decay must be in [0, 1), got {decay}")
        ema_coefficient(0, decay, window)  # validates window
        self.decay = decay
        self.window = window
        self.teacher = copy.deepcopy(student)
        for parameter in self.teacher.parameters():
            parameter.requires_grad_(False)

    @torch.no_grad()
    def update(self, student: nn.Module, step: int) -> None:
        """Blend the student's current weights into the teacher (buffers are copied)."""
        keep = ema_coefficient(step, self.decay, self.window)
        teacher_params = dict(self.teacher.named_parameters())
        for name, value in student.named_parameters():
            teacher_params[name].mul_(keep).add_(value.detach(), alpha=1.0 - keep)
        teacher_buffers = dict(self.teacher.named_buffers())
        for name, value in student.named_buffers():
            teacher_buffers[name].copy_(value)

    def forward(self, *args, **kwargs):
        return self.teacher(*args, **kwargs)
