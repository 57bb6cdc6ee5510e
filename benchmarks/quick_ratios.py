"""The op speed targets as ratios, in one short, interleaved run (a few minutes on 2 cores).

``python benchmarks/quick_ratios.py [--rounds 15] [--json out.json]`` times, at PWC-Net levels
L2 / L3 and batch 1 / 4, the C++ ops against their references, alternating the two callables
round by round so that load changes hit both alike, and prints one markdown table with
medians and ratios:

- ``correlation`` forward and forward+backward (2 threads), and the backward op alone at 1 and
  2 threads (thread scaling);
- ``backward_warp`` forward+backward (C channels, flow ~ 3 px) against ``grid_sample``, and
  its portable kernel build (``FLOWDEPTH_OPS_CPU_ISA=generic``) against the widest one this
  CPU runs;
- ``dual_head_correlation`` (K = 2) fused against the C++ correlation of the materialised
  ``dual_head_product``s, forward and forward+backward.

By default each round makes one untimed and five timed calls of a callable before moving on
(warm caches, like a benchmark loop); ``--block 0`` alternates single calls instead, so every
call starts with the caches the other callable left (the C++ ops then read their inputs from
memory: 1.3-1.8x slower at L3/L2 batch 1).

It complements ``bench_ops.py`` (full pytest-benchmark run, every level and backend): use it to
re-check the ratios on an idle machine.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import torch
from machine import cpu_model

import flowdepth_ops
from flowdepth_ops import _dispatch, reference

LEVELS = {"L3": (64, 40, 128), "L2": (32, 80, 256)}
CASES = [("L2", 1), ("L3", 1), ("L2", 4), ("L3", 4)]
MAX_DISPLACEMENT = 4


# Calls per callable per round. With 0, each round makes one call of each callable in turn, so
# every call finds the caches as the other callable left them ("cold"); with N > 0 each round
# makes one untimed call and N timed calls of a callable before the next one ("warm", like a
# pytest-benchmark loop, while load changes still hit all callables alike).
DEFAULT_BLOCK = 5


def interleaved_medians(functions: dict, rounds: int, block: int) -> dict:
    """Median wall time (s) of each no-argument callable, alternating them round by round."""
    for function in functions.values():
        function()
    times = {name: [] for name in functions}
    for _ in range(rounds):
        for name, function in functions.items():
            if block:
                function()
            for _ in range(max(block, 1)):
                start = time.perf_counter()
                function()
                times[name].append(time.perf_counter() - start)
    return {name: statistics.median(values) for name, values in times.items()}


def forward_backward(function, *leaves):
    def run():
        out = function()
        return torch.autograd.grad(out, leaves, torch.ones_like(out))

    return run


def no_grad(function):
    def run():
        with torch.no_grad():
            return function()

    return run


def with_isa(function, isa: str):
    """``function`` run with the C++ kernels capped at build ``isa`` (the extension reads
    FLOWDEPTH_OPS_CPU_ISA on every call)."""

    def run():
        before = os.environ.get("FLOWDEPTH_OPS_CPU_ISA")
        os.environ["FLOWDEPTH_OPS_CPU_ISA"] = isa
        try:
            return function()
        finally:
            if before is None:
                del os.environ["FLOWDEPTH_OPS_CPU_ISA"]
            else:
                os.environ["FLOWDEPTH_OPS_CPU_ISA"] = before

    return run


def random(shape, seed, positive=False, grad=False):
    generator = torch.Generator().manual_seed(seed)
    tensor = (
        torch.rand(shape, generator=generator)
        if positive
        else torch.randn(shape, generator=generator)
    )
    return tensor.requires_grad_(grad)


def measure_case(level: str, batch: int, rounds: int, block: int) -> dict:
    channels, height, width = LEVELS[level]
    shape = (batch, channels, height, width)
    cpp_corr = _dispatch.CPP.implementation("correlation")
    cpp_warp = _dispatch.CPP.implementation("backward_warp")
    f1, f2 = random(shape, 0, grad=True), random(shape, 1, grad=True)
    m1 = random((batch, 2, height, width), 2, positive=True, grad=True)
    m2 = random((batch, 2, height, width), 3, positive=True, grad=True)
    flow = (3 * random((batch, 2, height, width), 4)).requires_grad_(True)
    grad = random((batch, (2 * MAX_DISPLACEMENT + 1) ** 2, height, width), 5)
    ops = torch.ops.flowdepth_ops
    row = {"level": level, "batch": batch}

    torch.set_num_threads(2)
    corr = interleaved_medians(
        {
            "cpp_fwd": no_grad(lambda: cpp_corr(f1, f2, MAX_DISPLACEMENT)),
            "ref_fwd": no_grad(lambda: reference.correlation(f1, f2, MAX_DISPLACEMENT)),
            "cpp_fwd_bwd": forward_backward(lambda: cpp_corr(f1, f2, MAX_DISPLACEMENT), f1, f2),
            "ref_fwd_bwd": forward_backward(
                lambda: reference.correlation(f1, f2, MAX_DISPLACEMENT), f1, f2
            ),
        },
        rounds,
        block,
    )
    row.update({f"corr_{k}": v for k, v in corr.items()})

    backward = lambda: ops.correlation_backward(grad, f1.detach(), f2.detach(), MAX_DISPLACEMENT, 1)  # noqa: E731
    scaling = {}
    for _ in range(rounds):  # alternate thread counts round by round
        for threads in (1, 2):
            torch.set_num_threads(threads)
            scaling.setdefault(threads, []).append(
                interleaved_medians({"b": backward}, 1, block)["b"]
            )
    row["corr_bwd_1t"] = statistics.median(scaling[1])
    row["corr_bwd_2t"] = statistics.median(scaling[2])

    torch.set_num_threads(2)
    warp = interleaved_medians(
        {
            "cpp": forward_backward(lambda: cpp_warp(f2, flow), f2, flow),
            "ref": forward_backward(lambda: reference.backward_warp(f2, flow), f2, flow),
            "generic": with_isa(forward_backward(lambda: cpp_warp(f2, flow), f2, flow), "generic"),
        },
        rounds,
        block,
    )
    row.update({f"warp_{k}": v for k, v in warp.items()})

    fused = lambda: flowdepth_ops.dual_head_correlation(f1, m1, f2, m2, MAX_DISPLACEMENT)  # noqa: E731

    def materialised():
        psi1 = flowdepth_ops.dual_head_product(f1, m1)
        psi2 = flowdepth_ops.dual_head_product(f2, m2)
        return flowdepth_ops.correlation(psi1, psi2, MAX_DISPLACEMENT)

    dual = interleaved_medians(
        {
            "fused_fwd": no_grad(fused),
            "mat_fwd": no_grad(materialised),
            "fused_fwd_bwd": forward_backward(fused, f1, m1, f2, m2),
            "mat_fwd_bwd": forward_backward(materialised, f1, m1, f2, m2),
        },
        rounds,
        block,
    )
    row.update({f"dual_{k}": v for k, v in dual.items()})
    return row


def markdown(rows: list[dict]) -> str:
    def ms(seconds):
        return f"{1e3 * seconds:.2f}"

    lines = [
        "| case | corr fwd C++ / ref (ms) | × | corr fwd+bwd C++ / ref (ms) | × "
        "| corr bwd 1t → 2t (ms) | 2t/1t | warp fwd+bwd C++ / ref (ms) | × "
        "| warp fwd+bwd portable build (ms) | × "
        "| dual-head fwd fused / mat. (ms) | × | dual-head fwd+bwd fused / mat. (ms) | × |",
        "|" + "---|" * 15,
    ]
    for r in rows:
        lines.append(
            f"| {r['level']} B={r['batch']} "
            f"| {ms(r['corr_cpp_fwd'])} / {ms(r['corr_ref_fwd'])} "
            f"| {r['corr_ref_fwd'] / r['corr_cpp_fwd']:.1f}× "
            f"| {ms(r['corr_cpp_fwd_bwd'])} / {ms(r['corr_ref_fwd_bwd'])} "
            f"| {r['corr_ref_fwd_bwd'] / r['corr_cpp_fwd_bwd']:.1f}× "
            f"| {ms(r['corr_bwd_1t'])} → {ms(r['corr_bwd_2t'])} "
            f"| {r['corr_bwd_2t'] / r['corr_bwd_1t']:.2f} "
            f"| {ms(r['warp_cpp'])} / {ms(r['warp_ref'])} "
            f"| {r['warp_ref'] / r['warp_cpp']:.2f}× "
            f"| {ms(r['warp_generic'])} | {r['warp_generic'] / r['warp_cpp']:.2f}× "
            f"| {ms(r['dual_fused_fwd'])} / {ms(r['dual_mat_fwd'])} "
            f"| {r['dual_mat_fwd'] / r['dual_fused_fwd']:.2f}× "
            f"| {ms(r['dual_fused_fwd_bwd'])} / {ms(r['dual_mat_fwd_bwd'])} "
            f"| {r['dual_mat_fwd_bwd'] / r['dual_fused_fwd_bwd']:.2f}× |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--json", help="also write the raw medians (seconds) here")
    parser.add_argument(
        "--block",
        type=int,
        default=DEFAULT_BLOCK,
        help="timed calls per callable per round after one untimed call (0: one call each, "
        "cold caches)",
    )
    parser.add_argument("--cases", default=",".join(f"{level}B{batch}" for level, batch in CASES))
    args = parser.parse_args(argv)
    if _dispatch.CPP.implementation("correlation") is None:
        raise SystemExit("flowdepth_ops._C is not built")
    wanted = set(args.cases.split(","))
    rows = [
        measure_case(lv, b, args.rounds, args.block) for lv, b in CASES if f"{lv}B{b}" in wanted
    ]
    load = os.getloadavg()
    print(markdown(rows))
    print(
        f"\n{cpu_model()}, {os.cpu_count()} CPUs, torch "
        f"{torch.__version__}, {args.rounds} interleaved rounds of "
        f"{f'{args.block} warm calls' if args.block else 'one cold call'} each, load average "
        f"{load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f}"
    )
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(
                {"rows": rows, "loadavg": load, "rounds": args.rounds, "block": args.block},
                handle,
                indent=1,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
