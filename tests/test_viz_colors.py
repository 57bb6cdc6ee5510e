"""Flow colour wheel (Middlebury/Baker coding) and the magma / diverging colormaps."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from flowdepth.viz import (
    colorize,
    colorize_signed,
    flow_legend,
    flow_to_color,
    get_lut,
    make_colorwheel,
)


def _single(u: float, v: float, max_radius: float | None = 1.0) -> list[int]:
    return flow_to_color(np.array([[[u, v]]]), max_radius=max_radius)[0, 0].tolist()


def test_colorwheel_has_55_baker_colours():
    wheel = make_colorwheel()
    assert wheel.shape == (55, 3)
    assert wheel[0].tolist() == [255, 0, 0]  # red
    assert wheel[15].tolist() == [255, 255, 0]  # yellow starts YG
    assert wheel[21].tolist() == [0, 255, 0]  # green starts GC
    assert wheel[25].tolist() == [0, 255, 255]  # cyan starts CB
    assert wheel[36].tolist() == [0, 0, 255]  # blue starts BM
    assert wheel[49].tolist() == [255, 0, 255]  # magenta starts MR
    assert wheel[54].tolist() == [255, 0, 43]  # 255 - floor(255 * 5 / 6)


def test_zero_flow_is_white():
    assert _single(0.0, 0.0) == [255, 255, 255]
    assert flow_to_color(np.zeros((2, 3, 4))).tolist() == np.full((3, 4, 3), 255).tolist()
    assert flow_legend(31)[15, 15].tolist() == [255, 255, 255]


def test_directions_follow_the_wheel():
    # angle = atan2(-v, -u) / pi, wheel position (angle + 1) / 2 * 54
    # +u (right): -v is -0.0, atan2(-0.0, -1) = -pi, position 0: pure red, as in Middlebury's C code
    assert _single(1.0, 0.0) == [255, 0, 0]
    assert _single(1.0, -1e-9) == [255, 0, 43]  # pointing a hair up: position 54, the last colour
    assert _single(-1.0, 0.0) == [0, 209, 255]  # -u (left): position 27, cyan
    assert _single(0.0, 1.0) == [255, 229, 0]  # +v (down): position 13.5, orange-yellow
    assert _single(0.0, -1.0) == [88, 0, 255]  # -v (up): position 40.5, blue-violet


def test_saturation_grows_with_radius_and_out_of_range_darkens():
    assert _single(0.0, 0.5) == [255, 242, 127]  # 1 - 0.5 * (1 - wheel colour (255, 229.5, 0))
    assert _single(0.0, 2.0) == [191, 172, 0]  # radius > 1: wheel colour * 0.75
    # default max_radius: the longest vector is fully saturated, not darkened
    flow = np.array([[[0.0, 0.0], [3.0, 0.0], [6.0, 0.0]]])
    assert flow_to_color(flow)[0, 2].tolist() == [255, 0, 0]


def test_unknown_flow_is_black():
    flow = np.array([[[np.nan, 0.0], [2e9, 0.0], [1.0, np.inf], [1.0, 0.0], [0.5, 0.0]]])
    valid = np.array([[True, True, True, False, True]])
    image = flow_to_color(flow, valid=valid)
    assert image[0, :4].tolist() == [[0, 0, 0]] * 4
    assert image[0, 4].tolist() == [255, 0, 0]  # the only known vector sets max_radius


def test_layouts_dtype_and_shape():
    rng = np.random.default_rng(0)
    hw2 = rng.normal(size=(5, 7, 2))
    out = flow_to_color(hw2)
    assert out.dtype == np.uint8 and out.shape == (5, 7, 3)
    assert np.array_equal(out, flow_to_color(np.moveaxis(hw2, -1, 0)))
    assert np.array_equal(out, flow_to_color(torch.from_numpy(hw2).permute(2, 0, 1).float()))
    with pytest.raises(ValueError, match=r"\(2, H, W\) or \(H, W, 2\)"):
        flow_to_color(np.zeros((3, 4, 5)))


def test_magma_lut_is_matplotlibs_and_rises_in_luminance():
    """The table is matplotlib's magma as bytes (what monodepth2's ``(to_rgba * 255).astype
    (np.uint8)`` figures show); its luminance rises, up to the bytes' truncation."""
    lut = get_lut("magma")
    assert lut.shape == (256, 3) and lut.dtype == np.uint8
    assert lut[0].tolist() == [0, 0, 3]
    assert lut[128].tolist() == [182, 54, 121]
    assert lut[255].tolist() == [251, 252, 191]
    luminance = lut.astype(float) @ [0.299, 0.587, 0.114]
    assert np.all(np.diff(luminance) > -0.5)
    with pytest.raises(ValueError, match="unknown colormap"):
        get_lut("jet")


def test_magma_lut_equals_matplotlib_byte_for_byte():
    colormaps = pytest.importorskip("matplotlib").colormaps
    expected = colormaps["magma"](np.arange(256), bytes=True)[:, :3]
    np.testing.assert_array_equal(get_lut("magma"), expected)


def test_colorize_percentile_scaling():
    values = np.arange(100, dtype=float).reshape(10, 10)
    image = colorize(values)
    lut = get_lut("magma")
    assert image.dtype == np.uint8 and image.shape == (10, 10, 3)
    assert image[0, 0].tolist() == lut[0].tolist()
    p95 = np.percentile(values, 95)
    above = values.ravel() >= p95
    assert np.all(image.reshape(-1, 3)[above] == lut[255])  # clipped at the 95th percentile
    assert not np.all(image.reshape(-1, 3)[~above] == lut[255])
    full = colorize(values, percentile=None)
    assert full[9, 8].tolist() != lut[255].tolist() and full[9, 9].tolist() == lut[255].tolist()


def test_colorize_explicit_range_invalid_and_constant():
    values = np.array([[0.0, 5.0, 10.0, np.nan]])
    image = colorize(values, vmin=0.0, vmax=10.0, valid=np.array([[True, True, False, True]]))
    lut = get_lut("magma")
    assert image[0, 0].tolist() == lut[0].tolist()
    assert image[0, 1].tolist() == lut[128].tolist()  # round(0.5 * 255) = 128
    assert image[0, 2].tolist() == [0, 0, 0] and image[0, 3].tolist() == [0, 0, 0]
    assert colorize(np.full((3, 3), 7.0)).shape == (3, 3, 3)
    assert colorize(torch.ones(1, 1, 4, 4), cmap="gray")[0, 0].tolist() == [0, 0, 0]


def test_colorize_signed_centres_zero():
    values = np.array([[-2.0, 0.0, 2.0]])
    image = colorize_signed(values, limit=2.0)
    lut = get_lut("coolwarm")
    assert image[0, 0].tolist() == lut[0].tolist()  # blue
    assert image[0, 2].tolist() == lut[255].tolist()  # red
    assert image[0, 1].tolist() == lut[128].tolist()  # light grey centre
    assert image[0, 0, 2] > image[0, 0, 0] and image[0, 2, 0] > image[0, 2, 2]
