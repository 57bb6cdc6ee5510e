"""Learning, tested: one optimiser step goes downhill toward a known flow, a short staged run
learns flow and depth, and the pass rule that judges it.

These fail when training climbs the flow loss (e.g. ``loss - flow_weight * flow`` in the
objective) or predicts ~zero flow, which the trainer's own tests (finite losses, parameters
that move) cannot see.
"""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch
import torch.nn.functional as F

from flowdepth.data.synthetic import SyntheticConfig, generate_dataset
from flowdepth.evaluate.runner import evaluate_model
from flowdepth.losses.flow import supervised_flow_loss
from flowdepth.models import FlowDepthNet, ModelConfig, PoseNet
from flowdepth.train import Trainer, load_config
from flowdepth.train.config import LossConfig, OptimizerConfig, TrainConfig
from flowdepth.train.objective import TrainingObjective
from flowdepth.train.stages import (
    build_optimizer,
    optimizer_groups,
    plan_stage,
    select_trainable,
    set_warmup_lr,
)
from flowdepth_ops import backward_warp

pytestmark = pytest.mark.usefixtures("one_thread")

# The staged run's pass rule: flow EPE at most EPE_RATIO of the zero-flow EPE on the same
# pixels, the mean predicted flow within MAGNITUDE_BAND of the ground truth's, and depth abs rel
# at least ABS_REL_GAIN below the untrained network's.
ABS_REL_GAIN = 0.10
EPE_RATIO = 0.85
MAGNITUDE_BAND = (0.5, 2.0)


def failed_criteria(untrained: dict, trained: dict) -> list[str]:
    """The pass rule's failed criteria, each as a sentence; empty when the run learned.

    Args:
        untrained, trained: evaluation rows (``abs_rel``, ``epe``, ``zero_flow_epe`` and,
            when present, ``flow_magnitude`` / ``gt_flow_magnitude``) before and after.
    """
    failures = []
    values = {k: trained.get(k) for k in ("abs_rel", "epe", "zero_flow_epe")}
    if not all(isinstance(v, int | float) and math.isfinite(v) for v in values.values()):
        return [f"non-finite metrics: {values}"]
    ratio = trained["epe"] / trained["zero_flow_epe"]
    if ratio > EPE_RATIO:
        failures.append(
            f"EPE {trained['epe']:.3f} is {ratio:.2f}x the zero flow's "
            f"{trained['zero_flow_epe']:.3f} (need <= {EPE_RATIO})"
        )
    magnitude, gt_magnitude = trained.get("flow_magnitude"), trained.get("gt_flow_magnitude")
    if magnitude is not None and gt_magnitude:
        low, high = MAGNITUDE_BAND
        if not low * gt_magnitude <= magnitude <= high * gt_magnitude:
            failures.append(
                f"mean |flow| {magnitude:.2f} px is outside {low}-{high}x the ground truth's "
                f"{gt_magnitude:.2f} px"
            )
    if trained["abs_rel"] > (1 - ABS_REL_GAIN) * untrained["abs_rel"]:
        failures.append(
            f"abs rel {trained['abs_rel']:.3f} is not {100 * ABS_REL_GAIN:.0f} % below the "
            f"untrained {untrained['abs_rel']:.3f}"
        )
    return failures


MATCHING_STEPS = 150
MATCHING_RATE = 1e-3
SHIFT = 2.0  # px: frame t+1 is frame t moved right by this much, so the flow is (+2, 0)


