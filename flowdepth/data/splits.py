"""monodepth2 split files: one ``<folder> <frame_index> <side>`` line per sample.

Example: ``2011_09_26/2011_09_26_drive_0002_sync 0000000069 l``. The frame index may be
zero-padded or not; ``side`` is ``l`` (image_02) or ``r`` (image_03).
"""

from __future__ import annotations

from pathlib import Path

from .errors import DataFormatError, require_file

SIDES = {"l": 2, "r": 3}


def read_split(path: str | Path) -> list[tuple[str, int, str]]:
    """Read a split file into ``[(folder, frame_index, side), ...]`` (blank lines skipped)."""
    path = require_file(path)
    entries = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 3 or not parts[1].isdigit() or parts[2] not in SIDES:
            raise DataFormatError(
                path, f"line {number} is not '<folder> <frame_index> <l|r>': {line!r}"
            )
        entries.append((parts[0], int(parts[1]), parts[2]))
    return entries


def format_split_line(folder: str, frame_index: int, side: str = "l") -> str:
    """``folder frame side`` with the frame zero-padded to 10 digits, as in eigen/test_files.txt."""
    if side not in SIDES:
        raise ValueError(f"side must be 'l' or 'r', got {side!r}")
    return f"{folder} {frame_index:010d} {side}"


def write_split(path: str | Path, entries: list[tuple[str, int, str]]) -> None:
    """Write ``[(folder, frame_index, side), ...]`` as a split file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(format_split_line(*entry) + "\n" for entry in entries))
