"""Every variant of FlowDepthNet: shapes, gradients, the exchange paths, EMA at inference,
backend agreement, checkpoints."""

from __future__ import annotations

import copy

import pytest
import torch

import flowdepth_ops
from flowdepth.models import FlowDepthNet, FlowDepthOutput, ModelConfig
from flowdepth.models.flow_decoder import DenseFlowEstimator

VARIANTS = ("I", "II", "III", "IV", "V", "VI")
WITH_F2D = {"III", "IV", "VI"}
WITH_EMA = {"IV", "VI"}
WITH_DUAL_HEAD = {"V", "VI"}


pytestmark = pytest.mark.usefixtures("one_thread")


def build(variant: str, seed: int = 0) -> FlowDepthNet:
    torch.manual_seed(seed)
    return FlowDepthNet(ModelConfig.variant(variant))


@pytest.fixture(scope="module")
def models() -> dict[str, FlowDepthNet]:
    return {v: build(v) for v in VARIANTS}


def image_pair(batch: int, height: int, width: int, seed: int = 1):
    generator = torch.Generator().manual_seed(seed)
    image_t = torch.rand(batch, 3, height, width, generator=generator)
    # frame t+1: frame t shifted by 2 px plus noise, so flow has something to find
    image_t1 = torch.roll(image_t, shifts=2, dims=-1) * 0.9 + 0.1 * torch.rand(
        batch, 3, height, width, generator=generator
    )
    return image_t, image_t1


def all_tensors(out: FlowDepthOutput) -> list[torch.Tensor]:
    tensors = out.disp_t + out.disp_t1 + out.flow + (out.flow_backward or [])
    return tensors + (out.masks_t or []) + (out.masks_t1 or [])


def combined_loss(out: FlowDepthOutput) -> torch.Tensor:
    """Random fixed projections of every output, so no gradient cancels by symmetry."""
    generator = torch.Generator().manual_seed(7)
    total = torch.zeros(())
    for tensor in all_tensors(out):
        weights = torch.randn(tensor.shape, generator=generator)
        total = total + (tensor * weights).mean() + tensor.square().mean()
    return total


def flow_estimators(branch) -> list[DenseFlowEstimator]:
    return list(branch.estimators)


def f2d_feeding_branch(model: FlowDepthNet):
    return model.teacher.teacher if model.teacher is not None else model.flow_branch


@pytest.mark.parametrize("variant", VARIANTS)
def test_forward_backward_shapes_and_gradients(models, variant):
    model = models[variant]
    model.train()
    model.zero_grad(set_to_none=True)
    batch, height, width = 2, 64, 128
    out = model(*image_pair(batch, height, width), backward=True)

    assert [tuple(d.shape) for d in out.disp_t] == [
        (batch, 1, height >> s, width >> s) for s in range(4)
    ]
    assert [tuple(d.shape) for d in out.disp_t1] == [tuple(d.shape) for d in out.disp_t]
    levels = 6 if variant == "I" else 5  # the PWC-Net baseline also estimates at 1/64
    expected_flow = [(batch, 2, height, width)] + [
        (batch, 2, height >> k, width >> k) for k in range(2, levels + 1)
    ]
    assert [tuple(f.shape) for f in out.flow] == expected_flow
    assert [tuple(f.shape) for f in out.flow_backward] == expected_flow
    if variant in WITH_DUAL_HEAD:
        expected_masks = [(batch, 2, height >> k, width >> k) for k in range(2, 6)]
        assert [tuple(m.shape) for m in out.masks_t] == expected_masks
        assert [tuple(m.shape) for m in out.masks_t1] == expected_masks
    else:
        assert out.masks_t is None and out.masks_t1 is None
    for tensor in all_tensors(out):
        assert torch.isfinite(tensor).all()
    for disp in out.disp_t:
        assert disp.min() >= 0 and disp.max() <= 1
    # flow[0] is flow[1] (1/4) upsampled x4 and scaled x4 to stay in pixels
    assert torch.allclose(out.flow[0].mean(dim=(2, 3)), 4 * out.flow[1].mean(dim=(2, 3)), atol=1e-4)

    combined_loss(out).backward()
    groups = model.parameter_groups()
    assert set(groups) == {"encoder", "depth", "flow", "f2d"}
    assert bool(groups["f2d"]) == (variant in WITH_F2D)
    for group, parameters in groups.items():
        for parameter in parameters:
            assert parameter.requires_grad
            assert parameter.grad is not None, f"{group}: parameter without gradient"
            assert parameter.grad.abs().sum() > 0, f"{group}: zero gradient"
    trained = {id(p) for ps in groups.values() for p in ps}
    if variant in WITH_EMA:
        teacher = list(model.teacher.parameters())
        assert teacher and all(p.grad is None and not p.requires_grad for p in teacher)
        assert not trained & {id(p) for p in teacher}
    # every parameter of the model is either trained or the frozen teacher's
    others = [p for p in model.parameters() if id(p) not in trained]
    assert all(not p.requires_grad for p in others)
    assert bool(others) == (variant in WITH_EMA)


