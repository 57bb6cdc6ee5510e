"""The paper's three training stages: which parameters train, which losses apply.

| stage   | trains                                        | losses        | EMA teacher |
|---------|-----------------------------------------------|---------------|-------------|
| `depth` | encoder, depth decoder, pose net              | depth         | no          |
| `flow`  | + flow decoder, D2F, dual-head masks          | depth + flow  | yes (if the variant has EMA) |
| `f2d`   | + F2D                                         | depth + flow  | yes (if the variant has EMA) |

Variant I (separate monodepth2 + PWC-Net) has no D2F/F2D: its ``depth`` stage trains the
depth net and pose net, ``flow`` adds the separate PWC-Net, and ``f2d`` fine-tunes both at
the stage's learning rate. Every stage freezes everything, unfreezes its set, and builds a
fresh Adam over exactly that set (so Adam moments never leak from one stage's parameter
set into the next).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .config import OptimizerConfig, StageConfig

# Parameter groups of ``FlowDepthNet.parameter_groups()`` that each stage trains.
STAGE_GROUPS: dict[str, tuple[str, ...]] = {
    "depth": ("encoder", "depth"),
    "flow": ("encoder", "depth", "flow"),
    "f2d": ("encoder", "depth", "flow", "f2d"),
}


@dataclass(frozen=True)
class StagePlan:
    """What a stage does; ``index`` is its position in the config's stage list."""

    index: int
    name: str
    groups: tuple[str, ...]
    flow_loss: bool
    updates_teacher: bool


def plan_stage(index: int, stage: StageConfig, model: nn.Module) -> StagePlan:
    """Resolve a stage config against the model (does the variant have an EMA teacher?)."""
    trains_flow = stage.name in ("flow", "f2d")
    return StagePlan(
        index=index,
        name=stage.name,
        groups=STAGE_GROUPS[stage.name],
        flow_loss=trains_flow,
        updates_teacher=trains_flow and has_teacher(model),
    )


def has_teacher(model: nn.Module) -> bool:
    """True when the model keeps an EMA teacher copy of its flow branch."""
    return getattr(model, "teacher", None) is not None


def select_trainable(model: nn.Module, pose_net: nn.Module, plan: StagePlan) -> list[nn.Parameter]:
    """Freeze every parameter, unfreeze the stage's groups (+ the pose net); return them.

    The returned list has a stable order (groups in stage order, then pose), which the
    optimiser state relies on when it is restored from a checkpoint.
    """
    for parameter in model.parameters():
        parameter.requires_grad_(False)
    for parameter in pose_net.parameters():
        parameter.requires_grad_(False)
    groups = model.parameter_groups()
    missing = [name for name in plan.groups if name not in groups]
    if missing:
        raise KeyError(f"model.parameter_groups() lacks {missing}; it has {sorted(groups)}")
    trainable: list[nn.Parameter] = []
    seen: set[int] = set()
    for name in plan.groups:
        for parameter in groups[name]:
            if id(parameter) not in seen:
                seen.add(id(parameter))
                trainable.append(parameter)
    trainable.extend(pose_net.parameters())
    for parameter in trainable:
        parameter.requires_grad_(True)
    if hasattr(model, "set_stage"):
        model.set_stage(plan.name)
    return trainable


def build_optimizer(
    parameters: list[nn.Parameter], stage: StageConfig, options: OptimizerConfig
) -> torch.optim.Adam:
    """Adam over ``parameters`` at the stage's learning rate."""
    return torch.optim.Adam(
        parameters,
        lr=stage.lr,
        betas=tuple(options.betas),
        eps=options.eps,
        weight_decay=options.weight_decay,
    )
