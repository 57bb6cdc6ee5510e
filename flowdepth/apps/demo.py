"""``flowdepth demo``: synthetic data -> 3-stage training of variant VI -> evaluation -> PNGs.

Everything runs on the built-in synthetic scenes, so the command needs no download. The
defaults are sized for a 2-core CPU (9-21 minutes, depending on the CPU: README.md has
measured times); ``steps`` scales the training.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import torch

from ..data.kitti import KittiFlowDataset
from ..data.synthetic import generate_dataset, holds_dataset
from ..evaluate import format_table, write_json
from ..evaluate.runner import evaluate_model, find_dataset_roots
from ..inference import network_input
from ..train.demo_recipe import DemoSettings, synthetic_config, train_config
from ..viz import prediction_panel, save_png

__all__ = ["DemoSettings", "flow_summary", "prepare_synthetic_data", "run_demo"]


def prepare_synthetic_data(data_dir: Path, settings: DemoSettings) -> Path:
    """Render the demo's synthetic data into ``data_dir`` unless the same config is there."""
    synthetic = synthetic_config(settings)
    if holds_dataset(data_dir, synthetic):
        print(f"using the synthetic data already in {data_dir}")
        return data_dir
    print(f"rendering synthetic driving scenes into {data_dir} ...")
    summary = generate_dataset(data_dir, synthetic)
    print(
        f"  {summary.num_frames} frames, {summary.num_flow_pairs} flow pairs at "
        f"{summary.height}x{summary.width} in {summary.seconds:.1f} s"
    )
    return data_dir


def _write_panels(model, flow_root: Path, settings: DemoSettings, out_dir: Path) -> list[Path]:
    """Image | disparity | flow | GT flow | error | masks for the first test pairs."""
    dataset = KittiFlowDataset(flow_root)
    paths = []
    model.eval()
    for index in range(min(settings.panels, len(dataset))):
        item = dataset[index]
        image1 = network_input(item["image1"][None], settings.height, settings.width)
        image2 = network_input(item["image2"][None], settings.height, settings.width)
        gt_height, gt_width = item["image1"].shape[-2:]
        with torch.inference_mode():
            out = model(image1, image2)
        from ..evaluate import resize_flow

        flow = resize_flow(out.flow[0][0].float(), gt_height, gt_width)
        disp = torch.nn.functional.interpolate(
            out.disp_t[0], size=(gt_height, gt_width), mode="bilinear", align_corners=False
        )[0, 0]
        masks = None if out.masks_t is None else out.masks_t[0][0]
        panel = prediction_panel(
            item["image1"], disp, flow, item["flow_occ"], item["valid_occ"][0].numpy(), masks=masks
        )
        path = out_dir / f"panel_{item['name']}.png"
        save_png(path, panel)
        paths.append(path)
    return paths


def flow_summary(metrics: dict) -> str:
    """How the trained flow compares with zero flow (and the student, the dual-head masks)."""
    lines = [
        f"trained flow: EPE {metrics['epe']:.2f} = "
        f"{metrics['epe'] / metrics['zero_flow_epe']:.2f}x zero flow ({metrics['zero_flow_epe']:.2f}), "
        f"EPE-noc {metrics['epe_noc']:.2f} = "
        f"{metrics['epe_noc'] / metrics['zero_flow_epe_noc']:.2f}x zero flow "
        f"({metrics['zero_flow_epe_noc']:.2f}); mean |flow| {metrics['flow_magnitude']:.2f} px "
        f"(ground truth {metrics['gt_flow_magnitude']:.2f} px)"
    ]
    if metrics.get("identical_pair_flow_ratio") is not None:
        lines.append(
            f"flow for the pair (frame t, frame t) / flow for (t, t+1): "
            f"{metrics['identical_pair_flow_ratio']:.2f} (near 0: the flow matches the two "
            "frames; near 1: it comes from frame t's appearance alone)"
        )
    if metrics.get("student_epe") is not None:
        lines.append(
            f"EMA student flow: EPE {metrics['student_epe']:.2f}, "
            f"EPE-noc {metrics['student_epe_noc']:.2f} (the teacher above runs at inference)"
        )
    if metrics.get("rigid_mask_auc") is not None:
        lines.append(
            f"dual-head masks, ROC AUC: rigid head vs the static scene "
            f"{metrics['rigid_mask_auc']:.2f}, non-rigid head vs the moving objects "
            f"{metrics['nonrigid_mask_auc']:.2f} (1 = perfect, 0.5 = no separation, below 0.5 = "
            "the head marks the other part)"
        )
    return "\n".join(lines)


def run_demo(
    out_dir: str | Path = "demo_output",
    *,
    steps: int | None = None,
    threads: int | None = None,
    precision: str | None = None,
    settings: DemoSettings | None = None,
) -> dict:
    """Run the whole pipeline into ``out_dir``; returns the before/after metric rows."""
    from ..train.trainer import Trainer

    settings = settings or DemoSettings()
    if steps is not None:
        settings = dataclasses.replace(settings, steps=(steps, steps, max(1, steps // 3)))
    if precision is not None:
        settings = dataclasses.replace(settings, precision=precision)
    if threads is not None:
        torch.set_num_threads(threads)
    torch.set_flush_denormal(True)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()

    print("[1/4] synthetic data")
    data_dir = prepare_synthetic_data(out / "data", settings)
    roots = find_dataset_roots(data_dir)

    config = train_config(settings, roots.raw, out / "run", threads)
    trainer = Trainer(config)
    print(f"[2/4] evaluating the untrained variant {settings.variant} network ...")
    before = evaluate_model(trainer.model, data_dir, settings.height, settings.width)
    print(f"[3/4] training stages depth -> flow -> f2d for {sum(settings.steps)} steps ...")
    result = trainer.fit()
    print("[4/4] evaluating the trained network and drawing panels ...")
    after = evaluate_model(trainer.model, data_dir, settings.height, settings.width)

    rows = [
        {"model": settings.variant, "description": "untrained", **before},
        {"model": settings.variant, "description": f"trained {result.global_step} steps", **after},
        {
            "model": "-",
            "description": "zero flow (baseline)",
            "epe": after["zero_flow_epe"],
            "epe_noc": after["zero_flow_epe_noc"],
        },
    ]
    table = format_table(rows)
    (out / "metrics.md").write_text(table + "\n")
    write_json(
        out / "metrics.json",
        {"before": before, "after": after, "settings": dataclasses.asdict(settings)},
    )
    panels = _write_panels(trainer.model, roots.flow, settings, out)
    minutes = (time.perf_counter() - started) / 60
    print()
    print(table)
    print()
    print(flow_summary(after))
    print()
    print(f"demo finished in {minutes:.1f} min; outputs in {out}/:")
    print("  metrics.md, metrics.json    before vs after training")
    print(
        f"  {', '.join(p.name for p in panels)}    image | disparity | flow | GT flow | error | masks"
    )
    print(
        f"  {result.checkpoint}    checkpoint (flowdepth evaluate --checkpoint ... --data {data_dir})"
    )
    return {"before": before, "after": after, "checkpoint": str(result.checkpoint)}
