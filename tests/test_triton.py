"""Triton backend: the op contract (``ops_contract.OpContract``) and what only Triton has.

Without CUDA the kernels run on CPU tensors in triton's interpreter. ``TRITON_INTERPRET=1`` must
be in the environment when triton itself is first imported (its ``tl`` helpers are built then),
so this module sets it around that import at collection time, and again while its own tests run;
other modules never see it. A launch takes a fraction of a second there, so the shapes are
tiny. Triton's own cases: its ``torch.library`` ops under opcheck, the warp backward's skipped
passes, half precision, lazy imports and availability reasons. With CUDA the same tests run on
the GPU, plus the ``gpu``-marked ones (float16/bfloat16, ``torch.compile`` with inductor,
bitwise determinism).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from ops_contract import OpContract

from flowdepth_ops import _dispatch, reference

CUDA = torch.cuda.is_available()


def _import_triton():
    if CUDA or "triton" in sys.modules:
        return pytest.importorskip("triton", reason="triton is not installed")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("TRITON_INTERPRET", "1")
        return pytest.importorskip("triton", reason="triton is not installed")


triton = _import_triton()
DEVICE = "cuda" if CUDA else "cpu"
pytestmark = pytest.mark.triton
gpu = pytest.mark.skipif(not CUDA, reason="needs a CUDA device")


@pytest.fixture(scope="module", autouse=True)
def backend():
    """flowdepth_ops.triton with its kernels loaded in interpreter mode when there is no GPU."""
    with pytest.MonkeyPatch.context() as patch:
        if not CUDA:
            patch.setenv("TRITON_INTERPRET", "1")
        import flowdepth_ops.triton as triton_backend
        from flowdepth_ops.triton import _correlation, _dual_head, _warp, _warp_kernels

        available, reason = triton_backend.is_available()
        if not available:
            pytest.skip(reason)
        interpreted = [triton.language.standard.zeros, _warp_kernels.warp_mask_kernel]
        if not CUDA and any(type(f).__name__ != "InterpretedFunction" for f in interpreted):
            pytest.skip(
                "triton was imported before TRITON_INTERPRET was set (run this module first)"
            )
        del _correlation, _dual_head, _warp
        yield triton_backend


def _randn(*shape, dtype=torch.float32, scale=1.0):
    return (torch.randn(*shape, dtype=dtype) * scale).to(DEVICE).requires_grad_()


class TestTritonBackend(OpContract):
    """The op contract through the public ops with ``FLOWDEPTH_OPS_BACKEND=triton``."""

    backend_name = "triton"
    device = DEVICE


@pytest.mark.parametrize("needed", ["x", "flow"])
def test_backward_warp_computes_only_the_gradients_asked_for(backend, needed, monkeypatch):
    """Warping an image by a trained flow needs no grad_x (a sort and a gather per call):
    the backward skips it, and the gradient it does compute matches the reference."""
    from flowdepth_ops.triton import _warp

    def fail(*args):
        raise AssertionError("computed a gradient nobody asked for")

    monkeypatch.setattr(_warp, "_grad_flow" if needed == "x" else "_grad_x", fail)
    x, flow = _randn(1, 3, 5, 6), _randn(1, 2, 5, 6, scale=2.0)
    inputs = (x, flow.detach()) if needed == "x" else (x.detach(), flow)
    backend.backward_warp(*inputs).square().sum().backward()
    leaf = x if needed == "x" else flow
    twin = leaf.detach().requires_grad_()
    other = (flow if needed == "x" else x).detach()
    args = (twin, other) if needed == "x" else (other, twin)
    reference.backward_warp(*args).square().sum().backward()
    torch.testing.assert_close(leaf.grad, twin.grad, atol=1e-5, rtol=1e-4)
    assert (flow if needed == "x" else x).grad is None


def test_forced_backend_selects_these_kernels(backend, monkeypatch):
    """``FLOWDEPTH_OPS_BACKEND=triton`` routes the public ops to this package's functions."""
    monkeypatch.setenv(_dispatch.ENV_VAR, "triton")
    f1, flow = _randn(1, 3, 4, 5), _randn(1, 2, 4, 5)
    assert _dispatch.select("correlation", f1, f1) is backend.correlation
    assert _dispatch.select("backward_warp", f1, flow) is backend.backward_warp
    assert _dispatch.select("dual_head_product", f1, flow) is backend.dual_head_product


def _op_samples():
    torch.manual_seed(8)
    f1, f2, flow = (torch.randn(1, 2, 3, 4, device=DEVICE, requires_grad=True) for _ in range(3))
    masks = torch.rand(1, 2, 3, 4, device=DEVICE, requires_grad=True)
    return [
        ("correlation", (f1, f2, 1, 1)),
        ("dual_head_correlation", (f1, masks, f2, masks, 1, 2)),
        ("backward_warp", (f1, flow, "border")),
        ("backward_warp_mask", (flow.detach(),)),
        ("dual_head_product", (f1, masks)),
    ]