def _perturb_outputs(module: torch.nn.Module, make_delta):
    def hook(_module, _inputs, output):
        if isinstance(output, tuple):
            return (output[0] + make_delta(output[0]),) + tuple(output[1:])
        return output + make_delta(output)

    return module.register_forward_hook(hook)


def _run(model: FlowDepthNet, images, hooks_on=(), make_delta=None) -> FlowDepthOutput:
    handles = [_perturb_outputs(m, make_delta) for m in hooks_on]
    try:
        with torch.no_grad():
            return model(*images)
    finally:
        for handle in handles:
            handle.remove()


def _noise(x: torch.Tensor) -> torch.Tensor:
    return 0.5 * torch.randn(x.shape, generator=torch.Generator().manual_seed(3))


def _max_change(a: list[torch.Tensor], b: list[torch.Tensor]) -> float:
    return max((x - y).abs().max().item() for x, y in zip(a, b, strict=True))


@pytest.mark.parametrize("variant", VARIANTS)
def test_d2f_feeds_flow(models, variant):
    """Perturbing the depth-decoder features moves the flow in II-VI, never in I."""
    model = models[variant].eval()
    images = image_pair(1, 64, 64)
    decoder = model.baseline.depth_decoder if variant == "I" else model.depth_decoder
    reference = _run(model, images)
    perturbed = _run(model, images, hooks_on=list(decoder.upconv_pre)[1:], make_delta=_noise)
    assert _max_change(reference.disp_t, perturbed.disp_t) > 1e-3  # the hook did act
    change = _max_change(reference.flow, perturbed.flow)
    if variant == "I":
        assert change == 0.0
    else:
        assert change > 1e-4


def with_trained_f2d(model: FlowDepthNet) -> FlowDepthNet:
    """A copy whose F2D blocks weigh their correlation channel (an untrained block is the
    identity: its C_0 weights start at zero)."""
    model = copy.deepcopy(model)
    generator = torch.Generator().manual_seed(11)
    with torch.no_grad():
        for block in model.f2d or []:
            weight = block.conv.weight[:, -1:]
            weight.copy_(torch.randn(weight.shape, generator=generator))
    return model


@pytest.mark.parametrize("variant", VARIANTS[1:])
def test_f2d_feeds_depth(models, variant):
    """Perturbing the flow that feeds F2D (the teacher's with EMA) moves the disparity in
    III, IV, VI, not in II, V; with EMA the student's flow never reaches the depth branch."""
    model = with_trained_f2d(models[variant]).train()
    images = image_pair(1, 64, 64)
    reference = _run(model, images)
    feeder = flow_estimators(f2d_feeding_branch(model))
    perturbed = _run(model, images, hooks_on=feeder, make_delta=lambda f: torch.full_like(f, 1.5))
    change = _max_change(reference.disp_t, perturbed.disp_t)
    if variant in WITH_F2D:
        assert change > 1e-5
    else:
        assert change == 0.0
    # F2D refines frame t only; frame t+1's depth is the plain decoder's
    assert _max_change(reference.disp_t1, perturbed.disp_t1) == 0.0
    if variant in WITH_EMA:
        student = flow_estimators(model.flow_branch)
        moved = _run(model, images, hooks_on=student, make_delta=lambda f: torch.full_like(f, 1.5))
        assert _max_change(reference.disp_t, moved.disp_t) == 0.0
        assert _max_change(reference.flow, moved.flow) > 1e-3  # training returns the student


