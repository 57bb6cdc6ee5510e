"""Launch helpers shared by the Triton kernels: interpreter mode, dtypes, registration, configs.

Imported only by the kernel modules, i.e. only after triton imported successfully.
"""

from __future__ import annotations

import contextlib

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


# CUDA's launch limits per grid axis (x, y, z): a bigger grid fails with "invalid argument".
GRID_LIMITS = (2**31 - 1, 65535, 65535)
# Kernels index inside one channel plane with int32 arithmetic (pointers are 64-bit).
MAX_PLANE = 2**31 - 1


def check_grid(kernel_name: str, grid: tuple[int, ...]) -> tuple[int, ...]:
    """``grid`` unchanged, or a ValueError naming the axis past CUDA's limit."""
    for axis, (size, limit) in enumerate(zip(grid, GRID_LIMITS, strict=False)):
        if size > limit:
            raise ValueError(
                f"{kernel_name}: grid axis {'xyz'[axis]} has {size} programs, over CUDA's limit "
                f"of {limit} (grid {tuple(grid)}); split the batch"
            )
    return tuple(grid)


def check_plane(height: int, width: int) -> None:
    if height * width > MAX_PLANE:
        raise ValueError(
            f"an image plane of {height}x{width} has more than 2**31 - 1 pixels, "
            "which the Triton kernels do not index"
        )


def device_guard(device: torch.device):
    """The context a launch runs in: ``device`` made current on CUDA (triton launches on the
    current device and its stream), nothing elsewhere."""
    if device.type == "cuda":
        return torch.cuda.device(device)
    return contextlib.nullcontext()


def launch(kernel, grid, *args, **meta) -> None:
    """Launch ``kernel`` through ``wrap_triton`` so ``torch.compile`` / make_fx can trace it,
    on the device of its first tensor argument, after checking the grid against CUDA's limits.

    In interpreter mode ``wrap_triton`` hands back the raw interpreted function, which would
    dereference a FakeTensor's storage; there (and only there) a launch on fake tensors is a
    no-op, which is exactly what the fake kernel needs: outputs are allocated, not filled.
    When tracing (fake tensors) the device guard is the compiled graph's business.
    """
    tensors = [a for a in args if isinstance(a, torch.Tensor)]
    fake = any(is_fake(t) for t in tensors)
    if interpreting() and fake:
        return
    name = kernel_name(kernel)

    def checked_grid(meta_of_config):
        return check_grid(name, grid(meta_of_config) if callable(grid) else grid)

    guard = contextlib.nullcontext() if fake else device_guard(tensors[0].device)
    with guard:
        wrap_triton(kernel)[checked_grid](*args, **meta)


def kernel_name(kernel) -> str:
    """The Python name of a (possibly autotuned or interpreted) kernel."""
    while hasattr(kernel, "fn"):
        kernel = kernel.fn
    return getattr(kernel, "__name__", repr(kernel))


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


def size_class(n: int) -> int:
    """The autotuner's key for a size: its power-of-two class, so a kernel is tuned once per
    class instead of once per exact image width (a new resolution would re-tune every level).

    A symbolic size (``torch.compile(dynamic=True)``) passes through unchanged: rounding it
    would specialise the graph on the size and recompile it for every level."""
    if isinstance(n, torch.SymInt):
        return n
    return next_power_of_2(n)
