"""``python -m flowdepth.data.synthetic --out DIR [--height 128 ...]``: generate a dataset."""

from __future__ import annotations

import argparse
from dataclasses import fields

from .config import SyntheticConfig
from .write import generate_dataset


def build_parser() -> argparse.ArgumentParser:
    """One ``--option`` per :class:`SyntheticConfig` field (dashes for underscores)."""
    parser = argparse.ArgumentParser(prog="python -m flowdepth.data.synthetic", description=__doc__)
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument(
        "--workers", type=int, default=1, help="parallel processes (output does not depend on it)"
    )
    for field in fields(SyntheticConfig):
        parser.add_argument(
            f"--{field.name.replace('_', '-')}",
            dest=field.name,
            type=type(field.default),
            default=field.default,
        )
    return parser


def main(argv: list[str] | None = None) -> int:
    args = vars(build_parser().parse_args(argv))
    out, workers = args.pop("out"), args.pop("workers")
    summary = generate_dataset(out, SyntheticConfig(**args), workers=workers)
    print(
        f"wrote {summary.num_frames} frames ({summary.num_train} train / {summary.num_val} val / "
        f"{summary.num_test} test lines, {summary.num_flow_pairs} flow pairs) at "
        f"{summary.height}x{summary.width} to {summary.out_dir}: {summary.total_bytes / 1e6:.1f} MB "
        f"in {summary.seconds:.1f} s"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
