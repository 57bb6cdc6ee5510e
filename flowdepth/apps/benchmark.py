"""``flowdepth benchmark``: run the op benchmarks of a source checkout and print the table.

The benchmarks live in the repository's ``benchmarks/`` folder (they are not installed with
the package); this command runs them with pytest-benchmark and formats the JSON with
``benchmarks/report.py``.
"""

from __future__ import annotations

import runpy
import subprocess
import sys
import tempfile
from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"


def run_benchmarks(*, quick: bool = False, select: str | None = None) -> int:
    """Run ``benchmarks/bench_ops.py`` (``quick``: one short round per case) and print a table."""
    if not (BENCHMARKS / "bench_ops.py").is_file():
        raise FileNotFoundError(
            f"no benchmarks at {BENCHMARKS}: `flowdepth benchmark` needs the source checkout "
            "(pip install -e .)"
        )
    with tempfile.TemporaryDirectory() as tmp:
        json_path = Path(tmp) / "bench.json"
        command = [
            sys.executable,
            "-m",
            "pytest",
            str(BENCHMARKS / "bench_ops.py"),
            "-q",
            "--benchmark-only",
            f"--benchmark-json={json_path}",
            "-p",
            "no:cacheprovider",
        ]
        if quick:
            command += ["--benchmark-min-rounds=1", "--benchmark-max-time=0.05"]
        if select:
            command += ["-k", select]
        code = subprocess.call(command)
        if code != 0 or not json_path.is_file():
            raise RuntimeError(f"the benchmark run failed (pytest exit code {code})")
        report = runpy.run_path(str(BENCHMARKS / "report.py"))
        return int(report["main"]([str(json_path)]) or 0)
