"""Every Triton kernel compiles for a real GPU target (sm_90), without a GPU.

The interpreter tests (test_triton.py) check values; this checks what only triton's compiler
sees: types of loop-carried values, int arguments equal to 1 specialised to constexpr, dtype
casts. It runs ``python -m flowdepth_ops.triton._aot_check --quick`` in a fresh process (the
kernels must be compiled ``JITFunction``s, so ``TRITON_INTERPRET`` is removed there).
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

pytest.importorskip("triton", reason="triton is not installed (pip install -e .[triton])")


@pytest.mark.slow
@pytest.mark.triton
def test_every_kernel_variant_compiles_for_sm90():
    environment = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    environment["TRITON_DEFAULT_FP_FUSION"] = "1"  # triton 3.9's default, without its warning
    done = subprocess.run(
        [sys.executable, "-m", "flowdepth_ops.triton._aot_check", "--quick", "--arch", "90"],
        capture_output=True,
        text=True,
        env=environment,
        timeout=300,
    )
    failed = [line for line in done.stdout.splitlines() if line.startswith("FAIL")]
    assert done.returncode == 0 and not failed, done.stdout[-4000:] + done.stderr[-2000:]
    compiled = [line for line in done.stdout.splitlines() if line.startswith("ok")]
    assert len(compiled) >= 70, done.stdout[-2000:]
    # No variant may spill to local memory at these block sizes.
    assert all("local 0" in line for line in compiled), "\n".join(compiled)
