"""Colormaps without matplotlib: magma (depth / disparity) and a blue-white-red diverging map.

magma is matplotlib's own 256-entry table, byte for byte, so figures compare with monodepth2's;
coolwarm is a short table of control points interpolated linearly to a 256-entry LUT.
"""

from __future__ import annotations

import numpy as np
import torch

from ..arrays import to_numpy_2d

# matplotlib's magma (van der Walt & Smith, CC0) as 256 RGB byte triples, exactly what
# ``matplotlib.colormaps["magma"](np.arange(256), bytes=True)`` gives.
_MAGMA_HEX = (
    "00000300000400000601000701010901010b02020d02020f03031104031304041505041706051907051b08061d09071f"
    "0a07220b08240c09260d0a280e0a2a0f0b2c100c2f110c31120d33140d35150e38160e3a170f3c180f3f1a10411b1044"
    "1c10461e10491f114b20114d2211502311522511552611572811592a115c2b115e2d10602f1062301065321067341068"
    "350f6a370f6c390f6e3b0f6f3c0f713e0f72400f73420f74430f75450f76470f774810784a10794b10794d117a4f117b"
    "50127b52127c53137c55137d57147d58157e5a157e5b167e5d177e5e177f60187f61187f63197f651a80661a80681b80"
    "691c806b1c806c1d806e1e816f1e81711f81731f817420817621817721817922817a22817c23817e24817f2481812581"
    "8225818426818526818727818928818a28818c29808d29808f2a80912a80922b80942b80952c80972c7f992d7f9a2d7f"
    "9c2e7f9e2e7e9f2f7ea12f7ea3307ea4307da6317da7317da9327cab337cac337bae347bb0347bb1357ab3357ab53679"
    "b63679b83778b93778bb3877bd3977be3976c03a75c23a75c33b74c53c74c63c73c83d72ca3e72cb3e71cd3f70ce4070"
    "d0416fd1426ed3426dd4436dd6446cd7456bd9466ada4769dc4869dd4968de4a67e04b66e14c66e24d65e44e64e55063"
    "e65162e75262e85461ea5560eb5660ec585fed595fee5b5eee5d5def5e5df0605df1615cf2635cf3655cf3675bf4685b"
    "f56a5bf56c5bf66e5bf6705bf7715bf7735cf8755cf8775cf9795cf97b5df97d5dfa7f5efa805efa825ffb8460fb8660"
    "fb8861fb8a62fc8c63fc8e63fc9064fc9265fc9366fd9567fd9768fd9969fd9b6afd9d6bfd9f6cfda16efda26ffda470"
    "fea671fea873feaa74feac75feae76feaf78feb179feb37bfeb57cfeb77dfeb97ffebb80febc82febe83fec085fec286"
    "fec488fec689fec78bfec98dfecb8efdcd90fdcf92fdd193fdd295fdd497fdd698fdd89afdda9cfddc9dfddd9ffddfa1"
    "fde1a3fce3a5fce5a6fce6a8fce8aafceaacfcecaefceeb0fcf0b1fcf1b3fcf3b5fcf5b7fbf7b9fbf9bbfbfabdfbfcbf"
)
_MAGMA_LUT = np.frombuffer(bytes.fromhex(_MAGMA_HEX), dtype=np.uint8).reshape(256, 3).copy()

# Moreland's "cool to warm" diverging map: blue (negative) - light grey (zero) - red (positive).
_COOLWARM_POINTS = np.array(
    [
        (0.0, 59, 76, 192),
        (0.125, 98, 130, 234),
        (0.25, 141, 176, 254),
        (0.375, 184, 208, 249),
        (0.5, 221, 221, 221),
        (0.625, 245, 196, 173),
        (0.75, 244, 154, 123),
        (0.875, 222, 96, 77),
        (1.0, 180, 4, 38),
    ],
    dtype=np.float64,
)
_COOLWARM_POINTS[:, 1:] /= 255.0


