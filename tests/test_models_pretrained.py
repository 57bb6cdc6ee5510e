"""A local torchvision-format ResNet-18 state dict initialises the encoders (nothing is
downloaded): ``model.pretrained_encoder`` in the training config."""

from __future__ import annotations

import json

import pytest
import torch

from flowdepth.models import ResnetEncoder
from flowdepth.train import load_config
from flowdepth.train.trainer import build_networks


@pytest.fixture
def resnet18_file(tmp_path):
    """A torchvision-named ResNet-18 state dict (random values, fc included) as torchvision's
    ``resnet18().state_dict()`` would save it."""
    generator = torch.Generator().manual_seed(0)
    state = {
        name: torch.randn(tensor.shape, generator=generator)
        if tensor.is_floating_point()
        else tensor.clone()
        for name, tensor in ResnetEncoder().encoder.state_dict().items()
    }
    state["fc.weight"], state["fc.bias"] = torch.randn(1000, 512), torch.randn(1000)
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)
    return path, state


@pytest.mark.parametrize("variant", ["I", "VI"])
def test_pretrained_encoder_initialises_the_encoders_and_the_pose_net(resnet18_file, variant):
    path, state = resnet18_file
    config = load_config(
        None, [f"variant={variant}", f"model.pretrained_encoder={json.dumps(str(path))}"]
    )
    model, pose = build_networks(config)
    encoder = model.baseline.depth_encoder if variant == "I" else model.encoder
    loaded = encoder.encoder.state_dict()
    for name, tensor in state.items():
        if not name.startswith("fc."):
            assert torch.equal(loaded[name], tensor), name
    pose_conv1 = pose.encoder.encoder.conv1.weight
    torch.testing.assert_close(pose_conv1, torch.cat([state["conv1.weight"]] * 2, dim=1) / 2)
    random_model, _ = build_networks(load_config(None, [f"variant={variant}"]))
    random_encoder = random_model.baseline.depth_encoder if variant == "I" else random_model.encoder
    assert not torch.equal(random_encoder.encoder.conv1.weight, loaded["conv1.weight"])


def test_missing_pretrained_file_is_named(tmp_path):
    config = load_config(None, [f"model.pretrained_encoder={json.dumps(str(tmp_path / 'no.pth'))}"])
    with pytest.raises(FileNotFoundError, match="no.pth"):
        build_networks(config)
