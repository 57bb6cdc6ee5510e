"""Learning, tested: one optimiser step goes downhill toward a known flow, a short staged run
learns flow and depth, and the learning check's pass rule.

These fail when training climbs the flow loss (e.g. ``loss - flow_weight * flow`` in the
objective) or predicts ~zero flow, which the trainer's own tests (finite losses, parameters
that move) cannot see.
"""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch
import torch.nn.functional as F

from flowdepth.apps.evaluation import evaluate_model
from flowdepth.data.synthetic import SyntheticConfig, generate_dataset
from flowdepth.models import FlowDepthNet, ModelConfig, PoseNet
from flowdepth.train import Trainer, load_config
from flowdepth.train.config import LossConfig, OptimizerConfig, TrainConfig
from flowdepth.train.learning_check import failed_criteria
from flowdepth.train.objective import TrainingObjective
from flowdepth.train.stages import (
    build_optimizer,
    optimizer_groups,
    plan_stage,
    select_trainable,
    set_warmup_lr,
)

pytestmark = pytest.mark.usefixtures("one_thread")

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
    it generalises): flow EPE falls clearly below zero flow, the flow has a plausible size,
    depth beats the untrained net. The warm-up is shortened to fit the short stages."""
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
            "stages.1.max_steps=100",
            "stages.2.max_steps=5",
        ],
    )
    trainer = Trainer(config)
    untrained = evaluate_model(trainer.model, learning_data, 64, 128, fps_iters=0)
    trainer.fit()
    trained = evaluate_model(trainer.model, learning_data, 64, 128, fps_iters=0)
    assert failed_criteria(untrained, trained) == [], (untrained, trained)
