"""Write synthetic sequences in the KITTI layouts.

Layout under ``OUT`` (``DATE`` = ``config.date``, default ``2000_01_01``; sequence i is drive
``i + 1``; frames are ``%010d``, pairs ``%06d``)::

    OUT/synthetic_config.json                     the SyntheticConfig used (sorted keys)
    OUT/raw/DATE/calib_cam_to_cam.txt             K of cameras 00 and 02 as P_rect_0X = [K | 0],
                                                  S_rect_0X = rendered (width, height)
    OUT/raw/DATE/calib_velo_to_cam.txt            a fixed KITTI-like transform (no velodyne data)
    OUT/raw/DATE/DATE_drive_NNNN_sync/
        image_02/data/%010d.png                   RGB, 8 bit
        proj_depth/groundtruth/image_02/%010d.png dense depth, KITTI depth PNG (uint16 / 256 m;
                                                  sky = config.sky_depth)
        poses.txt                                 per frame, T_wc (camera to world) as 12
                                                  row-major numbers of its top 3x4
    OUT/raw/splits/eigen_zhou/train_files.txt     frames 1..F-2 of the training sequences
    OUT/raw/splits/eigen_zhou/val_files.txt       every val_every-th of those lines
    OUT/raw/splits/eigen/test_files.txt           frames 1..F-2 of the test (last) sequences
    OUT/raw/splits/eigen/gt_depths.npz            "data": object array of (H, W) float32 exact
                                                  depth, one per test line, in line order
    OUT/flow/training/image_2/%06d_10.png, _11.png  every pair t, t+1 of the test sequences
    OUT/flow/training/flow_occ/%06d_10.png        KITTI 16-bit flow; valid = in front of camera t+1
    OUT/flow/training/flow_noc/%06d_10.png        valid = also visible in frame t+1
    OUT/flow/training/obj_map/%06d_10.png         uint8: 0 static scene, k = k-th moving object
    OUT/flow/training/pairs.txt                   "%06d <folder> <frame t>" per pair

Split lines read ``DATE/DATE_drive_NNNN_sync 0000000005 l``. Every file is a pure function
of the config: the same seed gives byte-identical files.
"""

from __future__ import annotations

import json
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...progress import progress_bar
from ..calib import write_cam_to_cam, write_velo_to_cam
from ..flow_io import write_kitti_depth, write_kitti_flow
from ..png import write_png
from ..splits import write_split
from .config import SyntheticConfig
from .geometry import intrinsics_matrix
from .render import pair_truth, render_frame
from .scene import make_sequence

# Written last by generate_dataset: its presence marks a finished rendering of the config it holds.
CONFIG_FILE = "synthetic_config.json"
# KITTI's velodyne sits 0.27 m in front of and 0.08 m above camera 0; axes x fwd, y left, z up.
_VELO_TO_CAM_R = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
_VELO_TO_CAM_T = np.array([0.0, -0.08, -0.27])


@dataclass(frozen=True)
class DatasetSummary:
    """What :func:`generate_dataset` wrote (``seconds`` is the wall time it took)."""

    out_dir: Path
    raw_root: Path
    flow_root: Path
    height: int
    width: int
    num_sequences: int
    num_frames: int
    num_train: int
    num_val: int
    num_test: int
    num_flow_pairs: int
    total_bytes: int
    seconds: float


def drive_folder(config: SyntheticConfig, sequence_index: int) -> str:
    """``DATE/DATE_drive_NNNN_sync`` of a sequence, as split lines name it."""
    return f"{config.date}/{config.date}_drive_{sequence_index + 1:04d}_sync"


def _test_sequences(config: SyntheticConfig) -> range:
    return range(config.num_sequences - config.num_test_sequences, config.num_sequences)


def _write_sequence(args: tuple[SyntheticConfig, str, int]) -> list[np.ndarray]:
    """Render and write one sequence; returns the exact depths of its test-split frames."""
    config, out_dir, index = args
    out = Path(out_dir)
    sequence = make_sequence(config, index)
    drive = out / "raw" / drive_folder(config, index)
    is_test = index in _test_sequences(config)
    first_pair = (index - _test_sequences(config).start) * (config.frames_per_sequence - 1)
    flow_dir = out / "flow" / "training"
    test_depths = []
    previous = None
    for frame in range(config.frames_per_sequence):
        render = render_frame(sequence, frame, config)
        write_png(drive / "image_02" / "data" / f"{frame:010d}.png", render.image)
        write_kitti_depth(
            drive / "proj_depth" / "groundtruth" / "image_02" / f"{frame:010d}.png", render.depth
        )
        if is_test and 0 < frame < config.frames_per_sequence - 1:
            test_depths.append(render.depth.astype(np.float32))
        if is_test and previous is not None:
            truth = pair_truth(sequence, frame - 1, previous, config)
            name = f"{first_pair + frame - 1:06d}"
            write_png(flow_dir / "image_2" / f"{name}_10.png", previous.image)
            write_png(flow_dir / "image_2" / f"{name}_11.png", render.image)
            write_kitti_flow(flow_dir / "flow_occ" / f"{name}_10.png", truth.flow, truth.valid_occ)
            write_kitti_flow(flow_dir / "flow_noc" / f"{name}_10.png", truth.flow, truth.valid_noc)
            write_png(flow_dir / "obj_map" / f"{name}_10.png", truth.object_map)
        previous = render
    poses = np.stack([camera.pose[:3].ravel() for camera in sequence.cameras])
    (drive / "poses.txt").write_text(
        "".join(" ".join(f"{v:.9e}" for v in row) + "\n" for row in poses)
    )
    return test_depths


