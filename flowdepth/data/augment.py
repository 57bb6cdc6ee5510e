"""Photometric augmentation with torchvision ``ColorJitter`` semantics, in pure torch.

monodepth2 draws one jitter (brightness, contrast, saturation 0.2; hue 0.1; the four
adjustments in random order) per training snippet and applies it to every frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


def _grayscale(image: torch.Tensor) -> torch.Tensor:
    """(..., 3, H, W) -> (..., 1, H, W) ITU-R 601 luma, as torchvision."""
    r, g, b = image.unbind(dim=-3)
    return (0.299 * r + 0.587 * g + 0.114 * b).unsqueeze(-3)


def _blend(image: torch.Tensor, other: torch.Tensor, factor: float) -> torch.Tensor:
    return (factor * image + (1.0 - factor) * other).clamp(0.0, 1.0)


def adjust_brightness(image: torch.Tensor, factor: float) -> torch.Tensor:
    return (image * factor).clamp(0.0, 1.0)


def adjust_contrast(image: torch.Tensor, factor: float) -> torch.Tensor:
    mean = _grayscale(image).mean(dim=(-3, -2, -1), keepdim=True)
    return _blend(image, mean, factor)


def adjust_saturation(image: torch.Tensor, factor: float) -> torch.Tensor:
    return _blend(image, _grayscale(image), factor)


def _rgb_to_hsv(image: torch.Tensor) -> torch.Tensor:
    r, g, b = image.unbind(dim=-3)
    maxc, _ = image.max(dim=-3)
    minc, _ = image.min(dim=-3)
    chroma = maxc - minc
    saturation = chroma / torch.where(maxc == 0, torch.ones_like(maxc), maxc)
    safe = torch.where(chroma == 0, torch.ones_like(chroma), chroma)
    rc, gc, bc = (maxc - r) / safe, (maxc - g) / safe, (maxc - b) / safe
    hue = torch.where(maxc == r, bc - gc, torch.where(maxc == g, 2.0 + rc - bc, 4.0 + gc - rc))
    hue = torch.where(chroma == 0, torch.zeros_like(hue), hue)
    hue = torch.fmod(hue / 6.0 + 1.0, 1.0)
    return torch.stack((hue, saturation, maxc), dim=-3)


def _hsv_to_rgb(image: torch.Tensor) -> torch.Tensor:
    h, s, v = image.unbind(dim=-3)
    i = torch.floor(h * 6.0)
    f = h * 6.0 - i
    i = i.to(torch.int64) % 6
    p, q, t = v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f))
    choices = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)]
    out = torch.zeros_like(image)
    for k, (r, g, b) in enumerate(choices):
        mask = (i == k).unsqueeze(-3)
        out = torch.where(mask, torch.stack((r, g, b), dim=-3), out)
    return out


def adjust_hue(image: torch.Tensor, shift: float) -> torch.Tensor:
    """Rotate hue by ``shift`` in [-0.5, 0.5] (a fraction of the colour circle)."""
    hsv = _rgb_to_hsv(image)
    hsv = torch.stack(
        (torch.remainder(hsv[..., 0, :, :] + shift, 1.0), hsv[..., 1, :, :], hsv[..., 2, :, :]),
        dim=-3,
    )
    return _hsv_to_rgb(hsv).clamp(0.0, 1.0)


@dataclass(frozen=True)
class ColorJitter:
    """One drawn jitter: ``order`` of the 4 adjustments (0 brightness, 1 contrast,
    2 saturation, 3 hue) and their factors."""

    order: tuple[int, ...]
    brightness: float
    contrast: float
    saturation: float
    hue: float

    @classmethod
    def sample(
        cls,
        brightness: float = 0.2,
        contrast: float = 0.2,
        saturation: float = 0.2,
        hue: float = 0.1,
        generator: torch.Generator | None = None,
    ) -> ColorJitter:
        """Draw factors uniformly in [1 - x, 1 + x] (hue: [-hue, hue]) and a random order."""

        def uniform(lo: float, hi: float) -> float:
            return float(lo + (hi - lo) * torch.rand((), generator=generator))

        order = tuple(int(i) for i in torch.randperm(4, generator=generator))
        return cls(
            order=order,
            brightness=uniform(1 - brightness, 1 + brightness),
            contrast=uniform(1 - contrast, 1 + contrast),
            saturation=uniform(1 - saturation, 1 + saturation),
            hue=uniform(-hue, hue),
        )

    def __call__(self, image: torch.Tensor) -> torch.Tensor:
        """Apply to ``image`` (..., 3, H, W) float in [0, 1]; the leading dims (e.g. the
        frames of a snippet) all get the same jitter."""
        ops = (
            lambda x: adjust_brightness(x, self.brightness),
            lambda x: adjust_contrast(x, self.contrast),
            lambda x: adjust_saturation(x, self.saturation),
            lambda x: adjust_hue(x, self.hue),
        )
        if image.dim() > 3:
            return torch.stack(
                [self(frame) for frame in image.reshape(-1, *image.shape[-3:])]
            ).reshape(image.shape)
        for index in self.order:
            image = ops[index](image)
        return image
