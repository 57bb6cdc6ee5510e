"""The training recipe's stabilisers: warm-up, per-group rates, D2F input scale, F2D in
its own stage, the short-run EMA, and the stage-specific forward (no idle branches)."""

from __future__ import annotations

import pytest
import torch

from flowdepth.models import FlowDepthNet, ModelConfig, PoseNet
from flowdepth.models.exchange import D2FFusion, F2DBlock
from flowdepth.train.config import ConfigError, LossConfig, StageConfig, TrainConfig, load_config
from flowdepth.train.objective import TrainingObjective, shift_frame
from flowdepth.train.stages import (
    optimizer_groups,
    plan_stage,
    select_trainable,
    set_warmup_lr,
    warmup_factor,
)

pytestmark = pytest.mark.usefixtures("one_thread")


def build(variant: str, **options) -> FlowDepthNet:
    torch.manual_seed(0)
    return FlowDepthNet(ModelConfig.variant(variant, **options))


def frames(batch: int = 1, height: int = 64, width: int = 96):
    generator = torch.Generator().manual_seed(4)
    image_t = torch.rand(batch, 3, height, width, generator=generator)
    return image_t, torch.roll(image_t, shifts=2, dims=-1)


def test_warmup_ramps_every_group_linearly_then_holds():
    assert [warmup_factor(step, 4) for step in range(6)] == [0.25, 0.5, 0.75, 1.0, 1.0, 1.0]
    assert warmup_factor(0, 0) == 1.0
    parameter = torch.nn.Parameter(torch.zeros(1))
    other = torch.nn.Parameter(torch.zeros(1))
    optimizer = torch.optim.Adam(
        [
            {"params": [parameter], "lr": 1.0, "base_lr": 1e-3},
            {"params": [other], "lr": 1.0, "base_lr": 1e-4},
        ]
    )
    set_warmup_lr(optimizer, 1, 4)
    assert [group["lr"] for group in optimizer.param_groups] == pytest.approx([5e-4, 5e-5])


def test_lr_scales_set_each_groups_rate():
    """The flow stage's default scales: the shared encoder and the new flow branch at 10 x lr,
    the depth decoder and pose net (trained in stage 1) at 0.3 x lr; together exactly the
    stage's trainable set. In stage 1 only the depth decoder is slowed."""
    model, pose = build("VI"), PoseNet()
    stages = TrainConfig().stages
    plan = plan_stage(1, stages[1], model)
    trainable = select_trainable(model, pose, plan)
    fast, slow = sorted(optimizer_groups(model, pose, plan, stages[1]), key=lambda g: -g["lr"])
    assert fast["lr"] == pytest.approx(10 * stages[1].lr)
    assert slow["lr"] == pytest.approx(0.3 * stages[1].lr)
    groups = model.parameter_groups()
    fast_ids = {id(p) for p in fast["params"]}
    assert {id(p) for p in groups["flow"] + groups["encoder"]} == fast_ids
    slow_ids = {id(p) for p in slow["params"]}
    assert {id(p) for p in groups["depth"] + list(pose.parameters())} == slow_ids
    grouped = [id(p) for p in fast["params"] + slow["params"]]
    assert sorted(grouped) == sorted(id(p) for p in trainable)
    first = plan_stage(0, stages[0], model)
    rates = sorted(
        (g["lr"], len(g["params"])) for g in optimizer_groups(model, pose, first, stages[0])
    )
    assert rates == [
        (pytest.approx(0.2 * stages[0].lr), len(groups["depth"])),
        (stages[0].lr, len(groups["encoder"]) + len(list(pose.parameters()))),
    ]
    plain = StageConfig("depth", epochs=1, lr=1e-4)
    (only,) = optimizer_groups(model, pose, first, plain)
    assert only["lr"] == 1e-4 and len(only["params"]) == len(select_trainable(model, pose, first))


def test_lr_scales_are_validated_and_overridable():
    config = load_config(None, ["stages.0.lr_scales.pose=2.0"])
    assert config.stages[0].lr_scales == {"depth": 0.2, "pose": 2.0}
    with pytest.raises(ConfigError, match="unknown group 'decoder'"):
        load_config(None, ["stages.0.lr_scales.decoder=0.5"])
    with pytest.raises(ConfigError, match="must be > 0"):
        load_config(None, ["stages.1.lr_scales.flow=0"])