@pytest.mark.parametrize("index", range(5), ids=[name for name, _ in _op_samples()])
def test_opcheck(backend, index):
    """Schema, autograd registration, fake kernel and AOT dispatch of every registered op."""
    name, args = _op_samples()[index]
    op = getattr(torch.ops.flowdepth_ops_triton, name).default
    torch.library.opcheck(op, args)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16], ids=str)
def test_half_precision_keeps_dtype_and_accumulates_in_float32(backend, dtype):
    """Half inputs give half outputs whose error is the final rounding only: compare with the
    float32 reference evaluated on the same (already rounded) inputs."""
    torch.manual_seed(16)
    tol = (
        {"atol": 2e-3, "rtol": 2e-3} if dtype == torch.float16 else {"atol": 1.6e-2, "rtol": 1.6e-2}
    )
    f1, f2 = (torch.randn(1, 48, 3, 5).to(dtype).to(DEVICE) for _ in range(2))
    flow = (torch.randn(1, 2, 3, 5) * 2).to(dtype).to(DEVICE)
    masks = torch.rand(1, 2, 3, 5).to(dtype).to(DEVICE)
    cases = [
        (backend.correlation(f1, f2, 1), reference.correlation(f1.float(), f2.float(), 1)),
        (backend.backward_warp(f1, flow), reference.backward_warp(f1.float(), flow.float())),
        (
            backend.dual_head_product(f1, masks),
            reference.dual_head_product(f1.float(), masks.float()),
        ),
    ]
    for got, want in cases:
        assert got.dtype == dtype
        torch.testing.assert_close(got.float(), want, **tol)
    # The mask decides on the exact sum x + u (as the warp samples it), not a half-rounded one.
    large = (torch.randn(2, 2, 4, 6) * 8).to(dtype).to(DEVICE)
    mask = backend.backward_warp_mask(large)
    assert mask.dtype == dtype
    torch.testing.assert_close(mask.float(), reference.backward_warp_mask(large.float()))


@pytest.mark.slow
@pytest.mark.skipif(CUDA, reason="CPU interpreter variant; the GPU one is the inductor test")
def test_first_call_may_happen_inside_torch_compile():
    """In a fresh process the lazy imports (triton, the kernel modules) trace under fullgraph."""
    code = (
        "import torch, flowdepth_ops.triton as T\n"
        "def fn(a, b):\n"
        "    assert T.is_available()[0]\n"
        "    return T.correlation(a, T.backward_warp(b, a[:, :2]), 1).sum()\n"
        "a, b = torch.randn(1, 2, 3, 4), torch.randn(1, 2, 3, 4)\n"
        "got = torch.compile(fn, fullgraph=True, backend='aot_eager')(a, b)\n"
        "torch.testing.assert_close(got, fn(a, b))\n"
    )
    environment = {**os.environ, "TRITON_INTERPRET": "1"}
    subprocess.run([sys.executable, "-c", code], check=True, env=environment, timeout=300)


def test_import_does_not_import_triton():
    code = (
        "import sys, flowdepth_ops, flowdepth_ops.triton; "
        "assert 'triton' not in sys.modules, 'triton was imported'"
    )
    environment = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    subprocess.run([sys.executable, "-c", code], check=True, env=environment)


def test_is_available_reports_unimportable_triton():
    code = (
        "import sys; sys.modules['triton'] = None; import flowdepth_ops.triton as backend; "
        "ok, why = backend.is_available(); assert not ok and 'not importable' in why, why"
    )
    subprocess.run(
        [sys.executable, "-c", code], check=True, env={**os.environ, "TRITON_INTERPRET": "1"}
    )


def test_is_available_reports_torch_without_triton_op():
    """A torch older than 2.6 (no torch.library.triton_op) makes the backend unavailable with
    the reason, and an automatic call falls back instead of failing with an ImportError."""
    code = (
        "import torch, warnings\n"
        "del torch.library.triton_op\n"
        "import flowdepth_ops, flowdepth_ops.triton as backend\n"
        "ok, why = backend.is_available()\n"
        "assert not ok and 'too old' in why and 'triton_op' in why, why\n"
        "assert flowdepth_ops.available_backends()['triton'] == (ok, why)\n"
        "x = torch.randn(1, 2, 3, 4)\n"
        "torch.testing.assert_close(flowdepth_ops.correlation(x, x, 1).shape, (1, 9, 3, 4))\n"
    )
    subprocess.run(
        [sys.executable, "-c", code], check=True, env={**os.environ, "TRITON_INTERPRET": "1"}
    )


@pytest.mark.slow
@pytest.mark.skipif(CUDA, reason="on a GPU the script runs for real (benchmarks/gpu_check.py)")
def test_gpu_check_dry_run_agrees_with_reference():
    """The GPU check script runs end to end in the interpreter; its error column is tiny."""
    environment = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_check.py"
    done = subprocess.run(
        [sys.executable, str(script), "--dry-run"],
        capture_output=True,
        text=True,
        env=environment,
        timeout=120,
        check=True,
    )
    rows = [line.split() for line in done.stdout.splitlines() if line.startswith("tiny")]
    assert len(rows) == 6, done.stdout
    assert all(float(row[-1]) < 1e-5 for row in rows), done.stdout


