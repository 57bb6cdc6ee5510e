"""The fast inference path (stacked estimators, per-frame encoding of sequences) equals the plain one."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from flowdepth.models import FlowDepthNet, ModelConfig
from flowdepth.models.flow_decoder import ContextNetwork, DenseFlowEstimator
from flowdepth.models.stacked import deconv_as_conv, stacked_dense_forward

TOLERANCE = {"atol": 1e-4, "rtol": 1e-4}


pytestmark = pytest.mark.usefixtures("one_thread")


def frames(count: int, height: int = 64, width: int = 128, seed: int = 1) -> list[torch.Tensor]:
    """A short sequence drifting 2 px per frame, so consecutive flows are not trivial."""
    generator = torch.Generator().manual_seed(seed)
    base = torch.rand(1, 3, height, width, generator=generator)
    noise = [torch.rand(1, 3, height, width, generator=generator) for _ in range(count)]
    return [torch.roll(base, shifts=2 * k, dims=-1) * 0.9 + 0.1 * n for k, n in enumerate(noise)]


def build(variant: str) -> FlowDepthNet:
    torch.manual_seed(0)
    model = FlowDepthNet(ModelConfig.variant(variant)).eval()
    with torch.no_grad():  # move the teacher away from the student so using the wrong one shows
        if model.teacher is not None:
            for parameter in model.teacher.teacher.parameters():
                parameter.mul_(1.1)
    return model


def assert_outputs_close(a, b):
    assert len(a.disp_t) == len(b.disp_t) and len(a.flow) == len(b.flow)
    for x, y in zip(a.disp_t + a.flow, b.disp_t + b.flow, strict=True):
        assert x.shape == y.shape
        torch.testing.assert_close(x, y, **TOLERANCE)


@pytest.mark.parametrize("size", [(5, 7), (6, 8)])
def test_deconv_as_conv_equals_transposed_convolution(size):
    torch.manual_seed(0)
    deconv = nn.ConvTranspose2d(9, 3, 4, stride=2, padding=1)
    x = torch.randn(2, 9, *size)
    conv = deconv_as_conv(deconv)
    assert conv.shape == (12, 9, 3, 3)
    with torch.no_grad():
        expected = deconv(x)
        got = nn.functional.pixel_shuffle(nn.functional.conv2d(x, conv, padding=1), 2)
        got = got + deconv.bias.view(1, -1, 1, 1)
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5)


def test_deconv_as_conv_rejects_other_geometries():
    with pytest.raises(ValueError, match="4x4 stride-2 padding-1"):
        deconv_as_conv(nn.ConvTranspose2d(4, 2, 3, stride=2, padding=1))


@pytest.mark.parametrize("with_up_flow", [False, True])
def test_stacked_estimator_equals_dense_block(with_up_flow):
    torch.manual_seed(0)
    in_channels = 81 + 32 + (4 if with_up_flow else 0)
    estimator = DenseFlowEstimator(in_channels, upsample=True).eval()
    context = ContextNetwork(estimator.feature_channels).eval()
    x = torch.randn(2, in_channels, 10, 14)
    up_flow = torch.randn(2, 2, 10, 14) if with_up_flow else None
    with torch.no_grad():
        flow, features = estimator(x, up_flow)
        up_flow_ref, up_feat_ref = estimator.upsample(flow, features, (20, 28))
        refined_ref = flow + context(features)
        got_flow, got_up_flow, got_up_feat = stacked_dense_forward(
            estimator, x, up_flow, upsample_size=(20, 28)
        )
        refined, none_flow, none_feat = stacked_dense_forward(estimator, x, up_flow, context)
    torch.testing.assert_close(got_flow, flow, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(got_up_flow, up_flow_ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(got_up_feat, up_feat_ref, atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(refined, refined_ref, atol=1e-5, rtol=1e-5)
    assert none_flow is None and none_feat is None


@pytest.mark.parametrize("variant", ["I", "V", "VI"])
def test_fast_predict_equals_plain_predict(variant):
    model = build(variant)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    image_t, image_t1 = frames(2)
    with torch.inference_mode():
        plain = model.predict(image_t, image_t1, fast=False)
        fast = model.predict(image_t, image_t1)
    assert_outputs_close(fast, plain)
    assert fast.disp_t1 == [] and fast.flow_backward is None and fast.masks_t is None
    # the fast path regroups weights into temporaries; the model itself is untouched
    for key, value in model.state_dict().items():
        assert torch.equal(value, before[key]), key


def test_fast_predict_follows_weight_changes():
    """The stacked weights are cached per parameter version: an in-place update (optimiser step,
    EMA update, load_state_dict) must reach the next fast call."""
    model = build("VI")
    image_t, image_t1 = frames(2)
    with torch.inference_mode():
        model.predict(image_t, image_t1)
    estimator = model.teacher.teacher.estimators[-1]
    with torch.no_grad():
        estimator.dense[2][0].weight.mul_(0.5)
        model.teacher.teacher.context.layers[0][0].bias.add_(0.2)
    with torch.inference_mode():
        plain = model.predict(image_t, image_t1, fast=False)
        fast = model.predict(image_t, image_t1)
    assert_outputs_close(fast, plain)


@pytest.mark.parametrize("variant", ["I", "V", "VI"])
def test_predict_sequence_equals_pairwise_predict(variant):
    model = build(variant)
    sequence = frames(4)
    with torch.inference_mode():
        outputs = model.predict_sequence(sequence)
        pairwise = [
            model.predict(a, b, fast=False)
            for a, b in zip(sequence[:-1], sequence[1:], strict=True)
        ]
    assert len(outputs) == 3
    for got, expected in zip(outputs, pairwise, strict=True):
        assert_outputs_close(got, expected)
    # the pairs really differ, so a stale cache would be caught
    assert (pairwise[0].flow[1] - pairwise[2].flow[1]).abs().max() > 1e-4


def test_iter_predict_sequence_reads_one_frame_ahead():
    model = build("VI")
    sequence = frames(4)
    pulled = []

    def source():
        for frame in sequence:
            pulled.append(frame)
            yield frame

    with torch.inference_mode():
        outputs = model.iter_predict_sequence(source())
        first = next(outputs)
        assert len(pulled) == 2
        rest = list(outputs)
        assert list(model.iter_predict_sequence(iter(sequence[:1]))) == []
        expected = model.predict(sequence[0], sequence[1])
    assert len(rest) == 2 and len(pulled) == 4
    assert_outputs_close(first, expected)


def test_predict_sequence_checks_its_frames():
    model = build("II")
    with pytest.raises(ValueError, match="at least 2 frames"):
        model.predict_sequence(frames(1))
    with pytest.raises(ValueError, match="differ in shape"):
        model.predict_sequence([torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 96)])
    with pytest.raises(ValueError, match="multiples of 32"):
        list(model.iter_predict_sequence([torch.rand(1, 3, 64, 70)]))


def test_fast_predict_of_a_model_built_under_inference_mode():
    """Parameters created under inference_mode have no version counter; the weight cache must
    step aside instead of failing."""
    with torch.inference_mode():
        model = build("VI")
        image_t, image_t1 = frames(2)
        assert_outputs_close(
            model.predict(image_t, image_t1), model.predict(image_t, image_t1, fast=False)
        )


@pytest.mark.parametrize("autocast", [False, True])
def test_fast_predict_with_gradients_enabled_matches_the_plain_path_and_backpropagates(autocast):
    """Outside no_grad the stacked sums must not be written in place into the split views of a
    convolution's output (autograd refuses that); the result still equals the plain path."""
    model = build("VI")
    image_t, image_t1 = frames(2)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
        fast = model.predict(image_t, image_t1, fast=True)
        plain = model.predict(image_t, image_t1, fast=False)
    for got, want in zip(fast.flow, plain.flow, strict=True):
        assert relative_error(got, want.float()) < (0.02 if autocast else 1e-4)
    fast.flow[-1].square().mean().backward()
    # the EMA teacher that predicts in eval() holds no gradients; the shared encoder does
    grads = [p.grad for p in model.encoder.parameters()]
    assert all(g is not None for g in grads) and sum(g.abs().sum() for g in grads) > 0


