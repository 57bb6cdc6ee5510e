"""Result tables (Table I order), JSON/CSV writers and the FPS helper."""

from __future__ import annotations

import csv
import json
import time

import numpy as np
import pytest

from flowdepth.evaluate import TABLE_KEYS, format_table, measure_fps, write_csv, write_json
from flowdepth.evaluate.report import summarise_runs

ROW_VI = {
    "model": "VI",
    "description": "all",
    "params": 19_550_000,
    "fps": 12.345,
    "abs_rel": 0.1234,
    "sq_rel": 0.9,
    "rmse": 4.8,
    "rmse_log": 0.195,
    "a1": 0.871,
    "a2": 0.958,
    "a3": 0.981,
    "epe": 5.678,
    "epe_noc": 3.21,
    "fl_all": 17.25,
}


def test_table_header_follows_paper_table_one():
    header = format_table([]).splitlines()[0]
    assert header == (
        "| model | description | params | FPS | abs rel | sq rel | rmse | rmse log | δ<1.25 | δ<1.25² | δ<1.25³ "
        "| EPE | EPE-noc | Fl-all |"
    )
    assert TABLE_KEYS[0] == "model" and TABLE_KEYS[-1] == "fl_all" and len(TABLE_KEYS) == 14


def test_table_formats_values_and_marks_missing():
    baseline = {
        "model": "I",
        "description": "monodepth2 | PWC-Net",
        "params": 19_970_000,
        "abs_rel": 0.13,
    }
    lines = format_table([ROW_VI, baseline]).splitlines()
    assert len(lines) == 4 and lines[1] == "|" + "---|" * 14
    assert lines[2] == (
        "| VI | all | 19.55M | 12.3 | 0.123 | 0.900 | 4.800 | 0.195 | 0.871 | 0.958 | 0.981 | 5.68 | 3.21 | 17.25% |"
    )
    cells = [c.strip() for c in lines[3].strip("|").split(" | ")]
    assert cells[:4] == ["I", "monodepth2 \\| PWC-Net", "19.97M", "-"]
    assert cells[4] == "0.130" and cells[5:] == ["-"] * 9


def test_table_column_subset_keeps_table_order():
    text = format_table([ROW_VI], columns=["fl_all", "model"])
    assert text.splitlines()[0] == "| model | Fl-all |"
    with pytest.raises(ValueError, match="unknown table columns"):
        format_table([ROW_VI], columns=["accuracy"])


def test_write_json_converts_numpy_and_nan(tmp_path):
    path = write_json(
        tmp_path / "sub" / "m.json",
        {"a": np.float32(0.5), "b": np.arange(3), "c": float("nan"), "d": tmp_path},
    )
    data = json.loads(path.read_text())
    assert data == {"a": 0.5, "b": [0, 1, 2], "c": None, "d": str(tmp_path)}


def test_write_csv_round_trip(tmp_path):
    rows = [dict(ROW_VI, extra="x"), {"model": "I", "abs_rel": 0.2, "epe": None}]
    path = write_csv(tmp_path / "t.csv", rows)
    with path.open() as handle:
        read = list(csv.DictReader(handle))
    assert list(read[0].keys()) == list(TABLE_KEYS) + ["extra"]
    assert float(read[0]["abs_rel"]) == 0.1234 and read[0]["extra"] == "x"
    assert read[1]["model"] == "I" and read[1]["epe"] == "" and read[1]["fps"] == ""


def test_measure_fps_times_the_callable():
    calls = []

    def work():
        calls.append(1)
        time.sleep(0.01)

    result = measure_fps(work, warmup=2, iters=5, input_size=(320, 1024))
    assert len(calls) == 7
    assert 10.0 <= result["median_ms"] < 200.0
    assert result["fps"] == pytest.approx(1000.0 / result["median_ms"])
    assert result["min_ms"] <= result["median_ms"]
    assert result["threads"] >= 1 and result["device"] == "cpu" and result["cpu_model"]
    assert result["input_size"] == [320, 1024] and result["iters"] == 5
    with pytest.raises(ValueError, match="iters"):
        measure_fps(work, iters=0)


def test_summarise_runs_gives_mean_and_sample_std_per_group_and_the_table_prints_them():
    rows = [
        {"model": "II", "seed": 0, "params": 20.0e6, "epe": 3.0, "description": "d"},
        {"model": "II", "seed": 1, "params": 20.0e6, "epe": 5.0, "description": "d"},
        {"model": "VI", "seed": 0, "params": 21.0e6, "epe": 4.0, "abs_rel": None},
    ]
    two, one = summarise_runs(rows)
    assert (two["model"], two["runs"], two["seed"], two["params"]) == ("II", 2, 0, 20.0e6)
    assert two["epe"] == 4.0 and two["epe_std"] == pytest.approx(np.sqrt(2.0))
    assert "params_std" not in two and two["description"] == "d"
    assert (one["epe"], one["epe_std"], one["runs"]) == (4.0, 0.0, 1)
    assert "abs_rel_std" not in one
    table = format_table([two], columns=["model", "epe"])
    assert "4.00 ± 1.41" in table
