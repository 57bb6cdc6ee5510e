"""The ``flowdepth`` command line: each subcommand is a thin call into the packages.

Errors a user can fix (a wrong path, a bad argument) are printed as one line; ``--debug``
shows the full traceback instead.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Callable, Sequence

QUIET_HELP = "no progress bars (they show only on a terminal anyway)"


class UserError(Exception):
    """An error caused by the user's input, printed without a traceback."""


# Short spellings kept for the most used SyntheticConfig fields.
GENERATE_ALIASES = {
    "num_sequences": "--sequences",
    "num_test_sequences": "--test-sequences",
    "frames_per_sequence": "--frames",
    "num_moving_objects": "--moving-objects",
}


def _add_generate(sub: argparse._SubParsersAction) -> None:
    from .data.synthetic import SyntheticConfig

    p = sub.add_parser("generate", help="render the synthetic driving dataset (KITTI layouts)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument(
        "--workers", type=int, default=1, help="parallel processes (output does not depend on it)"
    )
    for field in dataclasses.fields(
        SyntheticConfig
    ):  # one option per field, default = the config's
        names = [f"--{field.name.replace('_', '-')}"]
        if field.name in GENERATE_ALIASES:
            names.append(GENERATE_ALIASES[field.name])
        p.add_argument(
            *names,
            dest=field.name,
            type=type(field.default),
            default=None,
            help=f"default {field.default}",
        )
    p.set_defaults(func=_run_generate)


def _run_generate(args: argparse.Namespace) -> None:
    from .apps.generate import generate
    from .data.synthetic import SyntheticConfig

    fields = {field.name for field in dataclasses.fields(SyntheticConfig)}
    generate(args.out, workers=args.workers, **{name: getattr(args, name) for name in fields})


def _add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="3-stage training (see flowdepth.train)", add_help=False)
    p.add_argument("rest", nargs=argparse.REMAINDER)
    p.set_defaults(func=_run_train)


def _run_train(args: argparse.Namespace) -> None:
    from .train import main as train_main

    _flush_denormals()
    train_main(args.rest)


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate", help="depth (Eigen) and flow (KITTI devkit) metrics of a checkpoint"
    )
    p.add_argument("--checkpoint", required=True)
    p.add_argument(
        "--data", required=True, help="dataset root written by `flowdepth generate` or KITTI"
    )
    p.add_argument("--out", default=None, help="folder for metrics.json / metrics.md")
    p.add_argument("--no-median-scaling", action="store_true")
    p.add_argument("--max-images", type=int, default=None)
    _add_device_option(p)
    p.set_defaults(func=_run_evaluate)


def _add_device_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--device",
        default="auto",
        help="auto (CUDA when available), cpu, cuda or cuda:N (default auto)",
    )


def _flush_denormals() -> None:
    """Denormal activations can make CPU convolutions 10-20x slower; neither training nor
    inference needs them, and the command owns its process."""
    import torch

    torch.set_flush_denormal(True)


def _run_evaluate(args: argparse.Namespace) -> None:
    from .apps.evaluation import evaluate_checkpoint

    _flush_denormals()
    evaluate_checkpoint(
        args.checkpoint,
        args.data,
        out_dir=args.out,
        median_scaling=not args.no_median_scaling,
        max_images=args.max_images,
        device=args.device,
    )


def _add_predict(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("predict", help="depth + flow for an image pair or a folder of frames")
    p.add_argument("inputs", nargs="+", help="two images, or one folder of consecutive frames")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--out", required=True)
    p.add_argument(
        "--precision",
        choices=("float32", "bfloat16"),
        default="float32",
        help="bfloat16: autocast convolutions (about 2x faster on CPUs with AMX/AVX-512 BF16)",
    )
    p.add_argument(
        "--format",
        choices=("files", "kitti"),
        default="files",
        help="files: PNG/.npy/.flo per pair; kitti: a KITTI 2015 folder's pairs in the "
        "submission layout (flow/, disp_0/)",
    )
    _add_device_option(p)
    p.set_defaults(func=_run_predict)


def _run_predict(args: argparse.Namespace) -> None:
    from .apps.predict import predict_paths

    _flush_denormals()
    predict_paths(
        args.inputs,
        args.checkpoint,
        args.out,
        args.precision,
        device=args.device,
        output_format=args.format,
    )


def _add_export(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export", help="a checkpoint's network as a plain weights file (safetensors or .pt)"
    )
    p.add_argument("checkpoint", help="training checkpoint (e.g. runs/x/checkpoints/last.pt)")
    p.add_argument("--out", required=True, help="weights file: .safetensors, .pt or .pth")
    p.set_defaults(func=_run_export)


def _run_export(args: argparse.Namespace) -> None:
    from .apps.export import export_weights

    export_weights(args.checkpoint, args.out)


def _add_params(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("params", help="parameter counts of variants I-VI beside the paper's")
    p.set_defaults(func=_run_params)


def _run_params(args: argparse.Namespace) -> None:
    from .apps.params import print_parameter_table

    print_parameter_table()


def _add_ablation(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "ablation", help="train and evaluate variants I-VI with one budget (Table I)"
    )
    p.add_argument("--out", default="ablation_output")
    p.add_argument(
        "--quick", action="store_true", help="a few minutes instead of ~35 per seed on 2 cores"
    )
    p.add_argument("--variants", default="I,II,III,IV,V,VI")
    p.add_argument("--steps", type=int, default=None, help="optimiser steps per stage")
    p.add_argument(
        "--seeds", type=int, default=1, help="train each variant with seeds 0..N-1 (mean ± std)"
    )
    p.add_argument("--threads", type=int, default=None, help="torch threads per run")
    p.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="runs trained at once in separate processes (default: 2 on 2 or more cores)",
    )
    p.add_argument(
        "--report-only",
        action="store_true",
        help="train nothing: write the table from the runs already finished in --out",
    )
    p.set_defaults(func=_run_ablation)


def _run_ablation(args: argparse.Namespace) -> None:
    from .apps.ablation import run_ablation

    run_ablation(
        args.out,
        quick=args.quick,
        variants=args.variants.split(","),
        steps=args.steps,
        seeds=args.seeds,
        threads=args.threads,
        jobs=args.jobs,
        report_only=args.report_only,
    )


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="synthetic data -> 3-stage training -> evaluation -> PNGs")
    p.add_argument("--out", default="demo_output")
    p.add_argument("--steps", type=int, default=None, help="optimiser steps per stage")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument(
        "--precision",
        choices=("float32", "bfloat16", "auto"),
        default=None,
        help="training precision (default float32); auto: bfloat16 on CPUs with AMX/AVX-512 BF16",
    )
    p.set_defaults(func=_run_demo)


