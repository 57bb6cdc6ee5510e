"""The parts of the network: encoder and its weight loader, depth decoder, pose helpers,
EMA arithmetic, configuration and parameter counts."""

from __future__ import annotations

import math

import pytest
import torch

from flowdepth.models import (
    DepthDecoder,
    FlowDepthNet,
    ModelConfig,
    PoseNet,
    ResnetEncoder,
    count_parameters,
    disp_to_depth,
    load_torchvision_resnet18,
    rot_from_axisangle,
    transformation_from_parameters,
)
from flowdepth.models.ema import EMATeacher, ema_coefficient
from flowdepth.models.exchange import DualHeadMaskNet, cost_volume, pixel_normalise
from flowdepth.models.params import PAPER_PARAMS_M, parameter_table

RESNET18_WITHOUT_FC = 11_176_512  # torchvision resnet18: 11,689,512 minus fc (513,000)
MONODEPTH2_DEPTH_DECODER = 3_152_724


pytestmark = pytest.mark.usefixtures("one_thread")


def torchvision_style_state(encoder: ResnetEncoder) -> dict[str, torch.Tensor]:
    """A state dict laid out like torchvision's resnet18 (with its fc classifier)."""
    state = {
        k: torch.randn_like(v) if v.is_floating_point() else v.clone()
        for k, v in encoder.encoder.state_dict().items()
    }
    state["fc.weight"] = torch.randn(1000, 512)
    state["fc.bias"] = torch.randn(1000)
    return state


def test_encoder_features_and_size():
    encoder = ResnetEncoder().eval()
    features = encoder(torch.rand(2, 3, 64, 96))
    assert [tuple(f.shape) for f in features] == [
        (2, c, 64 >> k, 96 >> k) for c, k in zip((64, 64, 128, 256, 512), range(1, 6), strict=True)
    ]
    assert sum(p.numel() for p in encoder.parameters()) == RESNET18_WITHOUT_FC
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        encoder(torch.rand(1, 6, 64, 64))


def test_encoder_normalises_like_monodepth2():
    encoder = ResnetEncoder().eval()
    image = torch.rand(1, 3, 32, 32)
    trunk = encoder.encoder
    by_hand = trunk.relu(trunk.bn1(trunk.conv1((image - 0.45) / 0.225)))
    torch.testing.assert_close(encoder(image)[0], by_hand)


def test_load_torchvision_resnet18(tmp_path):
    source = ResnetEncoder()
    state = torchvision_style_state(source)
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)

    encoder = ResnetEncoder()
    load_torchvision_resnet18(encoder, path)
    for key, value in encoder.encoder.state_dict().items():
        torch.testing.assert_close(value, state[key])

    pair = ResnetEncoder(num_input_images=2)
    load_torchvision_resnet18(pair, path)
    conv1 = pair.encoder.conv1.weight
    torch.testing.assert_close(conv1, torch.cat([state["conv1.weight"]] * 2, dim=1) / 2)
    # a pair of identical frames responds like the single frame
    # (float64: the halved weights summed over 6 channels round differently in float32)
    image = torch.rand(1, 3, 32, 32, dtype=torch.float64)
    single = torch.nn.functional.conv2d(image, state["conv1.weight"].double(), stride=2, padding=3)
    stacked = torch.nn.functional.conv2d(
        torch.cat([image, image], 1), conv1.double(), stride=2, padding=3
    )
    torch.testing.assert_close(stacked, single, atol=1e-9, rtol=1e-9)


def test_load_torchvision_resnet18_names_bad_keys(tmp_path):
    state = torchvision_style_state(ResnetEncoder())
    del state["layer4.1.bn2.weight"]
    state["layer5.0.conv1.weight"] = torch.zeros(1)
    state["conv1.weight"] = torch.zeros(64, 3, 3, 3)
    path = tmp_path / "bad.pth"
    torch.save(state, path)
    with pytest.raises(ValueError) as error:
        load_torchvision_resnet18(ResnetEncoder(), path)
    message = str(error.value)
    assert "layer4.1.bn2.weight" in message and "layer5.0.conv1.weight" in message
    assert "conv1.weight: file (64, 3, 3, 3) vs model (64, 3, 7, 7)" in message
    with pytest.raises(FileNotFoundError):
        load_torchvision_resnet18(ResnetEncoder(), tmp_path / "absent.pth")