def test_stacked_forward_compiles_fullgraph_after_the_cache_is_filled():
    torch.manual_seed(0)
    estimator = DenseFlowEstimator(81 + 32 + 4, upsample=True).eval()
    x, up_flow = torch.randn(1, 81 + 32 + 4, 6, 10), torch.randn(1, 2, 6, 10)
    with torch.no_grad():
        expected = stacked_dense_forward(estimator, x, up_flow, upsample_size=(12, 20))
        compiled = torch.compile(stacked_dense_forward, fullgraph=True, backend="eager")
        got = compiled(estimator, x, up_flow, upsample_size=(12, 20))
    for a, b in zip(got, expected, strict=True):
        torch.testing.assert_close(a, b, **TOLERANCE)


def relative_error(got: torch.Tensor, expected: torch.Tensor) -> float:
    return ((got.float() - expected).abs().mean() / expected.abs().mean()).item()


@pytest.mark.parametrize("variant", ["I", "VI"])
def test_predict_under_bfloat16_autocast_stays_close_to_float32(variant):
    """bfloat16 convolutions (AMX on recent Xeons), float32 flows; at inference the cost
    volumes and warps take bfloat16 features with float32 sums."""
    model = build(variant)
    sequence = frames(3)
    with torch.inference_mode():
        expected = model.predict_sequence(sequence)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            got = model.predict_sequence(sequence)
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
            plain = model.predict(sequence[0], sequence[1], fast=False)
    # flows are in pixels and stay float32 at every level, in both paths
    assert all(flow.dtype == torch.float32 for flow in plain.flow)
    for pair_got, pair_expected in zip(got, expected, strict=True):
        for flow, flow_expected in zip(pair_got.flow, pair_expected.flow, strict=True):
            assert flow.dtype == torch.float32 and flow.shape == flow_expected.shape
            assert relative_error(flow, flow_expected) < 0.04
        for disp, disp_expected in zip(pair_got.disp_t, pair_expected.disp_t, strict=True):
            assert disp.shape == disp_expected.shape
            assert relative_error(disp, disp_expected) < 0.04


