"""Folder / file-level flow evaluation (KITTI 2015 layout, .flo, .npy)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from flowdepth.data import flow_io
from flowdepth.evaluate import FlowMetrics
from flowdepth.evaluate.flow_files import evaluate_flow_files, evaluate_kitti_flow_folder


def _kitti_tree(tmp_path, rng, count=2, shape=(12, 20)):
    truth = []
    for index in range(count):
        gt = np.round(rng.normal(0, 8, size=(*shape, 2)) * 64) / 64  # exactly representable in PNG
        valid_occ = rng.random(shape) < 0.6
        valid_noc = valid_occ & (rng.random(shape) < 0.7)
        pred = gt + rng.normal(0, 3, size=gt.shape)
        stem = f"{index:06d}_10"
        flow_io.write_kitti_flow(tmp_path / "gt" / "flow_occ" / f"{stem}.png", gt, valid_occ)
        flow_io.write_kitti_flow(tmp_path / "gt" / "flow_noc" / f"{stem}.png", gt, valid_noc)
        truth.append((stem, pred, gt, valid_occ, valid_noc))
    return truth


def test_kitti_folder_matches_direct_accumulation(tmp_path):
    rng = np.random.default_rng(0)
    truth = _kitti_tree(tmp_path, rng)
    expected = FlowMetrics()
    for index, (stem, pred, gt, valid_occ, valid_noc) in enumerate(truth):
        pred = pred.astype(np.float32)
        if index == 0:
            flow_io.write_flo(tmp_path / "pred" / f"{stem}.flo", pred)
        else:
            (tmp_path / "pred").mkdir(exist_ok=True)
            np.save(
                tmp_path / "pred" / f"{stem}.npy", np.moveaxis(pred, -1, 0)
            )  # (2, H, W) works too
        expected.update(pred, gt, valid_occ, valid_noc=valid_noc)
    result = evaluate_kitti_flow_folder(tmp_path / "pred", tmp_path / "gt")
    want = expected.compute()
    for key in ("epe", "epe_noc", "fl_all", "fl_noc"):
        assert result[key] == pytest.approx(want[key], rel=1e-5)
    assert result["num_images"] == 2 and result["epe"] > 1.0 and 0 < result["fl_noc"] < 100


def test_kitti_folder_reports_missing_predictions(tmp_path):
    _kitti_tree(tmp_path, np.random.default_rng(1))
    (tmp_path / "pred").mkdir()
    with pytest.raises(FileNotFoundError, match="2 predictions missing.*000000_10, 000001_10"):
        evaluate_kitti_flow_folder(tmp_path / "pred", tmp_path / "gt")
    with pytest.raises(FileNotFoundError, match="no ground truth"):
        evaluate_kitti_flow_folder(tmp_path / "pred", tmp_path)


def test_devkit_sample_through_the_folder_evaluator(shared_data, tmp_path):
    sample = shared_data / "kitti_devkit_sample"
    (tmp_path / "training" / "flow_occ").mkdir(parents=True)
    (tmp_path / "pred").mkdir()
    shutil.copy(sample / "flow_gt.png", tmp_path / "training" / "flow_occ" / "000000_10.png")
    shutil.copy(sample / "flow_est.png", tmp_path / "pred" / "000000_10.png")
    result = evaluate_kitti_flow_folder(tmp_path / "pred", tmp_path / "training")
    direct = evaluate_flow_files([(sample / "flow_est.png", sample / "flow_gt.png")]).compute()
    assert result == direct
    # the devkit's values for this sample (see test_evaluate_flow.test_kitti_devkit_sample)
    assert result["epe"] == pytest.approx(12.2007, abs=0.01)
    assert result["fl_all"] == pytest.approx(20.6879, abs=0.01)
    assert result["num_pixels"] == 111_326 and result["epe_noc"] is None


def test_flo_pairs(shared_data):
    chairs = shared_data / "flyingchairs"
    gt_path = chairs / "0000000-gt.flo"
    result = evaluate_flow_files(
        [(gt_path, gt_path), (chairs / "0000001-gt.flo", gt_path)]
    ).compute()
    gt0 = flow_io.read_flo(gt_path)
    gt1 = flow_io.read_flo(chairs / "0000001-gt.flo")
    expected_epe = np.linalg.norm(gt1 - gt0, axis=-1).mean() / 2  # the first pair is perfect
    assert (
        result["epe"] == pytest.approx(expected_epe, rel=1e-5)
        and result["num_pixels"] == 2 * gt0[..., 0].size
    )
