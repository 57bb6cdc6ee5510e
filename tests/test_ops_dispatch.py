"""Dispatch, registration (opcheck, torch.compile), determinism and the fallback without _C."""

from __future__ import annotations

import importlib.util
import sys

import pytest
import torch
from ops_samples import (
    CPP_BUILT,
    CPP_REQUIRED,
    leaf_copies,
    make,
    make_masks,
    run_python,
    sample_inputs,
    use_backend,
)

import flowdepth_ops
from flowdepth_ops import _dispatch, reference

needs_cpp = pytest.mark.skipif(not CPP_BUILT, reason="flowdepth_ops._C is not built")

# Makes `import flowdepth_ops._C` fail in a child interpreter, as on a machine without the build.
BLOCK_EXTENSION = """
import importlib.abc, sys
class BlockExtension(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name == "flowdepth_ops._C":
            raise ImportError("not built (blocked by the test)")
sys.meta_path.insert(0, BlockExtension())
"""


def _cpu_kernels_registered() -> bool:
    """Whether the C++ operators exist with CPU kernels, asked of torch's dispatcher (not of
    the flag the backend reports)."""
    try:
        torch.ops.flowdepth_ops.correlation_forward  # noqa: B018 - raises when not registered
    except AttributeError:
        return False
    return torch._C._dispatch_has_kernel_for_dispatch_key(
        "flowdepth_ops::correlation_forward", "CPU"
    )


def test_available_backends_explain_themselves():
    backends = flowdepth_ops.available_backends()
    assert set(backends) == {"cpp", "triton", "reference"}
    assert backends["reference"][0] is True
    for available, reason in backends.values():
        assert isinstance(available, bool) and reason
    cpp_available, why = backends["cpp"]
    assert cpp_available is _cpu_kernels_registered(), why
    assert cpp_available is ("flowdepth_ops._C" in sys.modules), why
    if CPP_REQUIRED:
        assert cpp_available, f"FLOWDEPTH_REQUIRE_CPP is set but the C++ backend is not: {why}"
    if not cpp_available:
        assert "pip install --no-build-isolation -e ." in why, why
    # CPU float32 runs on C++ exactly when it is available
    f = make((1, 2, 3, 3))
    chosen = _dispatch.select("correlation", f, f)
    assert chosen is (
        _dispatch.CPP.implementation("correlation") if cpp_available else reference.correlation
    )
    if not torch.cuda.is_available():
        assert backends["triton"][0] is False and "CUDA" in backends["triton"][1]


def test_required_extension_that_does_not_load_fails_the_import():
    """FLOWDEPTH_REQUIRE_CPP=1 turns the silent fallback to the reference into an ImportError
    that says why; "0" keeps the fallback."""
    code = (
        BLOCK_EXTENSION + "import flowdepth_ops\nprint(flowdepth_ops.available_backends()['cpp'])"
    )
    required = run_python(code, env={"FLOWDEPTH_REQUIRE_CPP": "1"})
    assert required.returncode != 0, required.stdout
    last_line = required.stderr.strip().splitlines()[-1]
    assert last_line.startswith("ImportError: FLOWDEPTH_REQUIRE_CPP=1 requires the C++ backend")
    assert "blocked by the test" in last_line
    assert "pip install --no-build-isolation -e ." in last_line
    optional = run_python(code, env={"FLOWDEPTH_REQUIRE_CPP": "0"})
    assert optional.returncode == 0 and "(False, " in optional.stdout, optional.stderr


@needs_cpp
def test_required_extension_that_loads_imports_normally():
    done = run_python(
        "import flowdepth_ops\nprint(flowdepth_ops.available_backends()['cpp'][0])",
        env={"FLOWDEPTH_REQUIRE_CPP": "1"},
    )
    assert done.returncode == 0 and done.stdout.strip() == "True", done.stderr


def test_unknown_backend_name_is_rejected(monkeypatch):
    monkeypatch.setenv("FLOWDEPTH_OPS_BACKEND", "fortran")
    with pytest.raises(ValueError, match="FLOWDEPTH_OPS_BACKEND"):
        flowdepth_ops.correlation(make((1, 2, 3, 3)), make((1, 2, 3, 3)), 1)


@needs_cpp
def test_forced_cpp_rejects_half_precision_with_type_error():
    with use_backend("cpp"), pytest.raises(TypeError, match="float16"):
        flowdepth_ops.correlation(make((1, 2, 3, 3)).half(), make((1, 2, 3, 3)).half(), 1)
    with use_backend("cpp"), pytest.raises(TypeError, match="float16"):
        flowdepth_ops.backward_warp(make((1, 2, 3, 3)).half(), make((1, 2, 3, 3)).half())