def test_config_path_loads_pretrained_encoder(tmp_path):
    state = torchvision_style_state(ResnetEncoder())
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)
    model = FlowDepthNet(ModelConfig.variant("II", pretrained_encoder_path=str(path)))
    torch.testing.assert_close(
        model.encoder.encoder.layer3[0].conv1.weight, state["layer3.0.conv1.weight"]
    )


def test_depth_decoder_size_and_interleaved_equals_plain():
    decoder = DepthDecoder()
    assert sum(p.numel() for p in decoder.parameters()) == MONODEPTH2_DEPTH_DECODER
    torch.manual_seed(0)
    model = FlowDepthNet(ModelConfig.variant("II")).eval()
    image_t, image_t1 = torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        out = model(image_t, image_t1)
        plain_t = model.depth_decoder(model.encoder(image_t))
        plain_t1 = model.depth_decoder(model.encoder(image_t1))
    for ours, plain in zip(out.disp_t + out.disp_t1, plain_t + plain_t1, strict=True):
        torch.testing.assert_close(ours, plain, atol=1e-5, rtol=1e-5)


def test_disp_to_depth():
    disp = torch.tensor([0.0, 0.5, 1.0])
    scaled, depth = disp_to_depth(disp, 0.1, 100.0)
    torch.testing.assert_close(scaled, torch.tensor([0.01, 0.01 + 0.5 * 9.99, 10.0]))
    torch.testing.assert_close(depth, 1.0 / scaled)
    assert depth[0].item() == pytest.approx(100.0) and depth[-1].item() == pytest.approx(0.1)
    with pytest.raises(ValueError):
        disp_to_depth(disp, 1.0, 0.5)


def test_pose_net_output_shapes_and_scale():
    pose = PoseNet().eval()
    axisangle, translation = pose(torch.rand(2, 3, 64, 64), torch.rand(2, 3, 64, 64))
    assert axisangle.shape == (2, 1, 1, 3) and translation.shape == (2, 1, 1, 3)
    assert axisangle.abs().max() < 1.0  # x0.01 scaling of the raw output
    assert pose.encoder.encoder.conv1.in_channels == 6


def test_rotation_matches_rodrigues_and_inverse():
    angle = 0.3
    rot = rot_from_axisangle(torch.tensor([[[0.0, 0.0, angle]]]))
    expected = torch.eye(4)
    expected[0, 0] = expected[1, 1] = math.cos(angle)
    expected[0, 1], expected[1, 0] = -math.sin(angle), math.sin(angle)
    torch.testing.assert_close(rot[0], expected)

    generator = torch.Generator().manual_seed(0)
    axisangle = 0.5 * torch.randn(4, 1, 1, 3, generator=generator)
    translation = torch.randn(4, 1, 1, 3, generator=generator)
    forward = transformation_from_parameters(axisangle[:, 0], translation[:, 0])
    inverse = transformation_from_parameters(axisangle[:, 0], translation[:, 0], invert=True)
    torch.testing.assert_close(forward @ inverse, torch.eye(4).expand(4, 4, 4), atol=1e-5, rtol=0)
    rotation = forward[:, :3, :3]
    torch.testing.assert_close(
        rotation @ rotation.transpose(1, 2), torch.eye(3).expand(4, 3, 3), atol=1e-5, rtol=0
    )
    torch.testing.assert_close(forward[:, :3, 3], translation.reshape(4, 3))
    torch.testing.assert_close(torch.linalg.det(rotation), torch.ones(4))


