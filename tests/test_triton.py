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

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from ops_contract import OpContract

import flowdepth_ops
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


@pytest.fixture
def launches(backend, monkeypatch):
    """Every kernel launch of the test, as (kernel name, grid, args, constexprs, the
    autotuner's config kwargs or [{}])."""
    from flowdepth_ops.triton import _runtime

    recorded = []
    real = _runtime.wrap_triton

    def recording(kernel):
        launcher = real(kernel)

        class Recorder:
            def __getitem__(self, grid):
                def run(*args, **meta):
                    configs = [c.kwargs for c in getattr(kernel, "configs", [])] or [{}]
                    recorded.append((_runtime.kernel_name(kernel), grid, args, meta, configs))
                    return launcher[grid](*args, **meta)

                return run

        return Recorder()

    monkeypatch.setattr(_runtime, "wrap_triton", recording)
    return recorded


def _every_op_forward_and_backward():
    torch.manual_seed(21)
    f1, f2, x = _randn(1, 3, 4, 5), _randn(1, 3, 4, 5), _randn(1, 2, 4, 5, dtype=torch.float64)
    flow = _randn(1, 2, 4, 5, scale=2.0)
    masks = torch.rand(1, 2, 4, 5, device=DEVICE, requires_grad=True)
    outputs = [
        flowdepth_ops.correlation(f1, f2, 1),
        flowdepth_ops.dual_head_correlation(f1, masks, f2, masks, 1),
        flowdepth_ops.correlation(x, x, 1, 2),
        flowdepth_ops.backward_warp(f1, flow, "border"),
        flowdepth_ops.backward_warp_mask(flow),
        flowdepth_ops.dual_head_product(f1, masks),
    ]
    sum(out.double().sum() for out in outputs).backward()


def test_no_launch_passes_a_python_float(launches, monkeypatch):
    """A compiled kernel types a Python float argument as float32 (the interpreter keeps it
    float64), so a float64 cost volume scaled by ``1.0 / C`` was rounded through float32: no
    launch may pass one."""
    monkeypatch.setenv(_dispatch.ENV_VAR, "triton")
    _every_op_forward_and_backward()
    assert len({name for name, *_ in launches}) >= 7
    for name, _, args, _, _ in launches:
        floats = [a for a in args if isinstance(a, float)]
        assert not floats, f"{name} got the Python floats {floats}"


def test_every_launch_grid_is_checked_against_cuda_limits(launches, monkeypatch):
    """The grids the launcher hands triton pass through ``check_grid`` (axis y, z <= 65535)."""
    from flowdepth_ops.triton import _runtime

    monkeypatch.setenv(_dispatch.ENV_VAR, "triton")
    _every_op_forward_and_backward()
    for name, grid, _, meta, configs in launches:
        for config in configs:
            sizes = grid({**meta, **config}) if callable(grid) else grid
            assert _runtime.check_grid(name, sizes) == tuple(sizes)
    with pytest.raises(ValueError, match="grid axis y has 70000 programs"):
        _runtime.check_grid("kernel", (4, 70000, 1))


@pytest.mark.parametrize(
    ("batch", "channels", "height", "width", "max_displacement"),
    [(2, 480, 1100, 1600, 4), (1, 64, 1599, 256, 20), (8, 565, 2160, 3840, 4)],
    ids=["tall-wide-features", "max-displacement-20", "4k"],
)
def test_correlation_grids_fit_cuda_limits_at_large_shapes(
    backend, batch, channels, height, width, max_displacement
):
    """Rows times displacement (or channel) blocks used to be grid axis y: H = 1100 with
    C >= 480, or max_displacement 20 with H >= 1599, passed 65535 and the launch failed."""
    from flowdepth_ops.triton import _correlation
    from flowdepth_ops.triton._runtime import check_grid

    dd = (2 * max_displacement + 1) ** 2
    block_j = _correlation.displacement_block(dd)
    for block_w in (16, 32, 64, 128):
        for block_c in (8, 16, 32):
            forward = _correlation.forward_grid(
                {"BLOCK_W": block_w, "BLOCK_J": block_j}, batch, height, width, max_displacement
            )
            backward = _correlation.backward_grid(
                {"BLOCK_W": block_w, "BLOCK_C": block_c}, batch, channels, height, width
            )
            check_grid("forward", forward)
            check_grid("backward", backward)


@pytest.mark.parametrize(("size", "block"), [(1, 1), (9, 4), (25, 16), (49, 8), (81, 8), (441, 16)])
def test_displacement_block_fits_the_displacement_count(backend, size, block):
    """D = 9 used a dx-only block of 16 rows, 7 of them masked; now at most block - 1 of all
    D*D rows are padding, and fewer blocks mean fewer reads of f1."""
    from flowdepth_ops.triton._correlation import displacement_block

    assert displacement_block(size) == block


def test_autotune_keys_bucket_the_image_size(backend):
    """A new resolution must not re-tune every kernel: the keys hold size classes, not the
    exact width or height."""
    from flowdepth_ops.triton import _correlation_kernels, _runtime, _warp_kernels

    kernels = [
        _correlation_kernels.correlation_forward_kernel,
        _correlation_kernels.correlation_backward_kernel,
        _warp_kernels.warp_forward_kernel,
        _warp_kernels.warp_grad_flow_kernel,
    ]
    for kernel in kernels:
        assert not {"H", "W"} & set(kernel.keys), kernel.keys
    assert _runtime.size_class(200) == _runtime.size_class(256) == 256


