"""KITTI-devkit flow metrics: hand-made cases, resizing, background interpolation, real devkit data."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from flowdepth.data import flow_io
from flowdepth.evaluate import FlowMetrics, interpolate_background, resize_flow


def _flow(u, v) -> np.ndarray:
    return np.stack([np.asarray(u, float), np.asarray(v, float)], axis=-1)


def test_gt_vs_gt_gives_zero_error():
    rng = np.random.default_rng(0)
    gt = rng.normal(0, 20, size=(30, 40, 2))
    valid = rng.random((30, 40)) > 0.5
    metrics = FlowMetrics()
    metrics.update(gt, gt, valid, valid_noc=valid)
    result = metrics.compute()
    assert result["epe"] == 0.0 and result["fl_all"] == 0.0
    assert result["epe_noc"] == 0.0 and result["fl_noc"] == 0.0
    assert result["num_pixels"] == valid.sum()


def test_hand_computed_epe_and_outliers():
    gt = _flow([[3.0, 3.0], [100.0, 0.0]], [[4.0, 4.0], [0.0, 0.0]])
    pred = gt.copy()
    pred[0, 1, 0] += 3.5  # 3.5 px > 3 and 3.5 / 5 = 70 % > 5 %: outlier
    pred[1, 0, 1] += 4.0  # 4 px but only 4 % of |gt| = 100: not an outlier
    pred[1, 1, 0] += 50.0  # invalid pixel: ignored
    valid = np.array([[True, True], [True, False]])
    metrics = FlowMetrics()
    metrics.update(pred, gt, valid)
    result = metrics.compute()
    assert result["epe"] == pytest.approx((0 + 3.5 + 4.0) / 3)
    assert result["fl_all"] == pytest.approx(100 / 3)
    assert result["epe_noc"] is None and result["fl_noc"] is None


def test_outlier_thresholds_are_strict():
    gt = _flow([[10.0, 100.0, 0.0]], [[0.0, 0.0, 0.0]])
    pred = gt + _flow([[3.0, 5.0, 3.0001]], [[0.0, 0.0, 0.0]])
    # 3 px exactly: not > 3; 5 px on |gt| = 100: 5 % exactly, not > 5 %; zero gt with 3.0001 px: outlier
    metrics = FlowMetrics()
    metrics.update(pred, gt, np.ones((1, 3), bool))
    assert metrics.compute()["fl_all"] == pytest.approx(100 / 3)


def test_set_aggregation_weighs_pixels_not_images():
    metrics = FlowMetrics()
    gt_a = np.zeros((1, 1, 2))
    metrics.update(gt_a + 10.0, gt_a, np.ones((1, 1), bool))  # 1 pixel, outlier, EPE 14.14
    gt_b = np.zeros((1, 3, 2))
    metrics.update(gt_b, gt_b, np.ones((1, 3), bool))  # 3 pixels, perfect
    result = metrics.compute()
    assert result["fl_all"] == pytest.approx(25.0)  # per-image mean would be 50 %
    assert result["epe"] == pytest.approx(np.hypot(10, 10) / 4)
    assert [img["fl_all"] for img in metrics.per_image] == [100.0, 0.0]
    assert result["num_images"] == 2


def test_noc_uses_its_own_mask_and_gt():
    gt = _flow(np.full((2, 2), 10.0), np.zeros((2, 2)))
    pred = gt.copy()
    pred[0, 0, 0] += 8.0  # error only at a pixel that is occluded (not in noc)
    valid_occ = np.ones((2, 2), bool)
    valid_noc = valid_occ.copy()
    valid_noc[0, 0] = False
    metrics = FlowMetrics()
    metrics.update(pred, gt, valid_occ, valid_noc=valid_noc)
    result = metrics.compute()
    assert result["epe"] == pytest.approx(2.0) and result["fl_all"] == pytest.approx(25.0)
    assert result["epe_noc"] == 0.0 and result["fl_noc"] == 0.0
    assert result["num_pixels_noc"] == 3

    other_gt = gt.copy()
    other_gt[1, 1, 0] = 0.0  # a separate noc ground truth is honoured
    metrics.reset()
    metrics.update(pred, gt, valid_occ, gt_noc=other_gt, valid_noc=valid_noc)
    assert metrics.compute()["epe_noc"] == pytest.approx(10.0 / 3)


def test_layouts_and_torch_inputs_agree():
    rng = np.random.default_rng(1)
    gt = rng.normal(0, 5, size=(6, 7, 2))
    pred = gt + rng.normal(0, 4, size=gt.shape)
    valid = np.ones((6, 7), bool)
    a, b = FlowMetrics(), FlowMetrics()
    a.update(pred, gt, valid)
    b.update(
        torch.from_numpy(pred).permute(2, 0, 1),
        torch.from_numpy(gt).permute(2, 0, 1),
        torch.from_numpy(valid),
    )
    assert a.compute() == b.compute()
    assert a.compute()["epe"] > 1.0


def test_update_rejects_mismatched_shapes():
    metrics = FlowMetrics()
    with pytest.raises(ValueError, match="resize_flow"):
        metrics.update(np.zeros((4, 5, 2)), np.zeros((8, 10, 2)), np.ones((8, 10), bool))
    with pytest.raises(ValueError, match="valid_occ"):
        metrics.update(np.zeros((4, 5, 2)), np.zeros((4, 5, 2)), np.ones((5, 4), bool))
    with pytest.raises(ValueError, match=r"\(2, H, W\) or \(H, W, 2\)"):
        metrics.update(np.zeros((4, 5, 3)), np.zeros((4, 5, 2)), np.ones((4, 5), bool))


def test_resize_flow_rescales_vectors():
    flow = np.stack([np.full((4, 6), 2.0), np.full((4, 6), 1.0)])  # (2, H, W)
    out = resize_flow(flow, 8, 18)
    assert out.shape == (2, 8, 18)
    assert np.allclose(out[0], 6.0) and np.allclose(out[1], 2.0)
    hw2 = resize_flow(np.moveaxis(flow, 0, -1), 2, 3)
    assert isinstance(hw2, np.ndarray) and hw2.shape == (2, 3, 2)
    assert np.allclose(hw2[..., 0], 1.0) and np.allclose(hw2[..., 1], 0.5)
    batch = resize_flow(torch.from_numpy(flow)[None].float(), 8, 12)
    assert isinstance(batch, torch.Tensor) and batch.shape == (1, 2, 8, 12)
    assert torch.allclose(batch[0, 0], torch.tensor(4.0)) and torch.allclose(
        batch[0, 1], torch.tensor(2.0)
    )


def test_interpolate_background_like_devkit():
    u = np.array(
        [
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],  # no valid pixel: extended up from the row below
            [
                9.0,
                5.0,
                0.0,
                0.0,
                3.0,
                0.0,
            ],  # valid: 5 and 3 (interior gap -> min = 3), 9 is invalid
            [
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
            ],  # no valid pixel between valid rows: the devkit leaves it
            [0.0, 0.0, 7.0, 0.0, 0.0, 0.0],  # a single valid pixel extends over the row
        ]
    )
    valid = np.zeros(u.shape, bool)
    valid[1, [1, 4]] = True
    valid[3, 2] = True
    flow = _flow(u, -u)
    filled = interpolate_background(flow, valid)
    assert filled[1, :, 0].tolist() == [5.0, 5.0, 3.0, 3.0, 3.0, 3.0]
    # min is taken component-wise: v = -u takes -5 in the gap
    assert filled[1, :, 1].tolist() == [-5.0, -5.0, -5.0, -5.0, -3.0, -3.0]
    assert filled[0].tolist() == filled[1].tolist()
    assert filled[2].tolist() == flow[2].tolist()
    assert filled[3, :, 0].tolist() == [7.0] * 6
    assert flow[1, 0, 0] == 9.0  # input untouched


def test_sparse_estimate_is_interpolated_before_scoring():
    gt = _flow(np.full((1, 4), 2.0), np.zeros((1, 4)))
    pred = _flow([[2.0, 0.0, 0.0, 2.0]], np.zeros((1, 4)))
    metrics = FlowMetrics()
    metrics.update(
        pred, gt, np.ones((1, 4), bool), pred_valid=np.array([[True, False, False, True]])
    )
    assert metrics.compute()["epe"] == 0.0
    metrics.reset()
    metrics.update(pred, gt, np.ones((1, 4), bool))
    assert metrics.compute()["epe"] == pytest.approx(1.0)


# The KITTI devkit sample (flow_est.png against flow_gt.png): every estimate pixel is valid.
DEVKIT_SAMPLE_EPE = 12.2007
DEVKIT_SAMPLE_FL_ALL = 20.6879  # percent
DEVKIT_SAMPLE_PIXELS = 111_326


def test_kitti_devkit_sample(shared_data):
    folder = shared_data / "kitti_devkit_sample"
    gt, gt_valid = flow_io.read_kitti_flow(folder / "flow_gt.png")
    est, est_valid = flow_io.read_kitti_flow(folder / "flow_est.png")
    assert gt.shape == est.shape == (375, 1242, 2)
    metrics = FlowMetrics()
    metrics.update(est, gt, gt_valid, pred_valid=est_valid)
    result = metrics.compute()
    print(
        f"\nKITTI devkit sample: EPE {result['epe']:.4f} px, Fl-all {result['fl_all']:.4f} %, {result['num_pixels']} px"
    )
    # The values of the devkit's own evaluation (EPE, and outliers > 3 px and > 5 % of |gt|),
    # recomputed from the PNG bytes with a decoder written apart from flowdepth's.
    assert result["epe"] == pytest.approx(DEVKIT_SAMPLE_EPE, abs=0.01)
    assert result["fl_all"] == pytest.approx(DEVKIT_SAMPLE_FL_ALL, abs=0.01)
    assert result["num_pixels"] == gt_valid.sum() == DEVKIT_SAMPLE_PIXELS
    # perturbing the estimate by more than the thresholds everywhere must make every pixel an outlier
    worse = FlowMetrics()
    worse.update(est + 1000.0, gt, gt_valid)
    assert worse.compute()["fl_all"] == 100.0


def test_flo_ground_truth_against_itself(shared_data):
    gt = flow_io.read_flo(shared_data / "middlebury_rubberwhale" / "flow10.flo")
    valid = flow_io.flo_valid_mask(gt)
    assert 0 < valid.sum() < valid.size  # RubberWhale has unknown pixels
    metrics = FlowMetrics()
    metrics.update(np.where(valid[..., None], gt, 0.0), gt, valid)
    assert metrics.compute()["epe"] == 0.0


def _devkit_interpolate_background(flow: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """A line-by-line port of io_flow.h's FlowImage::interpolateBackground (the oracle)."""
    f, ok = flow.copy(), valid.copy()
    height, width = ok.shape
    for v in range(height):
        count = 0
        for u in range(width):
            if ok[v, u]:
                if count >= 1:
                    u1, u2 = u - count, u - 1
                    if u1 > 0 and u2 < width - 1:
                        ipol = np.minimum(f[v, u1 - 1], f[v, u2 + 1])
                        for uc in range(u1, u2 + 1):
                            f[v, uc] = ipol
                            ok[v, uc] = True
                count = 0
            else:
                count += 1
        for u in range(width):
            if ok[v, u]:
                for u2 in range(u):
                    f[v, u2], ok[v, u2] = f[v, u], True
                break
        for u in range(width - 1, -1, -1):
            if ok[v, u]:
                for u2 in range(u + 1, width):
                    f[v, u2], ok[v, u2] = f[v, u], True
                break
    for u in range(width):
        for v in range(height):
            if ok[v, u]:
                for v2 in range(v):
                    f[v2, u], ok[v2, u] = f[v, u], True
                break
        for v in range(height - 1, -1, -1):
            if ok[v, u]:
                for v2 in range(v + 1, height):
                    f[v2, u], ok[v2, u] = f[v, u], True
                break
    return f


@pytest.mark.parametrize("density", [0.05, 0.3, 0.8])
def test_interpolate_background_matches_devkit_port(density):
    rng = np.random.default_rng(int(density * 100))
    flow = rng.normal(0, 10, size=(23, 31, 2))
    valid = rng.random((23, 31)) < density
    valid[5] = False  # an all-invalid interior row
    assert np.array_equal(
        interpolate_background(flow, valid), _devkit_interpolate_background(flow, valid)
    )
