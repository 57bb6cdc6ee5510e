"""Smoke test of the learning benchmark script (``learning_curve.py``): it runs end to end.

The benchmark itself is a 30-minute script, not a pytest benchmark; its results live in
``benchmarks/README.md``. Here a few seconds of training on a tiny synthetic dataset check
that it writes its curve with one row per evaluation and the PNG.
"""

from __future__ import annotations

import json

import pytest
import torch


@pytest.mark.slow
def test_learning_curve_script_writes_its_curve(tmp_path):
    import learning_curve

    threads = torch.get_num_threads()
    try:
        code = learning_curve.main(
            [
                "--minutes",
                "0.05",
                "--out",
                str(tmp_path),
                "--evals",
                "2",
                "--threads",
                "1",
                "--synthetic",
                "height=64,width=192,num_sequences=2,num_test_sequences=1,frames_per_sequence=6",
            ]
        )
    finally:
        torch.set_num_threads(threads)
        torch.set_flush_denormal(False)
    assert code == 0
    report = json.loads((tmp_path / "curve.json").read_text())
    rows = report["rows"]
    assert rows[0]["stage"] == "init" and rows[-1]["stage"] == "f2d"
    assert [row["step"] for row in rows] == sorted(row["step"] for row in rows)
    assert rows[-1]["step"] == sum(report["steps"].values())
    for row in rows:
        assert 0 < row["abs_rel"] < 10 and 0 <= row["epe"] < 100 and row["zero_flow_epe"] > 0
        assert row["student_epe"] is not None  # variant VI has an EMA teacher and a student
    assert set(report["seconds_per_step"]) == {"depth", "flow", "f2d"}
    pytest.importorskip("matplotlib", reason="the curve PNG needs matplotlib (the viz extra)")
    assert (tmp_path / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
