"""SSIM, SSIM + L1, census and the smoothness regularisers on hand-made inputs."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from flowdepth.losses import (
    census_error,
    edge_aware_smoothness,
    photometric_error,
    second_order_flow_smoothness,
    ssim,
)
from flowdepth.losses.photometric import SSIM_C1, SSIM_C2


def constant(values, height=5, width=6, dtype=torch.float64):
    """(1, C, H, W) image with channel c equal to values[c]."""
    return torch.tensor(values, dtype=dtype).view(1, -1, 1, 1).expand(1, len(values), height, width)


def test_ssim_of_identical_images_is_zero():
    x = torch.rand(2, 3, 7, 9, dtype=torch.float64)
    assert ssim(x, x).abs().max().item() < 1e-12
    assert photometric_error(x, x).abs().max().item() < 1e-12


def test_ssim_of_constant_images_has_the_closed_form():
    a, b = 0.2, 0.6
    # No variance: SSIM = (2ab + C1) / (a^2 + b^2 + C1), the contrast factor is C2 / C2.
    expected = (1 - (2 * a * b + SSIM_C1) / (a * a + b * b + SSIM_C1)) / 2
    result = ssim(constant([a]), constant([b]))
    assert result.shape == (1, 1, 5, 6)
    torch.testing.assert_close(result, torch.full_like(result, expected))


def test_ssim_is_symmetric_bounded_and_matches_monodepth2_layout():
    x, y = torch.rand(2, 2, 3, 6, 8, dtype=torch.float64)
    d = ssim(x, y)
    assert d.shape == x.shape
    torch.testing.assert_close(d, ssim(y, x))
    assert d.min() >= 0 and d.max() <= 1
    assert d.mean() > 0.05  # independent noise is dissimilar


def ssim_by_average_pool(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """monodepth2's formulation, with ``avg_pool2d`` for the 3x3 statistics."""
    x, y = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x, mu_y = F.avg_pool2d(x, 3, 1), F.avg_pool2d(y, 3, 1)
    sigma_x = F.avg_pool2d(x * x, 3, 1) - mu_x**2
    sigma_y = F.avg_pool2d(y * y, 3, 1) - mu_y**2
    sigma_xy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    numerator = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    denominator = (mu_x**2 + mu_y**2 + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return torch.clamp((1 - numerator / denominator) / 2, 0, 1)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("shape", [(2, 3, 2, 2), (1, 3, 7, 11), (3, 1, 16, 5)])
def test_ssim_equals_the_average_pool_formulation_with_its_gradients(seed, shape):
    generator = torch.Generator().manual_seed(seed)
    x, y = (torch.rand(shape, generator=generator, dtype=torch.float64) for _ in range(2))
    x = x.transpose(-1, -2).contiguous().transpose(-1, -2).requires_grad_()  # non-contiguous
    y = y.requires_grad_()
    got, want = ssim(x, y), ssim_by_average_pool(x, y)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    weights = torch.rand(got.shape, generator=generator, dtype=torch.float64)
    grads = torch.autograd.grad((got * weights).sum(), (x, y))
    expected = torch.autograd.grad((want * weights).sum(), (x, y))
    for a, b in zip(grads, expected, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_photometric_error_weights_ssim_and_l1():
    pred, target = constant([0.1, 0.5, 0.9]), constant([0.2, 0.7, 0.6])
    l1 = (0.1 + 0.2 + 0.3) / 3
    only_l1 = photometric_error(pred, target, alpha=0.0)
    assert only_l1.shape == (1, 1, 5, 6)
    torch.testing.assert_close(only_l1, torch.full_like(only_l1, l1))
    structural = ssim(pred, target).mean(1, keepdim=True)
    torch.testing.assert_close(photometric_error(pred, target), 0.85 * structural + 0.15 * l1)
    torch.testing.assert_close(photometric_error(pred, target, alpha=1.0), structural)


def test_photometric_error_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="pred and target"):
        photometric_error(torch.rand(1, 3, 4, 4), torch.rand(1, 3, 4, 5))
    with pytest.raises(ValueError, match="x must have shape"):
        ssim(torch.rand(3, 4, 4), torch.rand(3, 4, 4))
    with pytest.raises(ValueError, match="H, W >= 2"):
        ssim(torch.rand(1, 3, 1, 4), torch.rand(1, 3, 1, 4))


def test_census_ignores_brightness_offsets_that_fool_l1():
    torch.manual_seed(0)
    image = torch.rand(1, 3, 12, 12, dtype=torch.float64) * 0.8
    brighter = image + 0.1
    assert census_error(image, image).abs().max().item() == 0
    assert census_error(image, brighter).abs().max().item() < 1e-9
    assert photometric_error(image, brighter, alpha=0.0).min().item() > 0.09
    other = torch.rand(1, 3, 12, 12, dtype=torch.float64)
    distance = census_error(image, other)
    assert distance.shape == (1, 1, 12, 12)
    assert distance[..., 3:-3, 3:-3].mean() > 0.2
    # The 3-pixel border (7x7 windows leave the image) is masked to zero.
    assert distance[..., :3, :].abs().max() == 0 and distance[..., :, -3:].abs().max() == 0


def test_census_rejects_even_patches():
    with pytest.raises(ValueError, match="patch_size"):
        census_error(torch.rand(1, 3, 8, 8), torch.rand(1, 3, 8, 8), patch_size=4)


def test_edge_aware_smoothness_of_a_ramp_has_the_known_value():
    disp = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64).view(1, 1, 1, 3).expand(1, 1, 4, 3)
    flat = constant([0.5, 0.5, 0.5], height=4, width=3)
    # mean 2 -> normalised ramp 0.5, 1, 1.5: |dx| = 0.5 everywhere, dy = 0.
    assert edge_aware_smoothness(disp, flat).item() == pytest.approx(0.5)
    assert edge_aware_smoothness(disp * 7.0, flat).item() == pytest.approx(0.5, rel=1e-6)
    # An image edge of height 1 in every channel between every column: weight exp(-1).
    stripes = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64).view(1, 1, 1, 3)
    stripes = stripes.expand(1, 3, 4, 3)
    assert edge_aware_smoothness(disp, stripes).item() == pytest.approx(0.5 * torch.e**-1)
    assert edge_aware_smoothness(torch.full_like(disp, 0.3), stripes).item() == 0


