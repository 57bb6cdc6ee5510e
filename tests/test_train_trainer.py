"""The staged trainer on a tiny synthetic dataset: stages, EMA, logs, checkpoints, resume, NaN.

Everything runs at 64x128 with batch 1 and 1-2 steps per stage, single-threaded.
"""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch

import flowdepth.train.objective as objective_module
from flowdepth.data.synthetic import SyntheticConfig, generate_dataset
from flowdepth.train import CheckpointError, Trainer, load_checkpoint, load_config
from flowdepth.train.trainer import NonFiniteLossError

HEIGHT, WIDTH = 64, 128


@pytest.fixture(scope="session")
def synthetic_raw(tmp_path_factory):
    """A 2-sequence synthetic dataset (4 training snippets) at 64x128; its KITTI-raw root."""
    out = tmp_path_factory.mktemp("synthetic")
    config = SyntheticConfig(
        height=HEIGHT, width=WIDTH, num_sequences=2, frames_per_sequence=6, num_test_sequences=1
    )
    generate_dataset(out, config)
    return out / "raw"


def tiny_config(raw, run_dir, *overrides, steps=(1, 1, 1)):
    return load_config(
        None,
        [
            f"data.root={json.dumps(str(raw))}",
            f"output_dir={json.dumps(str(run_dir))}",
            f"data.height={HEIGHT}",
            f"data.width={WIDTH}",
            "batch_size=1",
            "threads=1",
            "progress=false",
            "log_every=1",
            "device=cpu",
            *(f"stages.{i}.max_steps={n}" for i, n in enumerate(steps)),
            *overrides,
        ],
    )


def snapshot(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def changed(before, after, prefix: str) -> bool:
    keys = [k for k in before if k.startswith(prefix) and before[k].is_floating_point()]
    assert keys, f"no parameters under {prefix}"
    return any(not torch.equal(before[k], after[k]) for k in keys)


@pytest.fixture(scope="module")
def full_run(synthetic_raw, tmp_path_factory):
    """Variant VI through all three stages, 2 + 2 + 1 steps, uninterrupted."""
    run_dir = tmp_path_factory.mktemp("full_run")
    config = tiny_config(synthetic_raw, run_dir, steps=(2, 2, 1))
    trainer = Trainer(config)
    return config, trainer, trainer.fit()


def test_full_run_writes_config_metrics_and_checkpoints(full_run):
    config, _, result = full_run
    assert result.completed and result.global_step == 5 and len(result.losses) == 5
    assert all(math.isfinite(x) for x in result.losses)
    run_dir = result.run_dir
    assert load_config(run_dir / "config.json") == config
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3, 4, 5]
    assert [r["stage"] for r in rows] == ["depth", "depth", "flow", "flow", "f2d"]
    assert "flow" not in rows[0] and "flow" in rows[2] and "depth/reprojection" in rows[0]
    assert all(r["steps_per_second"] > 0 for r in rows)
    # Occlusion warm-up: early flow steps get a photometric signal, not only smoothness.
    assert all(r["flow/photometric"] > 0 and r["flow/occluded_fraction"] == 0 for r in rows[2:])
    names = sorted(p.name for p in (run_dir / "checkpoints").iterdir())
    assert names == ["last.pt", "stage1_depth.pt", "stage2_flow.pt", "stage3_f2d.pt"]
    checkpoint = load_checkpoint(result.checkpoint, expected_variant="VI")
    assert checkpoint["state"]["stage_index"] == 3 and checkpoint["state"]["global_step"] == 5
    assert checkpoint["state"]["ema_updates"] == 3  # one per step of the flow and f2d stages
    assert checkpoint["state"]["flow_steps"] == 3
    assert any(k.startswith("teacher.") for k in checkpoint["model"])
    assert checkpoint["config"] == config.to_dict()


