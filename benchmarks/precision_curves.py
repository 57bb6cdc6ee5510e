"""bfloat16 against float32 training: the same demo-sized runs, seeds side by side.

``python benchmarks/precision_curves.py [--seeds 2] [--steps 60,120,20] [--out runs/precision]``
renders the demo's synthetic data once (``OUT/data``), then trains variant VI through the
demo's three stages (its rates, warm-up and losses, ``--steps`` per stage) once per seed and
precision, interleaved (seed 0 float32, seed 0 bfloat16, seed 1 float32, ...) so that a busy
spell of the machine hits both precisions alike. Each run is evaluated on the demo's held-out
pairs like the demo. Prints, and writes to ``OUT/precision.json``:

- per run: seconds per step of each stage (the trainer's own timing), the final depth and flow
  losses (mean of the stage's last ``--tail`` logged values), abs rel, EPE and EPE-noc;
- per precision: mean ± std over the seeds, and for bfloat16 whether each mean lies within
  the seeds' spread (|mean difference| <= the larger of the two stds), the difference of the
  means with its standard error (sqrt(std32^2 / n32 + std16^2 / n16)), and its speed against
  float32, per stage.

Each finished run leaves ``OUT/<precision>_seed<k>/result.json``; a later call with the same
``--out`` reads those back instead of training again (a run stopped midway is trained anew), so
a stopped benchmark continues where it was, and ``--seeds`` can be raised afterwards.

``auto`` is not offered: the point is to compare the two on one machine. On a CPU without AMX
or AVX-512 BF16 bfloat16 convolutions are emulated and the bfloat16 runs take many times longer.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shutil
import statistics
import time
from pathlib import Path

import torch
from learning_curve import prepare_data
from machine import cpu_model

from flowdepth.evaluate.runner import evaluate_model, find_dataset_roots
from flowdepth.train.demo_recipe import DemoSettings, synthetic_config, train_config
from flowdepth.train.precision import cpu_has_fast_bfloat16
from flowdepth.train.trainer import Trainer

PRECISIONS = ("float32", "bfloat16")
METRICS = ("depth_loss", "flow_loss", "abs_rel", "epe", "epe_noc")
STAGES = ("depth", "flow", "f2d")
RESULT_FILE = "result.json"  # a finished run's row, written last


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=2, help="training seeds per precision")
    parser.add_argument("--steps", default="60,120,20", help="depth,flow,f2d steps per run")
    parser.add_argument("--tail", type=int, default=3, help="logged values averaged per loss")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("runs/precision"))
    return parser.parse_args(argv)


def read_log(metrics_file: Path) -> list[dict]:
    """The rows of a trainer's ``metrics.jsonl``."""
    return [json.loads(line) for line in metrics_file.read_text().splitlines()]


def final_losses(rows: list[dict], tail: int) -> dict[str, float]:
    """Mean of the last ``tail`` logged depth losses of the depth stage and flow losses of the
    flow stage."""

    def last(stage: str, key: str) -> float:
        values = [row[key] for row in rows if row.get("stage") == stage and key in row]
        return statistics.fmean(values[-tail:])

    return {"depth_loss": last("depth", "depth"), "flow_loss": last("flow", "flow")}


def seconds_per_step(rows: list[dict]) -> dict[str, float]:
    """Median of the trainer's logged seconds per step, per stage (first log row skipped)."""
    out = {}
    for stage in STAGES:
        rates = [row["steps_per_second"] for row in rows if row.get("stage") == stage]
        rates = rates[1:] or rates
        if rates:
            out[stage] = 1 / statistics.median(rates)
    return out


def train_and_evaluate(
    steps: tuple[int, ...], data_dir: Path, run_dir: Path, precision: str, seed: int, tail: int
) -> dict:
    """One demo-sized run: its step times, final losses and held-out metrics."""
    settings = dataclasses.replace(
        DemoSettings(), variant="VI", steps=steps, seed=seed, precision=precision
    )
    config = train_config(settings, find_dataset_roots(data_dir).raw, run_dir, threads=None)
    config = dataclasses.replace(config, progress=False)
    started = time.perf_counter()
    trainer = Trainer(config)
    trainer.fit()
    minutes = (time.perf_counter() - started) / 60
    after = evaluate_model(trainer.model, data_dir, settings.height, settings.width, fps_iters=0)
    log = read_log(run_dir / "metrics.jsonl")
    return {
        "precision": precision,
        "seed": seed,
        "steps": list(steps),
        "train_minutes": minutes,
        "seconds_per_step": seconds_per_step(log),
        **final_losses(log, tail),
        **{key: after[key] for key in ("abs_rel", "epe", "epe_noc", "zero_flow_epe")},
    }


def finished_run(run_dir: Path) -> dict | None:
    """The result a finished run left in ``run_dir``, or None when it has not finished."""
    result = run_dir / RESULT_FILE
    return json.loads(result.read_text()) if result.is_file() else None


