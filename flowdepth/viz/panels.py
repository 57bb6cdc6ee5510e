"""Figure panels: dual-head mask overlays, KITTI-style flow error maps, labelled tile grids, PNG output."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..arrays import to_hw2
from .colormaps import colorize
from .flow_color import flow_legend, flow_to_color

# The KITTI devkit's log colormap (log_colormap.h): [low, high) of the normalised error
# min(EPE / 3 px, EPE / (5 % of |gt|)) and its colour; below 1 is "correct" (blue shades).
KITTI_LOG_COLORS = (
    (0.0, 0.0625, (49, 54, 149)),
    (0.0625, 0.125, (69, 117, 180)),
    (0.125, 0.25, (116, 173, 209)),
    (0.25, 0.5, (171, 217, 233)),
    (0.5, 1.0, (224, 243, 248)),
    (1.0, 2.0, (254, 224, 144)),
    (2.0, 4.0, (253, 174, 97)),
    (4.0, 8.0, (244, 109, 67)),
    (8.0, 16.0, (215, 48, 39)),
    (16.0, np.inf, (165, 0, 38)),
)

# Head 0 (rigid / static) blue, head 1 (non-rigid / moving) orange, then more for K > 2.
MASK_COLORS = ((40, 110, 255), (255, 140, 0), (30, 200, 60), (220, 30, 200))


def to_uint8_image(image: np.ndarray | torch.Tensor) -> np.ndarray:
    """Any of (H, W), (H, W, 3), (3, H, W) [or (1, 3, H, W)], uint8 or float in [0, 1] -> (H, W, 3) uint8."""
    if isinstance(image, torch.Tensor):
        image = image.detach().cpu().numpy()
    image = np.asarray(image)
    if image.ndim == 4 and image.shape[0] == 1:
        image = image[0]
    if image.ndim == 3 and image.shape[0] in (1, 3) and image.shape[-1] not in (1, 3):
        image = np.moveaxis(image, 0, -1)
    if image.ndim == 3 and image.shape[-1] == 1:
        image = image[..., 0]
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=-1)
    if image.ndim != 3 or image.shape[-1] != 3:
        raise ValueError(f"image must be (H, W), (H, W, 3) or (3, H, W), got shape {image.shape}")
    if image.dtype == np.uint8:
        return image
    if np.issubdtype(image.dtype, np.floating):
        return np.round(np.clip(np.nan_to_num(image), 0.0, 1.0) * 255).astype(np.uint8)
    raise ValueError(f"image must be uint8 or float in [0, 1], got dtype {image.dtype}")


def mask_overlay(
    image: np.ndarray | torch.Tensor,
    masks: np.ndarray | torch.Tensor,
    *,
    alpha: float = 0.6,
    colors: Sequence[tuple[int, int, int]] = MASK_COLORS,
) -> np.ndarray:
    """Tint an image with the dual-head masks.

    Each pixel gets the mask-weighted mean of the head colours, blended in with strength
    ``alpha * min(sum_k masks_k, 1)``: pixels no head claims keep the image.

    Args:
        image: (H, W, 3) uint8 (or what ``to_uint8_image`` accepts).
        masks: (K, H', W') in [0, 1] (a (1, K, H', W') batch too); resized bilinearly to (H, W).

    Returns:
        (H, W, 3) uint8.
    """
    rgb = to_uint8_image(image).astype(np.float64)
    m = (
        masks.detach().cpu().double()
        if isinstance(masks, torch.Tensor)
        else torch.from_numpy(np.asarray(masks, np.float64))
    )
    if m.ndim == 4 and m.shape[0] == 1:
        m = m[0]
    if m.ndim != 3:
        raise ValueError(f"masks must be (K, H, W), got shape {tuple(m.shape)}")
    if m.shape[0] > len(colors):
        raise ValueError(f"{m.shape[0]} masks but only {len(colors)} colors")
    if m.shape[-2:] != rgb.shape[:2]:
        m = F.interpolate(m[None], size=rgb.shape[:2], mode="bilinear", align_corners=False)[0]
    m = np.clip(m.numpy(), 0.0, 1.0)
    palette = np.array(colors[: m.shape[0]], dtype=np.float64)  # (K, 3)
    total = m.sum(axis=0)
    tint = np.einsum("khw,kc->hwc", m, palette) / np.maximum(total, 1e-8)[..., None]
    strength = (alpha * np.minimum(total, 1.0))[..., None]
    return np.round(rgb * (1 - strength) + tint * strength).astype(np.uint8)


def error_map(
    pred_flow: np.ndarray | torch.Tensor,
    gt_flow: np.ndarray | torch.Tensor,
    valid: np.ndarray,
    valid_noc: np.ndarray | None = None,
    *,
    dilate: bool = True,
) -> np.ndarray:
    """The KITTI devkit's flow error image (``FlowImage::errorImage`` with log colours).

    Normalised error ``min(EPE / 3, 20 EPE / |gt|)`` through ``KITTI_LOG_COLORS``: blue below 1
    (not an outlier), yellow to red above. Pixels valid in ``valid`` but not in ``valid_noc``
    (occluded) are darkened by half. With ``dilate`` each valid pixel paints its 3x3
    neighbourhood (later pixels in raster order win, border pixels are skipped), as the devkit
    does so that sparse ground truth is visible. Invalid pixels are black.

    Args:
        pred_flow, gt_flow: (2, H, W) or (H, W, 2); valid, valid_noc: (H, W) bool.

    Returns:
        (H, W, 3) uint8.
    """
    pred, gt = to_hw2(pred_flow), to_hw2(gt_flow)
    if pred.shape != gt.shape:
        raise ValueError(f"pred_flow has shape {pred.shape[:2]} but gt_flow {gt.shape[:2]} (H, W)")
    valid = np.asarray(valid, dtype=bool)
    if valid.shape != gt.shape[:2]:
        raise ValueError(f"valid must have shape {gt.shape[:2]}, got {valid.shape}")
    epe = np.linalg.norm(pred - gt, axis=-1)
    magnitude = np.linalg.norm(gt, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        normalised = np.fmin(epe / 3.0, 20.0 * epe / magnitude)
    colours = np.zeros((*valid.shape, 3), np.float64)
    for low, high, rgb in KITTI_LOG_COLORS:
        colours[(normalised >= low) & (normalised < high)] = rgb
    if valid_noc is not None:
        occluded = ~np.asarray(valid_noc, dtype=bool)
        colours[occluded] *= 0.5
    colours = colours.astype(np.uint8)

    out = np.zeros_like(colours)
    if not dilate:
        out[valid] = colours[valid]
        return out
    source = valid.copy()
    source[[0, -1], :] = False
    source[:, [0, -1]] = False
    height, width = valid.shape
    # Sources in increasing raster order (offset -dy, -dx), so the devkit's "last one wins" holds.
    for dy in (1, 0, -1):
        for dx in (1, 0, -1):
            # out[y, x] <- colours[y - dy, x - dx] where that source pixel is valid
            src = (slice(max(-dy, 0), height - max(dy, 0)), slice(max(-dx, 0), width - max(dx, 0)))
            dst = (slice(max(dy, 0), height - max(-dy, 0)), slice(max(dx, 0), width - max(-dx, 0)))
            hit = source[src]
            out[dst][hit] = colours[src][hit]
    return out


def label_height(size: int) -> int:
    """Height of the label strip above each tile for a ``size`` px font."""
    return size + max(size // 2, 2)


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)  # Pillow's scalable font (FreeType builds)
    except (TypeError, OSError, ImportError):
        return ImageFont.load_default()


def _label_strip(text: str, width: int, size: int) -> np.ndarray:
    """Black ``text`` (Pillow's default font, not antialiased), centred on a white strip of
    ``width`` x ``label_height(size)``; a label wider than the tile gets a smaller font."""
    from PIL import Image, ImageDraw

    height = label_height(size)
    strip = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(strip)
    draw.fontmode = "1"
    font, box = _font(size), None
    while True:
        box = draw.textbbox((0, 0), text, font=font)
        if box[2] - box[0] <= width or size <= 6:
            break
        size -= 1
        font = _font(size)
    left = (width - (box[2] - box[0])) // 2 - box[0]
    top = (height - (box[3] - box[1])) // 2 - box[1]
    draw.text((left, top), text, fill="black", font=font)
    return np.asarray(strip, dtype=np.uint8).copy()


def make_panel(
    images: Sequence[np.ndarray | torch.Tensor],
    labels: Sequence[str] | None = None,
    *,
    columns: int | None = None,
    gap: int = 4,
    label_size: int = 16,
) -> np.ndarray:
    """Lay tiles out side by side (one row by default) or in a grid of ``columns``, on white.

    Tiles of different sizes are centred in cells of the largest tile's size; each label is
    drawn with Pillow's default font, ``label_size`` px, in a strip above its tile.

    Args:
        images: tiles, each (H, W, 3) uint8 (or what ``to_uint8_image`` accepts).
        labels: one string per tile, or None.

    Returns:
        (H', W', 3) uint8.
    """
    tiles = [to_uint8_image(img) for img in images]
    if not tiles:
        raise ValueError("make_panel needs at least one image")
    if labels is not None and len(labels) != len(tiles):
        raise ValueError(f"got {len(labels)} labels for {len(tiles)} images")
    columns = len(tiles) if columns is None else columns
    if columns < 1:
        raise ValueError(f"columns must be >= 1, got {columns}")
    cell_h = max(t.shape[0] for t in tiles)
    cell_w = max(t.shape[1] for t in tiles)
    strip_h = label_height(label_size) if labels is not None else 0
    rows = -(-len(tiles) // columns)
    panel_h = rows * (strip_h + cell_h) + (rows + 1) * gap
    panel_w = columns * cell_w + (columns + 1) * gap
    panel = np.full((panel_h, panel_w, 3), 255, np.uint8)
    for index, tile in enumerate(tiles):
        row, col = divmod(index, columns)
        top = gap + row * (strip_h + cell_h + gap)
        left = gap + col * (cell_w + gap)
        if labels is not None:
            panel[top : top + strip_h, left : left + cell_w] = _label_strip(
                labels[index], cell_w, label_size
            )
        y = top + strip_h + (cell_h - tile.shape[0]) // 2
        x = left + (cell_w - tile.shape[1]) // 2
        panel[y : y + tile.shape[0], x : x + tile.shape[1]] = tile
    return panel


def prediction_panel(
    image: np.ndarray | torch.Tensor,
    disp: np.ndarray | torch.Tensor,
    flow: np.ndarray | torch.Tensor,
    gt_flow: np.ndarray | torch.Tensor | None = None,
    gt_valid: np.ndarray | None = None,
    *,
    masks: np.ndarray | torch.Tensor | None = None,
    columns: int | None = None,
    min_tile_height: int = 256,
    legend: bool = True,
) -> np.ndarray:
    """The paper's figure row: image | disparity | flow [| GT flow | error] [| masks], and with
    ``legend`` the flow colour key and the disparity scale.

    Flow and GT flow share one colour scale (the GT's largest valid magnitude, else the
    flow's) so they compare; the key's rim is that magnitude. Tiles lower than
    ``min_tile_height`` are enlarged by a whole factor (nearest neighbour: the pixels stay
    visible) so a small network input still gives a readable figure.

    Args:
        image: (H, W, 3) / (3, H, W), uint8 or float in [0, 1]; disp: (H, W) disparity
            (any positive scale); flow: (2, H, W) or (H, W, 2) predicted flow at the image size;
        gt_flow, gt_valid: ground truth (valid all True when None); masks: (K, H', W') dual-head masks.

    Returns:
        (H', W', 3) uint8 panel.
    """
    tiles = [to_uint8_image(image), colorize(disp)]
    labels = ["image", "disparity"]
    max_radius = None
    if gt_flow is not None:
        gt = to_hw2(gt_flow)
        gt_valid = np.ones(gt.shape[:2], bool) if gt_valid is None else np.asarray(gt_valid, bool)
        magnitude = np.linalg.norm(gt, axis=-1)[gt_valid]
        max_radius = float(magnitude.max()) if magnitude.size else None
    tiles.append(flow_to_color(flow, max_radius=max_radius))
    labels.append("flow")
    if gt_flow is not None:
        tiles += [
            flow_to_color(gt, max_radius=max_radius, valid=gt_valid),
            error_map(flow, gt, gt_valid),
        ]
        labels += ["GT flow", "error"]
    if masks is not None:
        tiles.append(mask_overlay(image, masks))
        labels.append("masks")
    factor = -(-min_tile_height // tiles[0].shape[0]) if min_tile_height else 1
    tiles = [_enlarge(tile, factor) for tile in tiles]
    if legend:
        height = tiles[0].shape[0]
        radius = max_radius if max_radius else float(np.linalg.norm(to_hw2(flow), axis=-1).max())
        tiles += [flow_legend(height), disparity_scale(height)]
        labels += [f"flow key, rim {radius:.1f} px", "disparity"]
    return make_panel(tiles, labels, columns=columns, label_size=max(12, tiles[0].shape[0] // 16))


def _enlarge(tile: np.ndarray, factor: int) -> np.ndarray:
    return tile if factor <= 1 else np.repeat(np.repeat(tile, factor, axis=0), factor, axis=1)


def disparity_scale(height: int, width: int | None = None) -> np.ndarray:
    """(height, width, 3) uint8 key of the disparity colours: near (large disparity) at the
    top, far at the bottom, as :func:`colorize` maps them, with the two words on it."""
    from PIL import Image, ImageDraw

    width = width or max(height // 3, 24)
    ramp = np.linspace(1.0, 0.0, height)[:, None].repeat(width, axis=1)
    bar = Image.fromarray(colorize(ramp, percentile=None))
    draw = ImageDraw.Draw(bar)
    draw.fontmode = "1"
    font = _font(max(10, width // 4))
    draw.text((width // 2, 2), "near", fill="black", font=font, anchor="mt")
    draw.text((width // 2, height - 2), "far", fill="white", font=font, anchor="mb")
    return np.asarray(bar, dtype=np.uint8).copy()


def save_png(path: str | Path, array: np.ndarray) -> Path:
    """Write an (H, W) or (H, W, C) uint8 / uint16 array as PNG (parent folders created)."""
    from flowdepth.data.png import write_png

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_png(path, np.ascontiguousarray(array))
    return path