def test_launch_makes_the_tensors_device_current(launches, monkeypatch):
    """Triton launches on the current CUDA device: tensors on cuda:1 while cuda:0 is current
    would be read from the wrong device. Each launch enters its tensors' device."""
    from flowdepth_ops.triton import _runtime

    entered = []
    real_guard = _runtime.device_guard

    def guard(device):
        entered.append(device)
        return _runtime.contextlib.nullcontext()

    monkeypatch.setattr(_runtime, "device_guard", guard)
    monkeypatch.setenv(_dispatch.ENV_VAR, "triton")
    _every_op_forward_and_backward()
    assert len(entered) == len(launches) and all(d.type == DEVICE for d in entered)
    cuda_guard = real_guard(torch.device("cuda", 1))
    assert isinstance(cuda_guard, torch.cuda.device) and cuda_guard.idx == 1


def test_border_pile_up_is_summed_in_short_pieces(launches, monkeypatch):
    """Every sample clamped to one corner pixel gives that pixel a list of H*W entries; no
    program may loop over more than LIST_PIECE of them (the rest go through partial sums), the
    keys are int32, and the result still matches the reference bit for bit across runs."""
    from flowdepth_ops.triton import _warp

    monkeypatch.setattr(_warp, "LIST_PIECE", 4)  # several levels at a size the interpreter runs
    monkeypatch.setenv(_dispatch.ENV_VAR, "triton")
    torch.manual_seed(22)
    x = _randn(2, 3, 7, 9)
    flow = (torch.full((2, 2, 7, 9), -40.0) + torch.rand(2, 2, 7, 9)).to(DEVICE)
    cotangent = torch.randn(2, 3, 7, 9, device=DEVICE)
    (grad,) = torch.autograd.grad(flowdepth_ops.backward_warp(x, flow, "border"), x, cotangent)
    twin = x.detach().requires_grad_()
    (want,) = torch.autograd.grad(reference.backward_warp(twin, flow, "border"), twin, cotangent)
    torch.testing.assert_close(grad, want, atol=1e-5, rtol=1e-4)
    sums = [args for name, _, args, *_ in launches if name == "range_sum_kernel"]
    assert len(sums) >= 5  # first pieces and later pieces over three levels (63 -> 16 -> 4)
    for args in sums:
        start, end = args[3], args[4]
        assert int((end - start).max()) <= 4
    corner_keys = [args[1] for name, _, args, *_ in launches if name == "warp_corner_kernel"]
    assert corner_keys and all(keys.dtype == torch.int32 for keys in corner_keys)
    (again,) = torch.autograd.grad(flowdepth_ops.backward_warp(x, flow, "border"), x, cotangent)
    assert torch.equal(grad, again)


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


GPU_CHECK = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_check.py"


@pytest.mark.slow
@pytest.mark.skipif(CUDA, reason="on a GPU the script runs for real (benchmarks/gpu_check.py)")
def test_gpu_check_dry_run_covers_every_section_and_passes(tmp_path):
    """The GPU check runs end to end in the interpreter and writes its JSON: every op in every
    dtype checked forward and backward, every section present, no misses, exit status 0."""
    environment = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    done = subprocess.run(
        [sys.executable, str(GPU_CHECK), "--dry-run", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        env=environment,
        timeout=400,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    report = json.loads((tmp_path / "gpu_check.json").read_text())
    sections = report["sections"]
    expected = {"tests", "accuracy", "limits", "determinism", "nan_fill", "timing", "network"}
    assert expected | {"compile"} == set(sections) and report["misses"] == []
    checked = {(row["op"], row["dtype"]) for row in sections["accuracy"]}
    ops = {row["op"] for row in sections["accuracy"]}
    assert len(ops) == 7 and len(checked) == 7 * 4
    assert {row["shape"] for row in sections["accuracy"]} >= {"tiny", "tiny cl", "tiny md0"}
    assert {row["case"].split()[-1] for row in sections["network"]} == {"float32", "bfloat16"}
    assert any(row["level"] == "compilations" and row["error"] == 1 for row in sections["compile"])


def test_gpu_check_misses_a_wrong_op(backend):
    """The accuracy section fails an op whose values are off by 1 % (the old script printed an
    error column and never compared it)."""
    spec = importlib.util.spec_from_file_location("gpu_check", GPU_CHECK)
    gpu_check = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gpu_check)
    ctx = gpu_check.Context(dry_run=not CUDA)

    class OffByOnePercent:
        def __getattr__(self, name):
            function = getattr(backend, name)
            return (lambda *a: function(*a) * 1.01) if name == "correlation" else function

    ctx.fast = OffByOnePercent()
    rows = gpu_check.accuracy_of_every_op(ctx, "tiny", (1, 2, 3, 5), 1, 1, False, "float32")
    missed = {row["op"] for row in rows if not row["ok"]}
    assert missed == {"correlation"}, rows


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
