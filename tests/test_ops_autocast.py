"""Every public op under ``torch.autocast``: float32 compute where a gradient can be asked for,
bfloat16 features (float32 sums, float32 flows) at CPU inference on the C++ backend."""

from __future__ import annotations

import pytest
import torch
from ops_samples import BACKENDS_ON_CPU, CPP_BUILT, make, make_masks, use_backend

import flowdepth_ops
from flowdepth_ops.compat import spatial_correlation_sample

OPS = {
    "correlation": lambda f1, f2, flow, m1, m2: flowdepth_ops.correlation(f1, f2, 2),
    "correlation_dilated": lambda f1, f2, flow, m1, m2: flowdepth_ops.correlation(
        f1, f2, max_displacement=1, dilation_patch=2
    ),
    "backward_warp": lambda f1, f2, flow, m1, m2: flowdepth_ops.backward_warp(f2, flow),
    "backward_warp_border": lambda f1, f2, flow, m1, m2: flowdepth_ops.backward_warp(
        f2, flow, padding_mode="border"
    ),
    "backward_warp_mask": lambda f1, f2, flow, m1, m2: flowdepth_ops.backward_warp_mask(flow),
    "warp_correlation": lambda f1, f2, flow, m1, m2: flowdepth_ops.warp_correlation(
        f1, f2, flow, 2
    ),
    "dual_head_product": lambda f1, f2, flow, m1, m2: flowdepth_ops.dual_head_product(f1, m1),
    "dual_head_correlation": lambda f1, f2, flow, m1, m2: flowdepth_ops.dual_head_correlation(
        f1, m1, f2, m2, 2
    ),
    "spatial_correlation_sample": lambda f1, f2, flow, m1, m2: spatial_correlation_sample(
        f1, f2, patch_size=5
    ),
}
# What a network under CPU autocast hands the ops: convolution outputs in bfloat16 next to
# float32 tensors (flows, which the model keeps in float32, and cost volumes).
LOW = torch.bfloat16
MIXED = {"f1": LOW, "f2": torch.float32, "flow": torch.float32, "m1": LOW, "m2": torch.float32}


def op_inputs(seed: int, dtypes: dict[str, torch.dtype], shape=(2, 5, 6, 9)):
    b, _, h, w = shape
    values = {
        "f1": make(shape, seed=seed),
        "f2": make(shape, seed=seed + 1),
        "flow": make((b, 2, h, w), seed=seed + 2, scale=2.0),
        "m1": make_masks((b, 2, h, w), seed=seed + 3),
        "m2": make_masks((b, 2, h, w), seed=seed + 4),
    }
    return [values[name].to(dtypes[name]).requires_grad_(True) for name in values]


@pytest.mark.parametrize("backend", BACKENDS_ON_CPU)
@pytest.mark.parametrize("name", list(OPS))
def test_autocast_runs_in_float32_on_the_inputs_cast_up(name, backend):
    if backend == "cpp" and not CPP_BUILT:
        pytest.skip("flowdepth_ops._C is not built")
    op = OPS[name]
    inputs = op_inputs(seed=len(name), dtypes=MIXED)
    with use_backend(backend):
        with torch.autocast("cpu", dtype=LOW):
            out = op(*inputs)
        expected = op(*[t.detach().float() for t in inputs])
    assert out.dtype == torch.float32
    # same backend, same float32 values in: the same kernel ran, so the result is bit-equal
    torch.testing.assert_close(out, expected, rtol=0, atol=0)
    if out.requires_grad:
        grads = torch.autograd.grad(out.square().sum(), inputs, allow_unused=True)
        for tensor, grad in zip(inputs, grads, strict=True):
            if grad is not None:
                assert grad.dtype == tensor.dtype and torch.isfinite(grad).all()


def test_autocast_keeps_the_reference_in_float32():
    """The reference's einsum must not drop to bfloat16 inside an autocast region."""
    inputs = op_inputs(seed=7, dtypes=dict.fromkeys(MIXED, torch.float32))
    with use_backend("reference"):
        expected = OPS["dual_head_correlation"](*inputs)
        with torch.autocast("cpu", dtype=LOW):
            out = OPS["dual_head_correlation"](*inputs)
    torch.testing.assert_close(out, expected, rtol=0, atol=0)


def test_float64_is_not_cast_down_under_autocast():
    f1, f2 = make((1, 3, 4, 5), dtype=torch.float64), make((1, 3, 4, 5), dtype=torch.float64)
    with torch.autocast("cpu", dtype=LOW):
        assert flowdepth_ops.correlation(f1, f2, 1).dtype == torch.float64


def test_mixed_dtypes_outside_autocast_still_raise():
    f1, f2 = make((1, 3, 4, 5)).bfloat16(), make((1, 3, 4, 5))
    with pytest.raises(TypeError, match="f2 must have the dtype of f1"):
        flowdepth_ops.correlation(f1, f2, 1)