def test_d2f_sees_the_depth_features_at_unit_scale():
    """A depth decoder whose features grew 30x (stage 1 training does that) hands D2F the
    same fused features; without the normalisation they change completely."""
    torch.manual_seed(0)
    encoder, depth = torch.randn(2, 64, 8, 12), torch.randn(2, 32, 8, 12)
    normalised = D2FFusion(64, 32, 16)
    plain = D2FFusion(64, 32, 16, normalise_inputs=False)
    plain.load_state_dict(normalised.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(
            normalised(encoder, 30 * depth), normalised(encoder, depth), rtol=1e-5, atol=1e-5
        )
        change = (plain(encoder, 30 * depth) - plain(encoder, depth)).abs().mean()
        assert change > 5 * plain(encoder, depth).abs().mean()


def test_an_untrained_flow_branch_stays_small_when_stage_one_grew_the_depth_features():
    """The first stage-2 forward after stage 1: the depth features D2F reads have grown (here
    x35, as measured after stage 1), yet the untrained flow branch predicts a few pixels,
    as with fresh features, not tens of pixels."""
    image_t, image_t1 = frames()

    def mean_flow(model: FlowDepthNet) -> tuple[float, float]:
        with torch.no_grad():
            fresh = model(image_t, image_t1).flow[0].norm(dim=1).mean()
            for block in model.depth_decoder.upconv_pre:
                block.register_forward_hook(lambda _module, _inputs, output: 35.0 * output)
            grown = model(image_t, image_t1).flow[0].norm(dim=1).mean()
        return float(fresh), float(grown)

    fresh, grown = mean_flow(build("II").train())
    assert grown < 1.5 * fresh + 0.5, (fresh, grown)
    _, unnormalised = mean_flow(build("II", d2f_input_norm=False).train())
    assert unnormalised > 3 * grown, (grown, unnormalised)


def test_an_untrained_f2d_block_is_the_identity():
    block = F2DBlock(8)
    depth = torch.randn(2, 8, 6, 10)
    first, second = torch.randn(2, 16, 6, 10), torch.randn(2, 16, 6, 10)
    flow = torch.randn(2, 2, 6, 10)
    with torch.no_grad():
        torch.testing.assert_close(block(depth, first, second, flow), depth)


def _calls(module: torch.nn.Module) -> list[int]:
    count = [0]
    module.register_forward_hook(lambda *_: count.__setitem__(0, count[0] + 1))
    return count


def test_the_depth_stage_runs_no_flow_branch_and_the_flow_stage_no_teacher():
    """F2D off (stages 1 and 2): a depth-only forward runs neither flow branch, and a flow
    forward in training runs the student only (the teacher only feeds F2D). Outputs other
    than the skipped ones are unchanged, as an untrained F2D is the identity."""
    model = build("VI").train()
    student = _calls(model.flow_branch.estimators[0])
    teacher = _calls(model.teacher.teacher.estimators[0])
    image_t, image_t1 = frames()
    with torch.no_grad():
        with_f2d = model(image_t, image_t1, backward=True)
        assert (student[0], teacher[0]) == (1, 1)
        model.enable_f2d(False)
        flow_stage = model(image_t, image_t1, backward=True)
        assert (student[0], teacher[0]) == (2, 1)
        depth_stage = model(image_t, image_t1, flow=False)
        assert (student[0], teacher[0]) == (2, 1)
    assert depth_stage.flow == [] and depth_stage.masks_t is None
    for a, b in zip(
        with_f2d.disp_t + with_f2d.flow, flow_stage.disp_t + flow_stage.flow, strict=True
    ):
        torch.testing.assert_close(a, b)
    for a, b in zip(with_f2d.disp_t, depth_stage.disp_t, strict=True):
        torch.testing.assert_close(a, b)


def test_variant_one_skips_pwc_net_in_a_depth_only_forward():
    model = build("I").train()
    calls = _calls(model.baseline.pwc)
    with torch.no_grad():
        out = model(*frames(), flow=False)
    assert calls[0] == 0 and out.flow == [] and len(out.disp_t) == 4


def test_a_shifted_frame_adds_the_shift_to_the_flow():
    generator = torch.Generator().manual_seed(2)
    frame = torch.rand(2, 3, 12, 16, generator=generator)
    shift = torch.tensor([[3.0, -2.0], [-1.0, 4.0]]).view(2, 2, 1, 1)
    shifted = shift_frame(frame, shift)
    for b in range(2):
        u, v = int(shift[b, 0]), int(shift[b, 1])
        # shifted(y + v, x + u) == frame(y, x) wherever both lie inside the image
        ys, xs = slice(max(0, -v), 12 - max(0, v)), slice(max(0, -u), 16 - max(0, u))
        moved = shifted[b, :, ys.start + v : ys.stop + v, xs.start + u : xs.stop + u]
        assert torch.equal(moved, frame[b, :, ys, xs])


def test_the_pair_shift_reaches_the_flow_branch_and_its_loss_only():
    torch.manual_seed(0)
    # eval mode: in training mode batch norm would let the shifted frame into frame t's depth
    model, pose = FlowDepthNet(ModelConfig.variant("II")).eval(), PoseNet().eval()
    seen = []
    model.register_forward_pre_hook(lambda module, args: seen.append(args[1].clone()))
    color = torch.rand(2, 3, 3, 64, 64)
    K = torch.eye(4).repeat(2, 1, 1)
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2] = 37.0, 123.0, 32.0, 32.0
    batch = {"color": color, "color_aug": color, "K": K, "inv_K": torch.linalg.inv(K)}
    terms = {}
    for limit in (0, 3):
        objective = TrainingObjective(model, pose, LossConfig(flow_pair_shift=limit), (0, -1, 1))
        generator = torch.Generator().manual_seed(4)
        with torch.no_grad():
            _, terms[limit] = objective(batch, flow_loss=True, occlusion=False, generator=generator)
    assert torch.equal(seen[0], color[:, 2])  # frame t+1 as given without the shift
    assert not torch.equal(seen[1], color[:, 2])  # shifted with it
    assert terms[0]["depth"] == terms[3]["depth"]  # the depth loss reads the unshifted frames
    assert terms[0]["flow"] != terms[3]["flow"]
    with pytest.raises(ConfigError, match="flow_pair_shift"):
        load_config(None, ["loss.flow_pair_shift=-1"])
