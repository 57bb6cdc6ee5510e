"""correlation: every CPU backend against the reference, gradcheck, layouts and sizes."""

from __future__ import annotations

import textwrap

import pytest
import torch
from ops_samples import (
    BFLOAT16_TOLERANCE,
    CPP_BUILT,
    ISA_ORDER,
    assert_matches_reference,
    expected_kernel_isa,
    make,
    ran_check_code,
    require_cpp,
    run_python,
    use_backend,
)

import flowdepth_ops
from flowdepth_ops import reference

needs_cpp = pytest.mark.skipif(not CPP_BUILT, reason="flowdepth_ops._C is not built")


def check(
    shape, max_displacement, dilation_patch=1, layout="contiguous", dtype=torch.float32, seed=0
):
    f1 = make(shape, dtype=dtype, layout=layout, seed=seed)
    f2 = make(shape, dtype=dtype, layout=layout, seed=seed + 1)
    assert_matches_reference(
        flowdepth_ops.correlation,
        reference.correlation,
        (f1, f2),
        (max_displacement, dilation_patch),
        dtype,
    )


@pytest.mark.parametrize("channels", [1, 3, 32, 196])
@pytest.mark.parametrize("max_displacement", [0, 1, 2, 3, 4])
def test_channels_and_displacements(backend, channels, max_displacement):
    check((1, channels, 7, 9), max_displacement, seed=channels * 10 + max_displacement)


@pytest.mark.parametrize("dilation_patch", [1, 2])
@pytest.mark.parametrize("batch", [0, 1, 3])
def test_batch_and_dilation(backend, batch, dilation_patch):
    check((batch, 5, 11, 13), 3, dilation_patch, seed=batch)


@pytest.mark.parametrize("layout", ["channels_last", "strided"])
def test_layouts(backend, layout):
    check((2, 6, 9, 11), 2, 2, layout=layout)


@pytest.mark.parametrize(
    "shape, max_displacement, dilation_patch",
    [((2, 3, 3, 4), 4, 1), ((1, 2, 5, 3), 2, 3), ((1, 4, 1, 1), 1, 1)],
)
def test_displacement_larger_than_image(backend, shape, max_displacement, dilation_patch):
    check(shape, max_displacement, dilation_patch)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("width", [1, 3, 4, 6, 7, 12, 15, 24, 31, 40, 48, 63])
def test_widths_ending_in_every_tail_vector(backend, dtype, width):
    """The gradient kernels take a row in pairs of full lane vectors, then its tail in one vector
    of each halving width down to 16 bytes, then scalars: these widths end in every mix of them
    for float32 and float64 at 16-, 32- and 64-byte vectors."""
    check((2, 5, 3, width), 2, dtype=dtype, seed=width)


@pytest.mark.parametrize("dilation_patch", [1, 2])
def test_rows_too_wide_for_the_kernels_row_caches(backend, dilation_patch):
    """160 channels of 900 columns: the nine (or seventeen, dilated) padded f2 rows one output
    row reads exceed the kernels' 4 MiB row cache, so the forward and the gradient pass copy each
    row where it is read instead of keeping a ring of them."""
    check((1, 160, 5, 900), 4, dilation_patch, seed=5)


def test_layout_and_values_match_design():
    """Row-major (dy, dx) channels, mean over C, zero outside: checked on a hand-made case."""
    f1 = torch.zeros(1, 2, 3, 4)
    f2 = torch.zeros(1, 2, 3, 4)
    f1[0, :, 1, 1] = torch.tensor([1.0, 3.0])
    f2[0, :, 2, 3] = torch.tensor([2.0, 4.0])  # displacement dy = +1, dx = +2 from (1, 1)
    out = flowdepth_ops.correlation(f1, f2, max_displacement=2)
    assert out.shape == (1, 25, 3, 4)
    expected = torch.zeros_like(out)
    expected[0, (1 + 2) * 5 + (2 + 2), 1, 1] = (1 * 2 + 3 * 4) / 2
    torch.testing.assert_close(out, expected)
    dilated = flowdepth_ops.correlation(f1, f2, max_displacement=1, dilation_patch=2)
    assert dilated.abs().sum() == 0  # dy = 1 is not a multiple of 2