@pytest.mark.parametrize("variant", ["VI", "I"])
def test_each_stage_trains_exactly_its_parameter_set(synthetic_raw, tmp_path, variant, capsys):
    trainer = Trainer(tiny_config(synthetic_raw, tmp_path, f"variant={variant}", "progress=true"))
    model, pose = trainer.model, trainer.pose_net
    groups = {
        "VI": {"encoder": "encoder.", "depth": "depth_decoder.", "flow": "flow_branch."},
        "I": {
            "encoder": "baseline.depth_encoder.",
            "depth": "baseline.depth_decoder.",
            "flow": "baseline.pwc.",
        },
    }[variant]

    start = snapshot(model)
    pose_start = snapshot(pose)
    trainer.fit(stop_after_steps=1)  # stage 1: depth
    after_depth = snapshot(model)
    assert changed(start, after_depth, groups["encoder"])
    assert changed(start, after_depth, groups["depth"])
    assert changed(pose_start, snapshot(pose), "")
    assert not changed(start, after_depth, groups["flow"])
    if variant == "VI":
        assert not changed(start, after_depth, "f2d.")
        assert not changed(start, after_depth, "teacher.")  # no EMA before the flow stage

    trainer.fit(stop_after_steps=1)  # stage 2: + flow
    after_flow = snapshot(model)
    assert changed(after_depth, after_flow, groups["flow"])
    assert changed(after_depth, after_flow, groups["encoder"])
    if variant == "VI":
        assert not changed(after_depth, after_flow, "f2d.")
        # The first EMA update (coefficient 0) copies the student into the teacher.
        for key, value in after_flow.items():
            if key.startswith("flow_branch."):
                assert torch.equal(
                    after_flow["teacher.teacher." + key[len("flow_branch.") :]], value
                )

    result = trainer.fit(stop_after_steps=1)  # stage 3: + F2D
    after_f2d = snapshot(model)
    if variant == "VI":
        assert changed(after_flow, after_f2d, "f2d.")
        assert changed(after_flow, after_f2d, "teacher.")
    assert result.completed and trainer.state.ema_updates == (2 if variant == "VI" else 0)
    assert all(not p.requires_grad for n, p in model.named_parameters() if n.startswith("teacher."))
    err = capsys.readouterr().err  # the progress bar: stage, loss terms, rate
    assert "stage 1/3 depth" in err and "stage 3/3 f2d" in err and "loss=" in err
    assert "flow=" in err and ("it/s" in err or "s/it" in err)


def test_resume_continues_exactly_like_the_uninterrupted_run(full_run, synthetic_raw, tmp_path):
    """Interrupt mid stage 1, exactly at the stage boundary and mid stage 2 (Adam state, EMA
    counter, sampler position and RNG states in play); each resumed step is bitwise equal."""
    _, uninterrupted, expected = full_run
    run_dir = tmp_path / "run"
    resume = f"resume={json.dumps(str(run_dir))}"
    losses = []
    for index, steps in enumerate((1, 1, 1, None)):
        extra = [resume] if index else []
        trainer = Trainer(tiny_config(synthetic_raw, run_dir, *extra, steps=(2, 2, 1)))
        part = trainer.fit(stop_after_steps=steps)
        losses += part.losses
        # The very next loss after each resume is the uninterrupted run's, bitwise.
        assert losses == expected.losses[: len(losses)]
    assert part.completed and part.global_step == expected.global_step
    final, reference = snapshot(trainer.model), snapshot(uninterrupted.model)
    assert all(torch.equal(final[k], reference[k]) for k in reference)
    rows = (run_dir / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(r)["step"] for r in rows] == [1, 2, 3, 4, 5]


def depth_stage_of(config, run_dir):
    """Train only ``config``'s depth stage into ``run_dir``; the saved depth stage's path."""
    trainer = Trainer(
        dataclasses.replace(config, stages=config.stages[:1], output_dir=str(run_dir))
    )
    trainer.fit()
    return trainer.save_depth_stage(run_dir / "depth_stage.pt")


def test_a_run_started_from_a_saved_depth_stage_equals_one_that_trained_it(
    full_run, synthetic_raw, tmp_path
):
    """The depth stage's weights, position and RNG states carry over: the flow and F2D steps
    are bitwise those of the run that trained its own depth stage."""
    config, uninterrupted, expected = full_run
    depth_stage = depth_stage_of(config, tmp_path / "depth")
    trainer = Trainer(dataclasses.replace(config, output_dir=str(tmp_path / "run")))
    trainer.start_from_depth_stage(depth_stage)
    result = trainer.fit()
    assert result.completed and result.global_step == expected.global_step
    assert result.losses == expected.losses[2:]
    final, reference = snapshot(trainer.model), snapshot(uninterrupted.model)
    assert all(torch.equal(final[k], reference[k]) for k in reference)


