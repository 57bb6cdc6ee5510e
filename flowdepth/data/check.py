"""Scan a KITTI-raw and/or KITTI-2015 tree and report every bad file at once.

:func:`check_dataset` decodes every file the readers of :mod:`flowdepth.data` would open
(PNG and JPEG frames, depth and flow PNGs, ``.flo``, velodyne scans, calib files, split files,
``gt_depths.npz``) and checks that the files a split or a flow pair names exist. Problems are
collected, not raised, so one run lists all of them (``flowdepth check-data ROOT``).

Recognised layouts under ``root`` (any depth): folders holding ``image_0{2,3}/data/`` (a
KITTI-raw drive), folders holding ``image_2/`` with ``*_10.png`` (KITTI 2015 ``training``),
and ``splits/<name>/*_files.txt`` beside the DATE folders (monodepth2 / ``flowdepth generate``).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from ..progress import progress_bar
from .calib import read_calib_file
from .errors import DataFormatError
from .flow_io import read_flo, read_kitti_depth, read_kitti_flow
from .images import FRAME_EXTENSIONS, JPEG_SUFFIXES, find_frame, read_image
from .kitti import load_gt_depths
from .png import read_png
from .splits import SIDES, read_split
from .velodyne import load_velodyne_points

#: frames a training snippet reads around a train/val split entry (monodepth2: -1, 0, +1).
SPLIT_NEIGHBOURS = {"train_files.txt": (-1, 0, 1), "val_files.txt": (-1, 0, 1)}


@dataclass(frozen=True)
class Problem:
    """One bad or missing file: ``path`` and what is wrong with it."""

    path: Path
    message: str

    def __str__(self) -> str:
        return f"{self.path}: {self.message}"


def _walk(root: Path, problems: list[Problem]) -> Iterator[tuple[Path, list[str], list[str]]]:
    def on_error(error: OSError) -> None:
        where = Path(error.filename) if error.filename else root
        problems.append(Problem(where, f"cannot read directory ({error.strerror or error})"))

    for folder, dirs, files in os.walk(root, onerror=on_error):
        dirs.sort()
        yield Path(folder), dirs, sorted(files)


def _try(problems: list[Problem], path: Path, read: Callable[[Path], object]) -> object | None:
    """``read(path)``; a failure becomes a Problem (DataFormatError messages name the file)."""
    try:
        return read(path)
    except DataFormatError as error:
        problems.append(Problem(Path(error.path) if error.path else path, error.problem))
    except (OSError, ValueError) as error:
        problems.append(Problem(path, f"{type(error).__name__}: {error}"))
    return None


def _check_single_channel_png(path: Path) -> object:
    samples = read_png(path)
    if samples.ndim != 2:
        raise DataFormatError(path, f"must be single-channel, got shape {samples.shape}")
    return samples


READERS_BY_FOLDER: dict[str, Callable[[Path], object]] = {
    "flow_occ": read_kitti_flow,
    "flow_noc": read_kitti_flow,
    "obj_map": _check_single_channel_png,
    "groundtruth": read_kitti_depth,
}


def _reader_for(path: Path) -> Callable[[Path], object] | None:
    suffix = path.suffix.lower()
    if suffix == ".flo":
        return read_flo
    if suffix == ".bin" and path.parent.parent.name == "velodyne_points":
        return load_velodyne_points
    if path.name.startswith("calib_") and suffix == ".txt":
        return read_calib_file
    if suffix in (".png", ".ppm", ".pgm", ".pnm"):
        for part in reversed(path.parts[:-1]):
            if part in READERS_BY_FOLDER:
                return READERS_BY_FOLDER[part]
        return read_image
    if suffix in JPEG_SUFFIXES:
        return read_image
    return None


def _check_files(root: Path, problems: list[Problem]) -> list[Path]:
    """Decode every known file under ``root``; return the KITTI-2015 folders (with image_2)."""
    flow_roots, to_read = [], []
    for folder, _dirs, files in _walk(root, problems):
        if folder.name == "image_2" and any(f.endswith("_10.png") for f in files):
            flow_roots.append(folder.parent)
        for name in files:
            reader = _reader_for(folder / name)
            if reader is not None:
                to_read.append((folder / name, reader))
    for path, reader in progress_bar(to_read, "files", unit="file"):
        _try(problems, path, reader)
    return flow_roots


def _check_flow_pairs(training: Path, problems: list[Problem]) -> None:
    """Every ``image_2/N_10.png`` has its ``_11.png`` and, where a GT folder exists, its GT."""
    names = sorted(p.name[: -len("_10.png")] for p in (training / "image_2").glob("*_10.png"))
    folders = [f for f in ("flow_occ", "flow_noc", "obj_map") if (training / f).is_dir()]
    for name in names:
        expected = [training / "image_2" / f"{name}_11.png"]
        expected += [training / folder / f"{name}_10.png" for folder in folders]
        for path in expected:
            if not path.is_file():
                problems.append(Problem(path, f"missing file of flow pair {name}"))


def _check_split(split_file: Path, data_root: Path, problems: list[Problem]) -> None:
    entries = _try(problems, split_file, read_split)
    if entries is None:
        return
    offsets = SPLIT_NEIGHBOURS.get(split_file.name, (0,))
    missing: set[Path] = set()
    for number, (folder, frame, side) in enumerate(entries, start=1):
        for offset in offsets:
            stem = data_root / folder / f"image_0{SIDES[side]}" / "data" / f"{frame + offset:010d}"
            if find_frame(stem) is not None:
                continue
            path = stem.with_name(stem.name + FRAME_EXTENSIONS[0])
            if path not in missing:
                missing.add(path)
                problems.append(
                    Problem(
                        path,
                        f"missing frame {frame + offset} named by {split_file} line {number} "
                        f"('{folder} {frame} {side}', offset {offset:+d})",
                    )
                )
    gt_path = split_file.parent / "gt_depths.npz"
    if split_file.name == "test_files.txt" and gt_path.is_file():
        depths = _try(problems, gt_path, load_gt_depths)
        if depths is not None and len(depths) != len(entries):
            problems.append(
                Problem(
                    gt_path,
                    f"holds {len(depths)} depth maps but {split_file} has {len(entries)} lines",
                )
            )


def check_dataset(root: str | Path) -> list[Problem]:
    """All problems found under ``root`` (empty list: the tree reads cleanly).

    Args:
        root: a KITTI-raw data root, a KITTI-2015 folder, or a folder holding both (e.g.
            the output of ``flowdepth generate``: ``raw/`` and ``flow/training/``).
    """
    root = Path(root)
    if not root.is_dir():
        return [Problem(root, "not a directory")]
    problems: list[Problem] = []
    flow_roots = _check_files(root, problems)
    for training in flow_roots:
        _check_flow_pairs(training, problems)
    for split_file in sorted(root.rglob("splits/*/*_files.txt")):
        _check_split(split_file, split_file.parent.parent.parent, problems)
    return problems
