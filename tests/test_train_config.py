"""Training config: paper defaults, file loading, dotted overrides, validation messages."""

from __future__ import annotations

import json

import pytest

from flowdepth.train.config import (
    ConfigError,
    StageConfig,
    TrainConfig,
    apply_overrides,
    from_dict,
    load_config,
)


def test_defaults_follow_the_paper_schedule():
    config = TrainConfig()
    assert [(s.name, s.epochs, s.lr) for s in config.stages] == [
        ("depth", 20, 1e-4),
        ("flow", 20, 1e-4),
        ("f2d", 5, 1e-5),
    ]
    assert all(s.max_steps is None for s in config.stages)
    assert config.variant == "VI"
    assert config.ema_decay == 0.999
    assert config.loss.depth_smoothness == 1e-3


def test_round_trip_through_dict_and_file(tmp_path):
    config = TrainConfig(variant="III", batch_size=3, stages=[StageConfig("depth", 1, 2e-4, 5)])
    path = tmp_path / "config.json"
    config.save(path)
    assert load_config(path) == config
    assert from_dict(json.loads(path.read_text())) == config


def test_overrides_reach_nested_fields_and_list_items():
    config = load_config(
        None,
        [
            "stages.0.epochs=1",
            "stages.2.max_steps=7",
            "batch_size=2",
            "variant=II",
            "data.height=64",
            "data.frame_offsets=[0, 1]",
            "optimizer.grad_clip_norm=2.5",
            "resume=runs/old",
            "loss.automask=false",
        ],
    )
    assert config.stages[0].epochs == 1 and config.stages[2].max_steps == 7
    assert config.batch_size == 2 and config.variant == "II"
    assert config.data.height == 64 and config.data.frame_offsets == (0, 1)
    assert config.optimizer.grad_clip_norm == 2.5 and config.resume == "runs/old"
    assert config.loss.automask is False
    # null clears a nested and a top-level value (both default to None: set them first)
    cleared = from_dict(
        apply_overrides(config.to_dict(), ["optimizer.grad_clip_norm=null", "resume=null"])
    )
    assert cleared.optimizer.grad_clip_norm is None and cleared.resume is None
    assert cleared.batch_size == 2 and cleared.stages[2].max_steps == 7  # the rest is kept


def test_file_values_then_overrides(tmp_path):
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"batch_size": 5, "data": {"width": 128}, "seed": 3}))
    config = load_config(path, ["seed=4"])
    assert (config.batch_size, config.data.width, config.data.height, config.seed) == (
        5,
        128,
        128,
        4,
    )


def test_integer_lr_is_accepted_as_float():
    config = load_config(None, ["stages.0.lr=1"])
    assert config.stages[0].lr == 1.0 and isinstance(config.stages[0].lr, float)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("batch_sise=2", "unknown config key batch_sise"),
        ("data.hieght=64", "unknown config key data.hieght"),
        ("stages.5.epochs=1", "index must be 0..2"),
        ("batch_size=two", "batch_size must be an integer"),
        ("variant=VII", "variant must be one of"),
        ("data.height=100", "multiples of 32"),
        ("stages.1.name=pose", "stages.1.name must be one of"),
        ("loss.automask=1", "loss.automask must be true or false"),
        ("nonsense", "key=value"),
        ("stages.0.lr=0", "stages.0.lr must be > 0"),
    ],
)
def test_bad_overrides_name_the_key(override, message):
    with pytest.raises(ConfigError, match=message):
        load_config(None, [override])


def test_bad_files_are_reported(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.json")
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        load_config(broken)
    listing = tmp_path / "list.json"
    listing.write_text("[1, 2]")
    with pytest.raises(ConfigError, match="top level must be a mapping"):
        load_config(listing)


def test_yaml_needs_pyyaml_or_loads(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("batch_size: 2\nstages:\n  - {name: depth, epochs: 1, lr: 0.001}\n")
    try:
        import yaml  # noqa: F401
    except ImportError:
        with pytest.raises(ConfigError, match="PyYAML"):
            load_config(path)
    else:
        config = load_config(path)
        assert config.batch_size == 2 and config.stages == [StageConfig("depth", 1, 1e-3)]


def test_apply_overrides_does_not_mutate_its_input():
    base = TrainConfig().to_dict()
    before = json.dumps(base)
    apply_overrides(base, ["stages.0.epochs=1", "batch_size=9"])
    assert json.dumps(base) == before
