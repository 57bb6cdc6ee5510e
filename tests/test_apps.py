"""End-to-end tests of the CLI programs: generate, demo, evaluate, predict, params, ablation."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from flowdepth.apps.ablation import check_findings, format_findings, run_ablation
from flowdepth.apps.demo import DemoSettings, run_demo
from flowdepth.apps.evaluation import evaluate_checkpoint
from flowdepth.apps.predict import frame_pairs, predict_paths
from flowdepth.cli import build_parser, main
from flowdepth.data.flow_io import read_flo, read_kitti_depth
from flowdepth.data.png import read_png
from flowdepth.evaluate import evaluate_kitti_flow_folder
from flowdepth.evaluate.report import summarise_runs
from flowdepth.evaluate.runner import evaluate_flow_split, find_dataset_roots
from flowdepth.models import FlowDepthNet
from flowdepth.train.trained_model import load_trained_model
from flowdepth.viz import save_png

REPO_ROOT = Path(__file__).resolve().parents[1]
ONE_JOB = {"jobs": 1, "threads": 1}  # in this process, so capsys sees what it prints
TINY = DemoSettings(
    height=64,
    width=128,
    sequences=2,
    test_sequences=1,
    frames_per_sequence=5,
    batch_size=1,
    steps=(1, 1, 1),
    panels=1,
)


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    """One tiny demo run (1 step per stage) shared by the tests below."""
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("demo")
    result = run_demo(out, settings=TINY)
    return out, result


SUBCOMMANDS = (
    "generate",
    "evaluate",
    "predict",
    "export",
    "params",
    "ablation",
    "demo",
    "benchmark",
)


@pytest.mark.parametrize("command", SUBCOMMANDS)
def test_every_subcommand_has_help(command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        build_parser().parse_args([command, "--help"])
    assert exit_info.value.code == 0
    assert command in capsys.readouterr().out


def test_train_help_goes_to_the_trainer(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["train", "--help"])
    assert exit_info.value.code == 0
    assert "--resume" in capsys.readouterr().out


def test_demo_writes_metrics_panels_and_checkpoint(demo_run):
    out, result = demo_run
    metrics = json.loads((out / "metrics.json").read_text())
    for phase in ("before", "after"):
        for key in ("abs_rel", "a1", "epe", "epe_noc", "fl_all", "params", "fps"):
            assert np.isfinite(metrics[phase][key]), (phase, key)
    for key in ("zero_flow_epe", "zero_flow_epe_noc", "student_epe", "flow_magnitude"):
        assert np.isfinite(metrics["after"][key]), key
    for key in ("rigid_mask_auc", "nonrigid_mask_auc"):  # VI has dual-head masks
        assert 0.0 <= metrics["after"][key] <= 1.0, key
    table = (out / "metrics.md").read_text()
    assert "untrained" in table and "trained 3 steps" in table and "zero flow" in table
    panels = sorted(out.glob("panel_*.png"))
    assert len(panels) == 1
    panel = read_png(panels[0])
    assert panel.ndim == 3 and panel.shape[2] == 3 and panel.shape[1] > 5 * TINY.width
    assert (out / "run" / "checkpoints" / "last.pt").is_file()
    assert result["checkpoint"].endswith("last.pt")


def test_demo_reuses_rendered_data(demo_run, capsys):
    out, _ = demo_run
    from flowdepth.apps.demo import prepare_synthetic_data

    before = sorted(p.stat().st_mtime_ns for p in (out / "data").rglob("*.png"))
    prepare_synthetic_data(out / "data", TINY)
    assert "already" in capsys.readouterr().out
    assert sorted(p.stat().st_mtime_ns for p in (out / "data").rglob("*.png")) == before


def test_evaluate_checkpoint_matches_demo_metrics(demo_run, tmp_path):
    out, result = demo_run
    row = evaluate_checkpoint(result["checkpoint"], out / "data", out_dir=tmp_path)
    after = json.loads((out / "metrics.json").read_text())["after"]
    for key in ("abs_rel", "rmse", "a1", "epe", "epe_noc", "fl_all"):
        assert row[key] == pytest.approx(after[key], rel=1e-4, abs=1e-6), key
    assert json.loads((tmp_path / "metrics.json").read_text())["epe"] == pytest.approx(row["epe"])


def test_predict_pair_and_folder(demo_run, tmp_path):
    out, result = demo_run
    images = sorted((out / "data" / "flow" / "training" / "image_2").glob("*.png"))
    written = predict_paths(
        [str(images[0]), str(images[1])], result["checkpoint"], tmp_path / "pair"
    )
    assert len(written) == 1
    frame = read_png(images[0])
    flow = read_flo(f"{written[0]}_flow.flo")
    assert flow.shape == (*frame.shape[:2], 2) and np.isfinite(flow).all()
    disp = np.load(f"{written[0]}_disp.npy")
    assert disp.shape == frame.shape[:2] and (disp > 0).all()
    assert read_png(f"{written[0]}_flow.png").shape == (*frame.shape[:2], 3)
    folder = out / "data" / "raw"
    drive = next(folder.glob("*/*_sync/image_02/data"))
    assert len(frame_pairs([str(drive)])) == TINY.frames_per_sequence - 1


def test_predict_folder_equals_pairwise_and_bfloat16_stays_close(demo_run, tmp_path):
    """A folder runs as one sequence (each frame encoded once); its outputs equal those of the
    pairs run one by one, and ``precision="bfloat16"`` stays near float32."""
    out, result = demo_run
    drive = next((out / "data" / "raw").glob("*/*_sync/image_02/data"))
    pairs = frame_pairs([str(drive)])
    written = predict_paths([str(drive)], result["checkpoint"], tmp_path / "folder")
    low = predict_paths([str(drive)], result["checkpoint"], tmp_path / "bf16", "bfloat16")
    assert [w.name for w in written] == [first.stem for first, _ in pairs]
    for (first, second), stem, low_stem in zip(pairs, written, low, strict=True):
        single = predict_paths([str(first), str(second)], result["checkpoint"], tmp_path / "one")
        flow, flow_single = read_flo(f"{stem}_flow.flo"), read_flo(f"{single[0]}_flow.flo")
        np.testing.assert_allclose(flow, flow_single, rtol=1e-4, atol=1e-4)
        disp = np.load(f"{stem}_disp.npy")
        np.testing.assert_allclose(disp, np.load(f"{single[0]}_disp.npy"), rtol=1e-4, atol=1e-6)
        flow_low, disp_low = read_flo(f"{low_stem}_flow.flo"), np.load(f"{low_stem}_disp.npy")
        assert np.abs(flow_low - flow).mean() <= 0.05 * np.abs(flow).mean() + 1e-3
        assert np.abs(disp_low - disp).mean() <= 0.05 * np.abs(disp).mean()
    with pytest.raises(ValueError, match="precision must be one of"):
        predict_paths([str(drive)], result["checkpoint"], tmp_path / "x", "float16")


def test_predict_folder_rejects_frames_of_another_size(demo_run, tmp_path):
    out, result = demo_run
    drive = next((out / "data" / "raw").glob("*/*_sync/image_02/data"))
    frames = sorted(drive.glob("*.png"))[:2]
    folder = tmp_path / "frames"
    folder.mkdir()
    for index, frame in enumerate(frames):
        image = read_png(frame)
        save_png(folder / f"{index:03d}.png", image if index == 0 else image[:, :-8])
    with pytest.raises(ValueError, match="differs in size"):
        predict_paths([str(folder)], result["checkpoint"], tmp_path / "out")


def test_device_option_runs_evaluate_and_predict_where_asked(demo_run, tmp_path, capsys):
    """``--device cpu`` (and ``auto`` here) run; a CUDA device this torch cannot reach is a
    one-line error naming the option, for evaluate and predict alike."""
    out, result = demo_run
    checkpoint = result["checkpoint"]
    images = sorted((out / "data" / "flow" / "training" / "image_2").glob("*.png"))[:2]
    pair = [str(p) for p in images]
    predict = ["predict", *pair, "--checkpoint", checkpoint, "--out", str(tmp_path)]
    evaluate = ["evaluate", "--checkpoint", checkpoint, "--data", str(out / "data")]
    assert main([*predict, "--device", "cpu"]) == 0
    assert main([*evaluate, "--max-images", "1", "--device", "auto"]) == 0
    if torch.cuda.is_available():
        return
    capsys.readouterr()
    for command in (predict, evaluate):
        assert main([*command, "--device", "cuda"]) == 2
        error = capsys.readouterr().err.strip()
        assert error.count("\n") == 0 and "--device cuda: CUDA is not available" in error


def test_predict_kitti_format_reads_back_as_the_evaluated_flow(demo_run, tmp_path):
    """``--format kitti`` on a KITTI 2015 folder writes flow/ and disp_0/ with the devkit's
    names; the project's folder evaluation of those files gives the runner's numbers (up to
    the format's 1/64 px steps)."""
    out, result = demo_run
    training = out / "data" / "flow" / "training"
    assert main(["predict", str(training), "--checkpoint", result["checkpoint"],
                 "--out", str(tmp_path), "--format", "kitti"]) == 0  # fmt: skip
    names = sorted(p.name for p in (training / "flow_occ").glob("*_10.png"))
    assert sorted(p.name for p in (tmp_path / "flow").iterdir()) == names
    assert sorted(p.name for p in (tmp_path / "disp_0").iterdir()) == names
    disparity = read_kitti_depth(tmp_path / "disp_0" / names[0])
    assert disparity.shape == read_png(training / "image_2" / names[0]).shape[:2]
    assert (disparity > 0).all()
    from_files = evaluate_kitti_flow_folder(tmp_path / "flow", training)
    model, config = load_trained_model(result["checkpoint"])
    size = config["data"]["height"], config["data"]["width"]
    direct = evaluate_flow_split(model, training, *size)
    assert from_files["epe"] == pytest.approx(direct["epe"], abs=0.01)
    assert from_files["epe_noc"] == pytest.approx(direct["epe_noc"], abs=0.01)
    with pytest.raises(ValueError, match="one KITTI 2015 folder"):
        predict_paths(
            [str(training), str(training)], result["checkpoint"], tmp_path, output_format="kitti"
        )


@pytest.mark.parametrize("suffix", [".safetensors", ".pt"])
def test_exported_weights_load_into_the_same_network(demo_run, tmp_path, suffix):
    """``flowdepth export`` writes weights + config without the training state;
    ``FlowDepthNet.from_pretrained`` and ``torch.hub.load`` from the clone rebuild the network
    that predicts what the checkpoint's does."""
    out, result = demo_run
    weights = tmp_path / f"weights{suffix}"
    assert main(["export", result["checkpoint"], "--out", str(weights)]) == 0
    trained, config = load_trained_model(result["checkpoint"])
    loaded = FlowDepthNet.from_pretrained(str(weights))
    hub = torch.hub.load(str(REPO_ROOT), "flowdepth", source="local", weights=str(weights))
    assert loaded.config == dataclasses.replace(trained.config, pretrained_encoder_path=None)
    image = torch.rand(1, 3, config["data"]["height"], config["data"]["width"])
    with torch.inference_mode():
        want = trained.predict(image, image.flip(-1))
        for model in (loaded, hub):
            got = model.predict(image, image.flip(-1))
            torch.testing.assert_close(got.flow[0], want.flow[0], rtol=0, atol=0)
            torch.testing.assert_close(got.disp_t[0], want.disp_t[0], rtol=0, atol=0)
    # the network only: no pose network, optimiser or training state
    assert weights.stat().st_size < Path(result["checkpoint"]).stat().st_size


def test_plain_state_dicts_need_their_variant(demo_run, tmp_path):
    out, result = demo_run
    trained, config = load_trained_model(result["checkpoint"])
    plain = tmp_path / "plain.pth"
    torch.save(trained.state_dict(), plain)
    with pytest.raises(ValueError, match="pass config="):
        FlowDepthNet.from_pretrained(str(plain))
    model = FlowDepthNet.from_pretrained(str(plain), config=trained.config)
    torch.testing.assert_close(model.state_dict(), trained.state_dict())
    with pytest.raises(ValueError, match="does not fit"):
        FlowDepthNet.from_pretrained(str(plain), config="I")
    with pytest.raises(ValueError, match="must end in"):
        FlowDepthNet.from_pretrained(str(tmp_path / "w.bin"))


def test_find_dataset_roots_rejects_unknown_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="neither a KITTI-raw tree"):
        find_dataset_roots(tmp_path)


