"""Learning benchmark: how far the paper's unsupervised recipe gets in a wall-clock budget.

``python benchmarks/learning_curve.py [--minutes 30] [--variant VI] [--out runs/learning_curve]``
renders the default synthetic dataset (``flowdepth generate`` defaults, no download) unless it
is already in ``OUT/data``, trains the variant through the three stages with the default
training recipe and the paper's unsupervised losses, and evaluates the network every
``--eval-every`` steps: depth abs rel (Eigen protocol) and flow EPE / EPE-noc (KITTI devkit)
of the inference network (the EMA teacher) and of the student, beside zero flow.

The budget is training time: a probe of one step per stage sets each stage's step count so
the stages take ``--split`` of ``--minutes`` (evaluation comes on top and is reported).
Writes ``curve.json`` (settings, every evaluation) and, with matplotlib (``pip install
flowdepth[viz]``), ``curve.png``: EPE and abs rel against the step.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from flowdepth.data.synthetic import SyntheticConfig, generate_dataset, holds_dataset
from flowdepth.evaluate.runner import evaluate_model
from flowdepth.train.config import load_config
from flowdepth.train.trainer import Trainer

CURVE_KEYS = (
    "abs_rel",
    "epe",
    "epe_noc",
    "fl_all",
    "zero_flow_epe",
    "zero_flow_epe_noc",
    "student_epe",
    "student_epe_noc",
    "flow_magnitude",
    "identical_pair_flow_ratio",
    "student_identical_pair_flow_ratio",
    "rigid_mask_auc",
    "nonrigid_mask_auc",
)


def prepare_data(data_dir: Path, synthetic: SyntheticConfig) -> Path:
    """Render ``synthetic`` into ``data_dir`` unless the same config is already there."""
    if not holds_dataset(data_dir, synthetic):
        generate_dataset(data_dir, synthetic)
    return data_dir


def seconds_per_step(
    config, stage_names: tuple[str, ...], probe_dir: Path, overrides: list[str]
) -> dict[str, float]:
    """Wall time of one training step per stage, from a throw-away 3-step run of each stage
    with the run's ``overrides`` (the faster of its last two steps, as the trainer logs them;
    checkpoint writes excluded)."""
    probe = load_config(
        None,
        [
            *config_overrides(config),
            *overrides,
            f"output_dir={json.dumps(str(probe_dir))}",
            "log_every=1",
            *(f"stages.{i}.max_steps=3" for i in range(len(stage_names))),
        ],
    )
    Trainer(probe).fit()
    rows = [json.loads(line) for line in (probe_dir / "metrics.jsonl").read_text().splitlines()]
    times = {}
    for index, name in enumerate(stage_names):
        rates = [row["steps_per_second"] for row in rows if row["stage_index"] == index]
        times[name] = 1.0 / max(rates[1:] or rates)
    return times


def config_overrides(config) -> list[str]:
    """``key=value`` overrides that rebuild ``config``'s data, variant and size."""
    return [
        f"variant={config.variant}",
        f"data.root={json.dumps(config.data.root)}",
        f"data.height={config.data.height}",
        f"data.width={config.data.width}",
        "data.generate_if_missing=false",
        f"batch_size={config.batch_size}",
        f"seed={config.seed}",
        "progress=false",
    ]