def translated_batch(batch: int = 2, height: int = 64, width: int = 96) -> dict:
    """Frames t-1, t, t+1 of a smooth random texture moving right by ``SHIFT`` px per frame."""
    generator = torch.Generator().manual_seed(5)
    texture = torch.rand(batch, 3, height // 4, (width + 16) // 4, generator=generator)
    texture = F.interpolate(texture, scale_factor=4, mode="bicubic", align_corners=False)
    texture = texture.clamp(0, 1)
    start = 8
    frames = [
        texture[..., start - int(k * SHIFT) : start - int(k * SHIFT) + width] for k in (-1, 0, 1)
    ]
    color = torch.stack(frames, dim=1)  # (B, T, 3, H, W) in frame_offsets order (-1, 0, 1)
    color = color[:, [1, 0, 2]]  # -> (0, -1, 1)
    K = torch.tensor([[0.58 * width, 0, width / 2, 0], [0, 1.92 * height, height / 2, 0]])
    K = torch.cat([K, torch.tensor([[0.0, 0, 1, 0], [0, 0, 0, 1]])])[None].repeat(batch, 1, 1)
    return {"color": color, "color_aug": color, "K": K, "inv_K": torch.linalg.inv(K)}


def test_one_optimiser_step_lowers_the_photometric_loss_and_moves_the_flow_to_the_truth():
    """The full objective (depth + unsupervised flow), one small Adam step on every group of
    the flow stage: the photometric loss falls and the mean flow moves toward (+2, 0)."""
    torch.manual_seed(0)
    model, pose = FlowDepthNet(ModelConfig.variant("VI")), PoseNet()
    objective = TrainingObjective(model, pose, LossConfig(), (0, -1, 1)).train()
    model.enable_f2d(False)
    batch = translated_batch()
    parameters = [p for p in model.parameters() if p.requires_grad] + list(pose.parameters())
    optimizer = torch.optim.Adam(parameters, lr=2e-5)

    def evaluate() -> tuple[float, float]:
        with torch.no_grad():
            _, terms = objective(batch, flow_loss=True, occlusion=False)
            flow = model(batch["color"][:, 0], batch["color"][:, 2]).flow[0]
        return float(terms["flow/photometric"]), float(flow[:, 0].mean())

    photometric_before, u_before = evaluate()
    loss, _ = objective(batch, flow_loss=True, occlusion=False)
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    photometric_after, u_after = evaluate()
    assert photometric_after < photometric_before, (photometric_before, photometric_after)
    assert abs(u_after - SHIFT) < abs(u_before - SHIFT), (u_before, u_after)


@pytest.mark.slow
def test_the_first_flow_steps_do_not_blow_the_photometric_loss_up():
    """The flow stage's first 20 Adam steps at the demo's rate (2e-4) with the stage's
    warm-up and group rates: the photometric loss never rises above 1.3x its start (without
    a warm-up it went 0.61 -> 0.99 in two steps and |F| 4 -> 90 px)."""
    torch.manual_seed(0)
    model, pose = FlowDepthNet(ModelConfig.variant("VI")), PoseNet()
    objective = TrainingObjective(model, pose, LossConfig(), (0, -1, 1)).train()
    stage = dataclasses.replace(TrainConfig().stages[1], lr=2e-4)
    plan = plan_stage(1, stage, model)
    select_trainable(model, pose, plan)
    optimizer = build_optimizer(optimizer_groups(model, pose, plan, stage), OptimizerConfig())
    batch = translated_batch()
    photometric = []
    for step in range(20):
        set_warmup_lr(optimizer, step, OptimizerConfig().warmup_steps)
        loss, terms = objective(batch, flow_loss=True, occlusion=False)
        photometric.append(float(terms["flow/photometric"]))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert max(photometric) <= 1.3 * photometric[0], photometric


def shifted_pairs(batch: int, generator: torch.Generator, max_shift: float = 6.0):
    """Pairs of smooth random textures (64x128), the second moved by one random (u, v) per
    pair in [-max_shift, max_shift] px: the flow is that constant, which nothing in the first
    frame predicts. Returns ``(image_t, image_t1, flow)``, flow (B, 2, 64, 128)."""
    height, width = 64, 128
    texture = torch.rand(batch, 3, height // 4, width // 4, generator=generator)
    image_t = F.interpolate(texture, scale_factor=4, mode="bicubic", align_corners=False)
    image_t = image_t.clamp(0, 1)
    shift = (torch.rand(batch, 2, 1, 1, generator=generator) * 2 - 1) * max_shift
    flow = shift.expand(batch, 2, height, width).contiguous()
    image_t1 = backward_warp(image_t, -flow, "border")  # image_t1(p + flow) = image_t(p)
    return image_t, image_t1, flow


@pytest.mark.slow
def test_the_flow_branch_learns_to_match_the_two_frames():
    """Supervised on pairs whose flow is a random shift, variant II's flow branch must come to
    read its cost volumes within 150 steps: EPE well below zero flow and, for the pair
    (image_t, image_t), far less flow than for the real pair (a flow guessed from frame t
    alone gives a ratio near 1). At the paper's 1e-4 it does not read the cost volume in 150
    steps, which is why the rate here is the flow branch's capacity to match, not the
    training recipe. The bounds leave room for the trajectory to differ between CPUs (the
    library convolutions round differently): EPE 0.33x zero flow and ratio 0.17 on a
    Sapphire Rapids VM (scored on 8 pairs), 0.45x and 0.25 on these 32 pairs on a Zen 4 VM,
    where the run without the cost volume's feature normalisation ends at 0.44x and 0.21; so
    this test checks the capacity to match, not that normalisation."""
    torch.manual_seed(0)
    model = FlowDepthNet(ModelConfig.variant("II")).train()
    optimizer = torch.optim.Adam(model.flow_branch.parameters(), lr=MATCHING_RATE)
    generator = torch.Generator().manual_seed(1)
    warmup = OptimizerConfig().warmup_steps
    for step in range(MATCHING_STEPS):
        for group in optimizer.param_groups:
            group["lr"] = MATCHING_RATE * min(1.0, (step + 1) / warmup)
        image_t, image_t1, flow = shifted_pairs(4, generator)
        loss, _ = supervised_flow_loss(model(image_t, image_t1).flow[1:], flow)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    image_t, image_t1, flow = shifted_pairs(32, torch.Generator().manual_seed(99))
    model.eval()
    with torch.no_grad():
        predicted = model(image_t, image_t1).flow[0]
        identical = model(image_t, image_t).flow[0]
    inner = (slice(None), slice(None), slice(8, -8), slice(8, -8))  # away from the border
    epe = float((predicted - flow)[inner].norm(dim=1).mean())
    zero_flow_epe = float(flow[inner].norm(dim=1).mean())
    ratio = float(identical[inner].norm(dim=1).mean() / predicted[inner].norm(dim=1).mean())
    assert epe < 0.55 * zero_flow_epe, (epe, zero_flow_epe)
    assert ratio < 0.4, ratio


def test_the_pass_rule_needs_flow_well_below_zero_flow_and_depth_below_untrained():
    untrained = {"abs_rel": 0.60, "epe": 6.0, "epe_noc": 5.0, "zero_flow_epe": 5.0}
    good = {"abs_rel": 0.35, "epe": 3.0, "epe_noc": 2.0, "zero_flow_epe": 5.0}
    assert failed_criteria(untrained, good) == []
    near_zero_flow = {**good, "epe": 4.9}
    assert any("zero flow" in why for why in failed_criteria(untrained, near_zero_flow))
    diverged = {**good, "epe": float("nan")}
    assert failed_criteria(untrained, diverged)
    no_depth = {**good, "abs_rel": 0.58}
    assert any("abs rel" in why for why in failed_criteria(untrained, no_depth))


@pytest.fixture(scope="module")
def learning_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("learning")
    config = SyntheticConfig(
        height=64, width=128, num_sequences=2, frames_per_sequence=12, num_test_sequences=1
    )
    generate_dataset(out, config)
    return out


@pytest.mark.slow
def test_a_short_staged_run_learns_flow_and_depth(learning_data, tmp_path):
    """Variant II (shared encoder + D2F) through the three stages for a few dozen steps,
    trained on the frames it is then scored on (this tests that the recipe learns, not that
    it generalises): flow EPE falls clearly below zero flow, the flow has a plausible size and
    comes from matching the two frames (for the pair (t, t) the network predicts far less flow
    than for (t, t+1); a recipe that learns a prior from frame t alone scores ~1 there), depth
    beats the untrained net. The warm-up is shortened to fit the short stages; 300 flow steps
    because the matching starts after the warm-up and 160 left no margin: on a 2-core AVX2
    EPYC VM 160 steps gave EPE 0.61x zero flow, flow 0.64x the ground truth's length,
    identical-pair ratio 0.28, but on an AVX-512 EPYC VM (other oneDNN kernels, so another
    trajectory) 0.80x, 0.48x (failing the length band) and 0.42; 300 steps there: 0.46x,
    0.70x, 0.19, abs rel 0.60 -> 0.38."""
    config = load_config(
        None,
        [
            "variant=II",
            "optimizer.warmup_steps=10",
            f"data.root={json.dumps(str(learning_data / 'raw'))}",
            "data.split=eigen",
            "data.train_file=test_files.txt",
            "data.height=64",
            "data.width=128",
            "batch_size=2",
            f"output_dir={json.dumps(str(tmp_path / 'run'))}",
            "progress=false",
            "threads=2",
            "stages.0.max_steps=40",
            "stages.1.max_steps=300",
            "stages.1.epochs=60",
            "stages.2.max_steps=5",
        ],
    )
    trainer = Trainer(config)
    untrained = evaluate_model(trainer.model, learning_data, 64, 128, fps_iters=0)
    trainer.fit()
    trained = evaluate_model(trainer.model, learning_data, 64, 128, fps_iters=0)
    assert failed_criteria(untrained, trained) == [], (untrained, trained)
    assert trained["identical_pair_flow_ratio"] < 0.5, trained