def test_second_order_smoothness_is_zero_for_affine_flow_and_known_for_quadratic():
    ys, xs = torch.meshgrid(
        torch.arange(6, dtype=torch.float64), torch.arange(7, dtype=torch.float64), indexing="ij"
    )
    image = torch.full((1, 3, 6, 7), 0.5, dtype=torch.float64)
    affine = torch.stack((0.3 * xs - 0.2 * ys + 1, 0.1 * xs + 0.4 * ys)).unsqueeze(0)
    assert second_order_flow_smoothness(affine, image).abs().item() < 1e-12
    quadratic = torch.stack((xs * xs, torch.zeros_like(xs))).unsqueeze(0)
    # d_xx u = 2, v = 0 -> channel mean 1, halved; no curvature along y.
    assert second_order_flow_smoothness(quadratic, image).item() == pytest.approx(0.5)
    edges = image.clone()
    edges[..., ::2] = 0.0
    assert second_order_flow_smoothness(quadratic, edges).item() == pytest.approx(
        0.5 * torch.exp(torch.tensor(-5.0)).item()
    )


def test_smoothness_gradient_step_flattens_the_field():
    torch.manual_seed(1)
    image = F.avg_pool2d(torch.rand(1, 3, 10, 10, dtype=torch.float64), 3, 1, 1)
    flow = torch.randn(1, 2, 10, 10, dtype=torch.float64, requires_grad=True)
    loss = second_order_flow_smoothness(flow, image)
    loss.backward()
    with torch.no_grad():
        stepped = flow - 0.5 * flow.grad
    assert second_order_flow_smoothness(stepped, image) < loss
