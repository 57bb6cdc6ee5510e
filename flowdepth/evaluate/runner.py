"""Run a trained network over the test data and compute the published metrics.

Depth: the ``eigen`` test split of a KITTI-raw tree with its ``gt_depths.npz`` (Eigen
protocol, :func:`flowdepth.evaluate.evaluate_depth`). The network needs a frame pair, so
each test frame t is paired with t+1 (its depth output for frame t is what is scored).
Flow: the KITTI-2015 ``training`` tree (``flow_occ`` / ``flow_noc``, devkit metrics). Images
are resized to the network's size and the flow is resized back to the ground truth's.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path

import torch

from ..data.kitti import KittiFlowDataset, KittiRawDataset, load_gt_depths
from ..inference import model_device, network_input
from ..models import FlowDepthNet, count_parameters
from ..progress import progress_bar
from .depth_metrics import evaluate_depth
from .flow_metrics import FlowMetrics, resize_flow
from .mask_metrics import MaskSeparation
from .speed import measure_fps

DEPTH_SPLIT = Path("splits") / "eigen" / "test_files.txt"
STUDENT_KEYS = (
    "epe",
    "epe_noc",
    "fl_all",
    "identical_pair_flow_ratio",
    "rigid_mask_auc",
    "nonrigid_mask_auc",
)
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
    batches = progress_bar(range(0, count, batch_size), "depth", unit="batch")
    for start in batches:
        items = [dataset[i] for i in range(start, min(start + batch_size, count))]
        colors = torch.stack([item["color"] for item in items]).to(model_device(model))
        out = model.predict(colors[:, 0], colors[:, 1])  # colors: (B, 2, 3, H, W)
        disps.extend(d[0].numpy() for d in out.disp_t[0].float().cpu())
    result = evaluate_depth(
        disps,
        gt_depths[:count],
        pred_type="sigmoid_disp",
        median_scaling=median_scaling,
        disp_min_depth=model.config.min_depth,
        disp_max_depth=model.config.max_depth,
    )
    metrics = dict(result.metrics)
    if median_scaling:
        metrics["median_ratio"] = float(result.ratio_median)
        metrics["median_ratio_std"] = float(result.ratio_std)
    metrics["depth_images"] = count
    return metrics


def has_dual_head(model: torch.nn.Module) -> bool:
    """True for the variants with dual-head masks (V and VI)."""
    return bool(getattr(getattr(model, "config", None), "dual_head", False))


@torch.inference_mode()
def evaluate_flow_split(
    model: FlowDepthNet, flow_root: Path, height: int, width: int, *, max_images: int | None = None
) -> dict:
    """KITTI-devkit flow metrics (EPE, EPE-noc, Fl-all) of ``model`` on ``flow_root``, the
    EPE / EPE-noc of zero flow on the same pixels (``zero_flow_epe``, ``zero_flow_epe_noc``:
    the baseline to beat), and the mean length of the predicted and the ground-truth flow
    over the valid pixels (``flow_magnitude``, ``gt_flow_magnitude``, px).

    ``identical_pair_flow_ratio`` is the mean length of the flow predicted for the pair
    (image1, image1), over that of (image1, image2): a network that matches the two frames
    predicts no motion for identical frames (ratio near 0); one that predicts flow from the
    first frame's appearance alone (a scene prior, e.g. "the road expands towards the
    camera") predicts the same flow for both pairs (ratio near 1), however low its EPE.

    For dual-head variants, when the data has object maps, also ``rigid_mask_auc`` (ROC AUC
    of the rigid head's mask, head 0, as a score for the static scene) and
    ``nonrigid_mask_auc`` (head 1's mask as a score for moving objects); see
    :mod:`flowdepth.evaluate.mask_metrics`.
    """
    dataset = KittiFlowDataset(flow_root)
    device = model_device(model)
    metrics, zero_flow = FlowMetrics(), FlowMetrics()
    separation = MaskSeparation()
    magnitude = gt_magnitude = identical_magnitude = pixels = 0.0
    with_masks = has_dual_head(model)
    count = len(dataset) if max_images is None else min(max_images, len(dataset))
    for index in progress_bar(range(count), "flow", unit="pair"):
        item = dataset[index]
        gt_height, gt_width = item["image1"].shape[-2:]
        image1 = network_input(item["image1"][None].to(device), height, width)
        image2 = network_input(item["image2"][None].to(device), height, width)
        if with_masks and "obj_map" in item:
            out = model(image1, image2)  # the full forward also returns the masks
            separation.update(out.masks_t[0][0], item["obj_map"])
        else:
            out = model.predict(image1, image2)
        flow = resize_flow(out.flow[0][0].float().cpu(), gt_height, gt_width)
        identical = model.predict(image1, image1).flow[0][0].float().cpu()
        identical = resize_flow(identical, gt_height, gt_width)
        ground_truth = (
            item["flow_occ"],
            item["valid_occ"][0],
            item.get("flow_noc"),
            None if "valid_noc" not in item else item["valid_noc"][0],
        )
        metrics.update(flow, *ground_truth)
        zero_flow.update(torch.zeros_like(flow), *ground_truth)
        valid = item["valid_occ"][0]
        magnitude += float(flow.norm(dim=0)[valid].sum())
        gt_magnitude += float(item["flow_occ"].norm(dim=0)[valid].sum())
        identical_magnitude += float(identical.norm(dim=0)[valid].sum())
        pixels += float(valid.sum())
    summary, zero_summary = metrics.compute(), zero_flow.compute()
    row = {
        "epe": summary["epe"],
        "epe_noc": summary["epe_noc"],
        "fl_all": summary["fl_all"],
        "zero_flow_epe": zero_summary["epe"],
        "zero_flow_epe_noc": zero_summary["epe_noc"],
        "flow_magnitude": magnitude / pixels if pixels else None,
        "gt_flow_magnitude": gt_magnitude / pixels if pixels else None,
        "identical_pair_flow_ratio": identical_magnitude / magnitude if magnitude else None,
        "flow_images": count,
    }
    aucs = separation.compute()
    if len(aucs) >= 2:
        row["rigid_mask_auc"] = aucs[0]
        row["nonrigid_mask_auc"] = None if aucs[1] is None else 1.0 - aucs[1]
    return row


def student_model(model: torch.nn.Module) -> torch.nn.Module | None:
    """A copy of ``model`` whose EMA teacher holds the student's weights, or None without EMA.

    In eval mode the teacher runs (the paper drops the student at inference), so evaluating
    this copy scores the student flow branch under the same protocol.
    """
    teacher = getattr(model, "teacher", None)
    if teacher is None:
        return None
    clone = copy.deepcopy(model)
    clone.teacher.teacher.load_state_dict(clone.flow_branch.state_dict())
    return clone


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
    with_student: bool = True,
) -> dict:
    """All metrics of Table I (depth, flow, params, FPS) for ``model`` on ``data_root``.

    Flow is scored for the network as it runs at inference (the EMA teacher, for variants
    with EMA) and, with ``with_student``, for the student flow branch too (``student_epe``,
    ``student_epe_noc``, ``student_fl_all``, and the mask AUCs for dual-head variants).
    """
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
            student = student_model(model) if with_student else None
            if student is not None:
                student_row = evaluate_flow_split(
                    student.eval(), roots.flow, height, width, max_images=max_images
                )
                row.update(
                    {f"student_{k}": student_row[k] for k in STUDENT_KEYS if k in student_row}
                )
        if fps_iters > 0:
            row["fps"] = inference_fps(model, height, width, iters=fps_iters)
    finally:
        model.train(was_training)
    return row
