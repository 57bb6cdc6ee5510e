"""Run a trained network over the test data and compute the published metrics.

Depth: the ``eigen`` test split of a KITTI-raw tree with its ``gt_depths.npz`` (Eigen
protocol, :func:`flowdepth.evaluate.evaluate_depth`). The network needs a frame pair, so
each test frame t is paired with t+1 (its depth output for frame t is what is scored).
Flow: the KITTI-2015 ``training`` tree (``flow_occ`` / ``flow_noc``, devkit metrics). Images
are resized to the network's size and the flow is resized back to the ground truth's.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..data.kitti import KittiFlowDataset, KittiRawDataset, load_gt_depths
from ..evaluate import FlowMetrics, evaluate_depth, format_table, measure_fps, resize_flow
from ..evaluate import write_json as write_json_file
from ..models import FlowDepthNet, count_parameters

DEPTH_SPLIT = Path("splits") / "eigen" / "test_files.txt"
DEPTH_GT = Path("splits") / "eigen" / "gt_depths.npz"


@dataclass(frozen=True)
class DatasetRoots:
    """Where the evaluation data lives; either may be None when absent."""

    raw: Path | None
    flow: Path | None


def find_dataset_roots(root: str | Path) -> DatasetRoots:
    """Resolve a ``flowdepth generate`` output folder (``raw/`` + ``flow/``), a KITTI-raw
    tree (with ``splits/eigen/``) or a KITTI-2015 tree (with ``training/image_2``)."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"dataset folder {root} does not exist")
    raw_candidates = [root / "raw", root]
    flow_candidates = [root / "flow", root, root / "kitti_flow"]
    raw = next((p for p in raw_candidates if (p / DEPTH_SPLIT).is_file()), None)
    flow = next(
        (p for p in flow_candidates if (p / "training" / "image_2").is_dir()),
        None,
    )
    if raw is None and flow is None:
        raise FileNotFoundError(
            f"{root} holds neither a KITTI-raw tree with {DEPTH_SPLIT} nor a KITTI-2015 tree "
            "with training/image_2 (run `flowdepth generate --out DIR` for the synthetic data)"
        )
    return DatasetRoots(raw=raw, flow=flow)


def model_device(model: torch.nn.Module) -> torch.device:
    """The device of the model's parameters (inputs are moved there, outputs back to CPU)."""
    return next(model.parameters()).device


