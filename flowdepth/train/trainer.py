"""The staged trainer: data order, optimiser steps, EMA, logging, checkpoints, resume, DDP.

Data order is a pure function of ``(seed, stage, epoch)`` (:class:`ResumableSampler`), each
sample's augmentation a pure function of ``(seed, stage, epoch, index)`` (:class:`SeededSamples`,
so DataLoader workers do not matter), and a checkpoint records the position inside the epoch
plus every RNG state (torch, numpy, python, the loss's tie-break generator, per rank). A
resumed run therefore takes exactly the steps an uninterrupted run would have taken: the next
loss is bitwise equal on the same machine, world size and thread count.

Under torchrun every rank runs this same code; only rank 0 writes files. Gradients are
averaged by DDP, so all ranks apply identical Adam steps and the EMA teacher, updated from
identical students, stays identical too.
"""

from __future__ import annotations

import contextlib
import math
import random
import time
import warnings
from collections.abc import Iterator
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from .checkpoint import (
    capture_rng_state,
    copy_checkpoint,
    load_checkpoint,
    restore_rng_state,
    save_checkpoint,
)
from .config import StageConfig, TrainConfig
from .data import SeededSamples, build_train_dataset
from .distributed import (
    DistributedContext,
    ResumableSampler,
    any_rank_true,
    broadcast_buffers,
    gather_objects,
    init_distributed,
)
from .metrics import MetricsLog, MetricWindow
from .objective import TrainingObjective
from .precision import resolve_precision
from .stages import (
    StagePlan,
    build_optimizer,
    optimizer_groups,
    plan_stage,
    select_trainable,
    set_warmup_lr,
)
from .state import NonFiniteLossError, TrainResult, TrainState, resolve_resume_path
from .tensorboard import TensorBoardLog, training_panel
from .validation import HIGHER_IS_BETTER, validate, validation_dataset

# Spreads the sampler seeds of different stages apart (stage k, epoch e -> k * this + e).
_STAGE_EPOCH_STRIDE = 100_003
_PROGRESS_TERMS = ("loss", "depth", "flow")
# The variant tag of a checkpoint that holds only a finished depth stage.
DEPTH_STAGE = "depth stage"
# The settings a depth stage depends on, besides the stage itself.
_DEPTH_STAGE_INPUTS = ("model", "data", "loss", "optimizer", "batch_size", "seed", "precision")

__all__ = ["NonFiniteLossError", "TrainResult", "TrainState", "Trainer", "build_networks"]


def build_networks(config: TrainConfig) -> tuple[nn.Module, nn.Module]:
    """The depth + flow network of ``config.variant`` and a fresh pose network."""
    from flowdepth.models import FlowDepthNet, ModelConfig, PoseNet

    model_config = ModelConfig.variant(
        config.variant,
        ema_decay=config.ema_decay,
        ema_window=config.model.ema_window,
        d2f_input_norm=config.model.d2f_input_norm,
        cost_volume_norm=config.model.cost_volume_norm,
        mask_activation=config.model.mask_activation,
        min_depth=config.model.min_depth,
        max_depth=config.model.max_depth,
        pretrained_encoder_path=config.model.pretrained_encoder,
    )
    return FlowDepthNet(model_config), PoseNet(config.model.pretrained_encoder)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


class _StageLog:
    """The metrics rows of one stage: a row every ``log_every`` global steps, with the mean of
    each term and the steps per second since the previous row."""

    def __init__(self, trainer: Trainer, plan: StagePlan, optimizer: torch.optim.Optimizer):
        self.trainer, self.plan, self.optimizer = trainer, plan, optimizer
        self.window = MetricWindow()
        self.since = time.perf_counter()

    def add(self, terms: dict[str, float]) -> None:
        self.window.add(terms)
        if self.trainer.state.global_step % self.trainer.config.log_every == 0:
            self.flush()

    def flush(self) -> None:
        if not self.window.steps:
            return
        now = time.perf_counter()
        self.trainer._log(self.plan, self.optimizer, self.window, now - self.since)
        self.since = now


