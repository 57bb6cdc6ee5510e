"""Property tests of every public op: random shapes, dtypes, layouts and invalid arguments.

Valid arguments must give the reference's values and gradients; invalid ones must raise a
Python exception whose message names the offending argument. The properties run in a child
pytest process (``test_properties_in_a_subprocess``), so a segfault or abort in the C++
backend fails that one test instead of killing the test session.
"""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import flowdepth_ops
from flowdepth_ops import (
    _extension,
    backward_warp,
    backward_warp_mask,
    correlation,
    dual_head_correlation,
    dual_head_product,
    warp_correlation,
)
from flowdepth_ops import reference as ref
from flowdepth_ops.compat import SpatialCorrelationSampler, spatial_correlation_sample

CHILD_FLAG = "FLOWDEPTH_HARDENING_CHILD"
in_child = pytest.mark.skipif(
    os.environ.get(CHILD_FLAG) != "1", reason="runs inside test_properties_in_a_subprocess"
)
EXAMPLES = settings(
    max_examples=25,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
ERRORS = (TypeError, ValueError, RuntimeError)


def test_properties_in_a_subprocess():
    """Every ``in_child`` test below, in one child process; a crash there is a failure here."""
    env = {**os.environ, CHILD_FLAG: "1", "OMP_NUM_THREADS": "2"}
    child = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "-q",
            "-x",
            "-p",
            "no:cacheprovider",
            "-rs",
            __file__,
            "-k",
            "child",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=170,
        cwd=Path(__file__).resolve().parent.parent,
    )
    report = child.stdout[-6000:] + child.stderr[-3000:]
    assert child.returncode == 0, f"child pytest exited with {child.returncode}:\n{report}"
    assert " passed" in child.stdout and " failed" not in child.stdout, report
    if _extension.required():
        # A skip means the properties compared the reference with itself (see the last test).
        assert " skipped" not in child.stdout, report


# --- input builders -----------------------------------------------------------------------------

LAYOUTS = ("contiguous", "channels_last", "strided")
FLOAT_DTYPES = (torch.float32, torch.float64)


def make(shape, dtype, layout, generator, scale=1.0) -> torch.Tensor:
    """Random (B, C, H, W) tensor with the requested memory layout (values equal to a
    contiguous copy)."""
    if layout == "strided":  # every other column of a wider tensor
        b, c, h, w = shape
        wide = torch.randn(b, c, h, 2 * w, generator=generator, dtype=torch.float64) * scale
        return wide.to(dtype)[..., ::2]  # cast first: casting the view would copy it
    tensor = (torch.randn(shape, generator=generator, dtype=torch.float64) * scale).to(dtype)
    if layout == "channels_last":
        tensor = tensor.contiguous(memory_format=torch.channels_last)
    return tensor


def tolerance(dtype):
    return {torch.float64: 1e-10, torch.float32: 2e-5}[dtype]


def assert_close(actual, expected, dtype, what):
    assert actual.shape == expected.shape, f"{what}: shape {actual.shape} != {expected.shape}"
    assert actual.dtype == expected.dtype, f"{what}: dtype {actual.dtype} != {expected.dtype}"
    tol = tolerance(dtype)
    torch.testing.assert_close(actual, expected, rtol=tol, atol=tol, equal_nan=True, msg=what)


