"""Result tables in the paper's Table I column order, plus JSON / CSV writers.

A row is a dict with any of the keys of ``TABLE_COLUMNS`` (missing ones print as ``-``):
``model``, ``description``, ``params`` (a count; printed in millions), ``fps``, the depth metrics
``abs_rel``, ``sq_rel``, ``rmse``, ``rmse_log``, ``a1``, ``a2``, ``a3`` (``a*`` as fractions, as
``compute_depth_errors`` returns them) and the flow metrics ``epe``, ``epe_noc``, ``fl_all``
(percent, as ``FlowMetrics`` returns it).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

MISSING = "-"


def _fmt_params(value: Any) -> str:
    return f"{float(value) / 1e6:.2f}M"


def _fixed(digits: int) -> Callable[[Any], str]:
    return lambda value: f"{float(value):.{digits}f}"


def _percent(value: Any) -> str:
    return f"{float(value):.2f}%"


# (row key, header, formatter) in the order of the paper's Table I.
TABLE_COLUMNS: tuple[tuple[str, str, Callable[[Any], str]], ...] = (
    ("model", "model", str),
    ("description", "description", str),
    ("params", "params", _fmt_params),
    ("fps", "FPS", _fixed(1)),
    ("abs_rel", "abs rel", _fixed(3)),
    ("sq_rel", "sq rel", _fixed(3)),
    ("rmse", "rmse", _fixed(3)),
    ("rmse_log", "rmse log", _fixed(3)),
    ("a1", "δ<1.25", _fixed(3)),
    ("a2", "δ<1.25²", _fixed(3)),
    ("a3", "δ<1.25³", _fixed(3)),
    ("epe", "EPE", _fixed(2)),
    ("epe_noc", "EPE-noc", _fixed(2)),
    ("fl_all", "Fl-all", _percent),
)
TABLE_KEYS = tuple(key for key, _, _ in TABLE_COLUMNS)


def _cell(value: Any, formatter: Callable[[Any], str], spread: Any = None) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return MISSING
    text = formatter(value)
    if spread is not None and not (isinstance(spread, float) and math.isnan(spread)):
        text += " ± " + formatter(spread).rstrip("%M")
    return text.replace("|", "\\|")


def format_table(rows: Sequence[Mapping[str, Any]], *, columns: Sequence[str] | None = None) -> str:
    """A GitHub-markdown table of ``rows`` in Table I order.

    Args:
        rows: one mapping per model (see the module docstring for the keys).
        columns: a subset of ``TABLE_KEYS`` to show (kept in Table I order); default all.

    >>> print(format_table([{"model": "VI", "abs_rel": 0.1234, "fl_all": 7.5}], columns=["model", "abs_rel", "fl_all"]))
    | model | abs rel | Fl-all |
    |---|---|---|
    | VI | 0.123 | 7.50% |
    """
    wanted = set(TABLE_KEYS if columns is None else columns)
    unknown = wanted - set(TABLE_KEYS)
    if unknown:
        raise ValueError(f"unknown table columns {sorted(unknown)}; choose from {list(TABLE_KEYS)}")
    chosen = [col for col in TABLE_COLUMNS if col[0] in wanted]
    lines = [
        "| " + " | ".join(header for _, header, _ in chosen) + " |",
        "|" + "---|" * len(chosen),
    ]
    for row in rows:
        cells = (_cell(row.get(key), fmt, row.get(f"{key}_std")) for key, _, fmt in chosen)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def summarise_runs(
    rows: Sequence[Mapping[str, Any]],
    group_key: str = "model",
    *,
    plain_keys: Sequence[str] = ("params", "seed"),
) -> list[dict[str, Any]]:
    """Mean and sample standard deviation of every numeric key over the rows of each group.

    Rows of one ``row[group_key]`` (e.g. the seeds of one variant) become one row holding
    ``key`` = the mean and ``key_std`` = the standard deviation (``ddof=1``; 0 for a single
    run) of each numeric value, ``runs`` = the group's size, and the group's first values of
    the non-numeric keys and of ``plain_keys`` (the same in every run, or an identifier).
    :func:`format_table` prints such rows as ``mean ± std``. Groups keep the order of their
    first row; ``None`` values are left out of a key's statistics.

    >>> rows = [{"model": "VI", "epe": 2.0}, {"model": "VI", "epe": 4.0}]
    >>> summary = summarise_runs(rows)[0]
    >>> summary["epe"], round(summary["epe_std"], 3), summary["runs"]
    (3.0, 1.414, 2)
    """
    groups: dict[Any, list[Mapping[str, Any]]] = {}
    for row in rows:
        groups.setdefault(row.get(group_key), []).append(row)
    summary = []
    for members in groups.values():
        merged: dict[str, Any] = {}
        for key in dict.fromkeys(k for row in members for k in row):
            values = [row.get(key) for row in members if row.get(key) is not None]
            numeric = [v for v in values if isinstance(v, int | float) and not isinstance(v, bool)]
            if values and len(numeric) == len(values) and key not in plain_keys:
                merged[key] = float(np.mean(numeric))
                merged[f"{key}_std"] = float(np.std(numeric, ddof=1)) if len(numeric) > 1 else 0.0
            elif values:
                merged[key] = values[0]
        merged["runs"] = len(members)
        summary.append(merged)
    return summary


def to_jsonable(obj: Any) -> Any:
    """Recursively convert numpy / torch values, dataclasses and paths into JSON types.

    NaN and infinities become ``None`` (JSON has no NaN).
    """
    if hasattr(obj, "as_dict") and callable(obj.as_dict):
        return to_jsonable(obj.as_dict())
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return to_jsonable(dataclasses.asdict(obj))
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if hasattr(obj, "detach") and hasattr(obj, "tolist"):  # torch.Tensor without importing torch
        return to_jsonable(obj.detach().cpu().tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_json(path: str | Path, obj: Any) -> Path:
    """Write ``obj`` (see ``to_jsonable``) as indented UTF-8 JSON; creates parent folders."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        json.dumps(to_jsonable(obj), indent=2, ensure_ascii=False) + "\n", encoding="utf-8"
    )
    return path


def write_csv(path: str | Path, rows: Sequence[Mapping[str, Any]]) -> Path:
    """Write rows as CSV with raw (unformatted) values.

    Columns: the ``TABLE_KEYS`` present in any row, in Table I order, then any other keys in
    order of first appearance. Missing values are empty cells.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    present = {key for row in rows for key in row}
    fields = [key for key in TABLE_KEYS if key in present]
    for row in rows:
        fields.extend(key for key in row if key not in fields)
    with path.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=fields, restval="")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if v is None else to_jsonable(v)) for k, v in row.items()})
    return path
