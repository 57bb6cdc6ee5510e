"""ResNet-18 encoder in monodepth2's ``ResnetEncoder`` layout (our own implementation).

Parameter names below ``ResnetEncoder.encoder`` match torchvision's ``resnet18`` (minus
``fc``), so a local torchvision-format state dict loads with :func:`load_torchvision_resnet18`.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from .layers import normalise_image


class BasicBlock(nn.Module):
    """torchvision ``BasicBlock``: two 3x3 convs with batch norm and an identity/1x1 shortcut."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.downsample = None
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride, bias=False),
                nn.BatchNorm2d(out_channels),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18Trunk(nn.Module):
    """torchvision ResNet-18 without the classifier (``avgpool``/``fc``)."""

    def __init__(self, in_channels: int = 3):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = nn.Sequential(BasicBlock(64, 64), BasicBlock(64, 64))
        self.layer2 = nn.Sequential(BasicBlock(64, 128, 2), BasicBlock(128, 128))
        self.layer3 = nn.Sequential(BasicBlock(128, 256, 2), BasicBlock(256, 256))
        self.layer4 = nn.Sequential(BasicBlock(256, 512, 2), BasicBlock(512, 512))
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(module, nn.BatchNorm2d):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)


class ResnetEncoder(nn.Module):
    """monodepth2 ResNet-18 encoder.

    Args:
        num_input_images: frames stacked along channels (1 for depth, 2 for the pose net).

    Forward:
        image: (B, 3 * num_input_images, H, W) float in [0, 1]; normalised inside with
        ``(x - 0.45) / 0.225``.

    Returns:
        five features at 1/2, 1/4, 1/8, 1/16, 1/32 of (H, W) with
        ``num_ch_enc = (64, 64, 128, 256, 512)`` channels.
    """

    num_ch_enc = (64, 64, 128, 256, 512)

    def __init__(self, num_input_images: int = 1):
        super().__init__()
        if num_input_images < 1:
            raise ValueError(f"num_input_images must be >= 1, got {num_input_images}")
        self.num_input_images = num_input_images
        self.encoder = ResNet18Trunk(3 * num_input_images)

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        expected = 3 * self.num_input_images
        if image.dim() != 4 or image.shape[1] != expected:
            raise ValueError(f"image must be (B, {expected}, H, W), got {tuple(image.shape)}")
        net = self.encoder
        x = net.relu(net.bn1(net.conv1(normalise_image(image))))
        features = [x]
        features.append(net.layer1(net.maxpool(x)))
        features.append(net.layer2(features[-1]))
        features.append(net.layer3(features[-1]))
        features.append(net.layer4(features[-1]))
        return features


def load_torchvision_resnet18(encoder: ResnetEncoder, path: str | Path) -> None:
    """Load a local torchvision-format ResNet-18 state dict into ``encoder``.

    ``fc.*`` entries are ignored. For ``num_input_images = n > 1`` the 3-channel ``conv1``
    weights are repeated n times along the input channels and divided by n (monodepth2's
    way), so a stacked pair of identical frames gives the single-frame response.

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: the file is not a state dict, or its keys/shapes do not match; the message
            lists the missing, unexpected and shape-mismatched keys.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pretrained encoder weights not found: {path}")
    state = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{path} does not hold a plain state dict (name -> tensor)")
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    n = encoder.num_input_images
    if n > 1 and "conv1.weight" in state:
        state["conv1.weight"] = torch.cat([state["conv1.weight"]] * n, dim=1) / n

    expected = encoder.encoder.state_dict()
    # Older torchvision files predate BatchNorm's ``num_batches_tracked`` counters.
    missing = sorted(
        k for k in expected if k not in state and not k.endswith("num_batches_tracked")
    )
    unexpected = sorted(k for k in state if k not in expected)
    mismatched = sorted(
        f"{k}: file {tuple(v.shape)} vs model {tuple(expected[k].shape)}"
        for k, v in state.items()
        if k in expected and v.shape != expected[k].shape
    )
    if missing or unexpected or mismatched:
        raise ValueError(
            f"{path} is not a torchvision ResNet-18 state dict for this encoder: "
            f"missing keys {missing}; unexpected keys {unexpected}; shape mismatches {mismatched}"
        )
    encoder.encoder.load_state_dict(state, strict=False)
