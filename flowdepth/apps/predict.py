"""``flowdepth predict``: depth and flow for an image pair or a folder of consecutive frames.

For each pair (t, t+1) it writes, named after frame t: ``<name>_disp.png`` (colour-mapped
disparity), ``<name>_disp.npy`` ((H, W) float32 network disparity), ``<name>_flow.png``
(Middlebury colour wheel) and ``<name>_flow.flo``, all at the input image's resolution.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..data.flow_io import write_flo
from ..data.kitti import image_to_tensor
from ..data.png import read_image
from ..evaluate import resize_flow
from ..viz import colorize, flow_to_color, save_png
from .evaluation import _network_input, load_trained_model

IMAGE_SUFFIXES = (".png", ".ppm", ".pgm")


def frame_pairs(inputs: list[str]) -> list[tuple[Path, Path]]:
    """Two image paths, or one folder whose sorted images form consecutive pairs."""
    paths = [Path(p) for p in inputs]
    if len(paths) == 1 and paths[0].is_dir():
        frames = sorted(p for p in paths[0].iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if len(frames) < 2:
            raise FileNotFoundError(f"{paths[0]} holds fewer than two .png/.ppm frames")
        return list(zip(frames[:-1], frames[1:], strict=True))
    if len(paths) == 2:
        for path in paths:
            if not path.is_file():
                raise FileNotFoundError(f"image {path} does not exist")
        return [(paths[0], paths[1])]
    raise ValueError(f"give two images or one folder of frames, got {len(paths)} paths")


@torch.inference_mode()
def predict_pair(model, image_t: torch.Tensor, image_t1: torch.Tensor, height: int, width: int):
    """(3, H0, W0) frames in [0, 1] -> disparity (H0, W0) and flow (2, H0, W0) at input size."""
    size = image_t.shape[-2:]
    out = model.predict(
        _network_input(image_t[None], height, width), _network_input(image_t1[None], height, width)
    )
    disp = F.interpolate(out.disp_t[0], size=size, mode="bilinear", align_corners=False)[0, 0]
    flow = resize_flow(out.flow[0][0].float(), *size)
    return disp.float(), flow


def predict_paths(inputs: list[str], checkpoint: str | Path, out_dir: str | Path) -> list[Path]:
    """Run a checkpoint on ``inputs`` and write the outputs into ``out_dir``."""
    pairs = frame_pairs(inputs)
    model, config = load_trained_model(checkpoint)
    height, width = config["data"]["height"], config["data"]["width"]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for first, second in pairs:
        image_t = image_to_tensor(read_image(first))
        image_t1 = image_to_tensor(read_image(second))
        if image_t.shape != image_t1.shape:
            raise ValueError(f"{first} and {second} differ in size")
        disp, flow = predict_pair(model, image_t, image_t1, height, width)
        stem = out / first.stem
        np.save(f"{stem}_disp.npy", disp.numpy())
        save_png(f"{stem}_disp.png", colorize(disp.numpy()))
        flow_hw2 = flow.permute(1, 2, 0).numpy()
        write_flo(f"{stem}_flow.flo", flow_hw2)
        save_png(f"{stem}_flow.png", flow_to_color(flow_hw2))
        written.append(stem)
        print(f"{first.name} -> {stem}_{{disp,flow}}.*")
    return written
