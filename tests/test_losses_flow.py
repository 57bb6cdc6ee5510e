"""Flow losses: occlusion check, unsupervised photometric/smoothness loss, supervised EPE."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from flowdepth.losses import epe, occlusion_mask, supervised_flow_loss, unsupervised_flow_loss
from flowdepth.losses.flow import PWC_LEVEL_WEIGHTS, resize_flow_pixels

HEIGHT, WIDTH = 16, 32


def texture(shift_x: float = 0.0, shift_y: float = 0.0, frequency: float = 1.0):
    """(1, 3, H, W) smooth pattern translated by (shift_x, shift_y) pixels; ``frequency``
    scales its spatial frequencies (lower it for patterns that survive downsampling)."""
    ys, xs = torch.meshgrid(
        (torch.arange(HEIGHT, dtype=torch.float64) - shift_y) * frequency,
        (torch.arange(WIDTH, dtype=torch.float64) - shift_x) * frequency,
        indexing="ij",
    )
    channels = [
        0.5 + 0.25 * torch.sin(0.8 * xs + 0.5 * ys + phase) + 0.15 * torch.cos(0.45 * ys - 0.7 * xs)
        for phase in (0.0, 1.1, 2.3)
    ]
    return torch.stack(channels).unsqueeze(0)


def constant_flow(u: float, v: float, height=HEIGHT, width=WIDTH, batch=1):
    flow = torch.empty(batch, 2, height, width, dtype=torch.float64)
    flow[:, 0], flow[:, 1] = u, v
    return flow


def flow_pyramid(u: float, v: float, levels: int = 4):
    """Constant flow at full, 1/2, 1/4, ... resolution, each in its own pixels."""
    return [constant_flow(u / 2**lv, v / 2**lv, HEIGHT >> lv, WIDTH >> lv) for lv in range(levels)]


def moving_block_flows():
    """A block covering columns [10, 20) moves 4 px right over a static background.

    Frame-2 background at columns [20, 24) is hidden by the block: occluded in the forward
    direction. Frame-1 columns [10, 14) are revealed in frame 2: occluded backwards.
    """
    flow_fw = torch.zeros(1, 2, HEIGHT, WIDTH, dtype=torch.float64)
    flow_bw = torch.zeros_like(flow_fw)
    flow_fw[:, 0, :, 10:20] = 4.0
    flow_bw[:, 0, :, 14:24] = -4.0
    return flow_fw, flow_bw


def test_occlusion_mask_flags_the_covered_strip():
    flow_fw, flow_bw = moving_block_flows()
    visible_fw = occlusion_mask(flow_fw, flow_bw)
    assert visible_fw.shape == (1, 1, HEIGHT, WIDTH) and visible_fw.dtype == torch.float64
    expected = torch.ones_like(visible_fw)
    expected[..., 20:24] = 0
    torch.testing.assert_close(visible_fw, expected)
    visible_bw = occlusion_mask(flow_bw, flow_fw)
    expected = torch.ones_like(visible_bw)
    expected[..., 10:14] = 0
    torch.testing.assert_close(visible_bw, expected)


def test_occlusion_mask_flags_pixels_leaving_the_frame_and_has_no_gradient():
    flow_fw = constant_flow(5.0, 0.0).requires_grad_()
    visible = occlusion_mask(flow_fw, constant_flow(-5.0, 0.0))
    assert not visible.requires_grad
    # x + 5 > W - 1 samples outside the image, where the zero-padded backward flow is 0.
    assert visible[..., : WIDTH - 5].min() == 1
    assert visible[..., WIDTH - 5 :].max() == 0
    # Consistent but large motion stays visible thanks to the relative tolerance.
    assert occlusion_mask(constant_flow(0.0, 0.0), constant_flow(0.0, 0.0)).min() == 1


def test_unsupervised_loss_is_zero_for_identical_images_and_zero_flow():
    image = texture()
    loss, terms = unsupervised_flow_loss(image, image, flow_pyramid(0, 0), flow_pyramid(0, 0))
    assert loss.item() == pytest.approx(0.0, abs=1e-12)
    assert terms["occluded_fraction"].item() == 0


def test_unsupervised_loss_prefers_the_true_flow():
    # Low frequencies, so that the area-downsampled levels (down to 4 x 8) stay unaliased.
    image1, image2 = texture(frequency=0.35), texture(shift_x=2.0, shift_y=1.0, frequency=0.35)

    def loss_for(u, v):
        flows_fw, flows_bw = flow_pyramid(u, v, levels=3), flow_pyramid(-u, -v, levels=3)
        loss, _ = unsupervised_flow_loss(image1, image2, flows_fw, flows_bw)
        return loss.item()

    true_loss = loss_for(2.0, 1.0)
    assert true_loss < 0.05
    for wrong in ((0.0, 0.0), (1.0, 1.0), (3.0, 1.0), (2.0, -1.0)):
        assert loss_for(*wrong) > true_loss + 0.05, wrong


def test_occlusion_mask_removes_the_unreconstructable_border_from_the_loss():
    image1, image2 = texture(), texture(shift_x=3.0)
    flows_fw, flows_bw = [constant_flow(3.0, 0.0)], [constant_flow(-3.0, 0.0)]
    _, without_mask = unsupervised_flow_loss(image1, image2, flows_fw)
    _, with_mask = unsupervised_flow_loss(image1, image2, flows_fw, flows_bw)
    # The last 3 columns sample past the border; masked, what is left is SSIM's 3x3 window
    # reaching into them from the neighbouring column.
    assert with_mask["occluded_fraction"].item() == pytest.approx(3 / WIDTH)
    assert with_mask["photometric"] < 0.5 * without_mask["photometric"]


def test_smoothness_term_has_the_documented_scale():
    # On a constant image the photometric term is 0 for any flow; only smoothness is left.
    image = torch.full((1, 3, HEIGHT, WIDTH), 0.4, dtype=torch.float64)
    xs = torch.arange(WIDTH, dtype=torch.float64).view(1, WIDTH).expand(HEIGHT, WIDTH)
    curvature = 0.05
    flow = torch.stack((curvature * xs * xs, torch.zeros_like(xs))).unsqueeze(0)
    coarse = F.avg_pool2d(flow, 2) / 2
    loss, terms = unsupervised_flow_loss(image, image, [flow, coarse], smooth_weight=50.0)
    # second_order_flow_smoothness(flow / min(H, W)) = (2c / min(H, W) / 2 channels) / 2.
    expected = 50.0 * (2 * curvature / min(HEIGHT, WIDTH)) / 2 / 2
    assert terms["smoothness"].item() == pytest.approx(expected)
    assert loss.item() == pytest.approx(expected)
    both, _ = unsupervised_flow_loss(
        image, image, [flow, coarse], smooth_weight=50.0, smooth_level_weights=(1.0, 1.0)
    )
    assert both > loss


def test_level_weights_scale_the_photometric_terms():
    image1, image2 = texture(), texture(shift_x=2.0)
    flows = flow_pyramid(0.0, 0.0, levels=3)
    _, terms = unsupervised_flow_loss(image1, image2, flows, smooth_weight=0.0)
    weighted, _ = unsupervised_flow_loss(
        image1, image2, flows, smooth_weight=0.0, level_weights=(1.0, 0.5, 0.0)
    )
    expected = terms["photometric_level0"] + 0.5 * terms["photometric_level1"]
    torch.testing.assert_close(weighted.detach(), expected)


def test_the_models_pyramid_layout_works_and_tiny_levels_are_skipped_by_default():
    # FlowDepthOutput.flow: full resolution, then 1/4 ... 1/64, each in its own pixels.
    height, width = 64, 128
    sizes = [(height, width)] + [(height >> k, width >> k) for k in range(2, 7)]
    image1 = torch.rand(2, 3, height, width, dtype=torch.float64)
    image2 = torch.roll(image1, 1, dims=3)
    flows_fw = [torch.ones(2, 2, h, w, dtype=torch.float64) * w / width for h, w in sizes]
    flows_bw = [-f for f in flows_fw]
    loss, terms = unsupervised_flow_loss(image1, image2, flows_fw, flows_bw)
    assert torch.isfinite(loss)
    evaluated = sorted(k for k in terms if k.startswith("photometric_level"))
    assert evaluated == [f"photometric_level{k}" for k in range(3)]  # 64x128, 16x32, 8x16
    supervised, supervised_terms = supervised_flow_loss(flows_fw, flows_fw[0])
    assert supervised.item() == pytest.approx(0.0, abs=1e-12)
    assert "epe_level5" not in supervised_terms  # six levels, five weights


def test_census_loss_ignores_a_brightness_change():
    image = texture() * 0.8
    brighter = image + 0.15
    zero = [constant_flow(0.0, 0.0)]
    census, _ = unsupervised_flow_loss(image, brighter, zero, census=True)
    photometric, _ = unsupervised_flow_loss(image, brighter, zero)
    assert census.item() < 1e-9
    assert photometric.item() > 0.02


@pytest.mark.parametrize("census", [False, True])
def test_gradient_step_on_a_toy_flow_lowers_the_loss(census):
    # The toy flow is one global translation (2 parameters), so smoothness stays 0 and the
    # step measures the photometric gradient alone.
    image1, image2 = texture(frequency=0.5), texture(shift_x=1.5, shift_y=-0.5, frequency=0.5)
    motion = torch.zeros(2, dtype=torch.float64, requires_grad=True)

    def loss_for(uv):
        flow = uv.view(1, 2, 1, 1).expand(1, 2, HEIGHT, WIDTH)
        return unsupervised_flow_loss(image1, image2, [flow], [-flow], census=census)[0]

    loss = loss_for(motion)
    loss.backward()
    with torch.no_grad():
        stepped = motion - 0.3 * motion.grad / motion.grad.norm()
    assert loss_for(stepped) < loss
    # Not necessarily componentwise (aperture problem), but towards the true (1.5, -0.5).
    truth = torch.tensor([1.5, -0.5], dtype=torch.float64)
    assert torch.dot(stepped, truth) > 0


def test_unsupervised_argument_errors():
    image = texture()
    with pytest.raises(ValueError, match="flows_bw has 1 levels"):
        unsupervised_flow_loss(image, image, flow_pyramid(0, 0, 2), flow_pyramid(0, 0, 1))
    with pytest.raises(ValueError, match="level_weights"):
        unsupervised_flow_loss(image, image, flow_pyramid(0, 0, 2), level_weights=(1.0,))
    with pytest.raises(ValueError, match=r"flows_fw\[0\]"):
        unsupervised_flow_loss(image, image, [torch.zeros(1, 3, HEIGHT, WIDTH)])


def test_epe_of_a_constant_offset():
    gt = torch.randn(2, 2, 6, 8, dtype=torch.float64)
    offset = torch.tensor([3.0, 4.0], dtype=torch.float64).view(1, 2, 1, 1)
    assert epe(gt + offset, gt).item() == pytest.approx(5.0)
    valid = torch.zeros(2, 1, 6, 8, dtype=torch.bool)
    valid[..., :3] = True
    pred = gt.clone()
    pred[..., :3] += offset  # wrong only on valid pixels
    gt_with_holes = gt.masked_fill(~valid, float("nan"))
    assert epe(pred, gt_with_holes, valid).item() == pytest.approx(5.0)
    assert epe(gt, gt_with_holes, valid).item() == 0


def test_supervised_loss_is_zero_at_the_ground_truth_with_finite_gradients():
    gt = constant_flow(3.0, -2.0)
    flows = [p.requires_grad_() for p in flow_pyramid(3.0, -2.0, levels=5)]
    loss, terms = supervised_flow_loss(flows, gt)
    assert loss.item() == pytest.approx(0.0, abs=1e-12)
    loss.backward()
    assert all(torch.isfinite(f.grad).all() for f in flows)


def test_supervised_loss_of_a_constant_offset_uses_the_level_weights():
    gt = constant_flow(3.0, -2.0)
    offset = torch.tensor([3.0, 4.0], dtype=torch.float64).view(1, 2, 1, 1)
    flows = [f + offset for f in flow_pyramid(3.0, -2.0, levels=6)]
    loss, terms = supervised_flow_loss(flows, gt)
    # Each of the 5 weighted levels is 5 px off in its own pixels; level 5 gets no weight.
    assert loss.item() == pytest.approx(5.0 * sum(PWC_LEVEL_WEIGHTS))
    assert "epe_level5" not in terms and terms["epe"].item() == pytest.approx(5.0)
    short, _ = supervised_flow_loss(flows[:2], gt)
    assert short.item() == pytest.approx(5.0 * (0.32 + 0.08))


def test_supervised_loss_pools_only_valid_ground_truth():
    gt = torch.full((1, 2, 4, 4), 100.0, dtype=torch.float64)
    valid = torch.zeros(1, 1, 4, 4)
    valid[..., 0::2, :] = 1  # every other row valid: each 2x2 cell half covered
    gt[:, 0] = torch.where(valid[:, 0] > 0, 1.0, 100.0)
    gt[:, 1] = torch.where(valid[:, 0] > 0, 0.0, -7.0)
    half = torch.zeros(1, 2, 2, 2, dtype=torch.float64)
    half[:, 0] = 0.5  # the valid GT (1, 0) rescaled to half resolution
    full = torch.zeros(1, 2, 4, 4, dtype=torch.float64)
    full[:, 0] = 1.0
    loss, terms = supervised_flow_loss([full, half], gt, valid, weights=(1.0, 1.0))
    assert loss.item() == pytest.approx(0.0, abs=1e-12)
    wrong_half = half.clone()
    wrong_half[:, 1] = 1.0
    _, terms = supervised_flow_loss([full, wrong_half], gt, valid.bool(), weights=(1.0, 1.0))
    assert terms["epe_level1"].item() == pytest.approx(1.0)


def test_gradient_step_on_supervised_loss_lowers_it():
    torch.manual_seed(0)
    gt = torch.randn(2, 2, HEIGHT, WIDTH, dtype=torch.float64) * 3
    flows = [torch.zeros(2, 2, HEIGHT >> lv, WIDTH >> lv, dtype=torch.float64) for lv in range(3)]
    for flow in flows:
        flow.requires_grad_()
    loss, _ = supervised_flow_loss(flows, gt)
    loss.backward()
    with torch.no_grad():
        stepped = [f - 0.5 * f.grad / f.grad.abs().mean() for f in flows]
    assert supervised_flow_loss(stepped, gt)[0] < loss


def test_supervised_argument_errors():
    with pytest.raises(ValueError, match="flow_gt"):
        supervised_flow_loss([constant_flow(0, 0)], torch.zeros(1, 3, HEIGHT, WIDTH))
    with pytest.raises(ValueError, match="valid"):
        supervised_flow_loss(
            [constant_flow(0, 0)], constant_flow(0, 0), torch.ones(1, 2, HEIGHT, WIDTH)
        )


@pytest.mark.parametrize("pair", ["0000000", "0000001"])
@pytest.mark.parametrize("census", [False, True])
def test_ground_truth_flow_explains_real_flyingchairs_frames_best(shared_data, pair, census):
    import numpy as np

    from flowdepth.data.flow_io import read_flo
    from flowdepth.data.images import read_image

    folder = shared_data / "flyingchairs"

    def image(name):
        pixels = read_image(folder / f"{pair}-{name}.ppm").astype(np.float32) / 255
        return torch.from_numpy(pixels).permute(2, 0, 1).unsqueeze(0)

    # Half resolution (flow halved too) keeps the 49-channel census transform fast.
    image1, image2 = (F.avg_pool2d(image(name), 2) for name in ("img0", "img1"))
    gt = torch.from_numpy(read_flo(folder / f"{pair}-gt.flo").copy()).permute(2, 0, 1)
    gt = F.avg_pool2d(gt.unsqueeze(0).float(), 2) / 2

    def loss_for(flow):
        return unsupervised_flow_loss(image1, image2, [flow], smooth_weight=0.0, census=census)[0]

    at_gt, halfway, zero = loss_for(gt), loss_for(0.5 * gt), loss_for(torch.zeros_like(gt))
    assert at_gt < halfway < zero
    assert at_gt < 0.7 * zero
    assert supervised_flow_loss([gt], gt)[0].item() == 0


def test_resize_flow_pixels_keeps_a_constant_flow_in_pixels_of_the_new_size():
    flow = constant_flow(2.0, -1.0, 8, 16)
    resized = resize_flow_pixels(flow, (16, 64))
    assert resized.shape == (1, 2, 16, 64)
    torch.testing.assert_close(resized[:, 0], torch.full((1, 16, 64), 8.0, dtype=flow.dtype))
    torch.testing.assert_close(resized[:, 1], torch.full((1, 16, 64), -2.0, dtype=flow.dtype))
    assert resize_flow_pixels(flow, (8, 16)) is flow


def test_photometric_upsampling_scores_coarse_levels_at_a_finer_size():
    """With ``photometric_upsample`` the 1/8 level of a 16x32 image (2x4, below the 8-pixel
    minimum) is compared at 8x16 and so counts; the true flow still scores best."""
    image1, image2 = texture(), texture(shift_x=2.0)
    levels = range(4)

    def loss_of(u: float, factor: int) -> tuple[float, dict]:
        pyramid = [constant_flow(u / 2**lv, 0.0, HEIGHT >> lv, WIDTH >> lv) for lv in levels]
        loss, terms = unsupervised_flow_loss(
            image1, image2, pyramid, smooth_weight=0.0, photometric_upsample=factor
        )
        return float(loss), terms

    _, plain = loss_of(2.0, 1)
    _, upsampled = loss_of(2.0, 4)
    assert "photometric_level3" not in plain and "photometric_level3" in upsampled
    assert loss_of(2.0, 4)[0] < loss_of(0.0, 4)[0]
    with pytest.raises(ValueError, match="photometric_upsample"):
        loss_of(2.0, 0)