@pytest.mark.skipif(CUDA, reason="only meaningful without a CUDA device")
def test_is_available_explains_missing_cuda(backend, monkeypatch):
    monkeypatch.delenv("TRITON_INTERPRET", raising=False)
    available, reason = backend.is_available()
    assert not available and "CUDA" in reason


# ---- CUDA only ------------------------------------------------------------------------------


@gpu
@pytest.mark.gpu
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16], ids=str)
def test_half_precision_within_tolerance(backend, dtype):
    """Half inputs, float32 accumulation: compare with the float32 reference on the same values."""
    torch.manual_seed(10)
    tol = {"atol": 2e-2, "rtol": 2e-2} if dtype == torch.float16 else {"atol": 8e-2, "rtol": 5e-2}
    f1, f2 = (torch.randn(2, 64, 24, 40, device="cuda").to(dtype) for _ in range(2))
    m1, m2 = (torch.rand(2, 2, 24, 40, device="cuda").to(dtype) for _ in range(2))
    # Keep sample points off integer coordinates: there bilinear interpolation has a kink, and
    # a half flow hits integers often; the reference's normalise/unnormalise round trip can
    # then land on the other side of the kink and pick the other one-sided flow gradient.
    whole = (torch.randn(2, 2, 24, 40, device="cuda") * 4).round().clamp(-12, 12)
    flow = (whole + 0.15 + 0.7 * torch.rand(2, 2, 24, 40, device="cuda")).to(dtype)
    cases = [
        (backend.correlation, reference.correlation, (f1, f2, 4, 1)),
        (backend.dual_head_correlation, reference.dual_head_correlation, (f1, m1, f2, m2, 4, 1)),
        (backend.backward_warp, reference.backward_warp, (f1, flow)),
        (backend.dual_head_product, reference.dual_head_product, (f1, m1)),
    ]
    for fast_fn, reference_fn, args in cases:
        half = [a.clone().requires_grad_() if isinstance(a, torch.Tensor) else a for a in args]
        full = [
            a.float().clone().requires_grad_() if isinstance(a, torch.Tensor) else a for a in args
        ]
        got = fast_fn(*half)
        want = reference_fn(*full)
        assert got.dtype == dtype
        torch.testing.assert_close(got.float(), want, **tol)
        cotangent = torch.randn_like(want)
        got_grads = torch.autograd.grad(
            got, [a for a in half if isinstance(a, torch.Tensor)], cotangent.to(dtype)
        )
        want_grads = torch.autograd.grad(
            want, [a for a in full if isinstance(a, torch.Tensor)], cotangent
        )
        for g, w in zip(got_grads, want_grads, strict=True):
            scale = w.abs().max().clamp_min(1.0)
            torch.testing.assert_close(g.float() / scale, w / scale, **tol)


@gpu
@pytest.mark.gpu
def test_compile_inductor_fullgraph_on_cuda(backend):
    torch.manual_seed(11)
    f1, f2, m = (torch.randn(2, 32, 20, 64, device="cuda", requires_grad=True) for _ in range(3))
    flow = (torch.randn(2, 2, 20, 64, device="cuda") * 3).requires_grad_()

    def head(ops, a, b, m, flow):
        warped = ops.backward_warp(b, flow)
        return ops.correlation(a, warped, 4).sum() + ops.dual_head_product(a, m[:, :2]).sum()

    compiled = torch.compile(lambda *t: head(backend, *t), fullgraph=True)
    inputs = (f1, f2, m, flow)
    got, want = compiled(*inputs), head(reference, *inputs)
    torch.testing.assert_close(got, want, atol=1e-3, rtol=1e-4)
    for g, w in zip(
        torch.autograd.grad(got, inputs), torch.autograd.grad(want, inputs), strict=True
    ):
        torch.testing.assert_close(g, w, atol=1e-4, rtol=1e-3)


@gpu
@pytest.mark.gpu
def test_backward_is_bitwise_deterministic_on_cuda(backend):
    torch.manual_seed(12)
    f1, f2 = (torch.randn(4, 64, 40, 128, device="cuda", requires_grad=True) for _ in range(2))
    flow = (torch.randn(4, 2, 40, 128, device="cuda") * 8).requires_grad_()
    cotangent_corr = torch.randn(4, 81, 40, 128, device="cuda")
    cotangent_warp = torch.randn(4, 64, 40, 128, device="cuda")

    def grads():
        corr = torch.autograd.grad(backend.correlation(f1, f2), (f1, f2), cotangent_corr)
        warp = torch.autograd.grad(backend.backward_warp(f1, flow), (f1, flow), cotangent_warp)
        return (*corr, *warp)

    for a, b in zip(grads(), grads(), strict=True):
        assert torch.equal(a, b)