def test_another_variant_takes_the_depth_network_and_keeps_its_own_flow_branch(
    full_run, synthetic_raw, tmp_path
):
    config, _, _ = full_run
    depth_stage = depth_stage_of(config, tmp_path / "depth")
    saved = torch.load(depth_stage, weights_only=True)
    baseline = Trainer(tiny_config(synthetic_raw, tmp_path / "I", "variant=I", steps=(2, 2, 1)))
    fresh_pwc = snapshot(baseline.model.baseline.pwc)
    baseline.start_from_depth_stage(depth_stage)
    depth = baseline.model.depth_network().state_dict()
    assert all(torch.equal(depth[k], saved["depth_network"][k]) for k in saved["depth_network"])
    assert all(
        torch.equal(v, fresh_pwc[k]) for k, v in baseline.model.baseline.pwc.state_dict().items()
    )
    assert baseline.pose_net.state_dict().keys() == saved["pose"].keys()
    assert baseline.state.stage_index == 1 and baseline.state.global_step == 2
    assert baseline.fit().completed


def test_a_depth_stage_from_other_settings_or_unfinished_is_refused(
    full_run, synthetic_raw, tmp_path
):
    config, _, _ = full_run
    depth_stage = depth_stage_of(config, tmp_path / "depth")
    other_seed = Trainer(tiny_config(synthetic_raw, tmp_path / "s", "seed=7", steps=(2, 2, 1)))
    with pytest.raises(ValueError, match=r"other \['seed'\]"):
        other_seed.start_from_depth_stage(depth_stage)
    longer = Trainer(tiny_config(synthetic_raw, tmp_path / "l", steps=(3, 2, 1)))
    with pytest.raises(ValueError, match=r"stages\.0"):
        longer.start_from_depth_stage(depth_stage)
    unfinished = Trainer(tiny_config(synthetic_raw, tmp_path / "u", steps=(2, 2, 1)))
    with pytest.raises(ValueError, match="just finished its first stage"):
        unfinished.save_depth_stage(tmp_path / "u" / "depth_stage.pt")
    with pytest.raises(CheckpointError, match="belongs to variant VI"):
        unfinished.start_from_depth_stage(uninterrupted_checkpoint(full_run))


def uninterrupted_checkpoint(full_run):
    return full_run[2].checkpoint


def test_dataloader_workers_do_not_change_the_batches(full_run, synthetic_raw, tmp_path):
    """Augmentation is seeded per sample, so worker processes reproduce the same steps."""
    _, _, expected = full_run
    config = tiny_config(synthetic_raw, tmp_path, "data.num_workers=2", steps=(2, 2, 1))
    assert Trainer(config).fit(stop_after_steps=2).losses == expected.losses[:2]


def test_nan_in_a_loss_term_stops_and_keeps_the_last_good_checkpoint(
    synthetic_raw, tmp_path, monkeypatch
):
    real_depth_loss = objective_module.depth_loss
    calls = {"n": 0}

    def depth_loss_nan_on_third_call(*args, **kwargs):
        loss, terms = real_depth_loss(*args, **kwargs)
        calls["n"] += 1
        if calls["n"] == 2:
            terms = dict(terms, reprojection=torch.tensor(float("nan")))
            loss = loss * float("nan")
        return loss, terms

    monkeypatch.setattr(objective_module, "depth_loss", depth_loss_nan_on_third_call)
    trainer = Trainer(tiny_config(synthetic_raw, tmp_path, steps=(1, 1, 1)))
    with pytest.raises(
        NonFiniteLossError,
        match=r"step 2 \(stage 2 'flow'\): depth/reprojection=nan, depth=nan, loss=nan.*"
        r"last good checkpoint: .*last.pt",
    ):
        trainer.fit()
    last = load_checkpoint(tmp_path / "checkpoints" / "last.pt")
    assert last["state"]["global_step"] == 1
    steps = [json.loads(r)["step"] for r in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1]


