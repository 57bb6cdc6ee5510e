"""``flowdepth predict``: depth and flow for an image pair or a folder of consecutive frames.

For each pair (t, t+1) it writes, named after frame t: ``<name>_disp.png`` (colour-mapped
disparity), ``<name>_disp.npy`` ((H, W) float32 network disparity), ``<name>_flow.png``
(Middlebury colour wheel) and ``<name>_flow.flo``, all at the input image's resolution.
``--precision bfloat16`` runs the convolutions in bfloat16 under ``torch.autocast``.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..data.flow_io import write_flo
from ..data.images import IMAGE_SUFFIXES, read_image
from ..data.kitti import image_to_tensor
from ..evaluate import resize_flow
from ..inference import inference_precision, model_device, network_input, resolve_device
from ..progress import progress_bar
from ..train.trained_model import load_trained_model
from ..viz import colorize, flow_to_color, save_png


def frame_pairs(inputs: list[str]) -> list[tuple[Path, Path]]:
    """Two image paths, or one folder whose sorted images form consecutive pairs."""
    paths = [Path(p) for p in inputs]
    if len(paths) == 1 and paths[0].is_dir():
        frames = sorted(p for p in paths[0].iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if len(frames) < 2:
            raise FileNotFoundError(
                f"{paths[0]} holds fewer than two frames ({', '.join(IMAGE_SUFFIXES)})"
            )
        return list(zip(frames[:-1], frames[1:], strict=True))
    if len(paths) == 2:
        for path in paths:
            if not path.is_file():
                raise FileNotFoundError(f"image {path} does not exist")
        return [(paths[0], paths[1])]
    raise ValueError(f"give two images or one folder of frames, got {len(paths)} paths")


def _at_input_size(out, size) -> tuple[torch.Tensor, torch.Tensor]:
    disp = F.interpolate(out.disp_t[0].float(), size=size, mode="bilinear", align_corners=False)
    return disp[0, 0], resize_flow(out.flow[0][0].float(), *size)


def predict_paths(
    inputs: list[str],
    checkpoint: str | Path,
    out_dir: str | Path,
    precision: str = "float32",
    device: str = "cpu",
) -> list[Path]:
    """Run a checkpoint on ``inputs`` and write the outputs into ``out_dir``.

    Frames are read one at a time and each is encoded once (:meth:`iter_predict_sequence`), so
    a folder of any length runs in constant memory. ``precision``: see :func:`inference_precision`;
    ``device``: ``auto``, ``cpu``, ``cuda`` or ``cuda:N``.
    """
    pairs = frame_pairs(inputs)
    model, config = load_trained_model(checkpoint, resolve_device(device))
    height, width = config["data"]["height"], config["data"]["width"]
    device = model_device(model)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [pairs[0][0]] + [second for _, second in pairs]
    size = None

    def network_inputs() -> Iterator[torch.Tensor]:
        nonlocal size
        for path in paths:
            image = image_to_tensor(read_image(path))
            if size is not None and image.shape[-2:] != size:
                raise ValueError(f"{path} differs in size from {paths[0]}")
            size = image.shape[-2:]
            yield network_input(image[None].to(device), height, width)

    written = []
    with inference_precision(precision, device):
        outputs = model.iter_predict_sequence(network_inputs())
        results = zip(pairs, outputs, strict=True)
        for (first, _), output in progress_bar(results, "pairs", total=len(pairs), unit="pair"):
            disp, flow = _at_input_size(output, size)
            written.append(_write_outputs(out / first.stem, disp.cpu(), flow.cpu()))
    print(f"{len(written)} pairs -> {out}/<first frame>_{{disp,flow}}.*")
    return written


def _write_outputs(stem: Path, disp: torch.Tensor, flow: torch.Tensor) -> Path:
    np.save(f"{stem}_disp.npy", disp.numpy())
    save_png(f"{stem}_disp.png", colorize(disp.numpy()))
    flow_hw2 = flow.permute(1, 2, 0).numpy()
    write_flo(f"{stem}_flow.flo", flow_hw2)
    save_png(f"{stem}_flow.png", flow_to_color(flow_hw2))
    return stem