def test_cli_errors_are_one_line(tmp_path):
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "flowdepth.cli",
            "predict",
            str(tmp_path / "missing.png"),
            str(tmp_path / "b.png"),
            "--checkpoint",
            "x.pt",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0
    assert "missing.png" in result.stderr and "Traceback" not in result.stderr


def test_cli_debug_shows_traceback(tmp_path):
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "flowdepth.cli",
            "--debug",
            "evaluate",
            "--checkpoint",
            str(tmp_path / "none.pt"),
            "--data",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode != 0 and "Traceback" in result.stderr


def test_params_prints_every_variant(capsys):
    assert main(["params"]) == 0
    out = capsys.readouterr().out
    for variant, paper in (("I", "19.97"), ("IV", "19.00"), ("VI", "19.55")):
        assert f"| {variant} |" in out and paper in out


def test_generate_command(tmp_path, capsys):
    code = main(
        [
            "generate",
            "--out",
            str(tmp_path),
            "--sequences",
            "2",
            "--frames",
            "4",
            "--height",
            "32",
            "--width",
            "64",
        ]
    )
    assert code == 0
    assert "wrote 8 frames" in capsys.readouterr().out
    roots = find_dataset_roots(tmp_path)
    assert roots.raw is not None and roots.flow is not None


def test_ablation_findings_compare_the_change_with_the_seeds_spread():
    summary = [
        {"model": "I", "epe_noc": 4.0, "epe_noc_std": 0.1, "abs_rel": 0.30, "abs_rel_std": 0.01},
        {"model": "II", "epe_noc": 3.0, "epe_noc_std": 0.2, "abs_rel": 0.35, "abs_rel_std": 0.01},
        {"model": "V", "epe_noc": 3.1, "epe_noc_std": 0.5},
    ]
    verdicts = {f["finding"]: f["verdict"] for f in check_findings(summary)}
    assert verdicts == {
        "D2F improves flow": "reproduced",  # -1.0, larger than the 0.2 spread
        "D2F costs a little depth accuracy": "reproduced",  # a rise was predicted
        "dual-head improves flow (without EMA)": "within the spread",
    }
    summary[2]["epe_noc"] = 4.0
    verdicts = {f["finding"]: f["verdict"] for f in check_findings(summary)}
    assert verdicts["dual-head improves flow (without EMA)"] == "opposite"
    assert "| D2F improves flow | I → II | epe_noc |" in format_findings(check_findings(summary))