def plot_curve(rows: list[dict], path: Path, title: str) -> Path | None:
    """EPE (teacher, student, zero flow) and abs rel against the step; None without matplotlib."""
    try:
        import matplotlib
    except ImportError:
        return None
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    steps = [row["step"] for row in rows]
    fig, (flow_ax, depth_ax) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    for key, label, style in (
        ("epe", "EPE (inference network)", "-o"),
        ("student_epe", "EPE (student)", "--"),
        ("epe_noc", "EPE-noc", "-s"),
        ("zero_flow_epe", "zero flow EPE", ":"),
        ("zero_flow_epe_noc", "zero flow EPE-noc", ":"),
    ):
        values = [row.get(key) for row in rows]
        if any(v is not None for v in values):
            flow_ax.plot(steps, values, style, label=label, markersize=3)
    flow_ax.set_ylabel("end-point error (px)")
    flow_ax.legend(fontsize=8)
    flow_ax.grid(True, alpha=0.3)
    depth_ax.plot(steps, [row.get("abs_rel") for row in rows], "-o", markersize=3)
    depth_ax.set_ylabel("depth abs rel")
    depth_ax.set_xlabel("optimiser step")
    depth_ax.grid(True, alpha=0.3)
    for row, previous in zip(rows[1:], rows[:-1], strict=True):
        if row["stage"] != previous["stage"]:
            for ax in (flow_ax, depth_ax):
                ax.axvline(previous["step"], color="grey", alpha=0.4)
    flow_ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=30.0, help="training budget")
    parser.add_argument("--variant", default="VI")
    parser.add_argument("--out", default="runs/learning_curve")
    parser.add_argument("--size", default="64x192", help="network input HxW (multiples of 32)")
    parser.add_argument(
        "--split", default="0.2,0.7,0.1", help="shares of the budget: depth, flow, f2d"
    )
    parser.add_argument("--evals", type=int, default=12, help="evaluations over the run")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--synthetic", default="", help="SyntheticConfig overrides, e.g. num_sequences=2"
    )
    parser.add_argument("overrides", nargs="*", metavar="key=value", help="TrainConfig overrides")
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    height, width = (int(v) for v in args.size.lower().split("x"))
    shares = [float(v) for v in args.split.split(",")]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    synthetic_options = dict(item.split("=") for item in args.synthetic.split(",") if item)
    synthetic = SyntheticConfig(**{k: int(v) for k, v in synthetic_options.items()})
    data_dir = prepare_data(out / "data", synthetic)
    base = [
        f"variant={args.variant}",
        f"data.root={json.dumps(str(data_dir / 'raw'))}",
        f"data.height={height}",
        f"data.width={width}",
        "data.generate_if_missing=false",
        f"seed={args.seed}",
        f"output_dir={json.dumps(str(out / 'run'))}",
        "progress=false",
        *args.overrides,
    ]
    config = load_config(None, base)
    names = tuple(stage.name for stage in config.stages)
    step_seconds = seconds_per_step(config, names, out / "probe", args.overrides)
    budget = args.minutes * 60
    steps = [
        max(1, int(share * budget / step_seconds[n]))
        for share, n in zip(shares, names, strict=True)
    ]
    config = load_config(
        None,
        [
            *base,
            *(f"stages.{i}.max_steps={s}" for i, s in enumerate(steps)),
            *(f"stages.{i}.epochs=1000000" for i in range(len(steps))),
        ],
    )
    print(
        f"{args.variant} at {height}x{width}: {args.minutes:g} min of training as "
        f"{' / '.join(f'{n} {s}' for n, s in zip(names, steps, strict=True))} steps "
        f"({', '.join(f'{n} {t:.2f} s' for n, t in step_seconds.items())} per step)",
        flush=True,
    )

    trainer = Trainer(config)
    rows: list[dict] = []
    every = max(1, sum(steps) // max(1, args.evals))
    train_seconds = 0.0
    started = time.perf_counter()

    def record(stage: str) -> None:
        metrics = evaluate_model(trainer.model, data_dir, height, width, fps_iters=0)
        row = {"step": trainer.state.global_step, "stage": stage, "train_seconds": train_seconds}
        row.update({key: metrics.get(key) for key in CURVE_KEYS})
        rows.append(row)
        ratio = row["epe"] / row["zero_flow_epe"]
        print(
            f"step {row['step']:5d} {stage:6s} abs rel {row['abs_rel']:.3f}  EPE {row['epe']:.2f}"
            f" (x{ratio:.2f} of zero flow)  EPE-noc {row['epe_noc']:.2f}",
            flush=True,
        )

    record("init")
    while trainer.state.stage_index < len(names):
        stage = names[trainer.state.stage_index]
        # a chunk never crosses into the next stage, so each row is labelled with the stage
        # that trained it and the last row of a stage sits at its boundary
        left = (
            trainer.stage_length(config.stages[trainer.state.stage_index])
            - trainer.state.stage_step
        )
        tick = time.perf_counter()
        trainer.fit(stop_after_steps=min(every, left))
        train_seconds += time.perf_counter() - tick
        record(stage)

    final = rows[-1]
    report = {
        "variant": args.variant,
        "size": [height, width],
        "minutes": args.minutes,
        "steps": dict(zip(names, steps, strict=True)),
        "seconds_per_step": step_seconds,
        "threads": torch.get_num_threads(),
        "train_seconds": train_seconds,
        "wall_seconds": time.perf_counter() - started,
        "synthetic": synthetic.to_dict(),
        "config": config.to_dict(),
        "final_epe_ratio": final["epe"] / final["zero_flow_epe"],
        "final_epe_noc_ratio": final["epe_noc"] / final["zero_flow_epe_noc"],
        "rows": rows,
    }
    (out / "curve.json").write_text(json.dumps(report, indent=2) + "\n")
    title = (
        f"variant {args.variant}, {height}x{width}, {train_seconds / 60:.1f} min training: "
        f"EPE {final['epe']:.2f} = x{report['final_epe_ratio']:.2f} of zero flow"
    )
    png = plot_curve(rows, out / "curve.png", title)
    print(title)
    print(f"wrote {out / 'curve.json'}" + (f" and {png}" if png else " (no matplotlib: no PNG)"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
