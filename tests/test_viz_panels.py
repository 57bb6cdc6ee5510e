"""Panels, mask overlays, KITTI-style error maps, PNG output and the (optional) bubble chart."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

from flowdepth.data import png
from flowdepth.viz import (
    bubble_chart,
    error_map,
    flow_legend,
    make_panel,
    mask_overlay,
    prediction_panel,
    save_png,
    to_uint8_image,
)
from flowdepth.viz.panels import KITTI_LOG_COLORS, disparity_scale, label_height

BLUE_BEST = list(KITTI_LOG_COLORS[0][2])
RED_WORST = list(KITTI_LOG_COLORS[-1][2])


def _tile(value: int, h: int = 10, w: int = 20) -> np.ndarray:
    return np.full((h, w, 3), value, np.uint8)


def test_make_panel_side_by_side_layout():
    tiles = [_tile(10), _tile(20), _tile(30)]
    panel = make_panel(tiles, gap=4)
    assert panel.shape == (10 + 2 * 4, 3 * 20 + 4 * 4, 3) and panel.dtype == np.uint8
    assert (
        np.all(panel[4:14, 4:24] == 10)
        and np.all(panel[4:14, 28:48] == 20)
        and np.all(panel[4:14, 52:72] == 30)
    )
    assert np.all(panel[:4] == 255) and np.all(panel[:, 24:28] == 255)  # white gaps


def test_make_panel_grid_labels_and_mixed_sizes():
    tiles = [_tile(0), _tile(0, 6, 10), np.zeros((10, 20), np.uint8)]  # the last one is grayscale
    panel = make_panel(tiles, labels=["image", "depth", "flow"], columns=2, gap=2, label_size=10)
    strip = label_height(10)  # font size + padding
    assert panel.shape == (2 * (strip + 10) + 3 * 2, 2 * 20 + 3 * 2, 3)
    label_area = panel[2 : 2 + strip, 2:22]
    assert (label_area == 0).any() and (label_area == 255).any()  # black text on white
    # the small tile is centred in its 10x20 cell: rows 2..8, cols 5..15 of the cell
    cell = panel[2 + strip : 2 + strip + 10, 24:44]
    assert np.all(cell[2:8, 5:15] == 0) and np.all(cell[0:2] == 255) and np.all(cell[:, :5] == 255)
    with pytest.raises(ValueError, match="2 labels for 3 images"):
        make_panel(tiles, labels=["a", "b"])
    with pytest.raises(ValueError, match="at least one"):
        make_panel([])


def test_to_uint8_image_accepts_float_chw_and_torch():
    chw = torch.full((3, 4, 5), 0.5)
    out = to_uint8_image(chw)
    assert out.shape == (4, 5, 3) and out.dtype == np.uint8 and np.all(out == 128)
    assert to_uint8_image(np.ones((1, 3, 4, 5))).shape == (4, 5, 3)
    with pytest.raises(ValueError, match="uint8 or float"):
        to_uint8_image(np.ones((4, 5, 3), np.int32))


def test_mask_overlay_tints_by_head():
    image = np.full((4, 6, 3), 100, np.uint8)
    masks = np.zeros((2, 4, 6))
    masks[0, :, :3] = 1.0  # head 0 (rigid) on the left half
    out = mask_overlay(image, masks, alpha=0.5, colors=[(0, 0, 200), (200, 0, 0)])
    assert out.shape == (4, 6, 3) and out.dtype == np.uint8
    assert out[0, 0].tolist() == [50, 50, 150]  # 0.5 * 100 + 0.5 * (0, 0, 200)
    assert out[0, 5].tolist() == [100, 100, 100]  # no head claims it: image unchanged
    low_res = torch.ones(1, 2, 2, 3) * torch.tensor([0.0, 1.0]).view(
        1, 2, 1, 1
    )  # head 1 everywhere
    resized = mask_overlay(image, low_res, alpha=0.5, colors=[(0, 0, 200), (200, 0, 0)])
    assert np.all(resized == np.array([150, 50, 50], np.uint8))


def test_error_map_colours_like_the_devkit():
    gt = np.zeros((5, 5, 2))
    gt[..., 0] = 10.0
    valid = np.zeros((5, 5), bool)
    valid[2, 2] = True
    perfect = error_map(gt, gt, valid)
    assert np.all(perfect[1:4, 1:4] == BLUE_BEST)  # each valid pixel paints its 3x3 block
    assert np.all(perfect[0] == 0) and np.all(perfect[:, 4] == 0)  # invalid: black

    wrong = gt.copy()
    wrong[2, 2, 0] += 100.0
    assert error_map(wrong, gt, valid, dilate=False)[2, 2].tolist() == RED_WORST
    assert error_map(wrong, gt, valid, dilate=False)[2, 1].tolist() == [0, 0, 0]
    occluded = error_map(wrong, gt, valid, valid_noc=np.zeros((5, 5), bool), dilate=False)
    assert occluded[2, 2].tolist() == [v // 2 for v in RED_WORST]


def test_error_map_normalised_error_bins():
    # n = min(EPE / 3, 20 EPE / |gt|) = EPE / 5 here (|gt| = 100)
    gt = np.zeros((1, 4, 2))
    gt[..., 0] = 100.0
    pred = gt.copy()
    pred[0, :, 1] = [0.1, 4.0, 6.0, 40.0]  # n = 0.02, 0.8, 1.2, 8 -> bins 0, 4, 5, 8
    out = error_map(pred, gt, np.ones((1, 4), bool), dilate=False)
    expected = [list(KITTI_LOG_COLORS[i][2]) for i in (0, 4, 5, 8)]
    assert out[0].tolist() == expected


def test_prediction_panel_has_all_tiles():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, size=(16, 24, 3), dtype=np.uint8)
    flow = rng.normal(size=(2, 16, 24))
    panel = prediction_panel(
        image, rng.uniform(0.1, 1, (16, 24)), flow, gt_flow=flow, masks=rng.random((2, 4, 6))
    )
    gap = 4
    # default: tiles enlarged 16x to >= 256 px, then the flow key and the disparity scale
    assert panel.shape[0] > 256 and panel.shape[1] > 6 * 24 * 16 + 256
    bare = {"min_tile_height": 0, "legend": False}
    panel = prediction_panel(
        image,
        rng.uniform(0.1, 1, (16, 24)),
        flow,
        gt_flow=flow,
        masks=rng.random((2, 4, 6)),
        **bare,
    )
    assert panel.shape[1] == 6 * 24 + 7 * gap  # image | disparity | flow | GT flow | error | masks
    short = prediction_panel(image, rng.uniform(0.1, 1, (16, 24)), flow, **bare)
    assert short.shape[1] == 3 * 24 + 4 * gap


def test_prediction_panel_enlarges_small_tiles_and_adds_the_keys():
    """A 64 px network input becomes a >= 256 px figure whose pixels are the input's, enlarged
    by 4; the flow key and the disparity scale follow at the tiles' height, labelled."""
    rng = np.random.default_rng(1)
    image = rng.integers(0, 255, size=(64, 96, 3), dtype=np.uint8)
    flow = rng.normal(size=(2, 64, 96)) * 3
    panel = prediction_panel(image, rng.uniform(0.1, 1, (64, 96)), flow)
    strip = label_height(max(12, 256 // 16))
    gap = 4
    tile = panel[gap + strip : gap + strip + 256, gap : gap + 384]
    np.testing.assert_array_equal(tile, np.repeat(np.repeat(image, 4, axis=0), 4, axis=1))
    key = panel[gap + strip : gap + strip + 256]
    # cells are as wide as the widest tile (384): the key (256 wide) is centred in cell 3
    left = 3 * (384 + gap) + gap + 64
    wheel = key[:, left : left + 256]
    np.testing.assert_array_equal(wheel, flow_legend(256))
    labels = panel[gap : gap + strip]
    assert (labels == 0).any()  # black label text
    scale = disparity_scale(256)
    assert scale.shape == (256, 85, 3)
    top, bottom = scale[40:50].mean(), scale[200:210].mean()
    assert top > bottom  # near (bright magma) at the top, far (dark) at the bottom


def test_save_png_round_trip(tmp_path):
    array = np.random.default_rng(0).integers(0, 255, size=(7, 9, 3), dtype=np.uint8)
    path = save_png(tmp_path / "nested" / "panel.png", array)
    assert path.is_file()
    assert np.array_equal(png.read_png(path), array)


ROWS = [
    {"model": "I", "epe_noc": 4.1, "abs_rel": 0.125, "params": 19_970_000},
    {"model": "VI", "epe_noc": 3.2, "abs_rel": 0.115, "params": 19_550_000},
]


def test_bubble_chart_without_matplotlib_says_how_to_install(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # makes `import matplotlib` fail
    with pytest.raises(ImportError, match=r"pip install flowdepth\[viz\]"):
        bubble_chart(ROWS, tmp_path / "chart.png")
    assert not (tmp_path / "chart.png").exists()


def test_bubble_chart_rejects_rows_without_coordinates(tmp_path):
    with pytest.raises(ValueError, match="nothing to plot"):
        bubble_chart([{"model": "I"}], tmp_path / "chart.png")


def test_bubble_chart_writes_png(tmp_path):
    pytest.importorskip("matplotlib")
    path = bubble_chart(ROWS, tmp_path / "chart.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