def test_ablation_runs_side_by_side_give_the_results_of_one_after_the_other(tmp_path):
    """Two worker processes train the same runs (from the same shared depth stage) as the
    inline loop does, bitwise at equal thread counts."""
    settings = dict(variants=["I", "V"], steps=1, seeds=1, sizes=TINY, threads=1)
    inline = run_ablation(tmp_path / "inline", jobs=1, **settings)
    side_by_side = run_ablation(tmp_path / "workers", jobs=2, **settings)
    for one, other in zip(inline, side_by_side, strict=True):
        for key in ("abs_rel", "epe", "epe_noc"):
            assert one[key] == other[key], (one["model"], key)
    assert (tmp_path / "workers" / "depth_stage_seed0" / "depth_stage.pt").is_file()


def test_ablation_findings_use_the_per_seed_differences_when_seeds_pair_up():
    """Seeds that share everything but the variant's change: a small, consistent per-seed
    improvement is a reproduced finding although the seed-to-seed spread is larger."""
    runs = [
        {"model": model, "seed": seed, "epe_noc": base + shift}
        for seed, base in enumerate((2.0, 3.0, 4.0))
        for model, shift in (("II", 0.0), ("V", -0.1))
    ]
    summary = summarise_runs(runs)
    unpaired = {f["finding"]: f for f in check_findings(summary)}
    paired = {f["finding"]: f for f in check_findings(summary, runs)}
    finding = "dual-head improves flow (without EMA)"
    assert unpaired[finding]["verdict"] == "within the spread"  # -0.1 against a std of 1.0
    assert paired[finding]["verdict"] == "reproduced"
    assert paired[finding]["paired_change"] == pytest.approx(-0.1)
    assert paired[finding]["seeds"] == 3
    assert "-0.100 ± 0.000 (3)" in format_findings(list(paired.values()))
    runs[1]["epe_noc"] = 3.5  # seed 0 of V now worse than seed 0 of II
    assert {f["finding"]: f for f in check_findings(summary, runs)}[finding]["verdict"] == (
        "within the spread"
    )
    tiny = [
        {"model": model, "seed": seed, "epe_noc": base * factor}
        for seed, base in enumerate((2.0, 3.0, 4.0))
        for model, factor in (("II", 1.0), ("V", 0.999))
    ]
    verdicts = {f["finding"]: f["verdict"] for f in check_findings(summarise_runs(tiny), tiny)}
    assert verdicts[finding] == "negligible"  # consistent over the seeds, but 0.1 %