BFLOAT16_CPP_OPS = (
    "correlation",
    "dual_head_correlation",
    "dual_head_product",
    "backward_warp",
    "warp_correlation",
)


@needs_cpp
@pytest.mark.parametrize("op", BFLOAT16_CPP_OPS)
def test_auto_dispatch_runs_bfloat16_on_cpp(op):
    assert torch.bfloat16 in _dispatch.CPP.dtypes_for(op)
    tensors = (make((1, 4, 5, 6)).bfloat16(), make((1, 4, 5, 6), seed=1).bfloat16())
    assert _dispatch.select(op, *tensors) is _dispatch.CPP.implementation(op)


def test_auto_dispatch_falls_back_to_reference_for_half_precision_warp():
    x, flow = make((1, 4, 5, 6)).half(), make((1, 2, 5, 6), seed=1).half()
    assert _dispatch.select("backward_warp", x, flow) is reference.backward_warp
    with torch.profiler.profile() as profile:
        out = flowdepth_ops.backward_warp(x, flow)
    names = {event.name for event in profile.events()}
    assert "aten::grid_sampler_2d" in names  # the reference's kernel ran ...
    assert not any(name.startswith("flowdepth_ops::") for name in names)  # ... and no C++ op
    assert out.dtype == torch.float16
    torch.testing.assert_close(out, reference.backward_warp(x, flow))


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the CPU-only message")
def test_forced_triton_without_cuda_says_why(monkeypatch):
    monkeypatch.delenv("TRITON_INTERPRET", raising=False)
    with use_backend("triton"), pytest.raises(RuntimeError, match="triton: not available"):
        flowdepth_ops.correlation(make((1, 2, 3, 3)), make((1, 2, 3, 3)), 1)


def test_fallback_without_extension_warns_once_and_never_imports_triton():
    result = run_python(
        """
        import importlib.abc, sys, warnings
        class BlockExtension(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path, target=None):
                if name == "flowdepth_ops._C":
                    raise ImportError("not built (blocked by the test)")
        sys.meta_path.insert(0, BlockExtension())
        import torch, flowdepth_ops
        from flowdepth_ops import reference
        f = torch.randn(1, 3, 5, 6)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            out = flowdepth_ops.correlation(f, f.flip(-1), 2)
            flowdepth_ops.backward_warp(f, torch.zeros(1, 2, 5, 6))
        assert torch.equal(out, reference.correlation(f, f.flip(-1), 2))
        messages = [str(w.message) for w in caught]
        assert len(messages) == 1 and "pip install --no-build-isolation -e ." in messages[0], messages
        available, why = flowdepth_ops.available_backends()["cpp"]
        assert not available and "not built" in why, why
        assert "triton" not in sys.modules, "triton imported on a CPU-only path"
        print("ok")
        """
    )
    assert result.returncode == 0 and "ok" in result.stdout, result.stderr


@pytest.mark.triton
@pytest.mark.skipif(importlib.util.find_spec("triton") is None, reason="triton is not installed")
def test_forced_triton_backend_runs_under_the_interpreter():
    result = run_python(
        """
        import os, sys, torch, flowdepth_ops
        from flowdepth_ops import reference
        f1, f2 = torch.randn(1, 2, 3, 4), torch.randn(1, 2, 3, 4)
        out = flowdepth_ops.correlation(f1, f2, 1)
        torch.testing.assert_close(out, reference.correlation(f1, f2, 1))
        assert "flowdepth_ops.triton" in sys.modules
        print("ok")
        """,
        env={"FLOWDEPTH_OPS_BACKEND": "triton", "TRITON_INTERPRET": "1"},
    )
    assert result.returncode == 0 and "ok" in result.stdout, result.stderr


@needs_cpp
def test_cpu_ops_do_not_import_triton():
    result = run_python(
        """
        import sys, torch, flowdepth_ops
        f = torch.randn(1, 3, 5, 6, requires_grad=True)
        m = torch.rand(1, 2, 5, 6)
        flowdepth_ops.correlation(f, f, 2).sum().backward()
        flowdepth_ops.backward_warp(f, torch.zeros(1, 2, 5, 6)).sum().backward()
        flowdepth_ops.dual_head_correlation(f, m, f, m, 1)
        flowdepth_ops.compat.spatial_correlation_sample(f, f, patch_size=3)
        assert "triton" not in sys.modules and "flowdepth_ops.triton" not in sys.modules
        print("ok")
        """
    )
    assert result.returncode == 0 and "ok" in result.stdout, result.stderr


