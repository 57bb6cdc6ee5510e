"""Progress bars for the commands that run longer than a few seconds.

``progress_bar`` wraps an iterable in a tqdm bar on stderr. Bars show only when stderr is a
terminal (tqdm's own rule, so logs and pipes stay clean) and progress is on; ``flowdepth
--quiet`` turns them off for the whole process (:func:`set_progress`).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import TypeVar

from tqdm import tqdm

T = TypeVar("T")
_enabled = True


def set_progress(enabled: bool) -> None:
    """Show (True, the default) or hide every progress bar of this process."""
    global _enabled
    _enabled = enabled


def progress_enabled() -> bool:
    return _enabled


def progress_bar(
    iterable: Iterable[T], description: str, *, total: int | None = None, unit: str = "it"
) -> Iterator[T]:
    """``iterable`` with a progress bar (when enabled and stderr is a terminal)."""
    return iter(
        tqdm(
            iterable,
            desc=description,
            total=total,
            unit=unit,
            dynamic_ncols=True,
            leave=False,
            disable=None if _enabled else True,
        )
    )
