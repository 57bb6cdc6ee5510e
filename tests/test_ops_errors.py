"""Bad input: every op raises the right error type with a message naming the argument."""

from __future__ import annotations

import json

import pytest
import torch
from ops_samples import BACKENDS_ON_CPU, CPP_BUILT, make, run_python, use_backend

import flowdepth_ops

F32 = lambda *shape: make(shape)  # noqa: E731
F64 = lambda *shape: make(shape, dtype=torch.float64)  # noqa: E731

PUBLIC_CASES = {
    "f1 3-D": (
        lambda: flowdepth_ops.correlation(F32(2, 3, 4), F32(2, 3, 4)),
        ValueError,
        "f1 must be a 4-D",
    ),
    "f1 not a tensor": (
        lambda: flowdepth_ops.correlation([1.0], F32(1, 2, 3, 4)),
        TypeError,
        "f1 must be a torch.Tensor",
    ),
    "f1 integer": (
        lambda: flowdepth_ops.correlation(
            torch.ones(1, 2, 3, 4, dtype=torch.int64), F32(1, 2, 3, 4)
        ),
        TypeError,
        "f1 must be a floating",
    ),
    "f2 shape": (
        lambda: flowdepth_ops.correlation(F32(1, 2, 3, 4), F32(1, 2, 3, 5)),
        ValueError,
        r"f2 must have the shape of f1 \(1, 2, 3, 4\), got \(1, 2, 3, 5\)",
    ),
    "f2 dtype": (
        lambda: flowdepth_ops.correlation(F32(1, 2, 3, 4), F64(1, 2, 3, 4)),
        TypeError,
        "f2 must have the dtype of f1",
    ),
    "f2 device": (
        lambda: flowdepth_ops.correlation(F32(1, 2, 3, 4), torch.empty(1, 2, 3, 4, device="meta")),
        ValueError,
        "f2 must be on the device",
    ),
    "max_displacement negative": (
        lambda: flowdepth_ops.correlation(F32(1, 2, 3, 4), F32(1, 2, 3, 4), -1),
        ValueError,
        "max_displacement must be >= 0, got -1",
    ),
    "max_displacement float": (
        lambda: flowdepth_ops.correlation(F32(1, 2, 3, 4), F32(1, 2, 3, 4), 1.5),
        TypeError,
        "max_displacement must be an int",
    ),
    "dilation_patch zero": (
        lambda: flowdepth_ops.correlation(F32(1, 2, 3, 4), F32(1, 2, 3, 4), 1, 0),
        ValueError,
        "dilation_patch must be >= 1",
    ),
    "flow 3 channels": (
        lambda: flowdepth_ops.backward_warp(F32(1, 3, 4, 5), F32(1, 3, 4, 5)),
        ValueError,
        r"flow must have 2 channels \(u, v\), got shape \(1, 3, 4, 5\)",
    ),
    "flow size": (
        lambda: flowdepth_ops.backward_warp(F32(1, 3, 4, 5), F32(1, 2, 4, 6)),
        ValueError,
        "flow must match the batch and spatial size",
    ),
    "flow batch": (
        lambda: flowdepth_ops.backward_warp(F32(2, 3, 4, 5), F32(1, 2, 4, 5)),
        ValueError,
        "flow must match the batch",
    ),
    "flow dtype": (
        lambda: flowdepth_ops.backward_warp(F32(1, 3, 4, 5), F64(1, 2, 4, 5)),
        TypeError,
        "flow must have the dtype of x",
    ),
    "padding_mode value": (
        lambda: flowdepth_ops.backward_warp(F32(1, 3, 4, 5), F32(1, 2, 4, 5), "reflection"),
        ValueError,
        "padding_mode must be one of",
    ),
    "padding_mode type": (
        lambda: flowdepth_ops.backward_warp(F32(1, 3, 4, 5), F32(1, 2, 4, 5), 0),
        TypeError,
        "padding_mode must be a str",
    ),
    "mask flow channels": (
        lambda: flowdepth_ops.backward_warp_mask(F32(1, 1, 4, 5)),
        ValueError,
        "flow must have 2 channels",
    ),
    "masks batch": (
        lambda: flowdepth_ops.dual_head_product(F32(2, 3, 4, 5), F32(1, 2, 4, 5)),
        ValueError,
        "masks must match the batch and spatial size",
    ),
    "masks space": (
        lambda: flowdepth_ops.dual_head_product(F32(1, 3, 4, 5), F32(1, 2, 5, 5)),
        ValueError,
        "masks must match",
    ),
    "masks dtype": (
        lambda: flowdepth_ops.dual_head_product(F32(1, 3, 4, 5), F64(1, 2, 4, 5)),
        TypeError,
        "masks must have the dtype",
    ),
    "m2 heads": (
        lambda: flowdepth_ops.dual_head_correlation(
            F32(1, 3, 4, 5), F32(1, 2, 4, 5), F32(1, 3, 4, 5), F32(1, 3, 4, 5)
        ),
        ValueError,
        "m2 must have the shape of m1",
    ),
    "f2 of dual head": (
        lambda: flowdepth_ops.dual_head_correlation(
            F32(1, 3, 4, 5), F32(1, 2, 4, 5), F32(1, 4, 4, 5), F32(1, 2, 4, 5)
        ),
        ValueError,
        "f2 must have the shape of f1",
    ),
}


