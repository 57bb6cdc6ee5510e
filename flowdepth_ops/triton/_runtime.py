"""Launch helpers shared by the Triton kernels: interpreter mode, dtypes, registration, configs.

Imported only by the kernel modules, i.e. only after triton imported successfully.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl
from torch._subclasses.fake_tensor import is_fake
from torch.library import custom_op, triton_op, wrap_triton

from . import interpreting as _interpreting_now

# Triton decides at decoration time whether a @triton.jit function is interpreted, and the
# kernel modules are decorated right after this import: fix the mode once, for all of them.
INTERPRETED = _interpreting_now()


def interpreting() -> bool:
    """Whether this process's kernels were built for triton's CPU interpreter."""
    return INTERPRETED


def accumulator_dtype(dtype: torch.dtype) -> tl.dtype:
    """float32 accumulation for float32/float16/bfloat16, float64 for float64 inputs."""
    return tl.float64 if dtype == torch.float64 else tl.float32


def launch(kernel, grid, *args, **meta) -> None:
    """Launch ``kernel`` through ``wrap_triton`` so ``torch.compile`` / make_fx can trace it.

    In interpreter mode ``wrap_triton`` hands back the raw interpreted function, which would
    dereference a FakeTensor's storage; there (and only there) a launch on fake tensors is a
    no-op, which is exactly what the fake kernel needs: outputs are allocated, not filled.
    """
    if interpreting() and any(isinstance(a, torch.Tensor) and is_fake(a) for a in args):
        return
    wrap_triton(kernel)[grid](*args, **meta)


def kernel_op(name: str):
    """Register ``fn`` (which allocates outputs and launches kernels via :func:`launch`) as the
    operator ``name``, with ``fn`` itself as its fake kernel.

    On a GPU this is ``torch.library.triton_op``: torch.compile decomposes the op and sees the
    kernels. In the interpreter it is an opaque ``custom_op`` instead: decomposing would trace
    ``fn`` on fake tensors, where an interpreted kernel cannot be recorded, and the compiled graph
    would lose it. Eager behaviour, schema and autograd are the same either way.
    """

    def decorate(fn):
        if not interpreting():
            return triton_op(name, mutates_args=())(fn)
        op = custom_op(name, mutates_args=())(fn)
        op.register_fake(fn)
        return op

    return decorate


def autotune_configs(gpu_configs: list[dict], interpreter_config: dict) -> list[triton.Config]:
    """The configs a kernel is autotuned over: a short GPU list, or one config in the interpreter
    (every extra config would be run and timed there, at seconds per launch)."""
    chosen = [interpreter_config] if interpreting() else gpu_configs
    configs = []
    for entry in chosen:
        entry = dict(entry)
        num_warps = entry.pop("num_warps", 4)
        configs.append(triton.Config(entry, num_warps=num_warps))
    return configs


def next_power_of_2(n: int) -> int:
    return triton.next_power_of_2(max(int(n), 1))
