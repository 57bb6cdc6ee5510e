"""``flowdepth ablation``: variants I-VI trained with one budget and N seeds, evaluated, as Table I.

Every variant trains on the same synthetic data with seeds ``0 .. seeds-1`` (the seed sets
the initial weights, the data order and the augmentation). Writes, into the output folder:

- ``ablation.md``: the settings, Table I as ``mean ± std`` over the seeds, and the paper's
  findings checked against the seeds' spread (:func:`check_findings`);
- ``ablation.csv`` / ``ablation.json``: every run's row (``seed`` column) and the summary;
- ``bubble_chart.png`` when matplotlib is installed (the means).

Each seed's depth stage is trained once, in ``depth_stage_seed<seed>/``, and every variant's
run of that seed starts its flow stage from it: the depth stage trains the same network (the
depth encoder and decoder, the pose net) in every variant, so sharing it costs the comparison
nothing, takes a sixth of the depth steps and leaves the variants' differences to the stages
that differ. Runs go ``jobs`` at a time in worker processes.

The full table takes hours on a CPU, so it can be built in pieces: each run keeps its result in
``run_<variant>_seed<seed>/result.json`` and a rerun into the same folder with the same settings
(:class:`DemoSettings` and the recipe around them, :func:`_recipe`) reuses it; a run that was
cut off resumes from its last checkpoint (every ``CHECKPOINT_EVERY`` steps and at each stage's
end), taking the steps it would have taken.
E.g. ``--variants I,II`` today, ``--variants III,IV,V,VI`` tomorrow, then all variants once more
to write the table from the kept results.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import multiprocessing
import os
import shutil
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..evaluate import format_table, write_csv, write_json
from ..evaluate.report import summarise_runs
from ..evaluate.runner import evaluate_model
from ..progress import set_progress
from ..train.demo_recipe import DemoSettings, train_config
from .demo import prepare_synthetic_data

DESCRIPTIONS = {
    "I": "baseline (monodepth2 + PWC-Net)",
    "II": "I + shared encoder + D2F",
    "III": "II + F2D",
    "IV": "III + EMA",
    "V": "II + dual-head",
    "VI": "IV + dual-head",
}
QUICK_STEPS = (20, 20, 10)
# The demo's steps, so the demo's trained VI is one cell of the table. 6 variants x 3 seeds:
# 3 depth stages of 150 steps, then 18 runs of 200 + 40 steps, 2 at a time on 1 thread each
# at 64x192, batch 4: about 100 min in all on a 2-core AVX-512 (Zen 5) EPYC VM
# (docs/ablation.md); an AVX2-only EPYC VM takes about 2.3x as long.
FULL_STEPS = DemoSettings().steps
CHECKPOINT_EVERY = 50
# The network each seed's shared depth stage is trained in.
DEPTH_STAGE_NETWORK = "VI"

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
# A change below this fraction of the metric is "negligible", however consistent over the
# seeds (paired seeds can agree to 1e-4 on a change nobody would call an effect).
NEGLIGIBLE_CHANGE = 0.01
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
    jobs: int | None = None,
    sizes: DemoSettings | None = None,
    report_only: bool = False,
) -> list[dict]:
    """Train + evaluate each variant with each seed on the same data and step budget, reusing
    the results of runs already finished in ``out_dir`` with the same settings.

    ``report_only``: train nothing; write the table and the findings from the runs already
    finished in ``out_dir`` (a variant then has as many seeds as have finished, the table's
    ``runs`` line says how many), e.g. to look at a table that is still being built.

    Each seed's depth stage is trained once and starts every variant's flow stage
    (:func:`_finished_depth_stage`): the depth stage trains the same network in every variant.
    ``jobs`` runs that many trainings at once in separate processes, each with
    ``threads`` torch threads (default: the cores this process may use, shared out); on
    2 cores, 2 one-thread runs take 0.75x the time of one two-thread run after the other.
    Default: 2 jobs on 2 or more cores.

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
    jobs = default_jobs() if jobs is None else jobs
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    threads = threads or max(1, available_cores() // jobs)
    budget = QUICK_STEPS if quick else FULL_STEPS
    if steps is not None:
        budget = (steps, steps, max(1, steps // 3))
    out = Path(out_dir)
    base = dataclasses.replace(sizes or DemoSettings(), steps=budget, seed=0)
    started = time.perf_counter()
    if report_only:
        runs = _kept_runs(base, variants, seeds, out)
    else:
        torch.set_flush_denormal(True)
        data_dir = prepare_synthetic_data(out / "data", base)
        print(f"{len(variants) * seeds} runs, {jobs} at a time with {threads} torch threads each")
        with _executor(jobs) as executor:
            try:
                runs = _train_all(executor, base, variants, seeds, out, threads, data_dir)
            except BaseException:
                executor.shutdown(cancel_futures=True)  # not the queued runs after a failure
                raise
    minutes = (time.perf_counter() - started) / 60
    if report_only:  # the runs' own training and evaluation time, one after the other
        minutes = sum(run.get("train_minutes", 0.0) for run in runs)
    return _write_report(out, base, seeds, minutes, runs)


def _kept_runs(base: DemoSettings, variants: list[str], seeds: int, out: Path) -> list[dict]:
    """The result rows of the runs already finished in ``out`` with these settings."""
    runs = []
    for variant in variants:
        for seed in range(seeds):
            settings = dataclasses.replace(base, variant=variant, seed=seed)
            kept = _kept_result(out / f"run_{variant}_seed{seed}", _run_key(settings))
            if kept is None:
                print(f"   variant {variant} seed {seed}: no finished run in {out}")
            else:
                runs.append(kept)
    if not runs:
        raise ValueError(f"{out} holds no finished run with these settings")
    return runs


def _write_report(
    out: Path, base: DemoSettings, seeds: int, minutes: float, runs: list[dict]
) -> list[dict]:
    """Table I, the findings and the bubble chart of ``runs`` into ``out``; the summary rows."""
    budget = base.steps
    summary = summarise_runs(runs)
    write_json(
        out / "ablation.json",
        {"steps": budget, "seeds": seeds, "minutes": minutes, "runs": runs, "summary": summary},
    )
    write_csv(out / "ablation.csv", runs)
    findings = check_findings(summary, runs)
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


def _train_all(
    executor: concurrent.futures.Executor,
    base: DemoSettings,
    variants: list[str],
    seeds: int,
    out: Path,
    threads: int,
    data_dir: Path,
) -> list[dict]:
    """The result rows of every variant and seed (variant-major), each seed's runs
    submitted as soon as its depth stage is there (a seed whose runs have all finished needs
    none); ``ablation.json`` updated as runs end."""

    def finished(variant: str, seed: int) -> bool:
        settings = dataclasses.replace(base, variant=variant, seed=seed)
        return _kept_result(out / f"run_{variant}_seed{seed}", _run_key(settings)) is not None

    depth_stages = {
        executor.submit(
            _finished_depth_stage,
            dataclasses.replace(base, seed=seed),
            out / f"depth_stage_seed{seed}",
            threads,
            data_dir,
        ): seed
        for seed in range(seeds)
        if not all(finished(variant, seed) for variant in variants)
    }
    runs: dict[concurrent.futures.Future, tuple[str, int]] = {}

    def submit_runs(seed: int, depth_stage: Path | None) -> None:
        for variant in variants:
            settings = dataclasses.replace(base, variant=variant, seed=seed)
            run_dir = out / f"run_{variant}_seed{seed}"
            future = executor.submit(
                _finished_run, settings, run_dir, threads, data_dir, depth_stage
            )
            runs[future] = (variant, seed)

    for seed in sorted(set(range(seeds)) - set(depth_stages.values())):
        submit_runs(seed, None)  # every run kept
    for stage in concurrent.futures.as_completed(depth_stages):
        submit_runs(depth_stages[stage], stage.result())
    rows: dict[tuple[str, int], dict] = {}
    for finished in concurrent.futures.as_completed(runs):
        rows[runs[finished]] = finished.result()
        done = [rows[key] for key in sorted(rows, key=_run_order(variants))]
        write_json(out / "ablation.json", {"steps": base.steps, "seeds": seeds, "runs": done})
    return [rows[key] for key in sorted(rows, key=_run_order(variants))]


def _run_order(variants: list[str]):
    return lambda key: (variants.index(key[0]), key[1])


def available_cores() -> int:
    """The CPU cores this process may run on."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def default_jobs() -> int:
    """Trainings run at once by default: 2 where there are 2 cores or more.

    At the demo's size a training step scales poorly from 1 to 2 threads (a flow step took
    7.6 s on 1 thread, 4.9 s on 2 on a 2-core EPYC VM) while two one-thread runs side by side
    took 7.2-7.4 s a step each: 1.33x the throughput.
    """
    return 2 if available_cores() >= 2 else 1


class _InlineExecutor(concurrent.futures.Executor):
    """Runs each submitted call at once in this process (``jobs=1``: no worker processes,
    output and errors as in a plain loop)."""

    def submit(self, fn, /, *args, **kwargs):
        future: concurrent.futures.Future = concurrent.futures.Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except Exception as error:
            future.set_exception(error)
        return future


def _executor(jobs: int) -> concurrent.futures.Executor:
    if jobs == 1:
        return _InlineExecutor()
    return concurrent.futures.ProcessPoolExecutor(
        max_workers=jobs,
        mp_context=multiprocessing.get_context("spawn"),  # no fork of a threaded torch
        initializer=_start_worker,
    )


def _start_worker() -> None:
    torch.set_flush_denormal(True)
    set_progress(False)  # bars of runs side by side would overwrite each other


def _settings_key(settings: DemoSettings, stages: int = 3, **extra: Any) -> dict[str, Any]:
    """What a kept result must have been trained with to be reused: ``settings`` and the
    recipe of its first ``stages`` stages (:func:`_recipe`)."""
    key = {**dataclasses.asdict(settings), **extra, "recipe": _recipe(settings, stages)}
    return json.loads(json.dumps(key))


# Training-config entries that say where a run writes and how it reports, not what it trains.
_NOT_RECIPE = (
    "output_dir",
    "threads",
    "log_every",
    "logging",
    "checkpoint_every",
    "resume",
    "progress",
)


def _recipe(settings: DemoSettings, stages: int) -> dict[str, Any]:
    """The resolved training config of ``settings`` (model options, losses, optimiser, the
    stages' rates and rate scales) without its paths and reporting: a change to the recipe
    outside :class:`DemoSettings` (e.g. ``FLOW_STAGE_LR_SCALES``) must not reuse results
    trained before it."""
    config = train_config(settings, Path("raw"), Path("run"), threads=None)
    recipe = dataclasses.replace(config, stages=config.stages[:stages]).to_dict()
    for name in _NOT_RECIPE:
        recipe.pop(name)
    recipe["data"].pop("root")
    return recipe


def _finished_depth_stage(
    settings: DemoSettings, stage_dir: Path, threads: int, data_dir: Path
) -> Path:
    """The file of ``settings.seed``'s depth stage, which starts every variant's flow stage:
    kept from an earlier call with the same settings, or trained now (in variant VI's network;
    the variants share the depth network's structure and initial weights, and the depth stage
    trains nothing else but the pose net)."""
    depth_settings = dataclasses.replace(settings, variant=DEPTH_STAGE_NETWORK)
    stage_file = stage_dir / "depth_stage.pt"
    key = _settings_key(  # without the later stages' settings, which it does not depend on
        depth_settings,
        stages=1,
        steps=settings.steps[:1],
        learning_rates=settings.learning_rates[:1],
    )
    if _kept_result(stage_dir, key) is not None and stage_file.is_file():
        print(f"   kept the depth stage of seed {settings.seed} in {stage_file}")
        return stage_file
    _start_afresh_unless(stage_dir, key)
    print(f"== depth stage of seed {settings.seed} ({settings.steps[0]} steps)")
    started = time.perf_counter()
    trainer = _trainer(depth_settings, data_dir, stage_dir, threads, stages=1)
    trainer.fit()
    trainer.save_depth_stage(stage_file)
    minutes = (time.perf_counter() - started) / 60
    write_json(stage_dir / "result.json", {"settings": key, "result": {"train_minutes": minutes}})
    return stage_file


def _finished_run(
    settings: DemoSettings,
    run_dir: Path,
    threads: int,
    data_dir: Path,
    depth_stage: Path | None,
) -> dict:
    """The result row of one run: kept from an earlier call with the same settings, or
    trained from ``depth_stage`` (resumed from its last checkpoint when one is there) and
    evaluated now."""
    key = _run_key(settings)
    kept = _kept_result(run_dir, key)
    if kept is not None:
        print(f"   kept the result in {run_dir / 'result.json'}")
        return kept
    if depth_stage is None:
        raise ValueError(f"{run_dir} has no finished run, and no depth stage was given")
    _start_afresh_unless(run_dir, key)
    print(f"== variant {settings.variant} seed {settings.seed}: {DESCRIPTIONS[settings.variant]}")
    result = _train_and_evaluate(settings, data_dir, run_dir, threads, depth_stage)
    write_json(run_dir / "result.json", {"settings": key, "result": result})
    print(
        f"   variant {settings.variant} seed {settings.seed}: EPE {result['epe']:.3f} = "
        f"{result['epe_ratio']:.2f}x zero flow, abs rel {result['abs_rel']:.3f}"
    )
    return result


def _run_key(settings: DemoSettings) -> dict[str, Any]:
    return _settings_key(settings, depth_stage="shared by the variants of a seed")


def _kept_result(run_dir: Path, key: dict[str, Any]) -> dict | None:
    """The result an earlier call left in ``run_dir`` with the settings ``key``, or None."""
    kept = _read_json(run_dir / "result.json")
    return kept["result"] if kept is not None and kept.get("settings") == key else None


def _start_afresh_unless(run_dir: Path, key: dict[str, Any]) -> None:
    """Keep ``run_dir`` (and its checkpoints, to resume from) only when it holds a run with
    the settings ``key``; record ``key`` there."""
    settings_path = run_dir / "ablation_settings.json"
    if run_dir.exists() and _read_json(settings_path) != key:
        print(f"   {run_dir} holds a run with other settings: starting it afresh")
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    write_json(settings_path, key)


def _read_json(path: Path) -> Any:
    return json.loads(path.read_text()) if path.is_file() else None


def _trainer(
    settings: DemoSettings, data_dir: Path, run_dir: Path, threads: int, stages: int = 3
) -> Any:
    """The demo-sized trainer of ``settings`` with its first ``stages`` stages, resumed from
    the last checkpoint in ``run_dir`` when there is one."""
    from ..train.trainer import Trainer

    config = train_config(settings, data_dir / "raw", run_dir, threads)
    checkpoint = run_dir / "checkpoints" / "last.pt"
    if checkpoint.is_file():
        print(f"   resuming from {checkpoint}")
    config = dataclasses.replace(
        config,
        stages=config.stages[:stages],
        checkpoint_every=CHECKPOINT_EVERY,
        resume=str(checkpoint) if checkpoint.is_file() else None,
    )
    return Trainer(config)


def _train_and_evaluate(
    settings: DemoSettings, data_dir: Path, run_dir: Path, threads: int, depth_stage: Path
) -> dict:
    started = time.perf_counter()
    trainer = _trainer(settings, data_dir, run_dir, threads)
    if trainer.config.resume is None:
        trainer.start_from_depth_stage(depth_stage)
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


def check_findings(
    summary: Sequence[Mapping[str, Any]], runs: Sequence[Mapping[str, Any]] = ()
) -> list[dict[str, Any]]:
    """The paper's findings (``PAPER_FINDINGS``) checked against the seeds' spread.

    Unpaired: a finding is ``"reproduced"`` when the metric's mean moves the paper's way by
    more than the larger of the two variants' standard deviations, ``"opposite"`` when it
    moves the other way by more than that, else ``"within the spread"``.

    Paired, when ``runs`` (the per-seed rows) hold two or more seeds of both variants: the
    runs of one seed share the depth stage, the data order and, where the architectures
    agree, the initial weights, so the per-seed difference (after - before) isolates what the
    variant changes. Its mean against its standard deviation then gives the verdict, by the
    same rule; the unpaired numbers stay in the row. Either way a change smaller than
    ``NEGLIGIBLE_CHANGE`` of the metric is ``"negligible"``. Findings whose variants are
    missing are skipped.

    Returns:
        one dict per finding: ``finding``, ``from``, ``to``, ``metric``, ``before``,
        ``after`` (means), ``change`` (after - before), ``spread``, ``paired_change`` and
        ``paired_std`` (None when unpaired), ``seeds`` (paired seeds), ``verdict``.
    """
    by_model = {row["model"]: row for row in summary}
    checked = []
    for finding, before_model, after_model, metric in PAPER_FINDINGS:
        before, after = by_model.get(before_model), by_model.get(after_model)
        if before is None or after is None or before.get(metric) is None:
            continue
        change = after[metric] - before[metric]
        spread = max(before.get(f"{metric}_std", 0.0), after.get(f"{metric}_std", 0.0))
        differences = _paired_differences(runs, before_model, after_model, metric)
        paired = len(differences) >= 2
        paired_change = float(np.mean(differences)) if paired else None
        paired_std = float(np.std(differences, ddof=1)) if paired else None
        sign = 1 if finding in _EXPECTED_RISE else -1
        moved, noise = (paired_change, paired_std) if paired else (change, spread)
        if abs(moved) < NEGLIGIBLE_CHANGE * abs(before[metric]):
            verdict = "negligible"
        elif sign * moved > noise:
            verdict = "reproduced"
        elif -sign * moved > noise:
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
                "paired_change": paired_change,
                "paired_std": paired_std,
                "seeds": len(differences) if paired else 0,
                "verdict": verdict,
            }
        )
    return checked


def _paired_differences(
    runs: Sequence[Mapping[str, Any]], before_model: str, after_model: str, metric: str
) -> list[float]:
    """``after - before`` of ``metric`` for each seed that both variants have, seed order."""
    by_seed: dict[str, dict[Any, float]] = {before_model: {}, after_model: {}}
    for row in runs:
        if row.get("model") in by_seed and row.get(metric) is not None:
            by_seed[row["model"]][row.get("seed")] = row[metric]
    seeds = sorted(set(by_seed[before_model]) & set(by_seed[after_model]))
    return [by_seed[after_model][seed] - by_seed[before_model][seed] for seed in seeds]


def format_findings(findings: Sequence[Mapping[str, Any]]) -> str:
    """The checked findings as a markdown table."""
    lines = [
        "| paper finding | variants | metric | before → after | change | largest std "
        "| paired change (seeds) | verdict |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for f in findings:
        paired = (
            "-"
            if f.get("paired_change") is None
            else f"{f['paired_change']:+.3f} ± {f['paired_std']:.3f} ({f['seeds']})"
        )
        lines.append(
            f"| {f['finding']} | {f['from']} → {f['to']} | {f['metric']} | "
            f"{f['before']:.3f} → {f['after']:.3f} | {f['change']:+.3f} | {f['spread']:.3f} | "
            f"{paired} | {f['verdict']} |"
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
    runs = ", ".join(f"{row['model']} {row['runs']}" for row in summary)
    return (
        f"Synthetic data at {base.height}x{base.width}, steps per stage {budget}, "
        f"batch {base.batch_size}, seeds 0..{seeds - 1}, {minutes:.0f} min in all. "
        f"Values are mean ± standard deviation over the seeds.\n\n"
        f"{format_table(summary)}\n\n"
        f"EPE / zero-flow EPE: {ratios}.\n\n"
        f"Runs per variant: {runs}.\n\n"
        f"{format_findings(findings)}\n"
    )
