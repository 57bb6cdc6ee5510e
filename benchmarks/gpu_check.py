"""One prepared command for a CUDA machine: gpu tests, then Triton vs reference, one table.

    python benchmarks/gpu_check.py            # CUDA + triton: tests, PWC-Net sizes (B=8), FPS
    python benchmarks/gpu_check.py --dry-run  # CPU: triton interpreter, tiny sizes (CI smoke)

It builds nothing: the Triton kernels JIT-compile on first use. Rows (per PWC-Net level
L6..L2 at B=8 and C, H, W of PWC-Net's pyramid): correlation (max_displacement 4) forward and
forward+backward, fused dual-head correlation (K=2), backward warp forward and forward+backward,
dual-head product; then full-network inference FPS at 1024x320 with each backend.
GFLOP/s counts 2*B*H*W*D^2*C for a correlation forward (x3 with the two backward gathers);
GB/s counts the minimum traffic (every input read once, every output written once), and
``%peak`` relates it to the card's nominal DRAM bandwidth (H100 SXM 3.35, H100 PCIe 2.0,
H200 4.8 TB/s; ``--peak-gbs`` overrides). Aim: under 5 minutes in total.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PWC_LEVELS = [("L6", 196, 5, 16), ("L5", 128, 10, 32), ("L4", 96, 20, 64), ("L3", 64, 40, 128)]
PWC_LEVELS.append(("L2", 32, 80, 256))
DRY_LEVELS = [("tiny", 4, 3, 8)]
NOMINAL_PEAK_GBS = [("H200", 4800.0), ("H100 PCIe", 2000.0), ("H100", 3350.0), ("A100", 2039.0)]


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dry-run", action="store_true", help="CPU, triton interpreter, tiny")
    parser.add_argument("--skip-tests", action="store_true", help="benchmarks only")
    parser.add_argument("--iters", type=int, default=20, help="timed repetitions per entry")
    parser.add_argument("--peak-gbs", type=float, default=None, help="DRAM bandwidth, GB/s")
    parser.add_argument("--no-network", action="store_true", help="skip the network FPS row")
    parser.add_argument(
        "--network", action="store_true", help="with --dry-run: add the (slow, ~1 min) network row"
    )
    return parser.parse_args(argv)


def run_gpu_tests(timeout_s: float) -> bool:
    """tests/test_triton.py on the GPU (the CUDA device makes every test run there)."""
    command = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider"]
    command += [str(REPO / "tests" / "test_triton.py")]
    print("$", " ".join(command), flush=True)
    try:
        done = subprocess.run(command, cwd=REPO, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        print(f"gpu tests: timed out after {timeout_s:.0f} s")
        return False
    return done.returncode == 0


def timer(device: str, iters: int) -> Callable[[Callable[[], object]], float]:
    """Median milliseconds of ``fn()`` after warm-up (CUDA events on a GPU)."""
    import torch

    def measure(fn: Callable[[], object]) -> float:
        for _ in range(1 if device == "cpu" else 3):
            fn()
        if device == "cpu":
            samples = []
            for _ in range(iters):
                start = time.perf_counter()
                fn()
                samples.append((time.perf_counter() - start) * 1e3)
            return statistics.median(samples)
        torch.cuda.synchronize()
        samples = []
        for _ in range(iters):
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            end.record()
            torch.cuda.synchronize()
            samples.append(start.elapsed_time(end))
        return statistics.median(samples)

    return measure


def forward_backward(op: Callable, inputs: list, cotangent) -> Callable[[], object]:
    import torch

    def run():
        out = op(*inputs)
        leaves = [t for t in inputs if isinstance(t, torch.Tensor) and t.requires_grad]
        return torch.autograd.grad(out, leaves, cotangent)

    return run


def op_rows(
    fast, reference, levels, batch: int, device: str, measure, max_displacement: int = 4
) -> list[dict]:
    """One row per (level, op): both timings, throughput of the Triton one, max |difference|."""
    import torch

    rows = []
    for name, channels, height, width in levels:
        torch.manual_seed(0)
        shape = (batch, channels, height, width)
        f1, f2 = (torch.randn(shape, device=device, requires_grad=True) for _ in range(2))
        m1, m2 = (torch.rand(batch, 2, height, width, device=device) for _ in range(2))
        flow = (torch.randn(batch, 2, height, width, device=device) * 4).requires_grad_()
        md = max_displacement
        pixels, dd, element = batch * height * width, (2 * md + 1) ** 2, 4
        corr_flops = 2 * pixels * dd * channels
        warp_bytes = (2 * channels + 2) * pixels * element
        product_bytes = (channels + 2 + 2 * channels) * pixels * element
        g_corr = torch.randn(batch, dd, height, width, device=device)
        g_warp = torch.randn(shape, device=device)
        cases = [
            ("correlation fwd", "correlation", (f1, f2, md), None, corr_flops, None),
            ("correlation fwd+bwd", "correlation", (f1, f2, md), g_corr, 3 * corr_flops, None),
            (
                "dual-head corr fwd",
                "dual_head_correlation",
                (f1, m1, f2, m2, md),
                None,
                2 * pixels * dd * (channels + 2),
                None,
            ),
            ("backward_warp fwd", "backward_warp", (f1, flow), None, None, warp_bytes),
            ("backward_warp fwd+bwd", "backward_warp", (f1, flow), g_warp, None, 2 * warp_bytes),
            ("dual_head_product fwd", "dual_head_product", (f1, m1), None, None, product_bytes),
        ]
        for label, op_name, inputs, cotangent, flops, traffic in cases:
            fast_op, reference_op = getattr(fast, op_name), getattr(reference, op_name)
            with torch.no_grad():
                error = (fast_op(*inputs) - reference_op(*inputs)).abs().max().item()
            if cotangent is None:

                def timed(op, inputs=inputs):
                    with torch.no_grad():
                        return lambda: op(*inputs)

                fast_fn, reference_fn = timed(fast_op), timed(reference_op)
            else:
                fast_fn = forward_backward(fast_op, list(inputs), cotangent)
                reference_fn = forward_backward(reference_op, list(inputs), cotangent)
            fast_ms, reference_ms = measure(fast_fn), measure(reference_fn)
            rows.append(
                {
                    "level": f"{name} {channels}x{height}x{width}",
                    "op": label,
                    "triton_ms": fast_ms,
                    "reference_ms": reference_ms,
                    "gflops": flops / fast_ms / 1e6 if flops else None,
                    "gbs": traffic / fast_ms / 1e6 if traffic else None,
                    "max_err": error,
                }
            )
    return rows


def network_rows(device: str, size: tuple[int, int], measure) -> list[dict]:
    """Inference FPS of FlowDepthNet (variant VI) with the triton and the reference backend;
    ``max_err`` compares the finest flow of the two (random weights, so only plumbing)."""
    import torch

    try:
        from flowdepth.models.net import FlowDepthNet
    except ImportError as error:
        print(f"network FPS skipped: {error}")
        return []
    height, width = size
    torch.manual_seed(0)
    net = FlowDepthNet().to(device).eval()
    frames = [torch.rand(1, 3, height, width, device=device) for _ in range(2)]
    rows, previous = [], os.environ.get("FLOWDEPTH_OPS_BACKEND")
    timings, flows = {}, {}
    try:
        for backend in ("triton", "reference"):
            os.environ["FLOWDEPTH_OPS_BACKEND"] = backend
            with torch.inference_mode():
                flows[backend] = net.predict(*frames).flow[0]
                timings[backend] = measure(lambda: net.predict(*frames))
    finally:
        if previous is None:
            os.environ.pop("FLOWDEPTH_OPS_BACKEND", None)
        else:
            os.environ["FLOWDEPTH_OPS_BACKEND"] = previous
    rows.append(
        {
            "level": f"net {width}x{height} B=1",
            "op": f"inference ({1e3 / timings['triton']:.1f} FPS triton)",
            "triton_ms": timings["triton"],
            "reference_ms": timings["reference"],
            "gflops": None,
            "gbs": None,
            "max_err": (flows["triton"] - flows["reference"]).abs().max().item(),
        }
    )
    return rows


def peak_bandwidth(device: str, override: float | None) -> float | None:
    if override is not None or device == "cpu":
        return override
    import torch

    name = torch.cuda.get_device_name()
    return next((gbs for key, gbs in NOMINAL_PEAK_GBS if key in name), None)


def print_table(rows: list[dict], peak_gbs: float | None) -> None:
    def fmt(value, spec):
        width = int(spec[1:].split(".")[0])
        return f"{'-':>{width}}" if value is None else format(value, spec)

    header = f"{'level':<20}{'op':<34}{'triton ms':>10}{'ref ms':>10}{'speedup':>9}"
    header += f"{'GFLOP/s':>10}{'GB/s':>9}{'%peak':>7}{'max|err|':>10}"
    print(header)
    print("-" * len(header))
    for row in rows:
        speedup = row["reference_ms"] / row["triton_ms"] if row["triton_ms"] > 0 else None
        fraction = 100 * row["gbs"] / peak_gbs if row["gbs"] and peak_gbs else None
        print(
            f"{row['level']:<20}{row['op']:<34}{row['triton_ms']:>10.3f}"
            f"{row['reference_ms']:>10.3f}{fmt(speedup, '>9.2f')}{fmt(row['gflops'], '>10.1f')}"
            f"{fmt(row['gbs'], '>9.1f')}{fmt(fraction, '>7.1f')}{fmt(row['max_err'], '>10.1e')}"
        )


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.dry_run:
        os.environ["TRITON_INTERPRET"] = "1"  # before triton is first imported
    started = time.perf_counter()
    import torch

    import flowdepth_ops.triton as fast
    from flowdepth_ops import reference

    available, reason = fast.is_available()
    if not available:
        print(f"triton backend unavailable: {reason}")
        return 2
    device = "cpu" if args.dry_run else "cuda"
    if device == "cuda" and not torch.cuda.is_available():
        print("no CUDA device: use --dry-run")
        return 2
    label = "CPU (triton interpreter)" if device == "cpu" else torch.cuda.get_device_name()
    print(f"device: {label}; torch {torch.__version__}; {reason}", flush=True)

    tests_ok, tests_state = True, "skipped"
    if not (args.dry_run or args.skip_tests):
        tests_ok = run_gpu_tests(timeout_s=150)
        tests_state = "passed" if tests_ok else "FAILED"
    iters = 1 if args.dry_run else args.iters
    measure = timer(device, iters)
    levels, batch = (DRY_LEVELS, 1) if args.dry_run else (PWC_LEVELS, 8)
    # max_displacement 1 in the dry run: the interpreter's cost grows with D^2 launches' loops.
    rows = op_rows(fast, reference, levels, batch, device, measure, 1 if args.dry_run else 4)
    if not args.no_network and (args.network or not args.dry_run):
        size = (64, 64) if args.dry_run else (320, 1024)
        try:
            rows += network_rows(device, size, measure)
        except Exception as error:  # the op table must still print
            print(f"network FPS failed: {type(error).__name__}: {error}")
    print_table(rows, peak_bandwidth(device, args.peak_gbs))
    elapsed = time.perf_counter() - started
    print(f"gpu tests: {tests_state}; total {elapsed:.0f} s")
    return 0 if tests_ok else 1


if __name__ == "__main__":
    sys.exit(main())