@pytest.mark.parametrize(("decay", "window"), [(0.5, 1.0), (0.999, 1.0), (0.999, 0.1)])
def test_ema_teacher_equals_closed_form(decay, window):
    student = torch.nn.Linear(3, 2)
    ema = EMATeacher(student, decay, window)
    generator = torch.Generator().manual_seed(0)
    history = []
    for step in range(6):
        with torch.no_grad():
            student.weight.copy_(torch.randn(2, 3, generator=generator))
        history.append(student.weight.detach().clone())
        ema.update(student, step)
    # teacher_k = sum_s (1 - a_s) prod_{r > s} a_r p_s, a_s = min(1 - 1/(1 + window s), decay)
    coefficients = [min(1 - 1 / (1 + window * s), decay) for s in range(6)]
    expected = torch.zeros(2, 3)
    for s, value in enumerate(history):
        expected += (1 - coefficients[s]) * math.prod(coefficients[s + 1 :]) * value
    torch.testing.assert_close(ema.teacher.weight, expected)
    if decay == 0.999 and window == 1.0:
        # the mean-teacher ramp: while 1 - 1/(s + 1) < decay the teacher is the running mean
        torch.testing.assert_close(ema.teacher.weight, torch.stack(history).mean(0))
    assert not ema.teacher.weight.requires_grad
    assert ema_coefficient(0, decay, window) == 0.0
    with pytest.raises(ValueError):
        EMATeacher(student, 1.0)
    with pytest.raises(ValueError, match="window"):
        EMATeacher(student, decay, window=0.0)


def test_ema_window_sets_how_much_history_the_teacher_averages():
    """After n steps a window-w teacher weighs the latest student by about 1 / (1 + w n): the
    default 0.1 follows a short run's recent students, the mean-teacher ramp (1.0) weighs
    the whole history alike."""
    for step in (10, 100, 1000):
        assert 1 - ema_coefficient(step, 0.9999, 1.0) == pytest.approx(1 / (1 + step))
        assert 1 - ema_coefficient(step, 0.9999, 0.1) == pytest.approx(1 / (1 + 0.1 * step))
    assert ema_coefficient(10**6, 0.999, 0.1) == 0.999  # the decay caps it


def test_config_variants_and_validation():
    assert ModelConfig.variant("vi") == ModelConfig()
    assert ModelConfig.variant("IV").dual_head is False and ModelConfig.variant("IV").ema
    assert ModelConfig.variant("I").name == "I"
    assert ModelConfig.variant("V", ema_decay=0.99).ema_decay == 0.99
    with pytest.raises(ValueError, match="unknown variant"):
        ModelConfig.variant("VII")
    with pytest.raises(ValueError, match="baseline"):
        ModelConfig(shared_encoder=False)
    with pytest.raises(ValueError, match="fused_channels"):
        ModelConfig(fused_channels=(8, 8))
    with pytest.raises(ValueError, match="mask_activation"):
        ModelConfig(mask_activation="relu")


def test_parameter_table_against_paper():
    rows = parameter_table()
    assert [r["variant"] for r in rows] == list(PAPER_PARAMS_M)
    by_name = {r["variant"]: r for r in rows}
    for row in rows:
        assert row["paper"] == PAPER_PARAMS_M[row["variant"]]
        assert row["diff_pct"] == pytest.approx(
            100 * (row["ours_exact"] / 1e6 - row["paper"]) / row["paper"], abs=0.06
        )
        limit = 20.0 if row["variant"] == "I" else 15.0  # why I differs: params.NOTE
        assert abs(row["diff_pct"]) < limit
    # EMA adds no counted parameters; F2D and dual-head add what they add in Table I
    assert by_name["III"]["ours_exact"] == by_name["IV"]["ours_exact"]
    f2d = by_name["III"]["ours_exact"] - by_name["II"]["ours_exact"]
    dual_head = by_name["V"]["ours_exact"] - by_name["II"]["ours_exact"]
    assert f2d / 1e6 == pytest.approx(19.00 - 18.22, abs=0.05)
    assert dual_head / 1e6 == pytest.approx(18.78 - 18.22, abs=0.1)
    # the count leaves out the teacher, and agrees with a real (non-meta) model
    torch.manual_seed(0)
    model = FlowDepthNet(ModelConfig.variant("IV"))
    assert count_parameters(model) == by_name["IV"]["ours_exact"]
    everything = sum(p.numel() for p in model.parameters())
    assert everything - count_parameters(model) == sum(
        p.numel() for p in model.flow_branch.parameters()
    )


