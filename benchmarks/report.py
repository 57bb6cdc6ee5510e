"""Turns a pytest-benchmark JSON file of ``bench_ops.py`` into markdown tables.

    python benchmarks/report.py ops.json [-o table.md]

One table per op; one row per (level, batch, pass, backend, threads) with the median time,
GFLOP/s, GB/s, the speedup over the reference of the same case (2 threads; for
dual_head_correlation also over the materialised composition) and, for correlation
forward+backward, the peak extra memory as a multiple of inputs + output. ``main(argv)`` is
what ``flowdepth benchmark`` calls.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

LEVEL_ORDER = ["L6", "L5", "L4", "L3", "L2", "large"]
BACKEND_ORDER = ["cpp", "fused", "materialised", "sampler", "reference"]
PASS_ORDER = ["forward", "forward_backward"]


def _key(info: dict) -> tuple:
    return (info["op"], info["level"], info["batch"], info["pass"])


def _order(value, order: list) -> int:
    return order.index(value) if value in order else len(order)


def rows_by_op(benchmarks: list[dict]) -> dict[str, list[dict]]:
    """Each op's rows, sorted, with ``speedup`` / ``vs_materialised`` filled in."""
    median: dict[tuple, float] = {}
    rows = []
    for bench in benchmarks:
        info = bench.get("extra_info", {})
        if "op" not in info:
            continue
        row = dict(info, median=bench["stats"]["median"], name=bench["name"])
        rows.append(row)
        if row.get("threads") == 2:
            median[(*_key(row), row["backend"])] = row["median"]
    by_op: dict[str, list[dict]] = defaultdict(list)
    for row in rows:
        reference = median.get((*_key(row), "reference"))
        materialised = median.get((*_key(row), "materialised"))
        row["speedup"] = reference / row["median"] if reference else None
        row["vs_materialised"] = materialised / row["median"] if materialised else None
        by_op[row["op"]].append(row)
    for op_rows in by_op.values():
        op_rows.sort(
            key=lambda r: (
                _order(r["level"], LEVEL_ORDER),
                r["batch"],
                _order(r["pass"], PASS_ORDER),
                _order(r["backend"], BACKEND_ORDER),
                r.get("threads", 0),
            )
        )
    return dict(by_op)


def _number(value, fmt: str) -> str:
    return "" if value is None else format(value, fmt)


def markdown(data: dict) -> str:
    """The tables (with a header naming the machine) for one pytest-benchmark JSON document."""
    machine = data.get("machine_info", {})
    load = machine.get("load_average")
    lines = [
        f"Machine: {machine.get('cpu_model', 'unknown CPU')}, {machine.get('cpu_count', '?')} "
        f"logical CPUs; torch {machine.get('torch_version', '?')}"
        + (
            f"; load average (1/5/15 min) at the end {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f}"
            if load
            else ""
        )
        + f"; run {data.get('datetime', '?')}.",
        "",
    ]
    for op, op_rows in rows_by_op(data.get("benchmarks", [])).items():
        dual = op == "dual_head_correlation"
        header = ["level", "B", "pass", "backend", "threads", "median ms", "GFLOP/s", "GB/s"]
        header += ["× vs reference"] + (["× vs materialised"] if dual else [])
        header += [] if dual else ["peak extra / (in+out)"]
        lines += [f"### {op}", "", "| " + " | ".join(header) + " |"]
        lines.append("|" + "---|" * len(header))
        for row in op_rows:
            cells = [
                row["level"],
                str(row["batch"]),
                row["pass"].replace("_", "+"),
                row["backend"],
                str(row.get("threads", "")),
                f"{row['median'] * 1e3:.2f}",
                _number(row.get("gflops"), ".2f"),
                _number(row.get("gbytes_per_s"), ".2f"),
                _number(row["speedup"], ".1f"),
            ]
            if dual:
                cells.append(_number(row["vs_materialised"], ".2f"))
            else:
                cells.append(_number(row.get("peak_extra_ratio"), ".2f"))
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None, render=None, description: str | None = None) -> int:
    """Command line: ``json_file [-o output]``; ``render`` (default :func:`markdown`) turns the
    JSON document into the text written."""
    parser = argparse.ArgumentParser(description=description or __doc__.splitlines()[0])
    parser.add_argument("json_file", type=Path, help="output of pytest --benchmark-json")
    parser.add_argument("-o", "--output", type=Path, help="write here instead of stdout")
    args = parser.parse_args(argv)
    text = (render or markdown)(json.loads(args.json_file.read_text()))
    if args.output is None:
        sys.stdout.write(text)
    else:
        args.output.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