class Trainer:
    """Runs ``config.stages`` in order on ``dataset`` (default: the one ``config.data`` names).

    Args:
        config: the run's configuration.
        dataset: a map-style dataset of training samples (``KittiRawDataset`` items);
            built from ``config.data`` when None.
    """

    def __init__(self, config: TrainConfig, *, dataset: Dataset | None = None) -> None:
        self.config = config
        self.context: DistributedContext = init_distributed(config.device)
        self.device = self.context.device
        if config.threads is not None:
            torch.set_num_threads(config.threads)
        seed_everything(config.seed)  # identical initial weights on every rank
        self.model, self.pose_net = build_networks(config)
        self.model.to(self.device)
        self.pose_net.to(self.device)
        self.precision = resolve_precision(config.precision, self.device)
        self.objective = TrainingObjective(
            self.model, self.pose_net, config.loss, config.data.frame_offsets, self.precision
        )
        seed_everything(config.seed + 1_000_003 * self.context.rank)  # per-rank augmentation
        self.loss_generator = torch.Generator(device=self.device)
        self.loss_generator.manual_seed(config.seed + self.context.rank)

        if dataset is None:
            dataset = build_train_dataset(config.data, self.context)
        self.dataset = SeededSamples(dataset, config.seed)
        self.sampler = ResumableSampler(
            self.dataset,
            num_replicas=self.context.world_size,
            rank=self.context.rank,
            seed=config.seed,
        )
        self.steps_per_epoch = self.sampler.num_samples // config.batch_size
        if self.steps_per_epoch == 0:
            raise ValueError(
                f"the training set has {len(self.dataset)} samples: fewer than batch_size "
                f"({config.batch_size}) x processes ({self.context.world_size})"
            )

        self.run_dir = Path(config.output_dir)
        self.checkpoint_dir = self.run_dir / "checkpoints"
        self.metrics = MetricsLog(self.run_dir / "metrics.jsonl")
        self.validation_log = MetricsLog(self.run_dir / "validation.jsonl")
        self.validation_set = validation_dataset(config) if config.validation.every else None
        self._validated_at: int | None = None
        self.tensorboard: TensorBoardLog | None = None
        if config.logging.tensorboard and self.context.is_main:
            self.tensorboard = TensorBoardLog(self.run_dir / "tensorboard")
        self.state = TrainState()
        self.last_checkpoint: Path | None = None
        self._optimizer_state: dict[str, Any] | None = None
        if config.resume:
            self._resume(resolve_resume_path(config.resume))

    # --- schedule ---------------------------------------------------------------------

    def stage_length(self, stage: StageConfig) -> int:
        """Optimiser steps of a stage: its epochs, capped by ``max_steps``."""
        steps = stage.epochs * self.steps_per_epoch
        return steps if stage.max_steps is None else min(steps, stage.max_steps)

    def fit(self, stop_after_steps: int | None = None) -> TrainResult:
        """Train the remaining stages (all of them, or from the resumed position).

        Args:
            stop_after_steps: stop (and checkpoint) after this many steps of this call,
                as an interruption would; None runs to the end of the schedule.
        """
        if self.context.is_main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            self.config.save(self.run_dir / "config.json")
            self.metrics.truncate_after(self.state.global_step)
            self.validation_log.truncate_after(self.state.global_step)
        result = TrainResult(self.run_dir, 0, 0, False, None)
        budget = math.inf if stop_after_steps is None else stop_after_steps
        while self.state.stage_index < len(self.config.stages):
            if len(result.losses) >= budget:
                break
            if not self._run_stage(result, budget):
                break
        broadcast_buffers(self.objective, self.context)
        if self.tensorboard is not None:
            self.tensorboard.writer.flush()
        result.completed = self.state.stage_index >= len(self.config.stages)
        result.global_step = self.state.global_step
        result.stage_index = self.state.stage_index
        result.checkpoint = self.last_checkpoint
        return result

    def _run_stage(self, result: TrainResult, budget: float) -> bool:
        """Run the current stage to its end (True) or until ``budget`` steps (False)."""
        index = self.state.stage_index
        stage = self.config.stages[index]
        plan = plan_stage(index, stage, self.model)
        parameters = select_trainable(self.model, self.pose_net, plan)
        optimizer = self._stage_optimizer(plan, stage)
        step_module = self._wrap(self.objective)
        step_module.train()
        log = _StageLog(self, plan, optimizer)
        with self._progress_bar(index, stage) as bar:
            finished = self._train_steps(
                step_module, optimizer, parameters, plan, result, budget, log, bar
            )
        log.flush()  # the steps since the last row
        if not finished:
            self._save("last.pt", optimizer)
            return False
        if self.validation_set is not None and self._validated_at != self.state.global_step:
            self._validate(plan, optimizer)  # each stage ends validated
        self._finish_stage(index, stage)
        return True

    def _stage_optimizer(self, plan: StagePlan, stage: StageConfig) -> torch.optim.Optimizer:
        """A fresh optimiser over the stage's groups, or the saved one when resuming mid-stage."""
        optimizer = build_optimizer(
            optimizer_groups(self.model, self.pose_net, plan, stage), self.config.optimizer
        )
        if self._optimizer_state is not None:
            optimizer.load_state_dict(self._optimizer_state)
            self._optimizer_state = None
        return optimizer

    @contextlib.contextmanager
    def _progress_bar(self, index: int, stage: StageConfig) -> Iterator[tqdm]:
        bar = tqdm(
            total=self.stage_length(stage),
            initial=self.state.stage_step,
            desc=f"stage {index + 1}/{len(self.config.stages)} {stage.name}",
            dynamic_ncols=True,
            disable=not (self.context.is_main and self.config.progress),
        )
        try:
            yield bar
        finally:
            bar.close()

    def _train_steps(
        self,
        step_module: nn.Module,
        optimizer: torch.optim.Optimizer,
        parameters: list[nn.Parameter],
        plan: StagePlan,
        result: TrainResult,
        budget: float,
        log: _StageLog,
        bar: tqdm,
    ) -> bool:
        """Steps of the current stage, epoch after epoch, until the stage ends (True) or this
        fit has taken ``budget`` steps (False)."""
        total = self.stage_length(self.config.stages[plan.index])
        while self.state.stage_step < total:
            for batch in self._epoch_loader(plan.index):
                terms = self._train_step(step_module, optimizer, parameters, plan, batch)
                self._advance()
                result.losses.append(terms["loss"])
                result.final_terms = terms
                log.add(terms)
                self._log_panel(batch)
                bar.update(1)
                bar.set_postfix(
                    {k: f"{terms[k]:.4g}" for k in _PROGRESS_TERMS if k in terms}, refresh=False
                )
                if self.state.stage_step >= total:
                    break
                if len(result.losses) >= budget:
                    return False
                if self._validation_due():  # before last.pt, so that holds the best so far
                    self._validate(plan, optimizer)
                every = self.config.checkpoint_every
                if every and self.state.global_step % every == 0:
                    self._save("last.pt", optimizer)
            if self.state.batch_in_epoch >= self.steps_per_epoch:
                self.state.epoch += 1
                self.state.batch_in_epoch = 0
        return True

    def _finish_stage(self, index: int, stage: StageConfig) -> None:
        """Move the state to the next stage and write the stage's checkpoint (also last.pt)."""
        self.state = TrainState(
            stage_index=index + 1,
            global_step=self.state.global_step,
            ema_updates=self.state.ema_updates,
            flow_steps=self.state.flow_steps,
            best_validation=self.state.best_validation,
        )
        stage_file = self._save(f"stage{index + 1}_{stage.name}.pt", None)
        if self.context.is_main:
            copy_checkpoint(stage_file, self.checkpoint_dir / "last.pt")
        self.last_checkpoint = self.checkpoint_dir / "last.pt"

    def _wrap(self, module: nn.Module) -> nn.Module:
        """DDP around the objective, rebuilt per stage: DDP fixes its parameter set when built."""
        if not self.context.distributed:
            return module
        device_ids = [self.device.index] if self.device.type == "cuda" else None
        return DistributedDataParallel(module, device_ids=device_ids)

    def _epoch_loader(self, stage_index: int) -> DataLoader:
        epoch_key = stage_index * _STAGE_EPOCH_STRIDE + self.state.epoch
        self.sampler.set_position(epoch_key, self.state.batch_in_epoch * self.config.batch_size)
        self.dataset.epoch_key = epoch_key
        # A private generator: otherwise each new iterator draws its worker base seed from the
        # global torch RNG, which would shift the RNG stream of a resumed run.
        generator = torch.Generator()
        generator.manual_seed(
            hash((self.config.seed, stage_index, self.state.epoch, self.context.rank)) % 2**63
        )
        return DataLoader(
            self.dataset,
            batch_size=self.config.batch_size,
            sampler=self.sampler,
            drop_last=True,
            num_workers=self.config.data.num_workers,
            pin_memory=self.device.type == "cuda",
            generator=generator,
        )

    def _advance(self) -> None:
        self.state.batch_in_epoch += 1
        self.state.stage_step += 1
        self.state.global_step += 1

    # --- one step ------------------------------------------------------------------------

    def _train_step(
        self,
        step_module: nn.Module,
        optimizer: torch.optim.Optimizer,
        parameters: list[nn.Parameter],
        plan: StagePlan,
        batch: dict[str, Any],
    ) -> dict[str, float]:
        batch = {
            k: v.to(self.device, non_blocking=True) if isinstance(v, torch.Tensor) else v
            for k, v in batch.items()
        }
        occlusion = self.state.flow_steps >= self.config.loss.flow_occlusion_after
        loss, terms = step_module(
            batch, flow_loss=plan.flow_loss, occlusion=occlusion, generator=self.loss_generator
        )
        values = dict(zip(terms, torch.stack(list(terms.values())).tolist(), strict=True))
        self._check_finite(values, plan)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self._check_gradients(parameters, plan)
        set_warmup_lr(optimizer, self.state.stage_step, self.config.optimizer.warmup_steps)
        optimizer.step()
        if plan.updates_teacher:
            self.model.update_teacher(self.state.ema_updates)
            self.state.ema_updates += 1
        if plan.flow_loss:
            self.state.flow_steps += 1
        return values

    def _check_finite(self, values: dict[str, float], plan: StagePlan) -> None:
        """Stop every rank together when any rank's loss has a NaN/Inf term."""
        bad = [name for name, value in values.items() if not math.isfinite(value)]
        if not any_rank_true(bool(bad), self.context):
            return
        step = self.state.global_step + 1
        if bad:
            # Sub-terms first: they say where the NaN came from; the sums only inherit it.
            bad.sort(key=lambda name: ("/" not in name, name))
            what = ", ".join(f"{name}={values[name]}" for name in bad)
        else:
            what = "on another process"
        raise NonFiniteLossError(
            f"non-finite loss at step {step} (stage {plan.index + 1} '{plan.name}'): {what}; "
            f"training stopped, last good checkpoint: {self._last_good()}"
        )

    def _check_gradients(self, parameters: list[nn.Parameter], plan: StagePlan) -> None:
        grads = [p.grad for p in parameters if p.grad is not None]
        if not grads:
            return
        clip = self.config.optimizer.grad_clip_norm
        if clip is not None:
            norm = nn.utils.clip_grad_norm_(parameters, clip)
        else:
            norm = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
        if not math.isfinite(float(norm)):  # identical on every rank: DDP averaged the grads
            raise NonFiniteLossError(
                f"non-finite gradient at step {self.state.global_step + 1} (stage "
                f"{plan.index + 1} '{plan.name}'): the loss was finite but its gradient norm is "
                f"{float(norm)}; training stopped, last good checkpoint: {self._last_good()}"
            )

    def _last_good(self) -> str:
        return str(self.last_checkpoint) if self.last_checkpoint else "none written yet"

    # --- logging and checkpoints ---------------------------------------------------------

    def _log(
        self,
        plan: StagePlan,
        optimizer: torch.optim.Optimizer,
        window: MetricWindow,
        seconds: float,
    ) -> None:
        steps = window.steps
        means = window.flush()
        if not self.context.is_main:
            return
        row = {
            "step": self.state.global_step,
            "stage": plan.name,
            "stage_index": plan.index,
            "epoch": self.state.epoch,
            "lr": optimizer.param_groups[0]["lr"],
            "steps_per_second": steps / seconds if seconds > 0 else None,
            **means,
        }
        self.metrics.write(row)
        if self.tensorboard is not None:
            self.tensorboard.scalars(row)

    def _validation_due(self) -> bool:
        every = self.config.validation.every
        return bool(every) and self.state.global_step % every == 0

    def _validate(self, plan: StagePlan, optimizer: torch.optim.Optimizer) -> None:
        """Score the network on the validation split (every rank: the weights are the same
        everywhere), log it, and save ``best.pt`` when it beats the best so far."""
        options = self.config.validation
        metrics = validate(self.model, self.validation_set, options.max_images)
        self._validated_at = self.state.global_step
        if self.context.is_main:
            row = {"step": self.state.global_step, "stage": plan.name, **metrics}
            self.validation_log.write(row)
            if self.tensorboard is not None:
                self.tensorboard.scalars(row, group="val")
        value, best = metrics[options.metric], self.state.best_validation
        higher_is_better = options.metric in HIGHER_IS_BETTER
        if best is None or (value > best if higher_is_better else value < best):
            self.state.best_validation = value
            self._save("best.pt", optimizer, as_last=False)

    def _log_panel(self, batch: dict[str, Any]) -> None:
        """Every ``logging.image_every`` steps, the panel of the batch's first sample."""
        if self.tensorboard is None or self.state.global_step % self.config.logging.image_every:
            return
        panel = training_panel(self.model, batch, tuple(self.config.data.frame_offsets))
        self.tensorboard.panel(self.state.global_step, panel)

    def _save(
        self, name: str, optimizer: torch.optim.Optimizer | None, *, as_last: bool = True
    ) -> Path:
        """Write a checkpoint on rank 0 (every rank must call: RNG states are gathered);
        ``as_last``: it is the one a crash would resume from (``best.pt`` is not)."""
        path = self.checkpoint_dir / name
        position = self._position()
        if self.context.is_main:
            save_checkpoint(
                path,
                {
                    "variant": self.config.variant,
                    "model": self.model.state_dict(),
                    "optimizer": None if optimizer is None else optimizer.state_dict(),
                    **position,
                },
            )
        if as_last:
            self.last_checkpoint = path
        return path

    def _position(self) -> dict[str, Any]:
        """The pose net, the schedule position and every rank's RNG states, as saved in a
        checkpoint (every rank must call: the states are gathered)."""
        broadcast_buffers(self.objective, self.context)
        return {
            "pose": self.pose_net.state_dict(),
            "state": asdict(self.state),
            "world_size": self.context.world_size,
            "rng": gather_objects(capture_rng_state(), self.context),
            "loss_generator": gather_objects(self.loss_generator.get_state(), self.context),
            "config": self.config.to_dict(),
        }

    def _resume(self, path: Path) -> None:
        checkpoint = load_checkpoint(path, expected_variant=self.config.variant)
        self.model.load_state_dict(checkpoint["model"])
        self._restore_position(checkpoint, path)
        if self.state.stage_index > len(self.config.stages):
            raise ValueError(
                f"checkpoint {path} is past stage {self.state.stage_index}, but the config "
                f"has only {len(self.config.stages)} stages"
            )
        saved_names = [s["name"] for s in checkpoint["config"]["stages"]]
        names = [s.name for s in self.config.stages]
        if saved_names[: self.state.stage_index + 1] != names[: self.state.stage_index + 1]:
            warnings.warn(
                f"resuming {path}: its stages were {saved_names}, this config has {names}",
                stacklevel=2,
            )
        self._optimizer_state = checkpoint["optimizer"]
        self.last_checkpoint = path

    def _restore_position(self, checkpoint: dict[str, Any], path: Path) -> None:
        """Inverse of :meth:`_position`: pose net, schedule position, this rank's RNG states."""
        self.pose_net.load_state_dict(checkpoint["pose"])
        self.state = TrainState(**checkpoint["state"])
        rank = self.context.rank
        saved_world = checkpoint["world_size"]
        if saved_world != self.context.world_size:
            warnings.warn(
                f"resuming {path} written by {saved_world} processes with "
                f"{self.context.world_size}: the data order will differ from the original run",
                stacklevel=2,
            )
        source = rank if rank < saved_world else 0
        restore_rng_state(checkpoint["rng"][source])
        self.loss_generator.set_state(checkpoint["loss_generator"][source])

    # --- a depth stage shared between variants ---------------------------------------------

    def save_depth_stage(self, path: str | Path) -> Path:
        """Write the state after the depth stage, which this run must just have finished:
        the depth network (:meth:`FlowDepthNet.depth_network`), the pose net, the schedule
        position and the RNG states, without the variant's flow branch. Any variant's run
        with the same seed, data and depth stage can start from it
        (:meth:`start_from_depth_stage`): the depth stage trains nothing that differs
        between the variants."""
        if self.state.stage_index != 1 or self.config.stages[0].name != "depth":
            raise ValueError(
                "save_depth_stage needs a run that has just finished its first stage, the "
                f"depth stage; this one is at stage index {self.state.stage_index} of "
                f"{[s.name for s in self.config.stages]}"
            )
        path = Path(path)
        position = self._position()
        if self.context.is_main:
            depth = self.model.depth_network().state_dict()
            save_checkpoint(path, {"variant": DEPTH_STAGE, "depth_network": depth, **position})
        return path

    def start_from_depth_stage(self, path: str | Path) -> None:
        """Start at the second stage from a depth stage that :meth:`save_depth_stage` wrote
        (in any variant's run with this seed, data and depth stage): its depth network, pose
        net, position and RNG states replace this run's; the flow branch keeps the initial
        weights this variant's seed gave it."""
        path = Path(path)
        checkpoint = load_checkpoint(path, expected_variant=DEPTH_STAGE)
        saved, ours = checkpoint["config"], self.config.to_dict()
        differ = [key for key in _DEPTH_STAGE_INPUTS if saved[key] != ours[key]]
        if saved["stages"][0] != ours["stages"][0]:
            differ.append("stages.0")
        if differ:
            raise ValueError(
                f"{path} was trained with other {differ} than this run has; a depth stage "
                "can only start runs that would have trained the same one"
            )
        self.model.depth_network().load_state_dict(checkpoint["depth_network"])
        self._restore_position(checkpoint, path)