def _run_demo(args: argparse.Namespace) -> None:
    from .apps.demo import run_demo

    run_demo(args.out, steps=args.steps, threads=args.threads, precision=args.precision)


def _add_benchmark(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("benchmark", help="run the op benchmarks and print the table")
    p.add_argument("--quick", action="store_true", help="one short round per case")
    p.add_argument("-k", dest="select", default=None, help="pytest -k expression to pick cases")
    p.set_defaults(func=_run_benchmark)


def _run_benchmark(args: argparse.Namespace) -> None:
    from .apps.benchmark import run_benchmarks

    run_benchmarks(quick=args.quick, select=args.select)


def _add_check_data(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "check-data", help="decode every file of a KITTI-raw / KITTI-2015 tree, list all problems"
    )
    p.add_argument(
        "root", help="dataset root (KITTI raw, KITTI 2015 or `flowdepth generate` output)"
    )
    p.set_defaults(func=_run_check_data)


def _run_check_data(args: argparse.Namespace) -> None:
    from .data.check import check_dataset

    problems = check_dataset(args.root)
    for problem in problems:
        print(problem)
    if problems:
        raise SystemExit(1)
    print(f"{args.root}: no problems found")


SUBCOMMANDS: tuple[Callable[[argparse._SubParsersAction], None], ...] = (
    _add_generate,
    _add_train,
    _add_evaluate,
    _add_predict,
    _add_export,
    _add_params,
    _add_ablation,
    _add_demo,
    _add_benchmark,
    _add_check_data,
)


class _VersionAction(argparse.Action):
    """``--version``: this package, the torch it runs on and the op backends (for bug reports);
    imports torch only when asked."""

    def __init__(
        self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None
    ):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        import torch

        import flowdepth_ops

        from . import __version__

        backends = ", ".join(
            f"{name} {'yes' if ok else 'no'}"
            for name, (ok, _) in flowdepth_ops.available_backends().items()
        )
        print(f"flowdepth {__version__} (torch {torch.__version__}; op backends: {backends})")
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="flowdepth",
        description="Joint monocular depth and optical flow (D2F/F2D/dual-head/EMA).",
    )
    parser.add_argument("--debug", action="store_true", help="show full tracebacks")
    parser.add_argument("--quiet", action="store_true", help=QUIET_HELP)
    parser.add_argument(
        "--version", action=_VersionAction, help="print the version, torch's and the op backends"
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in SUBCOMMANDS:
        add(sub)
    for name, subparser in sub.choices.items():
        if name != "train":  # the trainer's own parser takes --quiet
            # SUPPRESS: a subcommand without the option keeps the top-level value
            subparser.add_argument(
                "--quiet", action="store_true", default=argparse.SUPPRESS, help=QUIET_HELP
            )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from .progress import set_progress

    parser = build_parser()
    # `train` forwards everything (its own --help included) to flowdepth.train's parser.
    args, unknown = parser.parse_known_args(argv)
    if args.command == "train":
        args.rest = unknown + args.rest + (["--quiet"] if args.quiet else [])
    elif unknown:
        parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    set_progress(not args.quiet)
    try:
        args.func(args)
    except KeyboardInterrupt:
        print("flowdepth: interrupted", file=sys.stderr)
        return 130
    except (UserError, OSError, ValueError) as error:
        if args.debug:
            raise
        print(f"flowdepth {args.command}: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