@pytest.mark.parametrize("variant", ["I", "V", "VI"])
def test_backward_flag_only_adds_the_backward_flow(models, variant):
    model = models[variant].train()
    images = image_pair(2, 64, 64)
    with torch.no_grad():
        one_way, both_ways = model(*images), model(*images, backward=True)
    assert one_way.flow_backward is None and len(both_ways.flow_backward) == len(both_ways.flow)
    backward_flow = both_ways.flow_backward
    both_ways.flow_backward = None
    for a, b in zip(all_tensors(one_way), all_tensors(both_ways), strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    if variant not in WITH_F2D:
        # swapping the frames turns the backward flow into the forward one (with F2D it does
        # not: the backward pairs read frame t's F2D-refined depth features)
        with torch.no_grad():
            swapped = model(images[1], images[0])
        torch.testing.assert_close(swapped.flow[1], backward_flow[1], atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("variant", ["IV", "VI"])
def test_eval_runs_the_teacher_only(variant):
    model = build(variant).eval()
    images = image_pair(1, 64, 64)
    reference = _run(model, images)
    with torch.no_grad():
        for parameter in model.flow_branch.parameters():
            parameter.add_(0.3)
    assert _max_change(reference.flow, _run(model, images).flow) == 0.0
    with torch.no_grad():
        model.teacher.teacher.estimators[-1].predict_flow.weight.mul_(2.0)
    assert _max_change(reference.flow, _run(model, images).flow) > 1e-4


@pytest.mark.parametrize(
    ("window", "keep"),
    [(1.0, 0.75), (0.1, 1 - 1 / 1.3)],  # min(1 - 1/(1 + window * 3), 0.999)
)
def test_update_teacher_blends_student_into_teacher(window, keep):
    torch.manual_seed(0)
    model = FlowDepthNet(ModelConfig.variant("VI", ema_window=window))
    teacher_before = [p.clone() for p in model.teacher.teacher.parameters()]
    with torch.no_grad():
        for parameter in model.flow_branch.parameters():
            parameter.add_(1.0)
    model.update_teacher(step=3)
    for old, student, new in zip(
        teacher_before,
        model.flow_branch.parameters(),
        model.teacher.teacher.parameters(),
        strict=True,
    ):
        torch.testing.assert_close(new, keep * old + (1 - keep) * student)
    build("II").update_teacher(step=5)  # no EMA: a no-op, not an error


def _cpp_available() -> tuple[bool, str]:
    available = getattr(flowdepth_ops, "available_backends", None)
    if available is None:
        return False, "flowdepth_ops.available_backends() does not exist yet"
    ok, why = available().get("cpp", (False, "no cpp entry in available_backends()"))
    return ok, why


@pytest.mark.parametrize("variant", ["I", "VI"])
def test_reference_and_cpp_backends_agree(models, variant, monkeypatch):
    ok, why = _cpp_available()
    if not ok:
        if flowdepth_ops._extension.required():  # CI: a skip here would hide a broken build
            pytest.fail(f"FLOWDEPTH_REQUIRE_CPP is set but the C++ backend is unavailable: {why}")
        pytest.skip(f"C++ backend unavailable: {why}")
    model = models[variant].train()
    images = image_pair(1, 64, 64)
    outputs = {}
    for backend in ("reference", "cpp"):
        monkeypatch.setenv("FLOWDEPTH_OPS_BACKEND", backend)
        outputs[backend] = _run(model, images, make_delta=None)
    for ref, cpp in zip(
        all_tensors(outputs["reference"]), all_tensors(outputs["cpp"]), strict=True
    ):
        torch.testing.assert_close(cpp, ref, atol=1e-4, rtol=1e-4)


def test_state_dict_round_trip_and_variant_mismatch(tmp_path):
    source = build("VI", seed=0).eval()
    images = image_pair(1, 64, 64)
    expected = _run(source, images)
    path = tmp_path / "vi.pt"
    torch.save(source.state_dict(), path)
    state = torch.load(path, weights_only=True)

    target = build("VI", seed=1).eval()
    assert _max_change(expected.flow, _run(target, images).flow) > 0
    target.load_state_dict(state)
    restored = _run(target, images)
    for a, b in zip(all_tensors(expected), all_tensors(restored), strict=True):
        torch.testing.assert_close(a, b, atol=0, rtol=0)

    other = build("V")
    with pytest.raises(RuntimeError, match=r"variant V.*missing keys.*unexpected keys.*teacher"):
        other.load_state_dict(state)


@pytest.mark.parametrize("variant", ["I", "V", "VI"])
def test_predict_matches_forward_in_eval(models, variant):
    model = models[variant].eval()
    images = image_pair(1, 64, 64)
    full = _run(model, images)
    with torch.inference_mode():
        lean = model.predict(*images)
    assert lean.disp_t1 == [] and lean.flow_backward is None and lean.masks_t is None
    for a, b in zip(full.disp_t + full.flow, lean.disp_t + lean.flow, strict=True):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("variant", ["I", "VI"])
def test_fresh_network_has_no_denormal_activations(models, variant):
    """Denormal floats slow CPU convolutions 10-20x; the initialisation must not produce them."""
    model = models[variant].eval()
    tiny = torch.finfo(torch.float32).tiny
    counts = {"denormal": 0, "values": 0}

    def count(_module, _inputs, output):
        counts["denormal"] += int(((output != 0) & (output.abs() < tiny)).sum())
        counts["values"] += output.numel()

    convs = [
        m for m in model.modules() if isinstance(m, torch.nn.Conv2d | torch.nn.ConvTranspose2d)
    ]
    handles = [conv.register_forward_hook(count) for conv in convs]
    try:
        with torch.no_grad():
            model(*image_pair(1, 64, 64), backward=True)
    finally:
        for handle in handles:
            handle.remove()
    assert counts["values"] > 0 and counts["denormal"] == 0


def test_rejects_bad_images(models):
    model = models["II"]
    with pytest.raises(ValueError, match="multiples of 32"):
        model(torch.rand(1, 3, 60, 64), torch.rand(1, 3, 60, 64))
    with pytest.raises(ValueError, match=r"image_t1.*differ"):
        model(torch.rand(1, 3, 64, 64), torch.rand(2, 3, 64, 64))
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        model(torch.rand(1, 1, 64, 64), torch.rand(1, 1, 64, 64))


@pytest.mark.slow
def test_inference_at_paper_resolution():
    model = build("VI").eval()
    image_t, image_t1 = image_pair(1, 320, 1024)
    with torch.inference_mode():
        out = model.predict(image_t, image_t1)
    assert tuple(out.disp_t[0].shape) == (1, 1, 320, 1024)
    assert tuple(out.flow[0].shape) == (1, 2, 320, 1024)
    assert all(torch.isfinite(t).all() for t in out.disp_t + out.flow)
