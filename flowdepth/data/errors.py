"""The one error type every reader in :mod:`flowdepth.data` raises for a bad file."""

from __future__ import annotations

from pathlib import Path


class DataFormatError(ValueError):
    """A data file is missing, truncated or not in the expected format.

    The message always names the file and says what was wrong with it.
    """

    def __init__(self, path: str | Path | None, problem: str) -> None:
        self.path = None if path is None else str(path)
        self.problem = problem
        where = "<bytes>" if path is None else str(path)
        super().__init__(f"{where}: {problem}")


class DataFileNotFoundError(DataFormatError, FileNotFoundError):
    """A data file that should exist does not (catchable as either parent)."""

    def __init__(self, path: str | Path, problem: str = "file does not exist") -> None:
        super().__init__(path, problem)


def require_file(path: str | Path) -> Path:
    """``path`` as a Path, or :class:`DataFileNotFoundError` when it is not an existing file."""
    path = Path(path)
    if not path.is_file():
        raise DataFileNotFoundError(path)
    return path