def mean_std(values: list[float]) -> tuple[float, float]:
    return statistics.fmean(values), statistics.stdev(values) if len(values) > 1 else 0.0


def summarise(runs: list[dict]) -> dict:
    """Per precision and metric: mean and std over seeds; bfloat16's agreement and speed."""
    by_precision = {p: [r for r in runs if r["precision"] == p] for p in PRECISIONS}
    summary: dict = {"metrics": {}, "speed": {}}
    counts = {p: len(by_precision[p]) for p in PRECISIONS}
    for key in METRICS:
        stats = {p: mean_std([r[key] for r in by_precision[p]]) for p in PRECISIONS}
        (mean32, std32), (mean16, std16) = stats["float32"], stats["bfloat16"]
        allowed = max(std32, std16)
        summary["metrics"][key] = {
            **{p: {"mean": m, "std": s} for p, (m, s) in stats.items()},
            "within_spread": abs(mean16 - mean32) <= allowed,
            "difference": mean16 - mean32,
            "standard_error": math.sqrt(
                std32**2 / counts["float32"] + std16**2 / counts["bfloat16"]
            ),
        }
    for stage in STAGES:
        times = {
            p: [
                r["seconds_per_step"][stage]
                for r in by_precision[p]
                if stage in r["seconds_per_step"]
            ]
            for p in PRECISIONS
        }
        if all(times.values()):
            ratios = [a / b for a, b in zip(times["float32"], times["bfloat16"], strict=False)]
            summary["speed"][stage] = {
                "float32_s": statistics.fmean(times["float32"]),
                "bfloat16_s": statistics.fmean(times["bfloat16"]),
                "speedup_min": min(ratios),
                "speedup_max": max(ratios),
            }
    return summary


def print_report(runs: list[dict], summary: dict) -> None:
    print("\nprecision seed  s/step depth flow f2d   depth loss  flow loss  abs rel  EPE  EPE-noc")
    for r in runs:
        s = r["seconds_per_step"]
        print(
            f"{r['precision']:9s} {r['seed']:4d}  {s.get('depth', 0):5.2f} {s.get('flow', 0):5.2f} "
            f"{s.get('f2d', 0):5.2f}   {r['depth_loss']:.4f}      {r['flow_loss']:.4f}     "
            f"{r['abs_rel']:.3f}  {r['epe']:.2f}  {r['epe_noc']:.2f}"
        )
    print(
        "\nmetric      float32 mean ± std    bfloat16 mean ± std   within the seeds' spread"
        "   bfloat16 - float32 ± standard error"
    )
    for key, row in summary["metrics"].items():
        a, b = row["float32"], row["bfloat16"]
        print(
            f"{key:10s}  {a['mean']:.4f} ± {a['std']:.4f}     {b['mean']:.4f} ± {b['std']:.4f}"
            f"      {'yes' if row['within_spread'] else 'NO ':3s}"
            f"                     {row['difference']:+.4f} ± {row['standard_error']:.4f}"
        )
    print("\nstage  float32 s/step  bfloat16 s/step  speed-up (range over seeds)")
    for stage, row in summary["speed"].items():
        print(
            f"{stage:5s}  {row['float32_s']:.2f}            {row['bfloat16_s']:.2f}             "
            f"{row['float32_s'] / row['bfloat16_s']:.2f}x ({row['speedup_min']:.2f}-"
            f"{row['speedup_max']:.2f})"
        )


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # as the demo trains
    torch.set_flush_denormal(True)
    steps = tuple(int(s) for s in args.steps.split(","))
    args.out.mkdir(parents=True, exist_ok=True)
    print(
        f"{cpu_model()}, {args.threads} threads, torch {torch.__version__}, "
        f"fast bfloat16 on this CPU: {cpu_has_fast_bfloat16()}"
    )
    data_dir = prepare_data(args.out / "data", synthetic_config(DemoSettings()))
    runs = []
    for seed in range(args.seeds):
        for precision in PRECISIONS:
            run_dir = args.out / f"{precision}_seed{seed}"
            runs.append(finished_run(run_dir))
            if runs[-1] is not None and tuple(runs[-1].get("steps", ())) != steps:
                raise SystemExit(
                    f"{run_dir} holds a run of {runs[-1].get('steps')} steps, not {list(steps)}: "
                    "choose another --out"
                )
            if runs[-1] is None:
                shutil.rmtree(run_dir, ignore_errors=True)  # a run stopped midway restarts
                runs[-1] = train_and_evaluate(steps, data_dir, run_dir, precision, seed, args.tail)
                (run_dir / RESULT_FILE).write_text(json.dumps(runs[-1], indent=2) + "\n")
            print(json.dumps(runs[-1]), flush=True)
    summary = summarise(runs)
    report = {
        "cpu": cpu_model(),
        "fast_bfloat16": cpu_has_fast_bfloat16(),
        "threads": args.threads,
        "steps": steps,
        "runs": runs,
        "summary": summary,
    }
    (args.out / "precision.json").write_text(json.dumps(report, indent=2) + "\n")
    print_report(runs, summary)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
