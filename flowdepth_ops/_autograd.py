"""The one autograd glue of every op on every backend (C++ and Triton).

An op's forward is a ``torch.library`` operator ``forward(t_0 .. t_{n-1}, *args)`` whose first
``n`` arguments are tensors; its backward is a Python function
``backward(grad, tensors, args, needs) -> n gradients`` that calls the backend's backward
operator. ``needs[i]`` says whether ``t_i`` wants a gradient, so a backend that computes the
gradients in separate passes (Triton's warp) skips the unneeded ones; whatever the backend
returns for an input that needs none is dropped (None), so autograd never holds it.

The forward's inputs are saved only when some tensor input needs a gradient (``setup_context``
runs whenever autograd records the op); ``saved_outputs`` also saves outputs the backward
reads (the fused dual-head cost volume's feature factor). Those outputs are marked
non-differentiable and gradients are not materialised: otherwise autograd would hand the
backward a zero-filled gradient of each of them (a whole cost volume of zeros per call).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch

Backward = Callable[[torch.Tensor, tuple, tuple, tuple[bool, ...]], Sequence[torch.Tensor | None]]


def register_autograd(
    op: Any, backward: Backward, num_tensors: int, *, saved_outputs: Sequence[int] = ()
) -> None:
    """Make ``op`` (an operator name or a ``CustomOpDef``) differentiable in its first
    ``num_tensors`` inputs with ``backward`` (see the module docstring). With ``saved_outputs``
    the forward returns a tuple and those outputs follow the inputs in ``tensors``."""

    def setup_context(ctx, inputs, output):
        needs = tuple(ctx.needs_input_grad[:num_tensors])
        ctx.needs = needs
        ctx.args = tuple(inputs[num_tensors:])
        extra = tuple(output[i] for i in saved_outputs)
        if extra:
            ctx.mark_non_differentiable(*extra)
            ctx.set_materialize_grads(False)
        if any(needs):
            ctx.save_for_backward(*inputs[:num_tensors], *extra)

    def backward_fn(ctx, grad, *_output_grads):
        if grad is None:  # only with saved_outputs: the op's result took no part in the loss
            return (None,) * (num_tensors + len(ctx.args))
        grads = backward(grad, tuple(ctx.saved_tensors), ctx.args, ctx.needs)
        kept = [g if need else None for g, need in zip(grads, ctx.needs, strict=True)]
        return (*kept, *([None] * len(ctx.args)))

    torch.library.register_autograd(op, backward_fn, setup_context=setup_context)


def fake_like(*tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Uninitialised tensors shaped like ``tensors`` (the gradients of a fake backward)."""
    return tuple(t.new_empty(t.shape) for t in tensors)


def check_fake_4d(**tensors: torch.Tensor) -> None:
    """In a fake (meta) kernel: every named tensor is 4-D, else a clear error at trace time."""
    for name, tensor in tensors.items():
        torch._check(
            tensor.dim() == 4, lambda name=name, t=tensor: f"{name} must be 4-D, got {t.dim()}-D"
        )
