"""``flowdepth predict``: depth and flow for an image pair or a folder of consecutive frames.

For each pair (t, t+1) it writes, named after frame t: ``<name>_disp.png`` (colour-mapped
disparity), ``<name>_disp.npy`` ((H, W) float32 network disparity), ``<name>_flow.png``
(Middlebury colour wheel) and ``<name>_flow.flo``, all at the input image's resolution.
``--format kitti`` writes a KITTI 2015 folder's pairs in the benchmark's submission layout
instead (``flow/NNNNNN_10.png``, ``disp_0/NNNNNN_10.png``). ``--precision bfloat16`` runs the
convolutions in bfloat16 under ``torch.autocast``.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..data.flow_io import write_flo, write_kitti_disparity, write_kitti_flow
from ..data.images import IMAGE_SUFFIXES, read_image
from ..data.kitti import image_to_tensor
from ..evaluate import resize_flow
from ..geometry import disp_to_depth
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


OUTPUT_FORMATS = ("files", "kitti")
# The KITTI stereo rig, for disparities in pixels: monodepth2's normalised focal length
# (fx = 0.58 W) and the 0.54 m baseline.
KITTI_FOCAL_FRACTION = 0.58
KITTI_BASELINE_M = 0.54


def kitti_pairs(inputs: list[str]) -> list[tuple[Path, Path]]:
    """The ``NNNNNN_10`` / ``NNNNNN_11`` pairs of a KITTI 2015 ``training``/``testing`` folder
    (or its ``image_2``), in name order."""
    if len(inputs) != 1 or not Path(inputs[0]).is_dir():
        raise ValueError("--format kitti takes one KITTI 2015 folder (with image_2/)")
    folder = Path(inputs[0])
    folder = folder / "image_2" if (folder / "image_2").is_dir() else folder
    firsts = sorted(folder.glob("*_10.png"))
    if not firsts:
        raise FileNotFoundError(f"{folder} holds no KITTI frame pairs (*_10.png, *_11.png)")
    pairs = [(first, first.with_name(first.name.replace("_10.png", "_11.png"))) for first in firsts]
    for _, second in pairs:
        if not second.is_file():
            raise FileNotFoundError(f"missing the second frame {second}")
    return pairs


def predict_paths(
    inputs: list[str],
    checkpoint: str | Path,
    out_dir: str | Path,
    precision: str = "float32",
    device: str = "cpu",
    output_format: str = "files",
) -> list[Path]:
    """Run a checkpoint on ``inputs`` and write the outputs into ``out_dir``.

    ``output_format="files"``: two images or a folder of consecutive frames, each frame read
    and encoded once (:meth:`iter_predict_sequence`, constant memory for any length); per pair
    ``<name>_disp.{png,npy}`` and ``<name>_flow.{png,flo}``. ``"kitti"``: one KITTI 2015 folder,
    each ``NNNNNN_10``/``_11`` pair on its own, written in the benchmark's submission layout
    (:func:`write_kitti_submission`). ``precision``: see :func:`inference_precision`;
    ``device``: ``auto``, ``cpu``, ``cuda`` or ``cuda:N``.

    Returns:
        the written stems (``files``) or flow files (``kitti``), one per pair.
    """
    if output_format not in OUTPUT_FORMATS:
        raise ValueError(f"format must be one of {OUTPUT_FORMATS}, got {output_format!r}")
    if output_format == "kitti":
        sequences = [list(pair) for pair in kitti_pairs(inputs)]
    else:
        pairs = frame_pairs(inputs)
        sequences = [[pairs[0][0]] + [second for _, second in pairs]]
    model, config = load_trained_model(checkpoint, resolve_device(device))
    height, width = config["data"]["height"], config["data"]["width"]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    total = sum(len(frames) - 1 for frames in sequences)
    predictions = (
        prediction
        for frames in sequences
        for prediction in _predict_sequence(model, frames, height, width, precision)
    )
    written = []
    for first, disp, flow in progress_bar(predictions, "pairs", total=total, unit="pair"):
        if output_format == "kitti":
            written.append(write_kitti_submission(out, first.stem, disp, flow, model.config))
        else:
            written.append(_write_outputs(out / first.stem, disp, flow))
    where = "flow/, disp_0/" if output_format == "kitti" else "<first frame>_{disp,flow}.*"
    print(f"{len(written)} pairs -> {out}/{where}")
    return written


def _predict_sequence(
    model, frames: list[Path], height: int, width: int, precision: str
) -> Iterator[tuple[Path, torch.Tensor, torch.Tensor]]:
    """(frame t, disparity (H, W), flow (2, H, W)) for each consecutive pair of ``frames``, on
    the CPU at the frames' own size (which must be one)."""
    device = model_device(model)
    size = None

    def network_inputs() -> Iterator[torch.Tensor]:
        nonlocal size
        for path in frames:
            image = image_to_tensor(read_image(path))
            if size is not None and image.shape[-2:] != size:
                raise ValueError(f"{path} differs in size from {frames[0]}")
            size = image.shape[-2:]
            yield network_input(image[None].to(device), height, width)

    with inference_precision(precision, device):
        outputs = model.iter_predict_sequence(network_inputs())
        for first, output in zip(frames[:-1], outputs, strict=True):
            disp, flow = _at_input_size(output, size)
            yield first, disp.cpu(), flow.cpu()


def write_kitti_submission(out: Path, name: str, disp: torch.Tensor, flow: torch.Tensor, options):
    """One pair in the KITTI 2015 submission layout: ``flow/<name>.png`` (16-bit KITTI flow,
    every pixel valid) and ``disp_0/<name>.png`` (16-bit disparity in pixels, value / 256).

    The disparity assumes the network's depth is in metres (a monocular network's is up to
    scale): ``fx * baseline / depth`` with the KITTI rig (``KITTI_FOCAL_FRACTION`` of the image
    width, ``KITTI_BASELINE_M``); ``options`` holds the model's ``min_depth`` / ``max_depth``.
    """
    scaled, _ = disp_to_depth(disp, options.min_depth, options.max_depth)
    disparity = KITTI_FOCAL_FRACTION * disp.shape[-1] * KITTI_BASELINE_M * scaled
    write_kitti_disparity(out / "disp_0" / f"{name}.png", disparity.numpy())
    flow_path = out / "flow" / f"{name}.png"
    write_kitti_flow(flow_path, flow.permute(1, 2, 0).numpy())
    return flow_path


def _write_outputs(stem: Path, disp: torch.Tensor, flow: torch.Tensor) -> Path:
    np.save(f"{stem}_disp.npy", disp.numpy())
    save_png(f"{stem}_disp.png", colorize(disp.numpy()))
    flow_hw2 = flow.permute(1, 2, 0).numpy()
    write_flo(f"{stem}_flow.flo", flow_hw2)
    save_png(f"{stem}_flow.png", flow_to_color(flow_hw2))
    return stem
