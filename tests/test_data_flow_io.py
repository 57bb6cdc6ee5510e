"""Flow/depth file formats: round trips to the quantisation step, real samples, bad files."""

from __future__ import annotations

import struct

import numpy as np
import pytest
import torch

from flowdepth.data import DataFormatError
from flowdepth.data.flow_io import (
    flo_valid_mask,
    read_flo,
    read_kitti_depth,
    read_kitti_flow,
    write_flo,
    write_kitti_depth,
    write_kitti_flow,
)
from flowdepth.data.images import read_image
from flowdepth.data.png import read_ppm, write_png
from flowdepth_ops import backward_warp


def test_flo_round_trip_is_exact(tmp_path):
    flow = np.random.default_rng(0).normal(0, 20, (7, 11, 2)).astype(np.float32)
    write_flo(tmp_path / "f.flo", flow)
    decoded = read_flo(tmp_path / "f.flo")
    assert decoded.dtype == np.float32 and decoded.shape == (7, 11, 2)
    np.testing.assert_array_equal(decoded, flow)
    assert (tmp_path / "f.flo").stat().st_size == 12 + 7 * 11 * 8


def test_kitti_flow_round_trip_within_quantisation(tmp_path):
    rng = np.random.default_rng(0)
    flow = rng.uniform(-300, 300, (9, 13, 2)).astype(np.float32)
    valid = rng.random((9, 13)) > 0.3
    write_kitti_flow(tmp_path / "f.png", flow, valid)
    decoded, decoded_valid = read_kitti_flow(tmp_path / "f.png")
    assert decoded.dtype == np.float32 and decoded_valid.dtype == bool
    np.testing.assert_array_equal(decoded_valid, valid)
    assert np.abs(decoded - flow)[valid].max() <= 0.5 / 64 + 1e-6
    exact = np.array([[[0.5 / 64 * 0.99 + 3.0, -100.0 + 1 / 64]]])  # float64 in, no float32 drift
    write_kitti_flow(tmp_path / "g.png", exact)
    np.testing.assert_array_equal(
        read_kitti_flow(tmp_path / "g.png")[0], [[[3.0, -100.0 + 1 / 64]]]
    )
    assert np.all(decoded[~valid] == 0)


def test_kitti_depth_round_trip_within_quantisation(tmp_path):
    depth = np.random.default_rng(0).uniform(0.5, 200, (6, 8)).astype(np.float32)
    depth[0, 0] = 0.0
    depth[1, 1] = np.inf
    write_kitti_depth(tmp_path / "d.png", depth)
    decoded = read_kitti_depth(tmp_path / "d.png")
    assert decoded.dtype == np.float32 and decoded.shape == (6, 8)
    good = np.isfinite(depth) & (depth > 0)
    assert np.abs(decoded - depth)[good].max() <= 0.5 / 256 + 1e-5
    assert decoded[0, 0] == 0 and decoded[1, 1] == 0


def _warp_l1(frame1: np.ndarray, frame2: np.ndarray, flow: np.ndarray, valid: np.ndarray):
    """Mean L1 to frame1 over valid pixels of frame2 unwarped and of frame2 warped by flow."""
    to_tensor = lambda a: torch.from_numpy(np.ascontiguousarray(a)).float()  # noqa: E731
    image2 = to_tensor(frame2).permute(2, 0, 1)[None] / 255
    image1 = to_tensor(frame1).permute(2, 0, 1)[None] / 255
    warped = backward_warp(image2, to_tensor(flow).permute(2, 0, 1)[None])
    mask = torch.from_numpy(valid)
    identity = (image2 - image1).abs().mean(1)[0][mask].mean().item()
    after = (warped - image1).abs().mean(1)[0][mask].mean().item()
    return identity, after


