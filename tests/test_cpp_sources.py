"""The C++ sources stand on their own: the kernel files that correlation.cpp and
backward_warp.cpp include once per instruction set also compile by themselves (so editors and
linters can parse them)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
from torch.utils.cpp_extension import include_paths

ROOT = Path(__file__).resolve().parents[1]
COMPILER = shutil.which("g++") or shutil.which("c++")


@pytest.mark.skipif(COMPILER is None, reason="no C++ compiler on PATH")
@pytest.mark.parametrize("name", ["correlation_kernels.inc", "backward_warp_kernels.inc"])
def test_kernel_files_compile_on_their_own(name):
    kernels = ROOT / "csrc" / "cpu" / name
    command = [COMPILER, "-std=c++17", "-fsyntax-only", "-x", "c++"]
    command += [f"-I{path}" for path in [ROOT / "csrc" / "cpu", *include_paths()]]
    done = subprocess.run([*command, str(kernels)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