def test_ablation_keeps_finished_runs_and_resumes_cut_off_ones(tmp_path, capsys):
    """A rerun into the same folder reuses a finished run's result; a run cut off after its
    last checkpoint resumes from it and ends with the same model, hence the same metrics."""
    torch.set_num_threads(1)
    first = run_ablation(tmp_path, variants=["I"], steps=1, seeds=1, sizes=TINY, **ONE_JOB)
    result_path = tmp_path / "run_I_seed0" / "result.json"
    assert result_path.is_file()
    capsys.readouterr()
    (tmp_path / "depth_stage_seed0" / "depth_stage.pt").unlink()  # a seed whose runs are kept
    again = run_ablation(tmp_path, variants=["I"], steps=1, seeds=1, sizes=TINY, **ONE_JOB)
    printed = capsys.readouterr().out
    assert "kept the result" in printed and "depth stage" not in printed  # needs no depth stage
    for key in ("abs_rel", "epe", "epe_noc", "zero_flow_epe"):
        assert again[0][key] == first[0][key], key
    result_path.unlink()  # as if evaluation had been cut off after training
    resumed = run_ablation(tmp_path, variants=["I"], steps=1, seeds=1, sizes=TINY, **ONE_JOB)
    assert "resuming from" in capsys.readouterr().out
    for key in ("abs_rel", "epe", "epe_noc"):
        assert resumed[0][key] == first[0][key], key
    other_budget = run_ablation(tmp_path, variants=["I"], steps=2, seeds=1, sizes=TINY, **ONE_JOB)
    assert "kept the result" not in capsys.readouterr().out
    assert other_budget[0]["abs_rel"] != first[0]["abs_rel"]