def test_real_kitti_flow_pair_decodes_and_warps(shared_data):
    folder = shared_data / "kitti_flow_pair"
    flow, valid = read_kitti_flow(folder / "flow_gt.png")
    assert flow.shape == (375, 1242, 2)
    assert 0.05 < valid.mean() < 0.5  # sparse (~16 % valid)
    magnitude = np.linalg.norm(flow[valid], axis=1)
    assert 0.5 < np.median(magnitude) < 100 and magnitude.max() < 512
    identity, after = _warp_l1(
        read_image(folder / "frame1.png"), read_image(folder / "frame2.png"), flow, valid
    )
    assert after < 0.6 * identity


def test_real_kitti_devkit_sample_decodes(shared_data):
    folder = shared_data / "kitti_devkit_sample"
    gt, gt_valid = read_kitti_flow(folder / "flow_gt.png")
    est, est_valid = read_kitti_flow(folder / "flow_est.png")
    assert gt.shape == est.shape == (375, 1242, 2)
    assert 0.05 < gt_valid.mean() < 0.6 and est_valid.mean() > 0.9
    magnitude = np.linalg.norm(gt[gt_valid], axis=1)
    assert 0.5 < np.median(magnitude) < 100
    epe = np.linalg.norm(gt - est, axis=2)[gt_valid]
    assert np.median(epe) < np.median(magnitude)  # the estimate is a real estimate of this GT


def test_real_middlebury_and_flyingchairs_flo(shared_data):
    rubber = shared_data / "middlebury_rubberwhale"
    flow = read_flo(rubber / "flow10.flo")
    assert flow.shape == (388, 584, 2)
    valid = flo_valid_mask(flow)
    assert 0.5 < valid.mean() < 1.0
    identity, after = _warp_l1(
        read_image(rubber / "frame10.png"), read_image(rubber / "frame11.png"), flow, valid
    )
    assert after < 0.6 * identity
    chairs = shared_data / "flyingchairs"
    flow = read_flo(chairs / "0000000-gt.flo")
    assert flow.shape == (384, 512, 2) and flo_valid_mask(flow).all()
    identity, after = _warp_l1(
        read_ppm(chairs / "0000000-img0.ppm"),
        read_ppm(chairs / "0000000-img1.ppm"),
        flow,
        np.ones(flow.shape[:2], bool),
    )
    assert after < 0.6 * identity


# ----------------------------------------------------------------------------- bad files


def test_flo_bad_magic_and_size(tmp_path):
    (tmp_path / "magic.flo").write_bytes(struct.pack("<fii", 1.0, 1, 1) + bytes(8))
    with pytest.raises(DataFormatError, match=r"magic\.flo: bad \.flo magic"):
        read_flo(tmp_path / "magic.flo")
    (tmp_path / "size.flo").write_bytes(struct.pack("<fii", 202021.25, 4, 4) + bytes(8))
    with pytest.raises(DataFormatError, match=r"size\.flo: wrong \.flo length"):
        read_flo(tmp_path / "size.flo")
    (tmp_path / "short.flo").write_bytes(b"PIEH")
    with pytest.raises(DataFormatError, match="truncated"):
        read_flo(tmp_path / "short.flo")
    with pytest.raises(FileNotFoundError, match="missing.flo"):
        read_flo(tmp_path / "missing.flo")


def test_8bit_png_where_16bit_flow_or_depth_is_expected(tmp_path):
    write_png(tmp_path / "rgb8.png", np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(DataFormatError, match=r"rgb8\.png: KITTI flow PNG must be 16-bit"):
        read_kitti_flow(tmp_path / "rgb8.png")
    write_png(tmp_path / "gray16.png", np.zeros((4, 4), np.uint16))
    with pytest.raises(DataFormatError, match="16-bit 3-channel"):
        read_kitti_flow(tmp_path / "gray16.png")
    write_png(tmp_path / "gray8.png", np.zeros((4, 4), np.uint8))
    with pytest.raises(DataFormatError, match=r"gray8\.png: KITTI depth PNG must be 16-bit"):
        read_kitti_depth(tmp_path / "gray8.png")