def holds_dataset(out_dir: str | Path, config: SyntheticConfig) -> bool:
    """``out_dir`` holds a finished rendering of ``config`` (its config file, written last by
    :func:`generate_dataset`, equals ``config``)."""
    marker = Path(out_dir) / CONFIG_FILE
    return marker.is_file() and json.loads(marker.read_text()) == config.to_dict()


def generate_dataset(
    out_dir: str | Path, config: SyntheticConfig | None = None, workers: int = 1
) -> DatasetSummary:
    """Render ``config`` (default :class:`SyntheticConfig`) into ``out_dir`` (layout: module doc).

    Args:
        workers: processes rendering sequences in parallel (the output does not depend on it).
    """
    start = time.perf_counter()
    config = config or SyntheticConfig()
    out = Path(out_dir)
    raw = out / "raw"
    out.mkdir(parents=True, exist_ok=True)
    # The config file marks a finished dataset (:func:`holds_dataset`): it is written last, so
    # an interrupted rendering is rendered again instead of being taken for complete.
    marker = out / CONFIG_FILE
    marker.unlink(missing_ok=True)
    W, H = config.width, config.height
    K = intrinsics_matrix(config.fx * W, config.fy * H, config.cx * W, config.cy * H)
    write_cam_to_cam(raw / config.date / "calib_cam_to_cam.txt", K, W, H)
    write_velo_to_cam(raw / config.date / "calib_velo_to_cam.txt", _VELO_TO_CAM_R, _VELO_TO_CAM_T)

    jobs = [(config, str(out), index) for index in range(config.num_sequences)]
    if workers > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            written = pool.map(_write_sequence, jobs)
            depths = list(progress_bar(written, "sequences", total=len(jobs), unit="seq"))
    else:
        depths = [_write_sequence(job) for job in progress_bar(jobs, "sequences", unit="seq")]

    tests = set(_test_sequences(config))
    inner = range(1, config.frames_per_sequence - 1)
    train_lines = [
        (drive_folder(config, i), f, "l")
        for i in range(config.num_sequences)
        if i not in tests
        for f in inner
    ]
    val_lines = train_lines[config.val_every - 1 :: config.val_every]
    val_set = set(val_lines)
    train_lines = [line for line in train_lines if line not in val_set]
    test_lines = [(drive_folder(config, i), f, "l") for i in sorted(tests) for f in inner]
    splits = raw / "splits"
    write_split(splits / "eigen_zhou" / "train_files.txt", train_lines)
    write_split(splits / "eigen_zhou" / "val_files.txt", val_lines)
    write_split(splits / "eigen" / "test_files.txt", test_lines)
    gt = np.empty(len(test_lines), dtype=object)
    for position, depth in enumerate(d for index in sorted(tests) for d in depths[index]):
        # rebuilt on numpy's own float32 dtype: arrays unpickled from worker processes carry
        # dtype objects of their own, which pickle would write out again and again, so the
        # npz bytes would depend on ``workers``
        gt[position] = np.frombuffer(depth.astype(np.float32).tobytes(), np.float32).reshape(
            depth.shape
        )
    _save_npz_deterministic(splits / "eigen" / "gt_depths.npz", gt)

    flow_root = out / "flow"
    num_pairs = len(tests) * (config.frames_per_sequence - 1)
    pair_lines = [
        f"{(i - min(tests)) * (config.frames_per_sequence - 1) + t:06d} {drive_folder(config, i)} {t:010d}\n"
        for i in sorted(tests)
        for t in range(config.frames_per_sequence - 1)
    ]
    if pair_lines:
        (flow_root / "training").mkdir(parents=True, exist_ok=True)
        (flow_root / "training" / "pairs.txt").write_text("".join(pair_lines))
    marker.write_text(json.dumps(config.to_dict(), sort_keys=True, indent=1) + "\n")
    total = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return DatasetSummary(
        out_dir=out,
        raw_root=raw,
        flow_root=flow_root,
        height=H,
        width=W,
        num_sequences=config.num_sequences,
        num_frames=config.num_sequences * config.frames_per_sequence,
        num_train=len(train_lines),
        num_val=len(val_lines),
        num_test=len(test_lines),
        num_flow_pairs=num_pairs,
        total_bytes=total,
        seconds=time.perf_counter() - start,
    )


def _save_npz_deterministic(path: Path, data: np.ndarray) -> None:
    """np.savez stamps zip entries with the current time; write the entry with a fixed one."""
    import io
    import zipfile

    buffer = io.BytesIO()
    np.lib.format.write_array(buffer, data, allow_pickle=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        info = zipfile.ZipInfo("data.npy", date_time=(2000, 1, 1, 0, 0, 0))
        info.compress_type = zipfile.ZIP_DEFLATED
        archive.writestr(info, buffer.getvalue())
