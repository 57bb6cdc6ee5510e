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
set into the next), with an optional linear warm-up of the learning rate and per-group rate
scales (``StageConfig.lr_scales``).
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
    if hasattr(model, "enable_f2d"):
        model.enable_f2d("f2d" in plan.groups)
    return trainable


def optimizer_groups(
    model: nn.Module, pose_net: nn.Module, plan: StagePlan, stage: StageConfig
) -> list[dict]:
    """Adam parameter groups of a stage: each of its parameter groups (and the pose net) at
    ``stage.lr * stage.lr_scales.get(group, 1)``, groups of equal rate merged.

    The parameters are those :func:`select_trainable` returns, in its order.
    """
    groups = model.parameter_groups()
    named = [(name, groups[name]) for name in plan.groups]
    named.append(("pose", list(pose_net.parameters())))
    by_rate: dict[float, list[nn.Parameter]] = {}
    seen: set[int] = set()
    for name, parameters in named:
        rate = stage.lr * stage.lr_scales.get(name, 1.0)
        for parameter in parameters:
            if id(parameter) not in seen:
                seen.add(id(parameter))
                by_rate.setdefault(rate, []).append(parameter)
    return [{"params": params, "lr": rate, "base_lr": rate} for rate, params in by_rate.items()]


def build_optimizer(groups: list[dict], options: OptimizerConfig) -> torch.optim.Adam:
    """Adam over the parameter ``groups`` of :func:`optimizer_groups`."""
    return torch.optim.Adam(
        groups,
        betas=tuple(options.betas),
        eps=options.eps,
        weight_decay=options.weight_decay,
    )


def warmup_factor(stage_step: int, warmup_steps: int) -> float:
    """Learning-rate factor of a stage's step ``stage_step`` (from 0): a linear ramp from
    ``1 / warmup_steps`` to 1 over the first ``warmup_steps`` steps, then 1."""
    if warmup_steps <= 0:
        return 1.0
    return min(1.0, (stage_step + 1) / warmup_steps)


def set_warmup_lr(optimizer: torch.optim.Optimizer, stage_step: int, warmup_steps: int) -> None:
    """Set every group's ``lr`` to its ``base_lr`` times :func:`warmup_factor`."""
    factor = warmup_factor(stage_step, warmup_steps)
    for group in optimizer.param_groups:
        group["lr"] = group["base_lr"] * factor
