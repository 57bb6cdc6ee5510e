"""Smoke test of the learning benchmark script (``learning_curve.py``): it runs end to end.

The benchmark itself is a 30-minute script, not a pytest benchmark; its results live in
``benchmarks/README.md``. Here a few seconds of training on a tiny synthetic dataset check
that it writes its curve with one row per evaluation and the PNG.
"""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch


@pytest.mark.slow
def test_learning_curve_script_writes_its_curve(tmp_path):
    import learning_curve

    threads = torch.get_num_threads()
    try:
        code = learning_curve.main(
            [
                "--minutes",
                "0.05",
                "--out",
                str(tmp_path),
                "--evals",
                "2",
                "--threads",
                "1",
                "--synthetic",
                "height=64,width=192,num_sequences=2,num_test_sequences=1,frames_per_sequence=6",
            ]
        )
    finally:
        torch.set_num_threads(threads)
        torch.set_flush_denormal(False)
    assert code == 0
    report = json.loads((tmp_path / "curve.json").read_text())
    rows = report["rows"]
    assert rows[0]["stage"] == "init" and rows[-1]["stage"] == "f2d"
    assert [row["step"] for row in rows] == sorted(row["step"] for row in rows)
    assert rows[-1]["step"] == sum(report["steps"].values())
    for row in rows:
        assert 0 < row["abs_rel"] < 10 and 0 <= row["epe"] < 100 and row["zero_flow_epe"] > 0
        assert row["student_epe"] is not None  # variant VI has an EMA teacher and a student
    assert set(report["seconds_per_step"]) == {"depth", "flow", "f2d"}
    pytest.importorskip("matplotlib", reason="the curve PNG needs matplotlib (the viz extra)")
    assert (tmp_path / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_precision_curves_reads_the_trainer_log_and_compares_the_seed_spread(tmp_path):
    """The precision benchmark's bookkeeping, on a hand-written trainer log and run rows (its
    training runs take minutes each, so they are not run here)."""
    import precision_curves

    log = tmp_path / "metrics.jsonl"
    rows = [
        {"stage": "depth", "steps_per_second": 1.0, "depth": 0.9},
        {"stage": "depth", "steps_per_second": 0.5, "depth": 0.2},
        {"stage": "depth", "steps_per_second": 0.5, "depth": 0.4},
        {"stage": "flow", "steps_per_second": 0.25, "depth": 0.1, "flow": 0.7},
        {"stage": "flow", "steps_per_second": 0.25, "depth": 0.1, "flow": 0.5},
    ]
    log.write_text("".join(json.dumps(row) + "\n" for row in rows))
    logged = precision_curves.read_log(log)
    assert precision_curves.final_losses(logged, tail=2) == pytest.approx(
        {"depth_loss": 0.3, "flow_loss": 0.6}
    )
    assert precision_curves.seconds_per_step(logged) == pytest.approx({"depth": 2.0, "flow": 4.0})

    def run(precision, seed, epe, seconds):
        metrics = dict.fromkeys(precision_curves.METRICS, 1.0) | {"epe": epe}
        return {"precision": precision, "seed": seed, "seconds_per_step": seconds, **metrics}

    runs = [
        run("float32", 0, 3.0, {"flow": 2.0}),
        run("bfloat16", 0, 3.1, {"flow": 1.0}),
        run("float32", 1, 3.4, {"flow": 2.2}),
        run("bfloat16", 1, 3.3, {"flow": 1.0}),
    ]
    summary = precision_curves.summarise(runs)
    assert summary["metrics"]["epe"]["within_spread"]  # 3.2 against 3.2 +- 0.28
    assert summary["speed"]["flow"]["speedup_min"] == pytest.approx(2.0)
    assert summary["speed"]["flow"]["speedup_max"] == pytest.approx(2.2)
    # bfloat16 3.2 +- 0.14 against float32 3.2 +- 0.28 over 2 seeds each
    assert summary["metrics"]["epe"]["difference"] == pytest.approx(0.0, abs=1e-12)
    assert summary["metrics"]["epe"]["standard_error"] == pytest.approx(
        (0.08 / 2 + 0.02 / 2) ** 0.5
    )
    runs[1]["epe"] = runs[3]["epe"] = 4.5  # far outside float32's spread
    assert not precision_curves.summarise(runs)["metrics"]["epe"]["within_spread"]


def test_precision_curves_continues_from_the_runs_it_finished(tmp_path, monkeypatch, capsys):
    """A finished run's result.json is read back, a run stopped midway (no result) is trained
    anew from an empty folder, and kept runs of other steps are refused."""
    import precision_curves

    trained = []

    def train_and_evaluate(steps, data_dir, run_dir, precision, seed, tail):
        assert not run_dir.exists() or not any(run_dir.iterdir())  # the partial run is gone
        trained.append((precision, seed))
        run_dir.mkdir(parents=True, exist_ok=True)
        metrics = dict.fromkeys(precision_curves.METRICS, 1.0 + seed)
        return {"precision": precision, "seed": seed, "steps": list(steps)} | {
            "seconds_per_step": {"flow": 1.0},
            **metrics,
        }

    monkeypatch.setattr(precision_curves, "train_and_evaluate", train_and_evaluate)
    monkeypatch.setattr(precision_curves, "prepare_data", lambda out, config: out)
    threads = torch.get_num_threads()
    try:
        argv = [
            "--seeds",
            "1",
            "--steps",
            "1,2,1",
            "--threads",
            str(threads),
            "--out",
            str(tmp_path),
        ]
        assert precision_curves.main(argv) == 0
        assert trained == [("float32", 0), ("bfloat16", 0)]
        stopped = tmp_path / "float32_seed1"
        stopped.mkdir()
        (stopped / "metrics.jsonl").write_text("{}\n")
        trained.clear()
        assert precision_curves.main([*argv[:1], "2", *argv[2:]]) == 0
        assert trained == [("float32", 1), ("bfloat16", 1)]
        report = json.loads((tmp_path / "precision.json").read_text())
        assert [(r["precision"], r["seed"]) for r in report["runs"]] == [
            ("float32", 0),
            ("bfloat16", 0),
            ("float32", 1),
            ("bfloat16", 1),
        ]
        assert report["summary"]["metrics"]["epe"]["difference"] == pytest.approx(0.0)
        with pytest.raises(SystemExit, match="not \\[1, 3, 1\\]"):
            precision_curves.main([*argv[:3], "1,3,1", *argv[4:]])
    finally:
        torch.set_flush_denormal(False)  # main() sets it, as a benchmark run does
    capsys.readouterr()


def test_precision_curves_trains_the_demo_recipe_at_its_steps_seed_and_precision(
    tmp_path, monkeypatch
):
    """A run of the precision benchmark is the demo's run (flowdepth.train.demo_recipe) with
    the benchmark's steps, seed and precision; the trainer and evaluation are stubbed."""
    import precision_curves

    from flowdepth.evaluate.runner import DEPTH_SPLIT
    from flowdepth.train.demo_recipe import DemoSettings, train_config

    configs = []

    class RecordingTrainer:
        def __init__(self, config):
            configs.append(config)
            self.model = None

        def fit(self):
            log = {"stage": "flow", "steps_per_second": 1.0, "depth": 0.5, "flow": 0.5}
            (tmp_path / "run" / "metrics.jsonl").write_text(
                json.dumps({**log, "stage": "depth"}) + "\n" + json.dumps(log) + "\n"
            )

    def evaluate_model(model, data_dir, height, width, fps_iters):
        assert (height, width) == (DemoSettings().height, DemoSettings().width)
        return dict.fromkeys(("abs_rel", "epe", "epe_noc", "zero_flow_epe"), 1.0)

    monkeypatch.setattr(precision_curves, "Trainer", RecordingTrainer)
    monkeypatch.setattr(precision_curves, "evaluate_model", evaluate_model)
    split = tmp_path / "raw" / DEPTH_SPLIT
    split.parent.mkdir(parents=True)
    split.touch()
    (tmp_path / "run").mkdir()
    run = precision_curves.train_and_evaluate(
        (3, 4, 5), tmp_path, tmp_path / "run", "bfloat16", seed=7, tail=1
    )
    assert run["precision"] == "bfloat16" and run["seed"] == 7 and run["flow_loss"] == 0.5
    demo = DemoSettings(steps=(3, 4, 5), seed=7, precision="bfloat16")
    expected = train_config(demo, tmp_path / "raw", tmp_path / "run", threads=None)
    assert configs == [dataclasses.replace(expected, progress=False)]
