"""bfloat16 training: autocast networks, float32 masters and losses, and ``auto``'s choice."""

from __future__ import annotations

import json

import pytest
import torch

from flowdepth.models.outputs import FlowDepthOutput
from flowdepth.train import load_config
from flowdepth.train import precision as precision_module
from flowdepth.train.cli import config_from_args
from flowdepth.train.config import ConfigError, LossConfig
from flowdepth.train.objective import TrainingObjective
from flowdepth.train.precision import as_float32, resolve_precision
from flowdepth.train.trainer import build_networks


@pytest.mark.parametrize("fast_cpu", [True, False])
def test_auto_picks_bfloat16_only_on_a_cpu_that_runs_it_fast(monkeypatch, fast_cpu):
    monkeypatch.setattr(precision_module, "cpu_has_fast_bfloat16", lambda: fast_cpu)
    chosen = resolve_precision("auto", torch.device("cpu"))
    assert chosen == ("bfloat16" if fast_cpu else "float32")
    assert resolve_precision("float32", torch.device("cpu")) == "float32"
    assert resolve_precision("bfloat16", torch.device("cpu")) == "bfloat16"


def test_precision_is_checked_and_reaches_the_config_from_the_cli():
    with pytest.raises(ConfigError, match="precision must be one of float32, bfloat16, auto"):
        load_config(None, [f"precision={json.dumps('half')}"])
    with pytest.raises(ValueError, match="precision must be one of"):
        resolve_precision("half", torch.device("cpu"))
    config, _ = config_from_args(["--precision", "bfloat16"])
    assert config.precision == "bfloat16"
    assert config_from_args([])[0].precision == "float32"


def test_as_float32_casts_every_tensor_of_an_output():
    half = torch.ones(1, 2, 4, 4, dtype=torch.bfloat16)
    output = FlowDepthOutput(
        disp_t=[half, half.float()], disp_t1=[], flow=[half], flow_backward=None, masks_t=[half]
    )
    cast = as_float32(output)
    assert isinstance(cast, FlowDepthOutput) and cast.flow_backward is None
    assert all(t.dtype == torch.float32 for t in [*cast.disp_t, *cast.flow, *cast.masks_t])
    pair = as_float32((half, {"a": half}, 3))
    assert pair[0].dtype == torch.float32 and pair[1]["a"].dtype == torch.float32 and pair[2] == 3


def _objective(precision: str, variant: str = "VI"):
    torch.manual_seed(0)
    config = load_config(None, [f"variant={json.dumps(variant)}"])
    model, pose_net = build_networks(config)
    return TrainingObjective(model, pose_net, LossConfig(), (0, -1, 1), precision)


def _batch(height=64, width=64):
    generator = torch.Generator().manual_seed(1)
    color = torch.rand(1, 3, 3, height, width, generator=generator)
    intrinsics = torch.eye(4).unsqueeze(0)
    intrinsics[:, 0, 0], intrinsics[:, 1, 1] = width * 0.6, height * 1.2
    intrinsics[:, 0, 2], intrinsics[:, 1, 2] = width / 2, height / 2
    return {"color": color, "color_aug": color, "K": intrinsics, "inv_K": intrinsics.inverse()}


@pytest.mark.slow
def test_bfloat16_step_runs_convolutions_in_bfloat16_and_keeps_float32_masters():
    """One flow step of VI in bfloat16: convolutions see bfloat16 (hooks), the loss and every
    term are float32, every gradient lands float32 on the float32 weights, and the loss is the
    float32 loss within bfloat16's rounding."""
    torch.set_num_threads(1)
    reference = _objective("float32")
    objective = _objective("bfloat16")
    objective.load_state_dict(reference.state_dict())
    convolution_dtypes = set()
    for module in objective.modules():
        if isinstance(module, torch.nn.Conv2d):
            module.register_forward_hook(lambda m, i, out: convolution_dtypes.add(out.dtype))
    batch = _batch()
    loss, terms = objective(batch, flow_loss=True, occlusion=True)
    want, _ = reference(batch, flow_loss=True, occlusion=True)
    assert convolution_dtypes == {torch.bfloat16}
    assert loss.dtype == torch.float32 and all(t.dtype == torch.float32 for t in terms.values())
    loss.backward()
    parameters = [p for p in objective.parameters() if p.grad is not None]
    assert parameters and all(p.dtype == p.grad.dtype == torch.float32 for p in parameters)
    assert all(torch.isfinite(p.grad).all() for p in parameters)
    torch.testing.assert_close(loss, want, rtol=0.05, atol=0.0)
