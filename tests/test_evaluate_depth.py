"""Depth metrics and the Eigen protocol (monodepth2 evaluate_depth.py) on hand-made cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from flowdepth.evaluate import (
    DEPTH_METRIC_NAMES,
    compute_depth_errors,
    eigen_mask,
    evaluate_depth,
    garg_crop_bounds,
)
from flowdepth.evaluate.depth_metrics import sigmoid_to_disp


def _random_gt(rng: np.random.Generator, shape=(40, 60), low=1.0, high=20.0) -> np.ndarray:
    return rng.uniform(low, high, size=shape)


def test_compute_depth_errors_hand_computed():
    gt = np.array([1.0, 2.0, 4.0])
    pred = np.array([2.0, 2.0, 2.0])
    errs = compute_depth_errors(gt, pred)
    # |diff| = 1, 0, 2 -> abs_rel = (1/1 + 0 + 2/4) / 3; sq_rel = (1/1 + 0 + 4/4) / 3
    assert errs["abs_rel"] == pytest.approx(0.5)
    assert errs["sq_rel"] == pytest.approx(2.0 / 3.0)
    assert errs["rmse"] == pytest.approx(math.sqrt(5.0 / 3.0))
    assert errs["rmse_log"] == pytest.approx(math.log(2.0) * math.sqrt(2.0 / 3.0))
    # max ratios 2, 1, 2: only the middle pixel is within 1.25**3 = 1.953
    assert (errs["a1"], errs["a2"], errs["a3"]) == pytest.approx((1 / 3, 1 / 3, 1 / 3))


def test_accuracy_thresholds_are_strict_and_symmetric():
    ratios = np.array([1.0, 1.2, 1.5, 1.9, 2.5])
    gt = np.ones(10)
    pred = np.concatenate([ratios, 1.0 / ratios])  # over- and under-estimates count the same
    errs = compute_depth_errors(gt, pred)
    assert (errs["a1"], errs["a2"], errs["a3"]) == pytest.approx((0.4, 0.6, 0.8))
    exact = compute_depth_errors(np.ones(1), np.array([1.25]))
    assert exact["a1"] == 0.0 and exact["a2"] == 1.0


def test_compute_depth_errors_rejects_bad_input():
    with pytest.raises(ValueError, match="same number"):
        compute_depth_errors(np.ones(3), np.ones(2))
    with pytest.raises(ValueError, match="at least one"):
        compute_depth_errors(np.ones(0), np.ones(0))
    with pytest.raises(ValueError, match="positive"):
        compute_depth_errors(np.ones(2), np.array([1.0, 0.0]))


def test_garg_crop_bounds_kitti_size():
    # 0.40810811*375 = 153.04, 0.99189189*375 = 371.96, 0.03594771*1242 = 44.65, 0.96405229*1242 = 1197.35
    assert garg_crop_bounds(375, 1242) == (153, 371, 44, 1197)
    assert garg_crop_bounds(100, 100) == (40, 99, 3, 96)


def test_eigen_mask_combines_range_and_crop():
    gt = np.full((100, 100), 10.0)
    gt[50, 50] = 0.0  # unknown
    gt[60, 60] = 80.0  # not < max_depth
    mask = eigen_mask(gt)
    assert mask.sum() == (99 - 40) * (96 - 3) - 2
    assert not mask[39, 50] and mask[40, 50] and not mask[99, 50]
    assert not mask[70, 2] and mask[70, 3] and not mask[70, 96]
    assert eigen_mask(gt, garg_crop=False).sum() == 100 * 100 - 2


def test_gt_vs_gt_gives_zero_error():
    rng = np.random.default_rng(0)
    gts = [_random_gt(rng) for _ in range(3)]
    result = evaluate_depth(gts, gts, pred_type="depth")
    for name in ("abs_rel", "sq_rel", "rmse", "rmse_log"):
        assert result.metrics[name] == pytest.approx(0.0, abs=1e-6)
    assert (result.metrics["a1"], result.metrics["a2"], result.metrics["a3"]) == (1.0, 1.0, 1.0)
    assert result.ratio_median == pytest.approx(1.0)
    assert result.num_images == 3 and result.per_image.shape == (3, len(DEPTH_METRIC_NAMES))


def test_median_scaling_makes_scaled_prediction_perfect():
    rng = np.random.default_rng(1)
    gts = [_random_gt(rng), _random_gt(rng)]
    preds = [gt * 3.7 for gt in gts]
    scaled = evaluate_depth(preds, gts, pred_type="depth")
    assert scaled.metrics["abs_rel"] == pytest.approx(0.0, abs=1e-6)
    assert scaled.ratios == pytest.approx([1 / 3.7, 1 / 3.7])
    assert scaled.ratio_std == pytest.approx(0.0, abs=1e-12)
    unscaled = evaluate_depth(preds, gts, pred_type="depth", median_scaling=False)
    assert unscaled.metrics["abs_rel"] == pytest.approx(2.7)  # |3.7 gt - gt| / gt
    assert unscaled.ratio_median is None and unscaled.ratios.size == 0


def test_ratio_statistics_like_monodepth2():
    gt = np.full((20, 20), 10.0)
    result = evaluate_depth([gt / 2, gt / 4], [gt, gt], pred_type="depth", garg_crop=False)
    assert result.ratios == pytest.approx([2.0, 4.0])
    assert result.ratio_median == pytest.approx(3.0)
    assert result.ratio_std == pytest.approx(1.0 / 3.0)  # std of [2/3, 4/3]


def test_prediction_is_clipped_to_80m():
    gt = np.full((10, 10), 50.0)
    pred = np.full((10, 10), 200.0)
    result = evaluate_depth([pred], [gt], pred_type="depth", median_scaling=False, garg_crop=False)
    assert result.metrics["abs_rel"] == pytest.approx(30.0 / 50.0)


def test_split_metric_is_mean_of_per_image_metrics():
    small_wrong = (np.full((4, 4), 10.0), np.full((4, 4), 20.0))
    big_right = (np.full((8, 8), 10.0), np.full((8, 8), 10.0))
    result = evaluate_depth(
        [small_wrong[1], big_right[1]],
        [small_wrong[0], big_right[0]],
        pred_type="depth",
        median_scaling=False,
        garg_crop=False,
    )
    # per-image abs_rel 1.0 and 0.0; pooled over pixels it would be 16 / 80 = 0.2
    assert result.metrics["abs_rel"] == pytest.approx(0.5)


def test_garg_crop_ignores_errors_outside_the_crop():
    gt = np.full((100, 100), 10.0)
    pred = gt.copy()
    pred[:40] = 70.0  # above the crop's first row
    cropped = evaluate_depth([pred], [gt], pred_type="depth", median_scaling=False)
    assert cropped.metrics["abs_rel"] == pytest.approx(0.0)
    full = evaluate_depth([pred], [gt], pred_type="depth", median_scaling=False, garg_crop=False)
    assert full.metrics["abs_rel"] == pytest.approx(0.4 * 6.0)


def test_invalid_gt_pixels_are_ignored():
    gt = np.full((10, 10), 10.0)
    gt[0] = 0.0
    gt[1] = 120.0
    pred = np.full((10, 10), 10.0)
    pred[:2] = 1.0  # wrong only where gt is invalid
    result = evaluate_depth([pred], [gt], pred_type="depth", median_scaling=False, garg_crop=False)
    assert result.metrics["abs_rel"] == pytest.approx(0.0)


def test_prediction_is_resized_to_gt_resolution():
    gt = np.full((48, 64), 10.0)
    disp = np.full((1, 1, 12, 16), 0.2)  # 5 m everywhere, with batch and channel dims
    result = evaluate_depth(disp, [gt], median_scaling=False)
    assert result.metrics["abs_rel"] == pytest.approx(0.5)


def test_resize_interpolates_disparity_half_pixel_bilinear():
    # cv2.resize INTER_LINEAR: source x = (x_out + 0.5) * (w_in / w_out) - 0.5, clamped at the border.
    small = np.tile(0.1 + 0.01 * np.arange(8), (4, 1))
    src_x = np.clip((np.arange(16) + 0.5) / 2 - 0.5, 0, 7)
    expected_disp = np.tile(0.1 + 0.01 * src_x, (8, 1))
    result = evaluate_depth([small], [1.0 / expected_disp], median_scaling=False, garg_crop=False)
    assert result.metrics["abs_rel"] == pytest.approx(0.0, abs=1e-6)
    shifted = evaluate_depth(
        [small],
        [1.0 / np.tile(0.1 + 0.01 * np.arange(16) / 2, (8, 1))],
        median_scaling=False,
        garg_crop=False,
    )
    assert shifted.metrics["abs_rel"] > 1e-3  # align_corners-style sampling would not match


def test_pred_types_agree():
    rng = np.random.default_rng(2)
    gt = _random_gt(rng, shape=(30, 50), high=60.0)
    sigmoid = rng.uniform(0.0, 0.3, size=(15, 25))
    disp = sigmoid_to_disp(sigmoid)
    assert disp.min() >= 0.01 and disp.max() <= 10.0
    a = evaluate_depth([sigmoid], [gt], pred_type="sigmoid_disp").metrics
    b = evaluate_depth([torch.from_numpy(disp)], [gt], pred_type="disp").metrics
    c = evaluate_depth([1.0 / disp], [gt], pred_type="depth").metrics
    for name in DEPTH_METRIC_NAMES:
        assert a[name] == pytest.approx(b[name], rel=1e-5)
        assert a[name] == pytest.approx(c[name], rel=1e-5)
    assert a["abs_rel"] > 0.1  # random prediction: the metric is not trivially zero


def test_evaluate_depth_argument_errors():
    gt = np.full((10, 10), 10.0)
    with pytest.raises(ValueError, match="1 predictions but 2"):
        evaluate_depth([gt], [gt, gt], pred_type="depth")
    with pytest.raises(ValueError, match="pred_type"):
        evaluate_depth([gt], [gt], pred_type="inverse")
    with pytest.raises(ValueError, match="no valid pixel"):
        evaluate_depth([gt], [np.zeros((10, 10))], pred_type="depth")
    with pytest.raises(ValueError, match=r"pred_disps\[0\].*\(H, W\)"):
        evaluate_depth([np.ones((2, 3, 10, 10))], [gt])


def test_as_dict_is_flat():
    gt = np.full((10, 10), 10.0)
    d = evaluate_depth([gt], [gt], pred_type="depth", garg_crop=False).as_dict()
    assert set(DEPTH_METRIC_NAMES) <= set(d) and d["num_images"] == 1 and d["ratio_median"] == 1.0


def test_accepts_monodepth2_style_object_array_of_gt():
    # gt_depths.npz["data"] is an object array of (H, W) maps of different sizes
    gts = np.empty(2, dtype=object)
    gts[0], gts[1] = np.full((10, 12), 10.0), np.full((8, 16), 20.0)
    preds = np.full((2, 1, 4, 6), 0.1)  # a batch of scaled disparities (depth 10 m)
    result = evaluate_depth(preds, gts, median_scaling=False, garg_crop=False)
    assert result.per_image[:, 0] == pytest.approx([0.0, 0.5])