def _lut_from_points(points: np.ndarray, size: int = 256) -> np.ndarray:
    positions = np.linspace(0.0, 1.0, size)
    channels = [np.interp(positions, points[:, 0], points[:, c]) for c in (1, 2, 3)]
    return np.round(np.stack(channels, axis=1) * 255).astype(np.uint8)


COLORMAPS: dict[str, np.ndarray] = {
    "magma": _MAGMA_LUT,
    "coolwarm": _lut_from_points(_COOLWARM_POINTS),
    "gray": np.repeat(np.arange(256, dtype=np.uint8)[:, None], 3, axis=1),
}


def get_lut(name: str) -> np.ndarray:
    """(256, 3) uint8 lookup table of a colormap (``magma``, ``coolwarm``, ``gray``)."""
    try:
        return COLORMAPS[name]
    except KeyError:
        raise ValueError(f"unknown colormap {name!r}; choose from {sorted(COLORMAPS)}") from None


def apply_lut(
    normalised: np.ndarray, lut: np.ndarray, invalid: np.ndarray | None = None
) -> np.ndarray:
    """(H, W) values in [0, 1] (clipped) -> (H, W, 3) uint8 via a (256, 3) LUT; invalid -> black."""
    index = np.round(np.clip(np.nan_to_num(normalised, nan=0.0), 0.0, 1.0) * 255).astype(np.int64)
    image = lut[index]
    if invalid is not None:
        image[invalid] = 0
    return image


def colorize(
    values: np.ndarray | torch.Tensor,
    cmap: str = "magma",
    percentile: float | None = 95,
    vmin: float | None = None,
    vmax: float | None = None,
    *,
    valid: np.ndarray | None = None,
) -> np.ndarray:
    """Map a scalar field (e.g. disparity) to colours.

    The range is ``[vmin, vmax]``; an unset ``vmax`` is the ``percentile``-th percentile of the
    finite values (95 as in monodepth2's figures: a few near pixels do not wash out the rest;
    ``None`` means the maximum), an unset ``vmin`` is their minimum. Values outside are clipped.

    Args:
        values: (H, W) (singleton dims allowed), numpy or torch. Show disparity (1 / depth), not
            depth, for the usual "near is bright" look.
        cmap: ``magma``, ``coolwarm`` or ``gray``.
        valid: optional (H, W) bool; False pixels (and NaN / inf) are black and not used for
            the range.

    Returns:
        (H, W, 3) uint8 RGB.
    """
    data = to_numpy_2d(values)
    lut = get_lut(cmap)
    invalid = ~np.isfinite(data)
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != data.shape:
            raise ValueError(f"valid must have shape {data.shape}, got {valid.shape}")
        invalid |= ~valid
    known = data[~invalid]
    if known.size == 0:
        return np.zeros((*data.shape, 3), np.uint8)
    lo = float(known.min()) if vmin is None else float(vmin)
    if vmax is not None:
        hi = float(vmax)
    elif percentile is None:
        hi = float(known.max())
    else:
        hi = float(np.percentile(known, percentile))
    span = hi - lo if hi > lo else 1.0
    return apply_lut((data - lo) / span, lut, invalid)


def colorize_signed(
    values: np.ndarray | torch.Tensor,
    limit: float | None = None,
    *,
    percentile: float = 95,
    cmap: str = "coolwarm",
) -> np.ndarray:
    """Diverging colours for signed values (e.g. a signed depth error): 0 is the map's centre.

    The range is ``[-limit, limit]``, by default the ``percentile``-th percentile of ``|values|``.
    Returns (H, W, 3) uint8; NaN / inf are black.
    """
    data = to_numpy_2d(values)
    invalid = ~np.isfinite(data)
    known = np.abs(data[~invalid])
    if limit is None:
        limit = float(np.percentile(known, percentile)) if known.size else 1.0
    limit = limit if limit > 0 else 1.0
    return apply_lut((data / limit + 1.0) / 2.0, get_lut(cmap), invalid)
