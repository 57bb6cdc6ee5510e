"""Pairs of known flow made from one frame, and the matching term that trains on them."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from flowdepth.models import FlowDepthNet, ModelConfig, PoseNet
from flowdepth.train.config import ConfigError, LossConfig, load_config
from flowdepth.train.matching_pairs import (
    NOISE_SHARE,
    ZOOM_SHARE,
    known_flow_pair,
    random_motion_field,
)
from flowdepth.train.objective import TrainingObjective

pytestmark = pytest.mark.usefixtures("one_thread")


def test_the_motion_field_is_smooth_bounded_and_differs_between_samples():
    generator = torch.Generator().manual_seed(0)
    field = random_motion_field(64, 24, 40, 5.0, generator=generator)
    assert field.shape == (64, 2, 24, 40) and field.dtype == torch.float32
    # translation (per axis) + zoom + noise, each within its share of the scale
    assert field.abs().max() <= 5.0 * (1 + ZOOM_SHARE + NOISE_SHARE) + 1e-4
    assert field.abs().amax(dim=(1, 2, 3)).mean() > 2.5  # not a tiny field
    means = field.mean(dim=(2, 3))
    assert means.std(dim=0).min() > 1.0  # each sample its own motion
    # not a constant translation: the zoom and noise make it vary across the image
    assert field.std(dim=(2, 3)).mean() > 0.2
    # smooth: neighbouring pixels move almost alike
    assert (field[..., 1:] - field[..., :-1]).abs().max() < 0.5
    again = random_motion_field(64, 24, 40, 5.0, generator=torch.Generator().manual_seed(0))
    assert torch.equal(field, again)
    half = random_motion_field(64, 24, 40, 2.5, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(half, field / 2, atol=1e-5)


def test_the_known_flow_leads_from_the_first_frame_to_the_image():
    """``first(p) = image(p + flow(p))``, checked with ``grid_sample`` (align_corners=True);
    ``valid`` marks the samples that stay inside the image."""
    generator = torch.Generator().manual_seed(1)
    image = torch.rand(3, 3, 20, 28, generator=generator)
    torch.manual_seed(2)
    first, flow, valid = known_flow_pair(image, 4.0)
    height, width = image.shape[-2:]
    ys, xs = torch.meshgrid(torch.arange(height * 1.0), torch.arange(width * 1.0), indexing="ij")
    x, y = xs + flow[:, 0], ys + flow[:, 1]
    grid = torch.stack([2 * x / (width - 1) - 1, 2 * y / (height - 1) - 1], dim=-1)
    expected = F.grid_sample(image, grid, align_corners=True, padding_mode="border")
    assert torch.allclose(first, expected, atol=1e-5)
    inside = (x >= 0) & (x <= width - 1) & (y >= 0) & (y <= height - 1)
    assert torch.equal(valid[:, 0].bool(), inside)
    assert 0.3 < valid.mean() < 1.0


def batch_of_frames() -> dict[str, torch.Tensor]:
    color = torch.rand(2, 3, 3, 64, 64, generator=torch.Generator().manual_seed(3))
    K = torch.eye(4).repeat(2, 1, 1)
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2] = 37.0, 123.0, 32.0, 32.0
    return {"color": color, "color_aug": color, "K": K, "inv_K": torch.linalg.inv(K)}


def test_the_matching_term_adds_its_weighted_epe_to_the_flow_stage_loss():
    torch.manual_seed(0)
    model, pose = FlowDepthNet(ModelConfig.variant("II")).eval(), PoseNet().eval()
    pairs = []
    model.register_forward_pre_hook(lambda module, args: pairs.append(args[:2]))
    batch = batch_of_frames()
    results = {}
    for weight in (0.0, 0.5):
        objective = TrainingObjective(
            model, pose, LossConfig(flow_matching_weight=weight), (0, -1, 1)
        )
        with torch.no_grad():
            results[weight] = objective(
                batch, flow_loss=True, occlusion=False, generator=torch.Generator().manual_seed(4)
            )
    (plain_loss, plain_terms), (loss, terms) = results[0.0], results[0.5]
    assert len(pairs) == 3  # the real pair, then the real pair and one pair of known flow
    first, second = pairs[2]
    assert torch.equal(second, batch["color_aug"][:, 0])  # the known pair leads to frame t
    assert not torch.equal(first, second)
    assert "flow/matching_epe" not in plain_terms and terms["flow/matching_epe"] > 0
    assert float(loss) == pytest.approx(float(plain_loss) + 0.5 * float(terms["flow/matching_epe"]))
    # the depth stage has no flow loss, so no matching term either
    objective = TrainingObjective(model, pose, LossConfig(flow_matching_weight=0.5), (0, -1, 1))
    with torch.no_grad():
        _, depth_terms = objective(batch, flow_loss=False)
    assert "flow/matching_epe" not in depth_terms and len(pairs) == 4


def test_the_matching_term_needs_a_positive_motion_and_a_weight_of_at_least_zero():
    with pytest.raises(ConfigError, match="flow_matching"):
        load_config(None, ["loss.flow_matching_weight=-1"])
    with pytest.raises(ConfigError, match="flow_matching"):
        load_config(None, ["loss.flow_matching_motion=0"])
