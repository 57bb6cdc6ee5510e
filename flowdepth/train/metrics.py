"""Loss bookkeeping: running means over a logging window, written as JSON lines.

``metrics.jsonl`` holds one object per logging step: ``step`` (global optimiser step),
``stage`` (its name), ``stage_index``, ``epoch``, ``lr``, ``steps_per_second`` and the mean of
every loss term over the steps since the previous row.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any


class MetricWindow:
    """Running sums of named scalars since the last :meth:`flush`."""

    def __init__(self) -> None:
        self._sums: dict[str, float] = defaultdict(float)
        self._counts: dict[str, int] = defaultdict(int)

    def add(self, values: dict[str, float]) -> None:
        for name, value in values.items():
            self._sums[name] += value
            self._counts[name] += 1

    @property
    def steps(self) -> int:
        """Steps added since the last flush (the count of the most frequent name)."""
        return max(self._counts.values(), default=0)

    def flush(self) -> dict[str, float]:
        """Means of everything added since the last flush; resets the window."""
        means = {name: self._sums[name] / self._counts[name] for name in self._sums}
        self._sums.clear()
        self._counts.clear()
        return means


class MetricsLog:
    """Appends rows to ``<run_dir>/metrics.jsonl`` (call only on rank 0)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    def truncate_after(self, step: int) -> None:
        """Drop rows logged after ``step`` (a resumed run re-does those steps)."""
        if not self.path.is_file():
            return
        kept = []
        for line in self.path.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut short by a crash
            if isinstance(row, dict) and row.get("step", 0) <= step:
                kept.append(line)
        self.path.write_text("".join(f"{line}\n" for line in kept))

    def write(self, row: dict[str, Any]) -> None:
        clean = {
            k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in row.items()
        }
        with self.path.open("a") as stream:
            stream.write(json.dumps(clean) + "\n")
