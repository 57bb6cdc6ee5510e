"""Every public op under ``torch.autocast``: float32 compute, whatever the input precisions."""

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


def test_autocast_region_compiles_fullgraph():
    def run(f1, f2, flow):
        with torch.autocast("cpu", dtype=LOW):
            warped = flowdepth_ops.backward_warp(f2, flow)
            return flowdepth_ops.correlation(f1.bfloat16(), warped, 1)

    inputs = [t.detach() for t in op_inputs(seed=3, dtypes=MIXED)[:3]]
    expected = run(*inputs)
    got = torch.compile(run, fullgraph=True, backend="aot_eager")(*inputs)
    assert got.dtype == torch.float32
    torch.testing.assert_close(got, expected, rtol=1e-6, atol=1e-6)
