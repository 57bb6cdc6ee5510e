"""How well a dual-head mask separates moving objects from the static scene: ROC AUC.

The paper's dual-head masks are meant to split the motion field into a rigid part (the static
scene, moving only with the camera) and a non-rigid part (independently moving objects),
without supervision. Given a ground-truth object map (0 = static scene, k > 0 = the k-th
moving object, as the synthetic generator and KITTI 2015's ``obj_map`` write it), the AUC of
a head's mask value as a score for "static" says how well that head separates the two:
1.0 perfectly, 0.5 not at all, below 0.5 the head marks the moving objects instead.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def roc_auc(scores: np.ndarray, labels: np.ndarray) -> float | None:
    """Area under the ROC curve of ``scores`` for binary ``labels`` (Mann-Whitney U).

    Ties count one half, so a constant score gives exactly 0.5.

    Args:
        scores: (N,) float.
        labels: (N,) bool, True for the positive class.

    Returns:
        The AUC in [0, 1], or None when either class is empty.

    >>> roc_auc(np.array([0.1, 0.4, 0.35, 0.8]), np.array([False, False, True, True]))
    0.75
    """
    scores = np.asarray(scores, dtype=np.float64).ravel()
    labels = np.asarray(labels, dtype=bool).ravel()
    if scores.shape != labels.shape:
        raise ValueError(f"scores {scores.shape} and labels {labels.shape} differ in shape")
    positives = int(labels.sum())
    negatives = labels.size - positives
    if positives == 0 or negatives == 0:
        return None
    order = np.argsort(scores, kind="mergesort")
    sorted_scores = scores[order]
    ranks = np.empty(scores.size, dtype=np.float64)
    # average ranks (1-based) over runs of tied scores
    boundaries = np.flatnonzero(np.diff(sorted_scores)) + 1
    starts = np.concatenate([[0], boundaries])
    ends = np.concatenate([boundaries, [scores.size]])
    for start, end in zip(starts, ends, strict=True):
        ranks[order[start:end]] = (start + end + 1) / 2.0
    rank_sum = ranks[labels].sum()
    return float((rank_sum - positives * (positives + 1) / 2.0) / (positives * negatives))


class MaskSeparation:
    """Accumulates per-head mask values and static/moving labels over pairs.

    ``update(masks, obj_map)`` takes the finest dual-head masks of frame t and the object
    map; :meth:`compute` gives the AUC of each head as a "static scene" score.
    """

    def __init__(self) -> None:
        self._scores: list[np.ndarray] = []
        self._static: list[np.ndarray] = []

    def update(self, masks: torch.Tensor, obj_map: torch.Tensor) -> None:
        """Args:
        masks: (K, h, w) mask values of one frame (any resolution; bilinearly resized).
        obj_map: (1, H, W) or (H, W) integer object map, 0 = static scene.
        """
        if masks.dim() != 3:
            raise ValueError(f"masks must be (K, h, w), got shape {tuple(masks.shape)}")
        labels = obj_map.reshape(obj_map.shape[-2:])
        resized = F.interpolate(
            masks[None].float(), size=labels.shape, mode="bilinear", align_corners=False
        )[0]
        self._scores.append(resized.reshape(masks.shape[0], -1).cpu().numpy())
        self._static.append((labels == 0).reshape(-1).cpu().numpy())

    def compute(self) -> list[float | None]:
        """AUC per head (None per head when no pair had both static and moving pixels)."""
        if not self._scores:
            return []
        scores = np.concatenate(self._scores, axis=1)
        static = np.concatenate(self._static)
        return [roc_auc(head, static) for head in scores]