@needs_cpp
@pytest.mark.parametrize("sample", sample_inputs(), ids=lambda s: f"{s.op}-{s.description}")
def test_opcheck_forward_ops(sample):
    torch.library.opcheck(getattr(torch.ops.flowdepth_ops, sample.op), sample.args)


@needs_cpp
@pytest.mark.parametrize("layout", ["contiguous", "channels_last"])
def test_opcheck_backward_ops(layout):
    f1, f2 = make((2, 3, 5, 6), layout=layout), make((2, 3, 5, 6), layout=layout, seed=1)
    flow, masks = make((2, 2, 5, 6), layout=layout, seed=2), make_masks((2, 2, 5, 6), layout=layout)
    ops = torch.ops.flowdepth_ops
    torch.library.opcheck(ops.correlation_backward, (make((2, 25, 5, 6), seed=3), f1, f2, 2, 1))
    for needs in ([True, True], [True, False], [False, True]):
        torch.library.opcheck(
            ops.backward_warp_backward, (make((2, 3, 5, 6), seed=4), f1, flow, "border", needs)
        )
    torch.library.opcheck(ops.dual_head_product_backward, (make((2, 6, 5, 6), seed=5), f1, masks))
    grad, masks2 = make((2, 25, 5, 6), seed=6), make_masks((2, 2, 5, 6), layout=layout, seed=7)
    for feature_cost in (f1.new_empty(0), ops.correlation_forward(f1, f2, 2, 1)):
        torch.library.opcheck(
            ops.dual_head_correlation_backward, (grad, f1, masks, f2, masks2, feature_cost, 2, 1)
        )


@needs_cpp
@pytest.mark.parametrize("layout", ["contiguous", "channels_last"])
def test_opcheck_bfloat16_ops(layout):
    """The bfloat16 kernels, a float32 flow beside bfloat16 features included."""
    low = dict(dtype=torch.bfloat16, layout=layout, requires_grad=True)
    f1, f2 = make((2, 3, 5, 6), **low), make((2, 3, 5, 6), seed=1, **low)
    m1, m2 = make_masks((2, 2, 5, 6), seed=2, **low), make_masks((2, 2, 5, 6), seed=3, **low)
    flow = make((2, 2, 5, 6), seed=4, scale=2.0, layout=layout, requires_grad=True)
    ops = torch.ops.flowdepth_ops
    torch.library.opcheck(ops.backward_warp_forward, (f1, flow, "zeros"))
    torch.library.opcheck(ops.backward_warp_forward, (f1, flow.bfloat16(), "border"))
    torch.library.opcheck(ops.dual_head_product_forward, (f1, m1))
    torch.library.opcheck(ops.dual_head_correlation_forward, (f1, m1, f2, m2, 2, 1, False))
    torch.library.opcheck(
        ops.backward_warp_backward,
        (make((2, 3, 5, 6), seed=5).bfloat16(), f1, flow, "zeros", [True, True]),
    )


def all_ops(f1, f2, flow, m1, m2):
    """Every public op once; returns one scalar so forward and backward can be compared."""
    return (
        flowdepth_ops.correlation(f1, f2, 2).square().sum()
        + flowdepth_ops.correlation(f1, f2, 1, 2).sum()
        + flowdepth_ops.backward_warp(f2, flow, "zeros").square().sum()
        + flowdepth_ops.backward_warp(f2, flow, "border").sum()
        + (flowdepth_ops.backward_warp_mask(flow) * f1[:, :1]).sum()
        + flowdepth_ops.dual_head_product(f1, m1).square().sum()
        + flowdepth_ops.dual_head_correlation(f1, m1, f2, m2, 1).sum()
        + flowdepth_ops.warp_correlation(f1, f2, flow, 1).sum()
    )


def all_op_inputs(dtype=torch.float32, shape=(2, 3, 6, 7)):
    b, _, h, w = shape
    return leaf_copies(
        [
            make(shape, dtype=dtype, seed=1),
            make(shape, dtype=dtype, seed=2),
            make((b, 2, h, w), dtype=dtype, seed=3, scale=2.0),
            make_masks((b, 2, h, w), dtype=dtype, seed=4),
            make_masks((b, 2, h, w), dtype=dtype, seed=5),
        ]
    )


