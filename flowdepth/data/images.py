"""Reading frames as ``(H, W, 3)`` uint8 RGB, whatever the file format.

JPEG (monodepth2's KITTI preparation writes ``.jpg`` frames) and PNGs of up to 8 bits per
sample are decoded by Pillow; 16-bit PNGs go through :mod:`flowdepth.data.png`, which keeps
all 16 bits (Pillow would cut 16-bit RGB to 8 bits on its own terms), and PPM/PGM through
:mod:`flowdepth.data.ppm`. A file that does not decode raises :class:`DataFormatError` naming it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import DataFormatError, require_file
from .png import PNG_SIGNATURE, decode_png, to_rgb8
from .ppm import decode_ppm

JPEG_SUFFIXES = (".jpg", ".jpeg")
PPM_SUFFIXES = (".ppm", ".pgm", ".pnm")
#: what a KITTI-raw ``image_0{2,3}/data`` folder may hold, in the order auto-detection tries
FRAME_EXTENSIONS = (".png", ".jpg", ".jpeg")
IMAGE_SUFFIXES = (".png", *JPEG_SUFFIXES, *PPM_SUFFIXES)
_PNG_BIT_DEPTH_OFFSET = 24  # signature (8) + IHDR length and type (8) + width, height (8)


def read_image(path: str | Path) -> np.ndarray:
    """Read a ``.png``, ``.jpg``/``.jpeg`` or ``.ppm``/``.pgm``/``.pnm`` image as ``(H, W, 3)``
    uint8 RGB (alpha dropped, gray repeated, 16-bit samples rounded to 8 bits)."""
    path = require_file(path)
    suffix = path.suffix.lower()
    if suffix in PPM_SUFFIXES:
        return to_rgb8(decode_ppm(path.read_bytes(), path))
    if suffix == ".png":
        data = path.read_bytes()
        if _png_bit_depth(data) == 16:
            return to_rgb8(decode_png(data, path))
        return _read_with_pillow(path)
    if suffix in JPEG_SUFFIXES:
        return _read_with_pillow(path)
    raise DataFormatError(
        path, f"unknown image extension {suffix!r} (expected one of {', '.join(IMAGE_SUFFIXES)})"
    )


def find_frame(stem: Path) -> Path | None:
    """The file ``stem`` + the first of ``FRAME_EXTENSIONS`` that exists, or None."""
    for extension in FRAME_EXTENSIONS:
        path = stem.with_name(stem.name + extension)
        if path.is_file():
            return path
    return None


def _png_bit_depth(data: bytes) -> int | None:
    """The IHDR bit depth of PNG bytes, or None when they do not start like a PNG."""
    if not data.startswith(PNG_SIGNATURE) or len(data) <= _PNG_BIT_DEPTH_OFFSET:
        return None
    return data[_PNG_BIT_DEPTH_OFFSET]


def _read_with_pillow(path: Path) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            return np.asarray(image.convert("RGB"), dtype=np.uint8).copy()
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as error:
        raise DataFormatError(path, f"cannot decode the image ({error})") from error
