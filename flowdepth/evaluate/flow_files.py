"""Flow metrics of saved predictions: KITTI 2015 folders (like the devkit) and ``.flo`` datasets."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from .flow_metrics import FlowMetrics

FLOW_SUFFIXES = (".png", ".flo", ".npy")


def read_flow_any(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read ``(flow (H, W, 2) float32, valid (H, W) bool)`` from a KITTI PNG, ``.flo`` or ``.npy``.

    ``.npy`` holds (H, W, 2) or (2, H, W) flow; ``.flo`` validity is Middlebury's (< 1e9, finite).
    """
    from flowdepth.data.flow_io import flo_valid_mask, read_flo, read_kitti_flow

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".png":
        return read_kitti_flow(path)
    if suffix == ".flo":
        flow = read_flo(path)
        return flow, flo_valid_mask(flow)
    if suffix == ".npy":
        flow = np.load(path)
        if flow.ndim == 3 and flow.shape[0] == 2 and flow.shape[-1] != 2:
            flow = np.moveaxis(flow, 0, -1)
        if flow.ndim != 3 or flow.shape[-1] != 2:
            raise ValueError(
                f"{path}: expected (H, W, 2) or (2, H, W) flow, got shape {flow.shape}"
            )
        return flow.astype(np.float32), np.all(np.isfinite(flow), axis=-1)
    raise ValueError(f"{path}: unknown flow file type {suffix!r}; expected one of {FLOW_SUFFIXES}")


def evaluate_flow_files(
    pairs: Iterable[tuple[str | Path, str | Path]],
    noc_gt_paths: Iterable[str | Path] | None = None,
) -> FlowMetrics:
    """Accumulate metrics over ``(prediction, ground truth)`` file pairs (any of ``FLOW_SUFFIXES``).

    A sparse prediction (KITTI PNG with invalid pixels) is filled by the devkit's background
    interpolation. ``noc_gt_paths`` (one per pair, e.g. KITTI ``flow_noc``) adds EPE-noc / Fl-noc.
    Sizes must match, as in the devkit (resize predictions with ``resize_flow`` before saving).

    Returns:
        the filled ``FlowMetrics``; call ``.compute()`` for the numbers.
    """
    pairs = list(pairs)
    nocs = list(noc_gt_paths) if noc_gt_paths is not None else [None] * len(pairs)
    if len(nocs) != len(pairs):
        raise ValueError(f"got {len(nocs)} noc ground-truth files for {len(pairs)} pairs")
    metrics = FlowMetrics()
    for (pred_path, gt_path), noc_path in zip(pairs, nocs, strict=True):
        pred, pred_valid = read_flow_any(pred_path)
        gt, valid = read_flow_any(gt_path)
        if pred.shape != gt.shape:
            raise ValueError(
                f"{pred_path}: size {pred.shape[:2]} differs from the ground truth {gt_path} {gt.shape[:2]}"
            )
        gt_noc = valid_noc = None
        if noc_path is not None:
            gt_noc, valid_noc = read_flow_any(noc_path)
        metrics.update(pred, gt, valid, gt_noc, valid_noc, pred_valid=pred_valid)
    return metrics


def evaluate_kitti_flow_folder(
    pred_dir: str | Path, gt_root: str | Path
) -> dict[str, float | int | None]:
    """Evaluate a folder of predictions against a KITTI 2015 ``training/`` folder, like the devkit.

    Args:
        pred_dir: ``NNNNNN_10.png`` (KITTI format), ``.flo`` or ``.npy``, one per ground truth.
        gt_root: folder with ``flow_occ/NNNNNN_10.png`` and (optionally) ``flow_noc/``.

    Returns:
        ``FlowMetrics.compute()``: ``epe``, ``epe_noc``, ``fl_all``, ``fl_noc`` (percent), counts.

    Raises:
        FileNotFoundError: no ground truth, or a ground-truth frame without a prediction (the
            devkit refuses incomplete submissions too; the message lists the missing stems).
    """
    pred_dir, gt_root = Path(pred_dir), Path(gt_root)
    occ_files = sorted((gt_root / "flow_occ").glob("*_10.png"))
    if not occ_files:
        raise FileNotFoundError(f"no ground truth {gt_root / 'flow_occ' / '*_10.png'}")
    pairs, missing = [], []
    for gt_file in occ_files:
        candidates = [pred_dir / (gt_file.stem + suffix) for suffix in FLOW_SUFFIXES]
        found = next((c for c in candidates if c.is_file()), None)
        if found is None:
            missing.append(gt_file.stem)
        else:
            pairs.append((found, gt_file))
    if missing:
        shown = ", ".join(missing[:5]) + (" ..." if len(missing) > 5 else "")
        raise FileNotFoundError(f"{len(missing)} predictions missing in {pred_dir}: {shown}")
    noc_dir = gt_root / "flow_noc"
    noc_files = [noc_dir / gt.name for gt in occ_files] if noc_dir.is_dir() else None
    if noc_files is not None and not all(f.is_file() for f in noc_files):
        raise FileNotFoundError(
            f"{noc_dir} exists but does not hold a flow_noc file for every flow_occ file"
        )
    return evaluate_flow_files(pairs, noc_files).compute()