@pytest.mark.parametrize("layout", ["channels_last", "strided"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_output_is_contiguous_and_keeps_dtype(backend, dtype, layout):
    f = make((1, 3, 4, 5), dtype=dtype, layout=layout)
    assert not f.is_contiguous()
    out = flowdepth_ops.correlation(f, f, 1)
    assert out.dtype == dtype and out.shape == (1, 9, 4, 5)
    assert out.is_contiguous()  # the documented (B, D*D, H, W) layout, whatever the inputs'


@pytest.mark.parametrize("dilation_patch", [1, 2])
def test_gradcheck_float64(backend, dilation_patch):
    f1 = make((2, 3, 5, 6), dtype=torch.float64, seed=5, requires_grad=True)
    f2 = make((2, 3, 5, 6), dtype=torch.float64, seed=6, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda a, b: flowdepth_ops.correlation(a, b, 2, dilation_patch), (f1, f2), fast_mode=True
    )


def test_nan_and_inf_propagate_as_values(backend):
    f1 = make((1, 2, 5, 5))
    f2 = make((1, 2, 5, 5), seed=1)
    f1[0, 0, 2, 2] = float("nan")
    f2[0, 1, 0, 0] = float("inf")
    out = flowdepth_ops.correlation(f1, f2, 1)
    assert out[0, :, 2, 2].isnan().all()
    assert out[0, 4, 0, 0].isinf()
    assert torch.isfinite(out[0, :, 4, 4]).all()


@needs_cpp
@pytest.mark.parametrize("channels, max_displacement", [(3, 1), (196, 2), (32, 4)])
def test_bfloat16_matches_float32_reference(channels, max_displacement):
    f1 = make((2, channels, 6, 19), seed=channels).bfloat16().requires_grad_(True)
    f2 = make((2, channels, 6, 19), seed=channels + 1).bfloat16().requires_grad_(True)
    with use_backend("cpp"):
        out = flowdepth_ops.correlation(f1, f2, max_displacement)
    assert out.dtype == torch.bfloat16
    a, b = (t.detach().float().requires_grad_(True) for t in (f1, f2))
    expected = reference.correlation(a, b, max_displacement)
    torch.testing.assert_close(out.float(), expected, **BFLOAT16_TOLERANCE)
    weight = make(out.shape, seed=7).bfloat16()
    grads = torch.autograd.grad(out, (f1, f2), weight)
    expected_grads = torch.autograd.grad(expected, (a, b), weight.float())
    for grad, expected_grad in zip(grads, expected_grads, strict=True):
        assert grad.dtype == torch.bfloat16
        torch.testing.assert_close(grad.float(), expected_grad, **BFLOAT16_TOLERANCE)


@needs_cpp
def test_bfloat16_accumulates_in_float32():
    """1 + 2^-7 summed 256 times: a bfloat16 running sum stalls at 256 (mean 1.0)."""
    f1 = torch.ones(1, 256, 1, 3, dtype=torch.bfloat16)
    f2 = torch.full((1, 256, 1, 3), 1 + 2**-7, dtype=torch.bfloat16)
    with use_backend("cpp"):
        out = flowdepth_ops.correlation(f1, f2, 0)
    assert torch.equal(out, torch.full_like(out, 1 + 2**-7))


@pytest.mark.parametrize("isa", ISA_ORDER)
def test_every_kernel_variant_matches_reference(isa):
    """FLOWDEPTH_OPS_CPU_ISA caps the kernel build (portable / AVX2 / AVX-512) that runs; each
    matches the reference in float32, float64 and bfloat16, with several lane-vector tails
    (widths 21, 37), a patch wider than one register group of columns (max displacement 5 gives
    11 columns: a group of 9 and one of 2), dilation, and the fused dual-head op. On a CPU
    without the requested instructions this checks the widest variant it has. After every
    forward and backward the extension reports which build ran: the requested one (or the
    widest this CPU has), never another."""
    require_cpp()
    expected = expected_kernel_isa(isa)
    done = run_python(
        "        import torch, flowdepth_ops\n        from flowdepth_ops import reference\n"
        + textwrap.indent(ran_check_code(expected), " " * 8)
        + """
        assert torch.ops.flowdepth_ops._last_kernel_isa() == "none"
        torch.manual_seed(0)
        cases = [((2, 6, 7, 21), 3, 1), ((1, 9, 5, 37), 5, 1), ((1, 4, 9, 23), 2, 3)]
        for dtype, tol in [(torch.float32, 1e-5), (torch.float64, 1e-12), (torch.bfloat16, 2e-2)]:
            for shape, md, dp in cases:
                f1, f2 = (torch.randn(*shape, dtype=dtype, requires_grad=True) for _ in range(2))
                wide = torch.float64 if dtype == torch.float64 else torch.float32
                out = flowdepth_ops.correlation(f1, f2, md, dp)
                ran()
                expected = reference.correlation(f1.to(wide), f2.to(wide), md, dp)
                torch.testing.assert_close(out.to(wide), expected, rtol=tol, atol=tol)
                weight = torch.randn(out.shape, dtype=wide)
                grads = torch.autograd.grad(out, (f1, f2), weight.to(dtype))
                ran()
                expected_grads = torch.autograd.grad(expected, (f1, f2), weight)
                for g, e in zip(grads, expected_grads):
                    torch.testing.assert_close(g.to(wide), e.to(wide), rtol=tol, atol=tol)
        f1, f2 = (torch.randn(2, 6, 7, 21, requires_grad=True) for _ in range(2))
        m1, m2 = (torch.rand(2, 2, 7, 21, requires_grad=True) for _ in range(2))
        out = flowdepth_ops.dual_head_correlation(f1, m1, f2, m2, 2, 2)
        ran()
        expected = reference.dual_head_correlation(f1, m1, f2, m2, 2, 2)
        torch.testing.assert_close(out, expected, rtol=1e-5, atol=1e-6)
        weight = torch.randn(out.shape)
        grads = torch.autograd.grad(out, (f1, m1, f2, m2), weight)
        ran()
        for g, e in zip(grads, torch.autograd.grad(expected, (f1, m1, f2, m2), weight)):
            torch.testing.assert_close(g, e, rtol=1e-5, atol=1e-6)
        print("ok")
        """,
        env={"FLOWDEPTH_OPS_CPU_ISA": isa},
    )
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr[-2000:]