def test_checkpoint_of_another_variant_or_tampered_is_refused(full_run, synthetic_raw, tmp_path):
    _, _, result = full_run
    with pytest.raises(CheckpointError, match="belongs to variant VI, but this run uses variant V"):
        Trainer(
            tiny_config(
                synthetic_raw, tmp_path, "variant=V", f"resume={json.dumps(str(result.checkpoint))}"
            )
        )
    body = torch.load(result.checkpoint, weights_only=True)
    key = next(k for k in body["model"] if k.startswith("encoder."))
    body["model"][key] = body["model"][key] + 1
    tampered = tmp_path / "tampered.pt"
    torch.save(body, tampered)
    with pytest.raises(CheckpointError, match="integrity check"):
        Trainer(tiny_config(synthetic_raw, tmp_path, f"resume={json.dumps(str(tampered))}"))


def test_tensorboard_log_holds_every_loss_term_the_rate_and_the_panel(synthetic_raw, tmp_path):
    """logging.tensorboard=true: the event file holds a scalar per metrics column (the loss
    terms and the learning rate) at the logged steps, and the prediction panel as an image."""
    event_accumulator = pytest.importorskip(
        "tensorboard.backend.event_processing.event_accumulator"
    )
    config = tiny_config(
        synthetic_raw,
        tmp_path,
        "logging.tensorboard=true",
        "logging.image_every=2",
        steps=(2, 2, 0),
    )
    Trainer(config).fit()
    events = event_accumulator.EventAccumulator(
        str(tmp_path / "tensorboard"), size_guidance={"images": 0, "scalars": 0}
    )
    events.Reload()
    tags = set(events.Tags()["scalars"])
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    columns = {k for row in rows for k, v in row.items() if isinstance(v, float)} - {"epoch"}
    assert {"train/lr", "train/loss", "train/depth", "train/flow"} <= tags
    assert {f"train/{c}" for c in columns} <= tags
    assert [e.step for e in events.Scalars("train/loss")] == [row["step"] for row in rows]
    images = events.Images("prediction")
    assert [image.step for image in images] == [2, 4]
    assert images[0].width >= 4 * WIDTH and images[0].height >= HEIGHT  # image|disp|flow|masks


def test_validation_logs_depth_metrics_and_keeps_the_best_checkpoint(synthetic_raw, tmp_path):
    """validation.every=2: validation rows at steps 2, 4 (mid-stage and at each stage end)
    and 5 (the last stage's end); best.pt holds the network of the lowest abs_rel, last.pt
    the final one."""
    split = synthetic_raw / "splits" / "validated"  # the tiny data's own val split is empty
    split.mkdir(exist_ok=True)
    lines = (synthetic_raw / "splits" / "eigen_zhou" / "train_files.txt").read_text()
    (split / "train_files.txt").write_text(lines)
    (split / "val_files.txt").write_text(lines)
    config = tiny_config(
        synthetic_raw,
        tmp_path,
        "data.split=validated",
        "validation.every=2",
        "validation.max_images=2",
        steps=(2, 2, 1),
    )
    trainer = Trainer(config)
    result = trainer.fit()
    rows = [json.loads(line) for line in (tmp_path / "validation.jsonl").read_text().splitlines()]
    assert [row["step"] for row in rows] == [2, 4, 5]
    assert [row["stage"] for row in rows] == ["depth", "flow", "f2d"]
    for row in rows:
        assert 0 < row["abs_rel"] < 10 and 0 <= row["a1"] <= 1 and row["images"] == 2
    best_step = min(rows, key=lambda row: row["abs_rel"])["step"]
    best = load_checkpoint(tmp_path / "checkpoints" / "best.pt")
    assert best["state"]["global_step"] == best_step
    assert best["state"]["best_validation"] == min(row["abs_rel"] for row in rows)
    assert result.checkpoint.name == "last.pt"
    assert load_checkpoint(result.checkpoint)["state"]["global_step"] == 5


def test_validation_without_val_frames_is_a_config_error(synthetic_raw, tmp_path):
    """The tiny data's val_files.txt is empty; a missing file is refused alike."""
    config = tiny_config(synthetic_raw, tmp_path, "validation.every=1")
    with pytest.raises(ValueError, match=r"validation.every is set but .*val_files.txt"):
        Trainer(config)
