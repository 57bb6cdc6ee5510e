"""Shared inputs and helpers for the flowdepth_ops tests.

``sample_inputs()`` mixes requires_grad, non-contiguous, channels-last, batch 0 and odd
sizes; it feeds ``opcheck`` and the backend-vs-reference comparisons alike.
"""

from __future__ import annotations

import contextlib
import os
import platform
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

from flowdepth_ops import _extension

CPP_BUILT = _extension.LOADED
# FLOWDEPTH_REQUIRE_CPP=1 (CI): a C++ test must fail, not skip, when the backend is missing.
CPP_REQUIRED = _extension.required()
BACKENDS_ON_CPU = ("cpp", "reference")
REPO_ROOT = Path(__file__).resolve().parents[1]


def require_cpp() -> None:
    """Skips the calling test when flowdepth_ops._C is not loaded; fails it instead under
    FLOWDEPTH_REQUIRE_CPP=1, where a skipped C++ test would hide a broken build."""
    if not CPP_BUILT:
        if CPP_REQUIRED:
            pytest.fail(f"FLOWDEPTH_REQUIRE_CPP is set but {_extension.STATUS}")
        pytest.skip("flowdepth_ops._C is not built")


def run_python(
    code: str, timeout: float = 120, env: dict | None = None
) -> subprocess.CompletedProcess:
    """Runs ``code`` in a fresh interpreter from the repository root (a crash cannot hurt us)."""
    base = {"PYTHONPATH": str(REPO_ROOT), "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "2"}
    base["HOME"] = os.environ.get("HOME", str(REPO_ROOT))
    env = {**base, **(env or {})}
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        cwd=REPO_ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@contextlib.contextmanager
def use_backend(name: str) -> Iterator[None]:
    """Forces ``FLOWDEPTH_OPS_BACKEND=name`` inside the block (``monkeypatch.setenv``, undone
    on exit); a test that forces one backend throughout takes the ``backend`` fixture or sets
    it on its own ``monkeypatch``."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("FLOWDEPTH_OPS_BACKEND", name)
        yield


def make(
    shape, *, dtype=torch.float32, layout="contiguous", seed=0, scale=1.0, requires_grad=False
):
    """A random (B, C, H, W) tensor laid out as ``contiguous``, ``channels_last`` or ``strided``
    (a view that skips every other column), with fresh values from ``seed``."""
    generator = torch.Generator().manual_seed(seed)
    if layout == "strided":
        base = torch.randn(*shape[:-1], 2 * shape[-1], generator=generator, dtype=dtype)
        tensor = (base * scale)[..., ::2]  # scaled first: scaling the view would copy it
    else:
        tensor = torch.randn(*shape, generator=generator, dtype=dtype) * scale
        if layout == "channels_last":
            tensor = tensor.contiguous(memory_format=torch.channels_last)
    assert tensor.shape == torch.Size(shape)
    if layout == "strided" and tensor.numel() > 1:
        assert not tensor.is_contiguous()
    return tensor.requires_grad_(requires_grad)


def make_masks(shape, *, dtype=torch.float32, layout="contiguous", seed=0, requires_grad=False):
    """Masks in (0, 1) of ``shape`` (B, K, H, W)."""
    return torch.sigmoid(make(shape, dtype=dtype, layout=layout, seed=seed)).requires_grad_(
        requires_grad
    )


@dataclass(frozen=True)
class Sample:
    """One call of a C++ op: ``torch.ops.flowdepth_ops.<op>(*args)``."""

    op: str
    args: tuple
    description: str


def sample_inputs(dtype=torch.float32) -> list[Sample]:
    """Forward-op calls covering every layout / batch / size case (fresh tensors each call)."""
    samples = []
    cases = [
        ((2, 3, 5, 7), "contiguous", True, "odd sizes, grad"),
        ((1, 4, 6, 5), "channels_last", True, "channels-last, grad"),
        ((3, 2, 4, 9), "strided", False, "non-contiguous"),
        ((0, 3, 5, 6), "contiguous", True, "batch 0"),
    ]
    for seed, ((b, c, h, w), layout, grad, text) in enumerate(cases):
        options = dict(dtype=dtype, layout=layout, requires_grad=grad)
        f1 = make((b, c, h, w), seed=seed, **options)
        f2 = make((b, c, h, w), seed=seed + 50, **options)
        flow = make((b, 2, h, w), seed=seed + 60, scale=2.0, **options)
        masks = make_masks((b, 2, h, w), seed=seed + 80, **options)
        samples += [
            Sample("correlation_forward", (f1, f2, 2, 1), text),
            Sample("correlation_forward", (f1, f2, 1, 2), text + ", dilation 2"),
            Sample("backward_warp_forward", (f1, flow, "zeros"), text + ", zeros"),
            Sample("backward_warp_forward", (f1, flow, "border"), text + ", border"),
            Sample("backward_warp_mask", (flow.detach(),), text),
            Sample("dual_head_product_forward", (f1, masks), text),
        ]
    return samples


# A float32 sum rounded once to bfloat16 (half an ulp, 2^-9 relative), against the float32
# reference; a bfloat16 running sum over C = 196 channels would be off by ~3 %.
BFLOAT16_TOLERANCE = {"rtol": 8e-3, "atol": 1e-3}


def tolerances(dtype: torch.dtype) -> dict:
    return (
        {"rtol": 1e-4, "atol": 1e-5} if dtype == torch.float32 else {"rtol": 1e-10, "atol": 1e-12}
    )


def leaf_copies(tensors):
    """Detached copies that require grad, keeping each tensor's strides."""
    return [t.detach().clone().requires_grad_(True) for t in tensors]


def forward_and_grads(fn, tensors, extra_args=(), seed=123):
    """Runs ``fn(*tensors, *extra_args)`` and the gradients of ``<out, random>`` to each tensor."""
    leaves = leaf_copies(tensors)
    out = fn(*leaves, *extra_args)
    weight = torch.randn(out.shape, generator=torch.Generator().manual_seed(seed), dtype=out.dtype)
    grads = torch.autograd.grad((out * weight).sum(), leaves, allow_unused=True)
    return out.detach(), [
        torch.zeros_like(t) if g is None else g for t, g in zip(leaves, grads, strict=True)
    ]


def assert_matches_reference(fn, reference_fn, tensors, extra_args=(), dtype=torch.float32):
    out, grads = forward_and_grads(fn, tensors, extra_args)
    expected, expected_grads = forward_and_grads(reference_fn, tensors, extra_args)
    torch.testing.assert_close(out, expected, **tolerances(dtype))
    for name, grad, expected_grad in zip("abcdefg", grads, expected_grads, strict=False):
        torch.testing.assert_close(
            grad, expected_grad, **tolerances(dtype), msg=lambda m, n=name: f"grad {n}: {m}"
        )


ISA_ORDER = ("generic", "avx2", "avx512")


def widest_isa_of_this_cpu() -> str:
    """The widest kernel build this CPU can run, from the flags the kernel dispatch checks, as
    /proc/cpuinfo lists them (not as the extension sees them)."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return "generic"
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        pytest.skip("needs /proc/cpuinfo to know which instructions this CPU has")
    flags = set(next(line for line in text.splitlines() if line.startswith("flags")).split())
    if not {"avx2", "fma"} <= flags:
        return "generic"
    return "avx512" if {"avx512f", "avx512vl", "avx512bw", "avx512dq"} <= flags else "avx2"


def expected_kernel_isa(requested: str) -> str:
    """The kernel build that FLOWDEPTH_OPS_CPU_ISA=``requested`` runs on this CPU."""
    widest = widest_isa_of_this_cpu()
    return ISA_ORDER[min(ISA_ORDER.index(requested), ISA_ORDER.index(widest))]


def ran_check_code(expected: str) -> str:
    """Python source of ``ran()``, which asserts that the latest kernel call ran ``expected``
    (for the subprocess tests of the kernel builds)."""
    return (
        "def ran():\n"
        "    variant = torch.ops.flowdepth_ops._last_kernel_isa()\n"
        f"    assert variant == {expected!r}, f'ran the {{variant}} kernels, expected {expected}'\n"
    )