def forward_backward(fn, inputs):
    out = fn(*inputs)
    return [out.detach(), *torch.autograd.grad(out, inputs)]


@needs_cpp
def test_torch_compile_fullgraph_matches_eager():
    inputs = all_op_inputs()
    eager = forward_backward(all_ops, inputs)
    compiled = forward_backward(torch.compile(all_ops, fullgraph=True, backend="aot_eager"), inputs)
    for got, expected in zip(compiled, eager, strict=True):
        torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)


OPS_FOR_THREADS = {
    "correlation": lambda f1, f2, flow, m1, m2: flowdepth_ops.correlation(f1, f2, 4),
    "correlation_bfloat16": lambda f1, f2, flow, m1, m2: flowdepth_ops.correlation(
        f1.bfloat16(), f2.bfloat16(), 3
    ),
    "correlation_dilated": lambda f1, f2, flow, m1, m2: flowdepth_ops.correlation(f1, f2, 2, 2),
    "warp_zeros": lambda f1, f2, flow, m1, m2: flowdepth_ops.backward_warp(f2, flow, "zeros"),
    "warp_border": lambda f1, f2, flow, m1, m2: flowdepth_ops.backward_warp(f2, flow, "border"),
    "mask": lambda f1, f2, flow, m1, m2: flowdepth_ops.backward_warp_mask(flow),
    "dual_head_product": lambda f1, f2, flow, m1, m2: flowdepth_ops.dual_head_product(f1, m1),
    "dual_head_correlation": lambda f1, f2, flow, m1, m2: flowdepth_ops.dual_head_correlation(
        f1, m1, f2, m2, 3
    ),
}


def op_outputs_and_grads(fn, inputs):
    """The op's output and its vector-Jacobian product with a fixed weight (no torch sums)."""
    out = fn(*inputs)
    if not out.requires_grad:
        return [out]
    weight = make(out.shape, seed=99)
    grads = torch.autograd.grad(out, inputs, weight, allow_unused=True)
    return [out.detach(), *(g for g in grads if g is not None)]


@needs_cpp
def test_parallel_for_uses_two_threads():
    previous = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert torch.ops.flowdepth_ops._parallel_workers(8) == 2, "built without -fopenmp?"
        torch.set_num_threads(1)
        assert torch.ops.flowdepth_ops._parallel_workers(8) == 1
    finally:
        torch.set_num_threads(previous)


@needs_cpp
@pytest.mark.parametrize("op", sorted(OPS_FOR_THREADS))
def test_one_and_two_threads_are_bitwise_identical(op):
    previous = torch.get_num_threads()
    inputs = all_op_inputs(shape=(2, 8, 24, 40))  # several tasks per parallel_for
    results = {}
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            results[threads] = op_outputs_and_grads(OPS_FOR_THREADS[op], inputs)
    finally:
        torch.set_num_threads(previous)
    assert len(results[1]) == len(results[2]) >= 1
    for one, two in zip(results[1], results[2], strict=True):
        assert torch.equal(one, two)


@pytest.mark.parametrize(
    "op, shapes",
    [
        (lambda a, b: flowdepth_ops.correlation(a, b, 1), ((1, 3, 4, 5), (1, 3, 4, 5))),
        (lambda a, b: flowdepth_ops.backward_warp(a, 2 * b), ((1, 3, 4, 5), (1, 2, 4, 5))),
        (flowdepth_ops.dual_head_product, ((1, 3, 4, 5), (1, 2, 4, 5))),
    ],
    ids=["correlation", "backward_warp", "dual_head_product"],
)
@pytest.mark.parametrize("asked", [0, 1])
def test_only_the_inputs_that_ask_get_gradients(op, shapes, asked, monkeypatch):
    """The shared autograd glue: an input that does not require grad gets none (a backend that
    computed it anyway must not hand it back), and the one that does matches the reference."""
    generator = torch.Generator().manual_seed(11)
    inputs = [torch.randn(shape, generator=generator, dtype=torch.float64) for shape in shapes]
    inputs[asked].requires_grad_()
    op(*inputs).square().sum().backward()
    twins = [t.detach().requires_grad_(i == asked) for i, t in enumerate(inputs)]
    monkeypatch.setenv("FLOWDEPTH_OPS_BACKEND", "reference")
    op(*twins).square().sum().backward()
    torch.testing.assert_close(inputs[asked].grad, twins[asked].grad)
    assert inputs[1 - asked].grad is None