def test_normalised_cost_volume_scores_a_perfect_match_one_at_any_scale():
    generator = torch.Generator().manual_seed(3)
    features = torch.randn(2, 5, 7, 9, generator=generator)
    scales = torch.rand(2, 1, 7, 9, generator=generator) * 50 + 0.01  # per pixel
    scaled = features * scales
    normalised = pixel_normalise(scaled)
    assert torch.allclose(normalised.square().mean(dim=1), torch.ones(2, 7, 9), atol=1e-5)
    cost = cost_volume(scaled, scaled * 3, None, None, 2, normalise=True)
    centre = cost.shape[1] // 2
    assert torch.allclose(cost[:, centre], torch.ones(2, 7, 9), atol=1e-5)
    reference = cost_volume(features, features, None, None, 2, normalise=True)
    assert torch.allclose(cost, reference, atol=1e-5)
    assert (cost <= 1 + 1e-5).all()
    assert pixel_normalise(torch.zeros(1, 4, 2, 2)).abs().max() == 0  # warped-in zeros stay


@pytest.mark.parametrize("variant", ["I", "II", "VI"])
def test_cost_volume_norm_switches_the_normalisation(variant):
    torch.manual_seed(0)
    images = torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 64)
    plain = FlowDepthNet(ModelConfig.variant(variant, cost_volume_norm=False)).eval()
    normalised = FlowDepthNet(ModelConfig.variant(variant)).eval()
    normalised.load_state_dict(plain.state_dict())
    with torch.no_grad():
        flow_plain = plain.predict(*images).flow[0]
        flow_normalised = normalised.predict(*images).flow[0]
        again = normalised.predict(*images).flow[0]
    assert torch.equal(flow_normalised, again)
    assert not torch.allclose(flow_plain, flow_normalised)


@pytest.mark.parametrize("first", [True, False])
def test_softmax_masks_share_one_unit_per_pixel_and_sigmoid_masks_do_not(first):
    """Each head's mask lies in (0, 1) either way; the softmax ones sum to 1 over the heads,
    so they cannot all shrink towards 0 together (the sigmoid masks' collapse)."""
    torch.manual_seed(0)
    features = torch.randn(2, 8, 5, 7)
    previous = None if first else torch.rand(2, 3, 3, 4)
    softmax = DualHeadMaskNet(8, 4, 3, first, "softmax")
    sigmoid = DualHeadMaskNet(8, 4, 3, first)
    sigmoid.load_state_dict(softmax.state_dict())
    with torch.no_grad():
        shared, independent = softmax(features, previous), sigmoid(features, previous)
    assert shared.shape == independent.shape == (2, 3, 5, 7)
    assert ((shared > 0) & (shared < 1)).all() and ((independent > 0) & (independent < 1)).all()
    assert torch.allclose(shared.sum(dim=1), torch.ones(2, 5, 7), atol=1e-6)
    assert not torch.allclose(independent.sum(dim=1), torch.ones(2, 5, 7), atol=1e-2)
    with pytest.raises(ValueError, match="activation"):
        DualHeadMaskNet(8, 4, 3, first, "tanh")


def test_mask_activation_reaches_every_mask_net():
    model = FlowDepthNet(ModelConfig.variant("V", mask_activation="sigmoid"))
    assert {net.activation for net in model.flow_branch.mask_nets} == {"sigmoid"}
    assert {net.activation for net in FlowDepthNet().flow_branch.mask_nets} == {"softmax"}
