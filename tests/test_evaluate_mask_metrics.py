"""Dual-head mask separation: ROC AUC against a pair-counting oracle, and the accumulator."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from flowdepth.evaluate.mask_metrics import MaskSeparation, roc_auc


def pair_count_auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """P(score of a positive > score of a negative), ties counting 1/2, by looping over pairs."""
    positives, negatives = scores[labels], scores[~labels]
    wins = sum(
        1.0 if p > n else 0.5 if p == n else 0.0 for p, n in itertools.product(positives, negatives)
    )
    return wins / (len(positives) * len(negatives))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_roc_auc_matches_counting_pairs_with_ties(seed):
    rng = np.random.default_rng(seed)
    scores = rng.integers(0, 6, size=41).astype(np.float64)  # many ties
    labels = rng.random(41) < 0.4
    assert roc_auc(scores, labels) == pytest.approx(pair_count_auc(scores, labels), abs=1e-12)


def test_roc_auc_extremes_and_errors():
    labels = np.array([False, False, True, True])
    assert roc_auc(np.array([0.0, 1.0, 2.0, 3.0]), labels) == 1.0
    assert roc_auc(np.array([3.0, 2.0, 1.0, 0.0]), labels) == 0.0
    assert roc_auc(np.full(4, 0.7), labels) == 0.5
    assert roc_auc(np.ones(3), np.ones(3, dtype=bool)) is None
    with pytest.raises(ValueError, match="shape"):
        roc_auc(np.ones(3), labels)


def test_mask_separation_scores_each_head_against_the_static_scene():
    """Head 0 is high on the static scene, head 1 on the moving object: AUC 1 and 0."""
    obj_map = torch.zeros(8, 8, dtype=torch.int64)
    obj_map[2:5, 3:7] = 2
    static = (obj_map == 0).float()
    separation = MaskSeparation()
    separation.update(torch.stack([0.2 + 0.6 * static, 0.8 - 0.6 * static]), obj_map[None])
    assert separation.compute() == [1.0, 0.0]
    with pytest.raises(ValueError, match=r"\(K, h, w\)"):
        separation.update(torch.ones(8, 8), obj_map)
    assert MaskSeparation().compute() == []