@pytest.mark.parametrize("trained", [True, False], ids=["with_grad", "inference"])
def test_autocast_region_compiles_fullgraph(trained):
    def run(f1, f2, flow):
        with torch.autocast("cpu", dtype=LOW):
            warped = flowdepth_ops.backward_warp(f2, flow)
            return flowdepth_ops.correlation(f1.bfloat16(), warped, 1)

    inputs = [t.detach().requires_grad_(trained) for t in op_inputs(seed=3, dtypes=MIXED)[:3]]
    expected = run(*inputs)
    got = torch.compile(run, fullgraph=True, backend="aot_eager")(*inputs)
    want = torch.float32 if trained or not CPP_BUILT else LOW
    assert got.dtype == expected.dtype == want
    torch.testing.assert_close(got, expected, rtol=1e-6, atol=1e-6)


# The argument names of OPS' lambdas that hold flows: they stay float32 at inference.
FLOW_ARGUMENTS = {"flow"}


@pytest.mark.parametrize("name", list(OPS))
def test_inference_under_autocast_runs_the_bfloat16_kernels(name):
    """At CPU inference (no gradient can be asked for) features go to bfloat16 and flows to
    float32, and the ops run exactly as called outside autocast with those dtypes."""
    if not CPP_BUILT:
        pytest.skip("flowdepth_ops._C is not built")
    op = OPS[name]
    inputs = [t.detach() for t in op_inputs(seed=len(name) + 11, dtypes=MIXED)]
    names = ("f1", "f2", "flow", "m1", "m2")
    with torch.autocast("cpu", dtype=LOW):
        with torch.no_grad():
            out = op(*inputs)
        out_unrecorded = op(*inputs)  # nothing requires grad: inference too
    cast = [
        t.float() if n in FLOW_ARGUMENTS else t.to(LOW) for n, t in zip(names, inputs, strict=True)
    ]
    expected = op(*cast)
    if name == "spatial_correlation_sample":
        # the drop-in keeps autocast's float32 policy: its users compare against the package
        expected = op(*[t.float() for t in inputs])
    elif name == "backward_warp_mask":
        assert out.dtype == torch.float32  # a function of the flow alone
    else:
        assert out.dtype == LOW
    torch.testing.assert_close(out, expected, rtol=0, atol=0)
    torch.testing.assert_close(out_unrecorded, expected, rtol=0, atol=0)


@pytest.mark.parametrize("name", list(OPS))
def test_inference_under_autocast_stays_close_to_float32(name):
    """The bfloat16 kernels sum in float32 and round each output once: within bfloat16's
    rounding of the inputs and the output of the float32 result."""
    op = OPS[name]
    inputs = [t.detach() for t in op_inputs(seed=len(name) + 23, dtypes=MIXED, shape=(2, 7, 9, 13))]
    with torch.no_grad(), torch.autocast("cpu", dtype=LOW):
        out = op(*inputs)
    expected = op(*[t.float() for t in inputs])
    scale = expected.abs().max().clamp_min(1e-6)
    assert ((out.float() - expected).abs().max() / scale).item() < 0.03


def test_inference_policy_leaves_forced_reference_and_float16_in_float32():
    inputs = [t.detach() for t in op_inputs(seed=5, dtypes=MIXED)]
    with torch.no_grad():
        with use_backend("reference"), torch.autocast("cpu", dtype=LOW):
            assert OPS["correlation"](*inputs).dtype == torch.float32
        with torch.autocast("cpu", dtype=torch.float16):
            assert OPS["correlation"](*inputs).dtype == torch.float32


@pytest.mark.skipif(not CPP_BUILT, reason="flowdepth_ops._C is not built")
def test_bfloat16_kernels_give_gradients_of_the_inputs_dtypes():
    """Outside the policy (gradients wanted) the same bfloat16 C++ kernels still have a
    backward: the float32 kernels on float32 copies, rounded to the inputs' dtypes."""
    for name in ("backward_warp", "dual_head_correlation", "dual_head_product", "correlation"):
        inputs = [t.detach() for t in op_inputs(seed=len(name), dtypes=MIXED)]
        names = ("f1", "f2", "flow", "m1", "m2")
        low = [
            (t.float() if n in FLOW_ARGUMENTS else t.to(LOW)).requires_grad_(True)
            for n, t in zip(names, inputs, strict=True)
        ]
        high = [t.detach().float().requires_grad_(True) for t in low]
        out, want = OPS[name](*low), OPS[name](*high)
        weights = torch.randn(out.shape, generator=torch.Generator().manual_seed(1))
        grads = torch.autograd.grad((out.float() * weights).sum(), low, allow_unused=True)
        expected = torch.autograd.grad((want * weights).sum(), high, allow_unused=True)
        for tensor, grad, grad_want in zip(low, grads, expected, strict=True):
            if grad is None:
                assert grad_want is None or not grad_want.any()
                continue
            assert grad.dtype == tensor.dtype
            scale = grad_want.abs().max().clamp_min(1e-6)
            assert ((grad.float() - grad_want).abs().max() / scale).item() < 0.05, name
