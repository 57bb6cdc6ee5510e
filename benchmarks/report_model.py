"""Turns a pytest-benchmark JSON file of ``bench_model.py`` into markdown tables.

    python benchmarks/report_model.py model.json [-o tables.md]

Four tables: inference FPS of variants I, V, VI side by side per (size, threads, mode), with
VI's speed relative to variant I in the same mode and to variant I ``plain`` (the separate
networks as trained); where the time goes (convolutions, flowdepth_ops, CPU time per pair);
peak resident memory of one ``predict``; and the training step.
"""

from __future__ import annotations

import report

VARIANTS = ("I", "V", "VI")
MODE_ORDER = ("plain", "fast", "sequence", "sequence-bf16")


def _rows(data: dict, field: str) -> list[dict]:
    return [b["extra_info"] for b in data.get("benchmarks", []) if field in b.get("extra_info", {})]


def _size_key(size: str) -> int:
    height, width = (int(v) for v in size.split("x"))
    return height * width


def _mode_key(mode: str) -> int:
    return MODE_ORDER.index(mode) if mode in MODE_ORDER else len(MODE_ORDER)


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return lines + ["| " + " | ".join(row) + " |" for row in rows] + [""]


def inference_table(rows: list[dict]) -> list[str]:
    fps = {(r["variant"], r["size"], r["threads"], r["mode"]): r for r in rows}
    cases = sorted(
        {(r["size"], r["threads"], r["mode"]) for r in rows},
        key=lambda c: (_size_key(c[0]), c[1], _mode_key(c[2])),
    )
    header = ["size", "threads", "mode"] + [f"{v} FPS (best)" for v in VARIANTS]
    header += ["VI / I, same mode", "VI / I plain"]
    body = []
    for size, threads, mode in cases:
        cells = [size, str(threads), mode]
        for variant in VARIANTS:
            row = fps.get((variant, size, threads, mode))
            cells.append("" if row is None else f"{row['fps']:.2f} ({row['best_fps']:.2f})")
        vi, i_same = fps.get(("VI", size, threads, mode)), fps.get(("I", size, threads, mode))
        i_plain = fps.get(("I", size, threads, "plain"))
        cells.append(f"{vi['fps'] / i_same['fps']:.2f}" if vi and i_same else "")
        cells.append(f"{vi['fps'] / i_plain['fps']:.2f}" if vi and i_plain else "")
        body.append(cells)
    return _table(header, body)


def shares_table(rows: list[dict]) -> list[str]:
    """One thread only: its CPU time is the number a shared machine disturbs least."""
    fewest = min(r["threads"] for r in rows)
    ordered = sorted(
        (r for r in rows if r["threads"] == fewest),
        key=lambda r: (_size_key(r["size"]), r["variant"], _mode_key(r["mode"])),
    )
    header = [
        "variant",
        "size",
        "threads",
        "mode",
        "CPU ms / pair",
        "convolutions",
        "flowdepth_ops",
    ]
    body = [
        [
            r["variant"],
            r["size"],
            str(r["threads"]),
            r["mode"],
            f"{r['cpu_ms_per_pair']:.0f}",
            f"{100 * r['conv_share']:.0f} %",
            f"{100 * r['flowdepth_ops_share']:.1f} %",
        ]
        for r in ordered
    ]
    return [f"At {fewest} thread{'s' if fewest > 1 else ''}:", ""] + _table(header, body)


def rss_table(rows: list[dict]) -> list[str]:
    ordered = sorted(rows, key=lambda r: (_size_key(r["size"]), r["variant"], _mode_key(r["mode"])))
    header = ["variant", "size", "mode", "peak RSS MiB", "RSS before predict MiB"]
    body = [
        [r["variant"], r["size"], r["mode"], f"{r['peak_rss_mib']:.0f}"]
        + [f"{r['rss_before_predict_mib']:.0f}"]
        for r in ordered
    ]
    return _table(header, body)


def training_table(rows: list[dict]) -> list[str]:
    ordered = sorted(rows, key=lambda r: (r["threads"], r["variant"]))
    header = ["variant", "size", "threads", "step s"]
    body = [[r["variant"], r["size"], str(r["threads"]), f"{r['step_s']:.2f}"] for r in ordered]
    return _table(header, body)


def markdown(data: dict) -> str:
    """The four tables for one pytest-benchmark JSON document of ``bench_model.py``."""
    machine = data.get("machine_info", {})
    lines = [
        f"Machine: {machine.get('cpu_model', 'unknown CPU')}, {machine.get('cpu_count', '?')} "
        f"logical CPUs; run {data.get('datetime', '?')}.",
        "",
    ]
    sections = [
        ("Inference, batch 1 (FPS: median of 3 rounds, best in brackets)", "fps", inference_table),
        ("Where the time goes", "conv_share", shares_table),
        ("Peak resident memory of one predict (fresh process, 1 thread)", "peak_rss_mib", rss_table),
        ("Training step (forward with backward flow, loss, backward, Adam, EMA)", "step_s",
         training_table),
    ]  # fmt: skip
    for title, field, render in sections:
        rows = _rows(data, field)
        if rows:
            lines += [f"#### {title}", ""] + render(rows)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    return report.main(argv, render=markdown, description=__doc__.splitlines()[0])


if __name__ == "__main__":
    raise SystemExit(main())