def check_against_reference(op, oracle, tensors, args, dtype):
    """Forward values and gradients of every tensor input match the reference."""
    ours_in = [t.detach().clone().requires_grad_(True) for t in tensors]
    ref_in = [t.detach().clone().requires_grad_(True) for t in tensors]
    ours = op(*ours_in, *args)
    expected = oracle(*ref_in, *args)
    assert_close(ours, expected, dtype, f"{op.__name__} forward")
    if ours.numel() == 0:
        return
    grad = torch.randn(ours.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    grad = grad.to(dtype)
    ours_grads = torch.autograd.grad(ours, ours_in, grad, allow_unused=True)
    ref_grads = torch.autograd.grad(expected, ref_in, grad, allow_unused=True)
    for index, (mine, theirs) in enumerate(zip(ours_grads, ref_grads, strict=True)):
        mine = torch.zeros_like(tensors[index]) if mine is None else mine
        theirs = torch.zeros_like(tensors[index]) if theirs is None else theirs
        assert_close(mine, theirs, dtype, f"{op.__name__} grad of input {index}")


shapes = st.tuples(
    st.integers(0, 2), st.integers(0, 4), st.integers(0, 7), st.integers(0, 7)
)  # (B, C, H, W), 0-sized and 1x1 included
dtypes = st.sampled_from(FLOAT_DTYPES)
layouts = st.sampled_from(LAYOUTS)
seeds = st.integers(0, 2**31 - 1)


# --- valid arguments match the reference --------------------------------------------------------


@in_child
@EXAMPLES
@given(shapes, dtypes, layouts, st.integers(0, 12), st.integers(1, 3), seeds)
def test_child_correlation_matches_reference(shape, dtype, layout, max_disp, dilation, seed):
    g = torch.Generator().manual_seed(seed)
    f1, f2 = make(shape, dtype, layout, g), make(shape, dtype, layout, g)
    check_against_reference(correlation, ref.correlation, [f1, f2], [max_disp, dilation], dtype)


@in_child
@settings(max_examples=8, deadline=None, derandomize=True)
@given(st.integers(1, 2), st.sampled_from([(1, 1), (1, 5), (3, 2)]), st.integers(20, 40), seeds)
def test_child_correlation_huge_displacement(channels, size, max_disp, seed):
    """max_displacement far beyond the image: every out-of-image term is 0, nothing crashes."""
    g = torch.Generator().manual_seed(seed)
    shape = (1, channels, *size)
    f1, f2 = (
        make(shape, torch.float32, "contiguous", g),
        make(shape, torch.float32, "contiguous", g),
    )
    check_against_reference(correlation, ref.correlation, [f1, f2], [max_disp, 1], torch.float32)


@in_child
@EXAMPLES
@given(
    shapes,
    dtypes,
    layouts,
    st.sampled_from(["zeros", "border"]),
    st.floats(0.0, 10.0),
    seeds,
)
def test_child_backward_warp_matches_reference(shape, dtype, layout, padding, scale, seed):
    g = torch.Generator().manual_seed(seed)
    x = make(shape, dtype, layout, g)
    flow = make((shape[0], 2, shape[2], shape[3]), dtype, layout, g, scale=scale)
    check_against_reference(backward_warp, ref.backward_warp, [x, flow], [padding], dtype)
    assert_close(backward_warp_mask(flow), ref.backward_warp_mask(flow), dtype, "mask")


@in_child
@EXAMPLES
@given(shapes, st.integers(1, 3), dtypes, layouts, seeds)
def test_child_dual_head_product_matches_reference(shape, heads, dtype, layout, seed):
    g = torch.Generator().manual_seed(seed)
    features = make(shape, dtype, layout, g)
    masks = make((shape[0], heads, shape[2], shape[3]), dtype, layout, g)
    check_against_reference(dual_head_product, ref.dual_head_product, [features, masks], [], dtype)


@in_child
@EXAMPLES
@given(shapes, st.integers(1, 2), dtypes, layouts, st.integers(0, 5), st.integers(1, 2), seeds)
def test_child_dual_head_correlation_matches_reference(
    shape, heads, dtype, layout, max_disp, dilation, seed
):
    g = torch.Generator().manual_seed(seed)
    mask_shape = (shape[0], heads, shape[2], shape[3])
    f1, f2 = make(shape, dtype, layout, g), make(shape, dtype, layout, g)
    m1, m2 = make(mask_shape, dtype, layout, g), make(mask_shape, dtype, layout, g)
    check_against_reference(
        dual_head_correlation,
        ref.dual_head_correlation,
        [f1, m1, f2, m2],
        [max_disp, dilation],
        dtype,
    )


@in_child
@EXAMPLES
@given(shapes, dtypes, layouts, st.integers(0, 4), st.integers(1, 2), st.floats(0.0, 4.0), seeds)
def test_child_warp_correlation_matches_reference(
    shape, dtype, layout, max_disp, dilation, scale, seed
):
    g = torch.Generator().manual_seed(seed)
    f1, f2 = make(shape, dtype, layout, g), make(shape, dtype, layout, g)
    flow = make((shape[0], 2, shape[2], shape[3]), dtype, layout, g, scale=scale)
    check_against_reference(
        warp_correlation, ref.warp_correlation, [f1, f2, flow], [max_disp, dilation], dtype
    )


def naive_spatial_correlation(input1, input2, kernel, patch, stride, padding, dilation, dpatch):
    """The compat module's formula written as loops (float64, tiny sizes only)."""
    b, _, h, w = input1.shape
    out_h = int((h + 2 * padding[0] - ((kernel[0] - 1) * dilation[0] + 1)) / stride[0]) + 1
    out_w = int((w + 2 * padding[1] - ((kernel[1] - 1) * dilation[1] + 1)) / stride[1]) + 1
    out = torch.zeros(b, patch[0], patch[1], max(out_h, 0), max(out_w, 0), dtype=torch.float64)
    a, c = input1.double(), input2.double()
    for ph, pw, oy, ox in itertools.product(
        range(patch[0]), range(patch[1]), range(max(out_h, 0)), range(max(out_w, 0))
    ):
        dy = (ph - (patch[0] - 1) // 2) * dpatch[0]
        dx = (pw - (patch[1] - 1) // 2) * dpatch[1]
        total = torch.zeros(b, dtype=torch.float64)
        for i, j in itertools.product(range(kernel[0]), range(kernel[1])):
            y1 = oy * stride[0] - padding[0] + i * dilation[0]
            x1 = ox * stride[1] - padding[1] + j * dilation[1]
            y2, x2 = y1 + dy, x1 + dx
            if 0 <= y1 < h and 0 <= x1 < w and 0 <= y2 < h and 0 <= x2 < w:
                total += (a[:, :, y1, x1] * c[:, :, y2, x2]).sum(1)
        out[:, ph, pw, oy, ox] = total
    return out


pairs = st.one_of(st.integers(1, 3), st.tuples(st.integers(1, 3), st.integers(1, 3)))


def as_pair(value):
    return value if isinstance(value, tuple) else (value, value)


@in_child
@settings(max_examples=30, deadline=None, derandomize=True)
@given(
    st.tuples(st.integers(0, 2), st.integers(1, 3), st.integers(1, 6), st.integers(1, 6)),
    layouts,
    pairs,
    pairs,
    pairs,
    st.one_of(st.integers(0, 2), st.tuples(st.integers(0, 2), st.integers(0, 2))),
    pairs,
    pairs,
    seeds,
)
def test_child_compat_matches_naive_loops(
    shape, layout, kernel, patch, stride, padding, dilation, dpatch, seed
):
    g = torch.Generator().manual_seed(seed)
    a, b = make(shape, torch.float64, layout, g), make(shape, torch.float64, layout, g)
    args = [as_pair(v) for v in (kernel, patch, stride, padding, dilation, dpatch)]
    k, p, d = args[0], args[3], args[4]
    try:
        ours = spatial_correlation_sample(a, b, kernel, patch, stride, padding, dilation, dpatch)
    except ValueError as error:  # only a window that does not fit the padded input is refused
        assert "kernel_size" in str(error)
        assert any(shape[2 + i] + 2 * p[i] < (k[i] - 1) * d[i] + 1 for i in (0, 1))
        return
    assert_close(ours, naive_spatial_correlation(a, b, *args), torch.float64, "compat")
    module = SpatialCorrelationSampler(kernel, patch, stride, padding, dilation, dpatch)
    assert torch.equal(module(a, b), ours)


@in_child
def test_child_compat_kernel_larger_than_input_with_stride():
    a = torch.randn(1, 1, 3, 3, dtype=torch.float64)
    ours = spatial_correlation_sample(a, a, kernel_size=4, stride=2)
    expected = naive_spatial_correlation(a, a, (4, 4), (1, 1), (2, 2), (0, 0), (1, 1), (1, 1))
    assert_close(ours, expected, torch.float64, "compat")


# --- invalid arguments raise, naming the argument -----------------------------------------------


def raises_naming(call, *names):
    with pytest.raises(ERRORS) as info:
        call()
    message = str(info.value)
    assert any(name in message for name in names), f"{names} not named in: {message}"


BAD_INTS = st.sampled_from([-1, -100, 1.5, True, "3", None, float("nan")])


@in_child
@EXAMPLES
@given(BAD_INTS, st.booleans())
def test_child_bad_integer_arguments_are_named(value, as_dilation):
    f = torch.randn(1, 2, 3, 3)
    if as_dilation:
        if value == -1 or value == -100:
            value = 0  # 0 is already invalid for dilation_patch
        raises_naming(lambda: correlation(f, f, 1, value), "dilation_patch")
        raises_naming(lambda: dual_head_correlation(f, f, f, f, 1, value), "dilation_patch")
    else:
        raises_naming(lambda: correlation(f, f, value), "max_displacement")
        raises_naming(lambda: warp_correlation(f, f, f[:, :2], value), "max_displacement")
        raises_naming(lambda: dual_head_correlation(f, f, f, f, value), "max_displacement")


BAD_TENSORS = [
    ("3-D", lambda: torch.randn(2, 3, 3)),
    ("5-D", lambda: torch.randn(1, 2, 3, 3, 1)),
    ("int", lambda: torch.ones(1, 2, 3, 3, dtype=torch.int64)),
    ("bool", lambda: torch.ones(1, 2, 3, 3, dtype=torch.bool)),
    ("complex", lambda: torch.ones(1, 2, 3, 3, dtype=torch.complex64)),
    ("float64 vs float32", lambda: torch.randn(1, 2, 3, 3, dtype=torch.float64)),
    ("other shape", lambda: torch.randn(1, 2, 4, 3)),
    ("other batch", lambda: torch.randn(2, 2, 3, 3)),
    ("list", lambda: [[1.0]]),
    ("None", lambda: None),
    ("meta device", lambda: torch.randn(1, 2, 3, 3, device="meta")),
]


@in_child
@EXAMPLES
@given(st.sampled_from(BAD_TENSORS), st.integers(0, 7))
def test_child_bad_tensor_arguments_are_named(bad, position):
    _, build = bad
    good = torch.randn(1, 2, 3, 3)
    flow = torch.randn(1, 2, 3, 3)
    masks = torch.randn(1, 2, 3, 3)
    value = build()
    cases = [
        (lambda: correlation(value, good), ("f1",)),
        (lambda: correlation(good, value), ("f2",)),
        (lambda: backward_warp(value, flow), ("x",)),
        (lambda: backward_warp(good, value), ("flow",)),
        (lambda: backward_warp_mask(value), ("flow",)),
        (lambda: dual_head_product(good, value), ("masks",)),
        (lambda: dual_head_product(value, masks), ("features",)),
        (lambda: spatial_correlation_sample(good, value), ("input2",)),
    ]
    call, names = cases[position]
    if position == 4 and _valid_flow(value):
        return  # a (B, 2, H, W) float flow on its own is a valid mask argument
    raises_naming(call, *names)


def _valid_flow(value) -> bool:
    return (
        isinstance(value, torch.Tensor)
        and value.dim() == 4
        and value.shape[1] == 2
        and value.is_floating_point()
    )


@in_child
@EXAMPLES
@given(st.sampled_from(["reflection", "Zeros", "", "border ", 0, None]))
def test_child_bad_padding_mode_is_named(mode):
    x, flow = torch.randn(1, 2, 3, 3), torch.randn(1, 2, 3, 3)
    raises_naming(lambda: backward_warp(x, flow, mode), "padding_mode")


@in_child
@EXAMPLES
@given(
    st.sampled_from(
        ["kernel_size", "patch_size", "stride", "padding", "dilation", "dilation_patch"]
    ),
    st.sampled_from([0, -1, (1, 2, 3), (1,), 1.5, "2", (1, None), True]),
)
def test_child_bad_compat_arguments_are_named(name, value):
    if name == "padding" and value == 0:
        return  # padding 0 is valid
    a = torch.randn(1, 2, 4, 4)
    raises_naming(lambda: spatial_correlation_sample(a, a, **{name: value}), name)
    raises_naming(lambda: SpatialCorrelationSampler(**{name: value})(a, a), name)


@in_child
def test_child_flow_with_wrong_channel_count_is_named():
    x = torch.randn(1, 3, 4, 4)
    for channels in (0, 1, 3):
        raises_naming(lambda c=channels: backward_warp(x, torch.randn(1, c, 4, 4)), "flow")
        raises_naming(lambda c=channels: backward_warp_mask(torch.randn(1, c, 4, 4)), "flow")


@in_child
def test_child_non_finite_inputs_do_not_crash():
    """NaN / inf values are data, not errors: no crash, and the reference's result."""
    # No huge finite values: a backend may accumulate products in wider precision than the
    # reference, so 1e38 * 1e38 overflows in one and not the other.
    special = torch.tensor([float("nan"), float("inf"), -float("inf"), 1.5, -2.0, 0.0])
    values = special[torch.randint(0, 6, (1, 2, 4, 5), generator=torch.Generator().manual_seed(0))]
    assert_close(
        correlation(values, values, 2), ref.correlation(values, values, 2), torch.float32, "corr"
    )
    # Flows from a seeded generator (the test used to draw them from the global one, so its
    # cases changed from run to run). No -2.0 here: a point at exactly -1 pixel is a tie between
    # "outside" and "an inside tap of weight 0", and the reference resolves it by the rounding
    # of its normalised grid (differently along x and y). A NaN tap then shows the difference.
    flow_special = torch.tensor([float("nan"), float("inf"), -float("inf"), 1.5, -2.5, 0.0])
    for seed in range(24):
        picks = torch.randint(0, 6, (1, 2, 4, 5), generator=torch.Generator().manual_seed(seed))
        flow = values * 0.0 + flow_special[picks]
        for mode in ("zeros", "border"):
            assert_close(
                backward_warp(values, flow, mode),
                ref.backward_warp(values, flow, mode),
                torch.float32,
                f"warp {mode}, seed {seed}",
            )
        assert_close(backward_warp_mask(flow), ref.backward_warp_mask(flow), torch.float32, "mask")


@in_child
@settings(max_examples=10, deadline=None, derandomize=True)
@given(st.sampled_from([torch.float16, torch.bfloat16]), seeds)
def test_child_half_precision_matches_or_is_refused_by_name(dtype, seed):
    """Half types on CPU: either close to the float64 reference, or a clear dtype error."""
    g = torch.Generator().manual_seed(seed)
    f1, f2 = make((1, 3, 4, 5), dtype, "contiguous", g), make((1, 3, 4, 5), dtype, "contiguous", g)
    flow = make((1, 2, 4, 5), dtype, "contiguous", g, scale=2.0)
    calls = [
        (lambda: correlation(f1, f2, 2), lambda: ref.correlation(f1.double(), f2.double(), 2)),
        (
            lambda: backward_warp(f1, flow),
            lambda: ref.backward_warp(f1.double(), flow.double()),
        ),
        (
            lambda: dual_head_product(f1, f2),
            lambda: ref.dual_head_product(f1.double(), f2.double()),
        ),
    ]
    for ours, oracle in calls:
        try:
            out = ours()
        except ERRORS as error:
            assert "dtype" in str(error) or str(dtype) in str(error), str(error)
            continue
        assert out.dtype == dtype
        torch.testing.assert_close(out.double(), oracle(), rtol=2e-2, atol=3e-2)


@in_child
def test_child_cpp_backend_is_the_one_under_test():
    """The properties above exercise the C++ path when it is built (else the reference, and
    this test skips): each public op, called as they call it, runs its C++ operator. Under
    FLOWDEPTH_REQUIRE_CPP=1 running anything else is a failure (and the parent refuses skips)."""
    backends = flowdepth_ops.available_backends()
    assert backends["reference"][0]
    required = _extension.required()
    forced = os.environ.get("FLOWDEPTH_OPS_BACKEND", "").strip().lower()
    if forced not in ("", "auto", "cpp"):
        assert not required, f"FLOWDEPTH_REQUIRE_CPP is set but FLOWDEPTH_OPS_BACKEND={forced}"
        pytest.skip("another backend is forced")
    if not backends["cpp"][0]:
        assert not required, f"FLOWDEPTH_REQUIRE_CPP is set: {backends['cpp'][1]}"
        pytest.skip(f"C++ extension not built: {backends['cpp'][1]}")
    g = torch.Generator().manual_seed(0)
    shape = (1, 3, 4, 5)
    f1, f2 = make(shape, torch.float32, "contiguous", g), make(shape, torch.float32, "strided", g)
    flow = make((1, 2, 4, 5), torch.float32, "channels_last", g)
    masks = make((1, 2, 4, 5), torch.float32, "contiguous", g)
    f1, f2, flow, masks = (t.requires_grad_(True) for t in (f1, f2, flow, masks))
    calls = [  # (public call, the C++ operators its forward and backward must run)
        (lambda: correlation(f1, f2, 2), ["correlation_forward", "correlation_backward"]),
        (
            lambda: backward_warp(f1, flow, "border"),
            ["backward_warp_forward", "backward_warp_backward"],
        ),
        (lambda: backward_warp_mask(flow), ["backward_warp_mask"]),
        (
            lambda: dual_head_product(f1, masks),
            ["dual_head_product_forward", "dual_head_product_backward"],
        ),
        (
            lambda: dual_head_correlation(f1, masks, f2, masks, 1),
            ["dual_head_correlation_forward", "dual_head_correlation_backward"],
        ),
        (
            lambda: warp_correlation(f1, f2, flow, 1),
            [
                "backward_warp_forward",
                "backward_warp_backward",
                "correlation_forward",
                "correlation_backward",
            ],
        ),
        (
            lambda: spatial_correlation_sample(f1, f2, patch_size=3),
            ["correlation_forward", "correlation_backward"],
        ),
    ]
    for call, ops in calls:
        with torch.profiler.profile() as profile:
            out = call()
            if out.requires_grad:
                out.sum().backward()
        names = {event.name for event in profile.events()}
        missing = [op for op in ops if f"flowdepth_ops::{op}" not in names]
        assert not missing, f"{missing} did not run; ran {sorted(names)}"