@pytest.mark.parametrize("variant", ["I", "VI"])
def test_fast_path_under_bfloat16_is_as_close_to_float32_as_the_plain_path(variant):
    """The stacked estimator sums one convolution per input block; rounding each partial sum to
    bfloat16 and adding them in bfloat16 cost the flow a relative error of 4.4 % where the plain
    path (one convolution over the concatenation, accumulated in float32) gives 0.7 %. The fast
    path must stay within 2x the plain path's error at every level."""
    model = build(variant)
    _, image_t, image_t1 = frames(3)
    with torch.inference_mode():
        expected = model.predict(image_t, image_t1, fast=False)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            fast = model.predict(image_t, image_t1, fast=True)
            plain = model.predict(image_t, image_t1, fast=False)
    for level, want in enumerate(expected.flow):
        fast_error = relative_error(fast.flow[level], want)
        plain_error = relative_error(plain.flow[level], want)
        assert fast_error <= 2 * plain_error + 1e-3, (level, fast_error, plain_error)


def test_fast_path_of_a_model_cast_to_bfloat16_stays_in_bfloat16():
    """Without autocast a bfloat16 model computes in bfloat16 end to end (the float32 sums of
    the autocast path would hand its bfloat16 convolutions float32 inputs)."""
    model = build("VI").to(torch.bfloat16)
    image_t, image_t1 = (frame.to(torch.bfloat16) for frame in frames(2))
    with torch.inference_mode():
        fast = model.predict(image_t, image_t1, fast=True)
        plain = model.predict(image_t, image_t1, fast=False)
    for got, want in zip(fast.flow, plain.flow, strict=True):
        assert got.dtype == torch.bfloat16 and torch.isfinite(got).all()
        assert relative_error(got, want.float()) < 0.1
