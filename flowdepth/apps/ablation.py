"""``flowdepth ablation``: variants I-VI trained with one budget and N seeds, evaluated, as Table I.

Every variant trains on the same synthetic data with seeds ``0 .. seeds-1`` (the seed sets
the initial weights, the data order and the augmentation). Writes, into the output folder:

- ``ablation.md``: the settings, Table I as ``mean ± std`` over the seeds, and the paper's
  findings checked against the seeds' spread (:func:`check_findings`);
- ``ablation.csv`` / ``ablation.json``: every run's row (``seed`` column) and the summary;
- ``bubble_chart.png`` when matplotlib is installed (the means).

The full table takes hours on a CPU, so it can be built in pieces: each run keeps its result in
``run_<variant>_seed<seed>/result.json`` and a rerun into the same folder with the same settings
reuses it; a run that was cut off resumes from its last checkpoint (every
``CHECKPOINT_EVERY`` steps and at each stage's end), taking the steps it would have taken.
E.g. ``--variants I,II`` today, ``--variants III,IV,V,VI`` tomorrow, then all variants once more
to write the table from the kept results.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from ..evaluate import format_table, write_csv, write_json
from ..evaluate.report import summarise_runs
from ..evaluate.runner import evaluate_model
from .demo import DemoSettings, prepare_synthetic_data, train_config

DESCRIPTIONS = {
    "I": "baseline (monodepth2 + PWC-Net)",
    "II": "I + shared encoder + D2F",
    "III": "II + F2D",
    "IV": "III + EMA",
    "V": "II + dual-head",
    "VI": "IV + dual-head",
}
QUICK_STEPS = (20, 20, 10)
# 6 variants x 3 seeds in ~2 h on a 2-core Sapphire Rapids VM: ~0.6 / 1.7 / 2.1 s per depth /
# flow / F2D step at 64x192, batch 4 (the matching term makes a flow step ~1.3x as long),
# plus ~20 s of evaluation -> ~410 s per run. A 2-core AMD EPYC VM takes about 2.3x as long.
FULL_STEPS = (150, 140, 30)
CHECKPOINT_EVERY = 50

# The paper's directional claims (Sec. IV-A): (finding, from, to, metric); lower is better.
PAPER_FINDINGS: tuple[tuple[str, str, str, str], ...] = (
    ("D2F improves flow", "I", "II", "epe_noc"),
    ("D2F costs a little depth accuracy", "I", "II", "abs_rel"),
    ("F2D improves depth", "II", "III", "abs_rel"),
    ("EMA improves depth", "III", "IV", "abs_rel"),
    ("EMA improves flow", "III", "IV", "epe_noc"),
    ("dual-head improves flow (without EMA)", "II", "V", "epe_noc"),
    ("dual-head improves flow (with F2D + EMA)", "IV", "VI", "epe_noc"),
)
# "D2F costs depth accuracy" predicts a rise, the other findings a fall.
_EXPECTED_RISE = {"D2F costs a little depth accuracy"}


def run_ablation(
    out_dir: str | Path = "ablation_output",
    *,
    quick: bool = False,
    variants: list[str] | None = None,
    steps: int | None = None,
    seeds: int = 1,
    threads: int | None = None,
    sizes: DemoSettings | None = None,
) -> list[dict]:
    """Train + evaluate each variant with each seed on the same data and step budget, reusing
    the results of runs already finished in ``out_dir`` with the same settings.

    ``sizes``: the data and batch sizes (default: the demo's, :class:`DemoSettings`); its steps,
    variant and seed are replaced by the budget and each run's.

    Returns the summary rows (one per variant, ``mean`` and ``key_std``; see
    :func:`flowdepth.evaluate.report.summarise_runs`).
    """
    variants = [v.strip().upper() for v in (variants or list(DESCRIPTIONS))]
    unknown = [v for v in variants if v not in DESCRIPTIONS]
    if unknown:
        raise ValueError(f"unknown variants {unknown}; choose from {list(DESCRIPTIONS)}")
    if seeds < 1:
        raise ValueError(f"seeds must be >= 1, got {seeds}")
    budget = QUICK_STEPS if quick else FULL_STEPS
    if steps is not None:
        budget = (steps, steps, max(1, steps // 3))
    torch.set_flush_denormal(True)
    out = Path(out_dir)
    base = dataclasses.replace(sizes or DemoSettings(), steps=budget, seed=0)
    data_dir = prepare_synthetic_data(out / "data", base)
    started = time.perf_counter()
    runs: list[dict] = []
    for variant in variants:
        for seed in range(seeds):
            settings = dataclasses.replace(base, variant=variant, seed=seed)
            print(
                f"== run {len(runs) + 1}/{len(variants) * seeds}: variant {variant} seed {seed}: "
                f"{DESCRIPTIONS[variant]} ({sum(budget)} steps)"
            )
            run_dir = out / f"run_{variant}_seed{seed}"
            runs.append(_finished_run(settings, run_dir, threads, data_dir))
            write_json(out / "ablation.json", {"steps": budget, "seeds": seeds, "runs": runs})
    summary = summarise_runs(runs)
    minutes = (time.perf_counter() - started) / 60
    write_json(
        out / "ablation.json",
        {"steps": budget, "seeds": seeds, "minutes": minutes, "runs": runs, "summary": summary},
    )
    write_csv(out / "ablation.csv", runs)
    findings = check_findings(summary)
    (out / "ablation.md").write_text(_report(base, budget, seeds, minutes, summary, findings))
    print(format_table(summary))
    print(format_findings(findings))
    try:
        from ..viz import bubble_chart

        bubble_chart(summary, out / "bubble_chart.png")
        print(f"bubble chart: {out / 'bubble_chart.png'}")
    except ImportError as error:
        print(f"no bubble chart: {error}")
    return summary


def _finished_run(
    settings: DemoSettings, run_dir: Path, threads: int | None, data_dir: Path
) -> dict:
    """The result row of one run: kept from an earlier call with the same settings, or
    trained (resumed from its last checkpoint when one is there) and evaluated now."""
    result_path, settings_path = run_dir / "result.json", run_dir / "ablation_settings.json"
    key = json.loads(json.dumps(dataclasses.asdict(settings)))
    if result_path.is_file():
        kept = json.loads(result_path.read_text())
        if kept.get("settings") == key:
            print(f"   kept the result in {result_path}")
            return kept["result"]
    if run_dir.exists() and _read_json(settings_path) != key:
        print(f"   {run_dir} holds a run with other settings: starting it afresh")
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    write_json(settings_path, key)
    result = _train_and_evaluate(settings, data_dir, run_dir, threads)
    write_json(result_path, {"settings": key, "result": result})
    return result


def _read_json(path: Path) -> Any:
    return json.loads(path.read_text()) if path.is_file() else None


def _train_and_evaluate(
    settings: DemoSettings, data_dir: Path, run_dir: Path, threads: int | None
) -> dict:
    from ..train.trainer import Trainer

    started = time.perf_counter()
    config = train_config(settings, data_dir / "raw", run_dir, threads)
    checkpoint = run_dir / "checkpoints" / "last.pt"
    if checkpoint.is_file():
        print(f"   resuming from {checkpoint}")
    resume = str(checkpoint) if checkpoint.is_file() else None
    config = dataclasses.replace(config, checkpoint_every=CHECKPOINT_EVERY, resume=resume)
    trainer = Trainer(config)
    trainer.fit()
    metrics = evaluate_model(trainer.model, data_dir, settings.height, settings.width)
    return {
        "model": settings.variant,
        "description": DESCRIPTIONS[settings.variant],
        "seed": settings.seed,
        **metrics,
        "epe_ratio": metrics["epe"] / metrics["zero_flow_epe"],
        "train_minutes": (time.perf_counter() - started) / 60,
    }


def check_findings(summary: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The paper's findings (``PAPER_FINDINGS``) checked against the seeds' spread.

    A finding is ``"reproduced"`` when the metric moves the paper's way by more than the
    larger of the two variants' standard deviations, ``"opposite"`` when it moves the other
    way by more than that, else ``"within the spread"``. Findings whose variants are missing
    are skipped.

    Returns:
        one dict per finding: ``finding``, ``from``, ``to``, ``metric``, ``before``,
        ``after`` (means), ``change`` (after - before), ``spread``, ``verdict``.
    """
    by_model = {row["model"]: row for row in summary}
    checked = []
    for finding, before_model, after_model, metric in PAPER_FINDINGS:
        before, after = by_model.get(before_model), by_model.get(after_model)
        if before is None or after is None or before.get(metric) is None:
            continue
        change = after[metric] - before[metric]
        spread = max(before.get(f"{metric}_std", 0.0), after.get(f"{metric}_std", 0.0))
        expected = change if finding in _EXPECTED_RISE else -change
        if expected > spread:
            verdict = "reproduced"
        elif -expected > spread:
            verdict = "opposite"
        else:
            verdict = "within the spread"
        checked.append(
            {
                "finding": finding,
                "from": before_model,
                "to": after_model,
                "metric": metric,
                "before": before[metric],
                "after": after[metric],
                "change": change,
                "spread": spread,
                "verdict": verdict,
            }
        )
    return checked


def format_findings(findings: Sequence[Mapping[str, Any]]) -> str:
    """The checked findings as a markdown table."""
    lines = [
        "| paper finding | variants | metric | before → after | change | largest std | verdict |",
        "|---|---|---|---|---|---|---|",
    ]
    for f in findings:
        lines.append(
            f"| {f['finding']} | {f['from']} → {f['to']} | {f['metric']} | "
            f"{f['before']:.3f} → {f['after']:.3f} | {f['change']:+.3f} | {f['spread']:.3f} | "
            f"{f['verdict']} |"
        )
    return "\n".join(lines)


def _report(
    base: DemoSettings,
    budget: tuple[int, int, int],
    seeds: int,
    minutes: float,
    summary: Sequence[Mapping[str, Any]],
    findings: Sequence[Mapping[str, Any]],
) -> str:
    ratios = ", ".join(
        f"{row['model']} {row['epe_ratio']:.2f} ± {row['epe_ratio_std']:.2f}"
        for row in summary
        if row.get("epe_ratio") is not None
    )
    return (
        f"Synthetic data at {base.height}x{base.width}, steps per stage {budget}, "
        f"batch {base.batch_size}, seeds 0..{seeds - 1}, {minutes:.0f} min in all. "
        f"Values are mean ± standard deviation over the seeds.\n\n"
        f"{format_table(summary)}\n\n"
        f"EPE / zero-flow EPE: {ratios}.\n\n"
        f"{format_findings(findings)}\n"
    )
