"""``flowdepth evaluate``: the published metrics of a training checkpoint, printed and saved.

The runner itself (splits, protocols, student and teacher) is :mod:`flowdepth.evaluate.runner`.
"""

from __future__ import annotations

from pathlib import Path

from ..evaluate import format_table
from ..evaluate import write_json as write_json_file
from ..evaluate.runner import evaluate_model
from ..inference import resolve_device
from ..train.trained_model import load_trained_model


def evaluate_checkpoint(
    checkpoint: str | Path,
    data_root: str | Path,
    *,
    out_dir: str | Path | None = None,
    median_scaling: bool = True,
    max_images: int | None = None,
    device: str = "cpu",
) -> dict:
    """``flowdepth evaluate``: metrics of a checkpoint, printed and optionally saved.
    ``device``: where the network runs (``auto``, ``cpu``, ``cuda``, ``cuda:N``)."""
    model, config = load_trained_model(checkpoint, resolve_device(device))
    height, width = config["data"]["height"], config["data"]["width"]
    row = {"model": config["variant"], "description": str(checkpoint)}
    row.update(
        evaluate_model(
            model, data_root, height, width, median_scaling=median_scaling, max_images=max_images
        )
    )
    table = format_table([row])
    print(table)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        write_json_file(out / "metrics.json", row)
        (out / "metrics.md").write_text(table + "\n")
        print(f"wrote {out / 'metrics.json'} and {out / 'metrics.md'}")
    return row
