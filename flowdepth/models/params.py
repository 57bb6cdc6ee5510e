"""Parameter counts of variants I-VI beside the paper's Table I (for ``flowdepth params``)."""

from __future__ import annotations

import torch

from .config import VARIANT_FLAGS, ModelConfig
from .net import FlowDepthNet, count_parameters

PAPER_PARAMS_M = {"I": 19.97, "II": 18.22, "III": 19.00, "IV": 19.00, "V": 18.78, "VI": 19.55}

NOTE = (
    "Counts exclude the pose network and the EMA teacher copy. Variant I is monodepth2 "
    "(ResNet-18 encoder 11.18M + depth decoder 3.15M) plus PWC-Net in its standard PyTorch "
    "form (9.37M; Sun et al. report 8.75M for their Caffe model): 23.70M, 19% above the "
    "paper's 19.97M, which is below the sum of the two published networks and cannot be "
    "reached without shrinking one of them (it is close to ResNet-18 + PWC-Net alone, "
    "19.93M). Variants II-VI share the encoder; their flow decoder keeps PWC-Net's dense "
    "estimators (128, 128, 96, 64, 32) at 4 levels plus the context network, about 5.6M "
    "that no channel choice removes, so they stay about 10% above the paper. The open "
    "sizes are chosen to keep the differences between variants as in Table I: D2F "
    "outputs 32, 24, 16, 16 channels at 1/32..1/4, mask nets 16 hidden channels, F2D "
    "convs map C_d + 1 -> C_d (256, 128, 64, 32), i.e. +0.79M for F2D (paper +0.78M) and "
    "+0.52M for dual-head (paper +0.56M)."
)


def parameter_table() -> list[dict]:
    """One row per variant: ``variant``, ``ours`` (M), ``paper`` (M), ``diff_pct``, ``ours_exact``.

    Models are built on the meta device, so no weights are allocated or initialised.
    """
    rows = []
    for name in VARIANT_FLAGS:
        with torch.device("meta"):
            model = FlowDepthNet(ModelConfig.variant(name))
        count = count_parameters(model)
        ours = count / 1e6
        paper = PAPER_PARAMS_M[name]
        rows.append(
            {
                "variant": name,
                "ours": round(ours, 2),
                "paper": paper,
                "diff_pct": round(100.0 * (ours - paper) / paper, 1),
                "ours_exact": count,
            }
        )
    return rows
