"""``torch.autocast`` support: what precision each public op runs in inside an autocast region.

Two policies, chosen per call:

- **float32** (autocast's own policy for precision-sensitive ops, its "fp32" list, which also
  holds ``grid_sample``): float16 / bfloat16 tensor arguments are cast up to float32 and the op
  runs with autocast off, so the pure-torch reference does not drop its einsum / matmul to low
  precision either. The result is float32; the next autocast convolution casts it back down.
  This is what training gets, and every call that could be differentiated.
- **bfloat16 inference**: under CPU bfloat16 autocast, when no argument can receive a gradient
  (``torch.no_grad()`` or nothing requires grad) and the C++ backend runs the ops, feature
  arguments go to bfloat16 and flows to float32. The C++ kernels sum bfloat16 inputs in float32
  and round each output once, so a network's cost volumes and warps read and write half the
  bytes and no whole feature map is cast up and back down. Flows stay float32: bfloat16 keeps
  8 significant bits, so a 100-pixel flow would round to 0.5 px.

Outside autocast nothing changes, and mixed dtypes still raise the ops' usual errors. float64
arguments are never cast.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable
from typing import TypeVar

import torch

from . import _dispatch, _extension

LOW_PRECISION = (torch.float16, torch.bfloat16)
Op = TypeVar("Op", bound=Callable)


def _up(value):
    if isinstance(value, torch.Tensor) and value.dtype in LOW_PRECISION:
        return value.float()
    return value


def _down(value):
    if isinstance(value, torch.Tensor) and value.dtype in (torch.float16, torch.float32):
        return value.bfloat16()
    return value


def _autocast_on(device_type: str) -> bool:
    # devices autocast does not know (meta, ...) make is_autocast_enabled raise; the op's own
    # checks then report the device
    return torch.amp.is_autocast_available(device_type) and torch.is_autocast_enabled(device_type)


def _first_tensor(values: tuple) -> torch.Tensor | None:
    # a plain loop: torch.compile of torch 2.6 cannot trace next() over a generator
    for value in values:
        if isinstance(value, torch.Tensor):
            return value
    return None


def _bfloat16_inference(device_type: str, values: tuple) -> bool:
    """The bfloat16 inference policy applies to a call with these argument values."""
    if device_type != "cpu" or torch.get_autocast_dtype("cpu") != torch.bfloat16:
        return False
    if not _extension.LOADED or _dispatch.forced_backend() not in (None, "cpp"):
        return False
    if not torch.is_grad_enabled():
        return True
    for value in values:
        if isinstance(value, torch.Tensor) and value.requires_grad:
            return False
    return True


def _policy(op: Op, flows: tuple[str, ...], low_precision_inference: bool) -> Op:
    flow_positions = frozenset(
        index for index, name in enumerate(inspect.signature(op).parameters) if name in flows
    )

    @functools.wraps(op)
    def wrapper(*args, **kwargs):
        values = (*args, *kwargs.values())
        first = _first_tensor(values)
        if first is None or not _autocast_on(first.device.type):
            return op(*args, **kwargs)
        if low_precision_inference and _bfloat16_inference(first.device.type, values):
            args = tuple(
                _up(a) if index in flow_positions else _down(a) for index, a in enumerate(args)
            )
            kwargs = {name: _up(v) if name in flows else _down(v) for name, v in kwargs.items()}
        else:
            args = tuple(_up(a) for a in args)
            kwargs = {name: _up(value) for name, value in kwargs.items()}
        with torch.autocast(first.device.type, enabled=False):
            return op(*args, **kwargs)

    return wrapper  # type: ignore[return-value]


def autocast_policy(*, flows: tuple[str, ...] = ()) -> Callable[[Op], Op]:
    """Wrap a public op: float32 under autocast, bfloat16 features at CPU inference (see the
    module docstring). ``flows`` names the arguments that hold sample displacements, which
    stay float32."""
    return lambda op: _policy(op, flows, low_precision_inference=True)


def float32_under_autocast(op: Op) -> Op:
    """Wrap a public op so that, under ``torch.autocast`` for the device of its first tensor
    argument, low-precision float tensor arguments become float32 and autocast is off inside,
    whether or not gradients are wanted."""
    return _policy(op, (), low_precision_inference=False)
