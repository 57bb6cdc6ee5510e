"""Training configuration: typed dataclasses, loaded from JSON (or YAML) plus CLI overrides.

One dataclass per concern (data, losses, stages, optimiser), gathered in :class:`TrainConfig`.
Defaults follow the paper (Sec. III-D): stage 1 ``depth`` 20 epochs at 1e-4, stage 2 ``flow``
20 epochs at 1e-4, stage 3 ``f2d`` 5 epochs at 1e-5, Adam. Image size and batch size default
to values that run on a 2-core CPU; the paper used 1024x320.

Overrides are ``dotted.key=value`` strings; the value is parsed as JSON when it is valid JSON
(``1``, ``1e-4``, ``null``, ``[1, 2]``, ``true``) and taken as a plain string otherwise
(``variant=VI``). List items are addressed by index: ``stages.0.max_steps=2``.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..data.images import FRAME_EXTENSIONS
from ..evaluate.depth_metrics import DEPTH_METRIC_NAMES
from .precision import TRAIN_PRECISIONS

STAGE_NAMES = ("depth", "flow", "f2d")
# The Eigen depth metrics validation can select best.pt by (a1..a3: higher is better).
VALIDATION_METRICS = DEPTH_METRIC_NAMES
VARIANTS = ("I", "II", "III", "IV", "V", "VI")


class ConfigError(ValueError):
    """A configuration file or override is invalid; the message names the key."""


@dataclass
class DataConfig:
    """Where the frames come from and at which size the network sees them.

    ``root`` is a KITTI-raw tree (monodepth2 layout) with ``splits/<split>/train_files.txt``.
    When ``generate_if_missing`` is set and the split file does not exist, the synthetic
    default dataset is rendered into ``root``'s parent first (``<parent>/raw`` is its KITTI-raw
    tree), so a plain ``flowdepth train`` works without a download. ``img_ext``: the frames'
    extension, ``.png`` or ``.jpg``/``.jpeg`` (monodepth2's KITTI preparation writes JPEG);
    None detects it from the first training frame.
    """

    root: str = "data/synthetic/raw"
    split: str = "eigen_zhou"
    train_file: str = "train_files.txt"
    height: int = 128
    width: int = 416
    frame_offsets: tuple[int, ...] = (0, -1, 1)
    augment: bool = True
    num_workers: int = 0
    generate_if_missing: bool = True
    img_ext: str | None = None


@dataclass
class LossConfig:
    """Weights of the loss terms (the switches beyond the paper: docs/training.md).

    ``flow_supervision``: ``"unsupervised"`` (photometric + occlusion + smoothness, the
    default), ``"supervised"`` (multi-scale EPE; the batches must carry ``flow_gt``) or
    ``"auto"`` (supervised whenever a batch carries ``flow_gt``). ``flow_smoothness`` is
    the unsupervised loss's ``smooth_weight`` (ARFlow's KITTI value, 50); ``flow_census``
    swaps SSIM + L1 for the census distance in the flow photometric term.
    ``flow_occlusion_after``: flow-training steps before the forward-backward occlusion mask
    is applied (UFlow's ``occ_after_num_steps``); until then every pixel counts. A fresh
    network's two flows disagree everywhere, so the mask would otherwise hide every pixel.
    ``flow_photometric_upsample``: each coarse flow level is bilinearly upsampled by this
    factor (capped at the image size) before its photometric term, as ARFlow does, so every
    level of a small image gets a photometric signal; 1 compares each level at its own size.
    ``flow_pair_shift``: in the flow stages, translate frame t+1 of every training pair by a
    random whole number of pixels in ``[-flow_pair_shift, flow_pair_shift]`` per axis before
    the network and the flow loss see it (the depth loss keeps the unshifted frames): flow the
    first frame's appearance cannot predict, so the flow branch has to match (0: off;
    docs/training.md).
    ``flow_matching_weight``: in the flow stages, add this weight times the supervised
    multi-scale EPE on pairs made from frame t and a random smooth flow of scale
    ``flow_matching_motion`` px (:mod:`flowdepth.train.matching_pairs`; the flow is known
    exactly, so no dataset ground truth is used; 0: off).
    """

    depth_weight: float = 1.0
    flow_weight: float = 1.0
    depth_smoothness: float = 1e-3
    automask: bool = True
    flow_smoothness: float = 50.0
    flow_census: bool = False
    flow_occlusion_after: int = 500
    flow_supervision: str = "unsupervised"
    flow_photometric_upsample: int = 4
    flow_pair_shift: int = 0
    flow_matching_weight: float = 0.1
    flow_matching_motion: float = 6.0


@dataclass
class StageConfig:
    """One training stage: which parts train (``name``), for how long, at which rate.

    ``name``: ``"depth"`` (encoder + depth decoder + pose), ``"flow"`` (+ flow decoder, D2F,
    dual-head masks; EMA teacher updates) or ``"f2d"`` (+ F2D). The stage ends after
    ``epochs`` epochs or ``max_steps`` optimiser steps, whichever comes first.
    ``lr_scales`` multiplies the learning rate of named parameter groups (``encoder``,
    ``depth`` = the depth decoder, ``flow``, ``f2d``, ``pose``; missing ones keep ``lr``),
    e.g. ``{"depth": 0.2}`` or, on the command line, ``stages.0.lr_scales.depth=0.2``.
    """

    name: str
    epochs: int
    lr: float
    max_steps: int | None = None
    lr_scales: dict[str, float] = field(default_factory=dict)


LR_SCALE_GROUPS = ("encoder", "depth", "flow", "f2d", "pose")
# Stabilisers of training from scratch (docs/training.md): the depth decoder learns slower
# than the encoder and pose net in stage 1 (its disparity otherwise saturates at "infinitely
# far" before the pose net has learned the motion). In stage 2 the new flow branch learns at
# 10x (at the paper's rate it does not start reading its cost volumes within a few hundred
# steps) and so does the shared encoder, whose features the flow branch matches; the depth
# decoder and pose net, trained in stage 1, move at 0.3x.
DEPTH_STAGE_LR_SCALES = {"depth": 0.2}
FLOW_STAGE_LR_SCALES = {"encoder": 10.0, "depth": 0.3, "pose": 0.3, "flow": 10.0}


def paper_stages() -> list[StageConfig]:
    """The paper's schedule: 20 / 20 / 5 epochs at 1e-4 / 1e-4 / 1e-5, with the rate scales
    above (``lr_scales={}`` gives the paper's plain rates)."""
    return [
        StageConfig("depth", epochs=20, lr=1e-4, lr_scales=dict(DEPTH_STAGE_LR_SCALES)),
        StageConfig("flow", epochs=20, lr=1e-4, lr_scales=dict(FLOW_STAGE_LR_SCALES)),
        StageConfig("f2d", epochs=5, lr=1e-5),
    ]


@dataclass
class OptimizerConfig:
    """Adam hyper-parameters shared by every stage (the learning rate is per stage).

    ``warmup_steps``: every stage ramps its learning rates linearly from ``1/warmup_steps``
    of their value to the full value over its first ``warmup_steps`` steps (0: no ramp).
    Each stage builds a fresh Adam, whose first steps move every weight by about the full
    learning rate whatever the gradient's size.
    """

    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    weight_decay: float = 0.0
    grad_clip_norm: float | None = None
    warmup_steps: int = 50


@dataclass
class ModelOptions:
    """Network options beside the variant's switches (:class:`flowdepth.models.ModelConfig`).

    ``d2f_input_norm``: D2F divides encoder and depth features by their per-sample RMS.
    ``cost_volume_norm``: the cost volumes correlate features scaled to unit RMS per pixel.
    ``mask_activation``: the dual-head masks' ``"sigmoid"`` (paper Eq. 2) or a ``"softmax"``
    over the heads.
    ``ema_window``: the EMA teacher averages this fraction of the steps taken so far
    (1.0: the mean-teacher ramp ``1 - 1/(n + 1)``), until ``TrainConfig.ema_decay`` caps it.
    ``min_depth`` / ``max_depth``: the range the sigmoid disparity maps to (monodepth2's
    options of the same names); training and evaluation both use it.
    ``pretrained_encoder``: a local torchvision ResNet-18 ``state_dict`` file (e.g. the
    ImageNet ``resnet18-f37072fd.pth``) that initialises the shared encoder (variant I: the depth
    encoder) and the pose encoder, as monodepth2's ``--weights_init pretrained``; nothing is
    downloaded. None: random initialisation.
    """

    d2f_input_norm: bool = True
    cost_volume_norm: bool = True
    mask_activation: str = "softmax"
    ema_window: float = 0.1
    min_depth: float = 0.1
    max_depth: float = 100.0
    pretrained_encoder: str | None = None


@dataclass
class LoggingConfig:
    """What a run logs beside ``metrics.jsonl``.

    ``tensorboard``: also write TensorBoard event files to ``<output_dir>/tensorboard`` (every
    metrics row as scalars; needs the ``[tensorboard]`` extra). ``image_every``: steps between
    the prediction panels logged there (image, disparity, flow, masks of a training sample).
    """

    tensorboard: bool = False
    image_every: int = 100


@dataclass
class ValidationConfig:
    """Depth validation on ``splits/<split>/val_files.txt`` during training.

    ``every``: steps between validations, which also run after each stage's last step (0: no
    validation). ``max_images``: validation frames with ground truth scored each time (None:
    all). ``metric``: the depth metric that picks ``checkpoints/best.pt`` (lower is better;
    for ``a1``..``a3`` higher is).
    """

    every: int = 0
    max_images: int | None = 50
    metric: str = "abs_rel"


@dataclass
class TrainConfig:
    """Everything one training run needs; saved as ``config.json`` beside every run.

    ``output_dir`` is the run folder (config, ``metrics.jsonl``, ``checkpoints/``).
    ``resume`` is a checkpoint file or a run folder (then its ``checkpoints/last.pt``).
    ``checkpoint_every``: steps between periodic checkpoints (0: only at the end of each
    stage). ``threads``: ``torch.set_num_threads`` per process (None: leave as is).
    ``device``: ``"auto"`` (CUDA when available), ``"cpu"`` or ``"cuda"``.
    ``ema_decay``: the cap of the teacher's EMA coefficient (``model.ema_window`` sets its ramp).
    ``precision``: ``"float32"``, ``"bfloat16"`` (autocast networks, float32 weights, optimiser
    and losses) or ``"auto"`` (bfloat16 where the hardware runs it fast; see
    :mod:`flowdepth.train.precision`).
    """

    variant: str = "VI"
    model: ModelOptions = field(default_factory=ModelOptions)
    data: DataConfig = field(default_factory=DataConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optimizer: OptimizerConfig = field(default_factory=OptimizerConfig)
    stages: list[StageConfig] = field(default_factory=paper_stages)
    batch_size: int = 4
    ema_decay: float = 0.999
    seed: int = 0
    threads: int | None = None
    device: str = "auto"
    precision: str = "float32"
    output_dir: str = "runs/train"
    log_every: int = 10
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    checkpoint_every: int = 0
    resume: str | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        validate(self)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict (tuples become lists) that :func:`from_dict` reads back."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def save(self, path: str | Path) -> None:
        """Write the config as indented JSON."""
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")


def validate(config: TrainConfig) -> None:
    """Raise :class:`ConfigError` naming the first inconsistent value."""
    if config.variant not in VARIANTS:
        raise ConfigError(f"variant must be one of {', '.join(VARIANTS)}, got {config.variant!r}")
    if config.data.height % 32 or config.data.width % 32 or config.data.height <= 0:
        raise ConfigError(
            f"data.height and data.width must be positive multiples of 32, got "
            f"{config.data.height}x{config.data.width}"
        )
    if 0 not in config.data.frame_offsets or 1 not in config.data.frame_offsets:
        raise ConfigError(
            f"data.frame_offsets must contain 0 and 1 (frames t and t+1), got {config.data.frame_offsets}"
        )
    if config.data.img_ext not in (None, *FRAME_EXTENSIONS):
        raise ConfigError(
            f"data.img_ext must be one of {', '.join(FRAME_EXTENSIONS)} or null (detect), got "
            f"{config.data.img_ext!r}"
        )
    if config.batch_size < 1:
        raise ConfigError(f"batch_size must be >= 1, got {config.batch_size}")
    if config.precision not in TRAIN_PRECISIONS:
        raise ConfigError(
            f"precision must be one of {', '.join(TRAIN_PRECISIONS)}, got {config.precision!r}"
        )
    if not config.stages:
        raise ConfigError("stages must list at least one stage")
    for i, stage in enumerate(config.stages):
        if stage.name not in STAGE_NAMES:
            raise ConfigError(
                f"stages.{i}.name must be one of {', '.join(STAGE_NAMES)}, got {stage.name!r}"
            )
        if stage.epochs < 0 or (stage.max_steps is not None and stage.max_steps < 0):
            raise ConfigError(f"stages.{i}: epochs and max_steps must be >= 0")
        if stage.lr <= 0:
            raise ConfigError(f"stages.{i}.lr must be > 0, got {stage.lr}")
        for group, scale in stage.lr_scales.items():
            if group not in LR_SCALE_GROUPS:
                raise ConfigError(
                    f"stages.{i}.lr_scales: unknown group {group!r}; groups are "
                    f"{', '.join(LR_SCALE_GROUPS)}"
                )
            if scale <= 0:
                raise ConfigError(f"stages.{i}.lr_scales.{group} must be > 0, got {scale}")
    if config.optimizer.warmup_steps < 0:
        raise ConfigError(
            f"optimizer.warmup_steps must be >= 0, got {config.optimizer.warmup_steps}"
        )
    if not 0.0 < config.model.ema_window <= 1.0:
        raise ConfigError(f"model.ema_window must be in (0, 1], got {config.model.ema_window}")
    if config.loss.flow_matching_weight < 0 or config.loss.flow_matching_motion <= 0:
        raise ConfigError(
            "loss.flow_matching_weight must be >= 0 and loss.flow_matching_motion > 0, got "
            f"{config.loss.flow_matching_weight}, {config.loss.flow_matching_motion}"
        )
    if config.loss.flow_pair_shift < 0:
        raise ConfigError(f"loss.flow_pair_shift must be >= 0, got {config.loss.flow_pair_shift}")
    if config.loss.flow_photometric_upsample < 1:
        raise ConfigError(
            "loss.flow_photometric_upsample must be >= 1, got "
            f"{config.loss.flow_photometric_upsample}"
        )
    if config.loss.flow_supervision not in ("unsupervised", "supervised", "auto"):
        raise ConfigError(
            "loss.flow_supervision must be 'unsupervised', 'supervised' or 'auto', got "
            f"{config.loss.flow_supervision!r}"
        )
    if config.loss.flow_occlusion_after < 0:
        raise ConfigError(
            f"loss.flow_occlusion_after must be >= 0, got {config.loss.flow_occlusion_after}"
        )
    if not 0.0 <= config.ema_decay < 1.0:
        raise ConfigError(f"ema_decay must be in [0, 1), got {config.ema_decay}")
    if config.validation.every < 0:
        raise ConfigError(f"validation.every must be >= 0, got {config.validation.every}")
    if config.validation.metric not in VALIDATION_METRICS:
        raise ConfigError(
            f"validation.metric must be one of {', '.join(VALIDATION_METRICS)}, got "
            f"{config.validation.metric!r}"
        )
    if config.logging.image_every < 1:
        raise ConfigError(f"logging.image_every must be >= 1, got {config.logging.image_every}")
    if config.log_every < 1 or config.checkpoint_every < 0:
        raise ConfigError("log_every must be >= 1 and checkpoint_every >= 0")
    if config.device not in ("auto", "cpu", "cuda"):
        raise ConfigError(f"device must be 'auto', 'cpu' or 'cuda', got {config.device!r}")


# --- dict <-> dataclass ----------------------------------------------------------------------


def _convert(value: Any, hint: Any, key: str) -> Any:
    """Coerce a JSON value to the annotated type ``hint``; ``key`` names it in errors."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(hint)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return _convert(value, option, key)
            except ConfigError as error:
                errors.append(str(error))
        raise ConfigError(errors[0] if errors else f"{key}: cannot be {value!r}")
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise ConfigError(f"{key} must be a mapping, got {value!r}")
        return _from_mapping(hint, value, key)
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{key} must be a mapping, got {value!r}")
        key_hint, value_hint = typing.get_args(hint) or (str, Any)
        return {
            _convert(k, key_hint, f"{key}.{k}"): _convert(v, value_hint, f"{key}.{k}")
            for k, v in value.items()
        }
    if origin in (list, tuple):
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key} must be a list, got {value!r}")
        args = typing.get_args(hint)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"{key} must have {len(args)} items, got {len(value)}")
            return tuple(
                _convert(v, a, f"{key}.{i}")
                for i, (v, a) in enumerate(zip(value, args, strict=True))
            )
        item = args[0] if args else Any
        items = [_convert(v, item, f"{key}.{i}") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if hint is Any:
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} must be true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key} must be an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key} must be a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} must be a string, got {value!r}")
        return value
    raise ConfigError(f"{key}: unsupported type {hint}")


def _from_mapping(cls: type, mapping: dict[str, Any], prefix: str = "") -> Any:
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(mapping) - set(names))
    if unknown:
        where = f"{prefix}." if prefix else ""
        raise ConfigError(
            f"unknown config key {where}{unknown[0]!s}; valid keys here: {', '.join(names)}"
        )
    kwargs = {
        name: _convert(value, hints[name], f"{prefix}.{name}" if prefix else name)
        for name, value in mapping.items()
    }
    try:
        return cls(**kwargs)
    except TypeError as error:  # a required field (e.g. a stage's name) is missing
        raise ConfigError(f"{prefix or cls.__name__}: {error}") from None


def from_dict(mapping: dict[str, Any]) -> TrainConfig:
    """Build a validated :class:`TrainConfig`; missing keys keep their defaults."""
    return _from_mapping(TrainConfig, mapping)


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def apply_overrides(mapping: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Set ``dotted.key=value`` overrides on a (nested) config dict; returns a new dict."""
    result = json.loads(json.dumps(mapping))
    for override in overrides:
        key, sep, text = override.partition("=")
        if not sep or not key:
            raise ConfigError(f"override {override!r} is not of the form key=value")
        parts = key.split(".")
        node: Any = result
        for depth, part in enumerate(parts[:-1]):
            node = _child(node, part, ".".join(parts[: depth + 1]))
        _set_child(node, parts[-1], _parse_value(text), key)
    return result


def _child(node: Any, part: str, key: str) -> Any:
    if isinstance(node, list):
        index = _index(node, part, key)
        return node[index]
    if isinstance(node, dict):
        if part not in node:
            raise ConfigError(f"unknown config key {key}")
        if node[part] is None:
            node[part] = {}
        return node[part]
    raise ConfigError(f"config key {key} is not a mapping or list")


def _set_child(node: Any, part: str, value: Any, key: str) -> None:
    if isinstance(node, list):
        node[_index(node, part, key)] = value
    elif isinstance(node, dict):
        node[part] = value  # unknown keys are reported by from_dict with the valid ones
    else:
        raise ConfigError(f"config key {key} is not a mapping or list")


def _index(node: list, part: str, key: str) -> int:
    if not part.isdigit() or int(part) >= len(node):
        raise ConfigError(f"config key {key}: index must be 0..{len(node) - 1}, got {part!r}")
    return int(part)


def read_config_file(path: str | Path) -> dict[str, Any]:
    """Read a JSON file (or YAML when PyYAML is installed and the suffix is .yaml/.yml)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    text = path.read_text()
    if path.suffix in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError:
            raise ConfigError(
                f"{path}: reading YAML needs PyYAML (pip install pyyaml); or use a .json config"
            ) from None
        data = yaml.safe_load(text)
    else:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as error:
            raise ConfigError(f"{path}: not valid JSON ({error})") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a mapping, got {type(data).__name__}")
    return data


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> TrainConfig:
    """Defaults, then the file at ``path`` (if given), then ``overrides`` (``key=value``)."""
    mapping = TrainConfig().to_dict()
    if path is not None:
        mapping = _merge(mapping, read_config_file(path))
    return from_dict(apply_overrides(mapping, list(overrides or [])))


def _merge(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    """Recursive dict update: nested mappings merge, everything else (lists too) replaces."""
    merged = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = value
    return merged
