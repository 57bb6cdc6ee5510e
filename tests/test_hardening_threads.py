"""Thread safety and thread-count independence of every op, forward and backward.

Each op runs on fixed inputs in child processes with 1, 2 and 4 torch (OpenMP) threads; all
results must be bitwise identical. In one process, several Python threads calling the ops at
once must reproduce the serial results exactly.
"""

from __future__ import annotations

import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch

from flowdepth_ops import (
    backward_warp,
    backward_warp_mask,
    correlation,
    dual_head_correlation,
    dual_head_product,
    warp_correlation,
)
from flowdepth_ops.compat import spatial_correlation_sample


def inputs(seed: int = 0) -> dict[str, torch.Tensor]:
    """Shapes big enough that every op's parallel loop splits across 4 threads."""
    g = torch.Generator().manual_seed(seed)
    return {
        "f1": torch.randn(2, 8, 24, 40, generator=g),
        "f2": torch.randn(2, 8, 24, 40, generator=g),
        "m1": torch.rand(2, 2, 24, 40, generator=g),
        "m2": torch.rand(2, 2, 24, 40, generator=g),
        "flow": torch.randn(2, 2, 24, 40, generator=g) * 3.0,
    }


CASES = {
    "correlation": lambda t: correlation(t["f1"], t["f2"], 4),
    "correlation_dilated": lambda t: correlation(t["f1"], t["f2"], 2, 2),
    "backward_warp_zeros": lambda t: backward_warp(t["f1"], t["flow"], "zeros"),
    "backward_warp_border": lambda t: backward_warp(t["f1"], t["flow"], "border"),
    "backward_warp_mask": lambda t: backward_warp_mask(t["flow"]),
    "dual_head_product": lambda t: dual_head_product(t["f1"], t["m1"]),
    "dual_head_correlation": lambda t: dual_head_correlation(t["f1"], t["m1"], t["f2"], t["m2"], 3),
    "warp_correlation": lambda t: warp_correlation(t["f1"], t["f2"], t["flow"], 3),
    # 5 rows a sample, 10 in all: with 4 threads each task's rows are fewer than the
    # displacement's reach, so the gradient passes read rows of grad beyond the task's own
    "correlation_short_tasks": lambda t: correlation(t["f1"][:, :, :5], t["f2"][:, :, 7:12], 4),
    "dual_head_short_tasks": lambda t: dual_head_correlation(
        t["f1"][:, :, 2:7], t["m1"][:, :, 2:7], t["f2"][:, :, :5], t["m2"][:, :, :5], 4
    ),
    "compat_fast": lambda t: spatial_correlation_sample(t["f1"], t["f2"], patch_size=5),
    "compat_general": lambda t: spatial_correlation_sample(
        t["f1"], t["f2"], kernel_size=3, patch_size=3, stride=2, padding=1
    ),
}


def run_case(name: str, seed: int = 0) -> dict[str, torch.Tensor]:
    """Forward output and the gradient of every input for ``CASES[name]``."""
    tensors = {k: v.clone().requires_grad_(True) for k, v in inputs(seed).items()}
    out = CASES[name](tensors)
    results = {"out": out.detach().clone()}
    if out.requires_grad:
        grad = torch.randn(out.shape, generator=torch.Generator().manual_seed(seed + 7))
        out.backward(grad)
        for key, tensor in tensors.items():
            if tensor.grad is not None:
                results[f"grad_{key}"] = tensor.grad.clone()
    return results


def _child(path: str) -> None:
    torch.save({name: run_case(name) for name in CASES}, path)


def test_results_are_bitwise_identical_with_1_2_and_4_threads(tmp_path):
    results = {}
    for threads in (1, 2, 4):
        path = tmp_path / f"threads{threads}.pt"
        env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
        code = (
            "import sys, torch; torch.set_num_threads(int(sys.argv[2])); "
            "sys.path.insert(0, sys.argv[3]); import test_hardening_threads as t; t._child(sys.argv[1])"
        )
        subprocess.run(
            [sys.executable, "-c", code, str(path), str(threads), str(Path(__file__).parent)],
            env=env,
            check=True,
            timeout=120,
            cwd=Path(__file__).resolve().parent.parent,
        )
        results[threads] = torch.load(path, weights_only=True)
    for name in CASES:
        single = results[1][name]
        assert "out" in single and (name == "backward_warp_mask" or len(single) > 1), name
        for threads in (2, 4):
            multi = results[threads][name]
            assert multi.keys() == single.keys(), name
            for key in single:
                assert torch.equal(multi[key], single[key]), (
                    f"{name} {key}: {threads} threads differ from 1 (max abs diff "
                    f"{(multi[key] - single[key]).abs().max().item():.3g})"
                )


def test_ops_are_safe_from_several_python_threads_at_once():
    jobs = [(name, seed) for seed in range(3) for name in CASES]
    serial = [run_case(name, seed) for name, seed in jobs]
    with ThreadPoolExecutor(max_workers=4) as pool:
        for _ in range(2):
            concurrent = list(pool.map(lambda job: run_case(*job), jobs))
            for (name, seed), expected, got in zip(jobs, serial, concurrent, strict=True):
                assert got.keys() == expected.keys(), name
                for key in expected:
                    assert torch.equal(got[key], expected[key]), f"{name} seed {seed} {key}"