@pytest.mark.parametrize("backend", BACKENDS_ON_CPU)
@pytest.mark.parametrize("case", sorted(PUBLIC_CASES))
def test_public_api_rejects_bad_input(backend, case):
    if backend == "cpp" and not CPP_BUILT:
        pytest.skip("flowdepth_ops._C is not built")
    call, error, message = PUBLIC_CASES[case]
    with use_backend(backend), pytest.raises(error, match=message):
        call()


# Direct calls of the C++ ops bypass the Python checks: the kernels must check for themselves.
CPP_CASES = {
    "half f1": (
        "ops.correlation_forward(t(1, 2, 3, 4).half(), t(1, 2, 3, 4).half(), 1, 1)",
        "TypeError",
        "f1 must be float32 or float64",
    ),
    "half x": (
        "ops.backward_warp_forward(t(1, 2, 3, 4).half(), t(1, 2, 3, 4).half(), 'zeros')",
        "TypeError",
        "x must be float32 or float64 or bfloat16",
    ),
    "float64 flow, bfloat16 x": (
        "ops.backward_warp_forward(t(1, 2, 3, 4).bfloat16(), t(1, 2, 3, 4).double(), 'zeros')",
        "TypeError",
        "flow must have the dtype of x",
    ),
    "half masks": (
        "ops.dual_head_product_forward(t(1, 2, 3, 4).half(), t(1, 2, 3, 4).half())",
        "TypeError",
        "features must be float32 or float64 or bfloat16",
    ),
    "3-D f1": (
        "ops.correlation_forward(t(2, 3, 4), t(2, 3, 4), 1, 1)",
        "ValueError",
        "f1 must be a 4-D",
    ),
    "shape f2": (
        "ops.correlation_forward(t(1, 2, 3, 4), t(1, 2, 3, 5), 1, 1)",
        "ValueError",
        "f2 must have the shape of f1",
    ),
    "dtype f2": (
        "ops.correlation_forward(t(1, 2, 3, 4), t(1, 2, 3, 4).double(), 1, 1)",
        "TypeError",
        "f2 must have the dtype of f1",
    ),
    "negative md": (
        "ops.correlation_forward(t(1, 2, 3, 4), t(1, 2, 3, 4), -1, 1)",
        "ValueError",
        "max_displacement must be >= 0",
    ),
    "huge md": (
        "ops.correlation_forward(t(1, 2, 3, 4), t(1, 2, 3, 4), 10**9, 1)",
        "ValueError",
        "too large",
    ),
    "zero dilation": (
        "ops.correlation_forward(t(1, 2, 3, 4), t(1, 2, 3, 4), 1, 0)",
        "ValueError",
        "dilation_patch must be >= 1",
    ),
    "grad shape": (
        "ops.correlation_backward(t(1, 8, 3, 4), t(1, 2, 3, 4), t(1, 2, 3, 4), 1, 1)",
        "ValueError",
        "grad_output must have shape",
    ),
    "flow channels": (
        "ops.backward_warp_forward(t(1, 2, 3, 4), t(1, 3, 3, 4), 'zeros')",
        "ValueError",
        "flow must have 2 channels",
    ),
    "flow size": (
        "ops.backward_warp_forward(t(1, 2, 3, 4), t(1, 2, 3, 5), 'zeros')",
        "ValueError",
        "flow must match",
    ),
    "padding_mode": (
        "ops.backward_warp_forward(t(1, 2, 3, 4), t(1, 2, 3, 4), 'reflection')",
        "ValueError",
        "padding_mode must be",
    ),
    "warp grad shape": (
        "ops.backward_warp_backward(t(1, 1, 3, 4), t(1, 2, 3, 4), t(1, 2, 3, 4), 'zeros',"
        " [True, True])",
        "ValueError",
        "grad_output must have the shape of x",
    ),
    "mask channels": (
        "ops.backward_warp_mask(t(1, 1, 3, 4))",
        "ValueError",
        "flow must have 2 channels",
    ),
    "masks size": (
        "ops.dual_head_product_forward(t(1, 2, 3, 4), t(1, 2, 3, 5))",
        "ValueError",
        "masks must match",
    ),
    "dual grad shape": (
        "ops.dual_head_product_backward(t(1, 3, 3, 4), t(1, 2, 3, 4), t(1, 2, 3, 4))",
        "ValueError",
        "grad_output must have shape",
    ),
}


@pytest.fixture(scope="module")
def cpp_errors():
    if not CPP_BUILT:
        pytest.skip("flowdepth_ops._C is not built")
    cases = json.dumps({name: code for name, (code, _, _) in CPP_CASES.items()})
    result = run_python(
        f"""
        import json, torch, flowdepth_ops
        ops = torch.ops.flowdepth_ops
        t = lambda *shape: torch.randn(*shape)
        seen = {{}}
        for name, code in json.loads({cases!r}).items():
            try:
                eval(code)
                seen[name] = ["no error", ""]
            except Exception as error:
                seen[name] = [type(error).__name__, str(error)]
        print(json.dumps(seen))
        """
    )
    assert result.returncode == 0, (
        f"the process crashed: {result.returncode} {result.stderr[-2000:]}"
    )
    return json.loads(result.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("case", sorted(CPP_CASES))
def test_cpp_ops_reject_bad_input_without_crashing(cpp_errors, case):
    _, error, message = CPP_CASES[case]
    kind, text = cpp_errors[case]
    assert kind == error and message in text, (kind, text)