def _network_input(image: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(B, 3, H0, W0) -> (B, 3, height, width), bilinear (area when shrinking a lot)."""
    if image.shape[-2:] == (height, width):
        return image
    return F.interpolate(image, size=(height, width), mode="bilinear", align_corners=False)


@torch.inference_mode()
def evaluate_depth_split(
    model: FlowDepthNet,
    raw_root: Path,
    height: int,
    width: int,
    *,
    median_scaling: bool = True,
    max_images: int | None = None,
    batch_size: int = 4,
) -> dict:
    """Eigen-protocol depth metrics of ``model`` on ``raw_root``'s eigen test split."""
    dataset = KittiRawDataset(raw_root, raw_root / DEPTH_SPLIT, height, width, frame_offsets=(0, 1))
    gt_depths = load_gt_depths(raw_root / DEPTH_GT)
    if len(gt_depths) != len(dataset):
        raise ValueError(
            f"{raw_root / DEPTH_GT} holds {len(gt_depths)} depth maps but "
            f"{raw_root / DEPTH_SPLIT} lists {len(dataset)} frames"
        )
    count = len(dataset) if max_images is None else min(max_images, len(dataset))
    disps = []
    for start in range(0, count, batch_size):
        items = [dataset[i] for i in range(start, min(start + batch_size, count))]
        colors = torch.stack([item["color"] for item in items]).to(model_device(model))
        out = model.predict(colors[:, 0], colors[:, 1])  # colors: (B, 2, 3, H, W)
        disps.extend(d[0].numpy() for d in out.disp_t[0].float().cpu())
    result = evaluate_depth(
        disps, gt_depths[:count], pred_type="sigmoid_disp", median_scaling=median_scaling
    )
    metrics = dict(result.metrics)
    if median_scaling:
        metrics["median_ratio"] = float(result.ratio_median)
        metrics["median_ratio_std"] = float(result.ratio_std)
    metrics["depth_images"] = count
    return metrics


@torch.inference_mode()
def evaluate_flow_split(
    model: FlowDepthNet, flow_root: Path, height: int, width: int, *, max_images: int | None = None
) -> dict:
    """KITTI-devkit flow metrics (EPE, EPE-noc, Fl-all) of ``model`` on ``flow_root``, and
    the EPE of zero flow on the same pixels (``zero_flow_epe``, the baseline to beat)."""
    dataset = KittiFlowDataset(flow_root)
    device = model_device(model)
    metrics, zero_flow = FlowMetrics(), FlowMetrics()
    count = len(dataset) if max_images is None else min(max_images, len(dataset))
    for index in range(count):
        item = dataset[index]
        gt_height, gt_width = item["image1"].shape[-2:]
        image1 = _network_input(item["image1"][None].to(device), height, width)
        image2 = _network_input(item["image2"][None].to(device), height, width)
        flow = model.predict(image1, image2).flow[0][0].float().cpu()
        flow = resize_flow(flow, gt_height, gt_width)
        ground_truth = (
            item["flow_occ"],
            item["valid_occ"][0],
            item.get("flow_noc"),
            None if "valid_noc" not in item else item["valid_noc"][0],
        )
        metrics.update(flow, *ground_truth)
        zero_flow.update(torch.zeros_like(flow), *ground_truth)
    summary = metrics.compute()
    return {
        "epe": summary["epe"],
        "epe_noc": summary["epe_noc"],
        "fl_all": summary["fl_all"],
        "zero_flow_epe": zero_flow.compute()["epe"],
        "flow_images": count,
    }


def inference_fps(model: FlowDepthNet, height: int, width: int, iters: int = 5) -> float:
    """Frames per second of ``model.predict`` on one random pair at height x width."""
    image_t = torch.rand(1, 3, height, width, device=model_device(model))
    image_t1 = torch.rand(1, 3, height, width, device=model_device(model))

    def run() -> None:
        with torch.inference_mode():
            model.predict(image_t, image_t1)

    return float(measure_fps(run, warmup=1, iters=iters)["fps"])


def evaluate_model(
    model: FlowDepthNet,
    data_root: str | Path,
    height: int,
    width: int,
    *,
    median_scaling: bool = True,
    max_images: int | None = None,
    fps_iters: int = 5,
) -> dict:
    """All metrics of Table I (depth, flow, params, FPS) for ``model`` on ``data_root``."""
    roots = find_dataset_roots(data_root)
    was_training = model.training
    model.eval()
    try:
        row: dict = {"params": count_parameters(model)}
        if roots.raw is not None:
            row.update(
                evaluate_depth_split(
                    model,
                    roots.raw,
                    height,
                    width,
                    median_scaling=median_scaling,
                    max_images=max_images,
                )
            )
        if roots.flow is not None:
            row.update(evaluate_flow_split(model, roots.flow, height, width, max_images=max_images))
        if fps_iters > 0:
            row["fps"] = inference_fps(model, height, width, iters=fps_iters)
    finally:
        model.train(was_training)
    return row


def load_trained_model(checkpoint: str | Path) -> tuple[FlowDepthNet, dict]:
    """The network stored in a training checkpoint, in eval mode, and the run's config dict."""
    from ..train import load_checkpoint
    from ..train.config import from_dict
    from ..train.trainer import build_networks

    payload = load_checkpoint(checkpoint)
    config = from_dict(payload["config"])
    model, _ = build_networks(config)
    model.load_state_dict(payload["model"])
    return model.eval(), payload["config"]


def evaluate_checkpoint(
    checkpoint: str | Path,
    data_root: str | Path,
    *,
    out_dir: str | Path | None = None,
    median_scaling: bool = True,
    max_images: int | None = None,
) -> dict:
    """``flowdepth evaluate``: metrics of a checkpoint, printed and optionally saved."""
    model, config = load_trained_model(checkpoint)
    height, width = config["data"]["height"], config["data"]["width"]
    row = {"model": config["variant"], "description": str(checkpoint)}
    row.update(
        evaluate_model(
            model, data_root, height, width, median_scaling=median_scaling, max_images=max_images
        )
    )
    table = format_table([row])
    print(table)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        write_json_file(out / "metrics.json", row)
        (out / "metrics.md").write_text(table + "\n")
        print(f"wrote {out / 'metrics.json'} and {out / 'metrics.md'}")
    return row


def as_numpy_image(image: torch.Tensor) -> np.ndarray:
    """(3, H, W) float in [0, 1] -> (H, W, 3) uint8."""
    return (image.clamp(0, 1).permute(1, 2, 0).numpy() * 255.0 + 0.5).astype(np.uint8)