def test_ablation_trains_afresh_when_the_recipe_changed_outside_the_demo_settings(
    tmp_path, capsys, monkeypatch
):
    """A kept result is reused only for the recipe it was trained with: a change to what
    DemoSettings does not hold (here the flow stage's encoder rate scale) retrains the run and
    its seed's depth stage is kept, since the depth stage's recipe did not change."""
    from flowdepth.train import config

    torch.set_num_threads(1)
    run_ablation(tmp_path, variants=["I"], steps=1, seeds=1, sizes=TINY, **ONE_JOB)
    capsys.readouterr()
    monkeypatch.setitem(config.FLOW_STAGE_LR_SCALES, "encoder", 1.0)
    run_ablation(tmp_path, variants=["I"], steps=1, seeds=1, sizes=TINY, **ONE_JOB)
    printed = capsys.readouterr().out
    assert "kept the result" not in printed and "== variant I seed 0" in printed
    assert "kept the depth stage" in printed
    key = json.loads((tmp_path / "run_I_seed0" / "result.json").read_text())["settings"]
    assert key["recipe"]["stages"][1]["lr_scales"]["encoder"] == 1.0


def test_ablation_report_only_writes_the_table_of_the_finished_runs(tmp_path, capsys):
    """--report-only trains nothing: the table holds the runs that have finished, each variant
    with the seeds it has, and says so; a folder without any finished run is an error."""
    torch.set_num_threads(1)
    trained = run_ablation(tmp_path, variants=["I"], steps=1, seeds=1, sizes=TINY, **ONE_JOB)
    capsys.readouterr()
    settings = dict(steps=1, sizes=TINY, report_only=True)
    report = run_ablation(tmp_path, variants=["I", "V"], seeds=2, **settings)
    printed = capsys.readouterr().out
    assert "variant I seed 1: no finished run" in printed and "variant V seed 0" in printed
    assert "== variant" not in printed and "depth stage" not in printed  # nothing trained
    assert [row["model"] for row in report] == ["I"] and report[0]["runs"] == 1
    assert report[0]["epe"] == trained[0]["epe"]
    assert "Runs per variant: I 1." in (tmp_path / "ablation.md").read_text()
    with pytest.raises(ValueError, match="no finished run"):
        run_ablation(tmp_path, variants=["I"], seeds=1, steps=2, sizes=TINY, report_only=True)


def test_demo_precision_reaches_the_trainer_config(tmp_path):
    from flowdepth.apps.demo import train_config

    assert build_parser().parse_args(["demo"]).precision is None  # DemoSettings: float32
    assert build_parser().parse_args(["demo", "--precision", "auto"]).precision == "auto"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["demo", "--precision", "float16"])
    assert train_config(TINY, tmp_path, tmp_path / "run", None).precision == "float32"
    settings = dataclasses.replace(TINY, precision="bfloat16")
    assert train_config(settings, tmp_path, tmp_path / "run", None).precision == "bfloat16"
