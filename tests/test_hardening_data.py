"""Corrupted data: every reader raises DataFormatError naming the file, and ``check-data``
lists all bad files of a tree at once (exit code 1)."""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from flowdepth.cli import main
from flowdepth.data.check import Problem, check_dataset
from flowdepth.data.errors import DataFormatError
from flowdepth.data.flow_io import read_flo, read_kitti_depth, read_kitti_flow, write_flo
from flowdepth.data.images import read_image
from flowdepth.data.kitti import KittiFlowDataset, KittiRawDataset
from flowdepth.data.png import read_png, write_png
from flowdepth.data.synthetic import SyntheticConfig, generate_dataset
from flowdepth.data.velodyne import load_velodyne_points


def expect_error_naming(path: Path, call, *words: str) -> DataFormatError:
    with pytest.raises(DataFormatError) as info:
        call()
    message = str(info.value)
    assert str(path) in message, message
    for word in words:
        assert word in message.lower(), message
    return info.value


def png_with_header(path: Path, bit_depth: int, color_type: int, payload: bytes) -> Path:
    """A PNG whose IHDR claims ``bit_depth`` / ``color_type`` (valid CRCs, 2x2 pixels)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
        )

    header = struct.pack(">IIBBBBB", 2, 2, bit_depth, color_type, 0, 0, 0)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(payload))
        + chunk(b"IEND", b"")
    )
    return path


@pytest.mark.parametrize("keep", [0, 8, 20, 40, 0.5, 0.9])
def test_truncated_png_names_the_file(tmp_path, keep):
    good = tmp_path / "good.png"
    write_png(good, np.random.default_rng(0).integers(0, 255, (16, 24, 3), dtype=np.uint8))
    data = good.read_bytes()
    cut = tmp_path / "cut.png"
    cut.write_bytes(data[: int(len(data) * keep) if isinstance(keep, float) else keep])
    expect_error_naming(cut, lambda: read_png(cut))
    expect_error_naming(cut, lambda: read_image(cut))


def test_png_with_corrupt_pixel_data_names_the_file(tmp_path):
    path = tmp_path / "bad.png"
    write_png(path, np.zeros((8, 8, 3), np.uint8))
    data = bytearray(path.read_bytes())
    data[45:60] = b"\xff" * 15  # inside the IDAT stream
    path.write_bytes(bytes(data))
    expect_error_naming(path, lambda: read_png(path))


@pytest.mark.parametrize("bit_depth, color_type", [(7, 2), (3, 2), (32, 0), (8, 5), (4, 6)])
def test_invalid_bit_depth_or_colour_type_names_the_file(tmp_path, bit_depth, color_type):
    path = png_with_header(tmp_path / "weird.png", bit_depth, color_type, b"\x00" * 64)
    expect_error_naming(path, lambda: read_png(path))


def test_8_bit_png_where_kitti_needs_16_bit_names_the_file(tmp_path):
    path = tmp_path / "flow8.png"
    write_png(path, np.zeros((4, 5, 3), np.uint8))
    expect_error_naming(path, lambda: read_kitti_flow(path), "16")
    expect_error_naming(path, lambda: read_kitti_depth(path), "16")


def velodyne_bytes(points) -> bytes:
    """A KITTI velodyne scan: float32 (x, y, z, reflectance) per point, little-endian."""
    return b"".join(struct.pack("<4f", *point) for point in points)


SCAN = [(10.0, 0.5, -1.0, 0.25), (4.0, -0.8, 0.4, 0.5), (-3.0, 2.0, 0.0, 1.0)]


def test_velodyne_scan_reads_points_and_names_a_truncated_file(tmp_path):
    good = tmp_path / "0000000000.bin"
    good.write_bytes(velodyne_bytes(SCAN))
    points = load_velodyne_points(good)
    assert points.dtype == np.float32 and points.shape == (3, 4)
    np.testing.assert_array_equal(points[:, :3], np.array(SCAN, np.float32)[:, :3])
    assert (points[:, 3] == 1).all()  # homogeneous coordinate, not the reflectance
    data = good.read_bytes()
    for cut in range(1, 16):  # every cut that leaves a partial point, not only partial floats
        path = tmp_path / f"cut{cut}.bin"
        path.write_bytes(data[:-cut])
        expect_error_naming(path, lambda p=path: load_velodyne_points(p))
    empty = tmp_path / "empty.bin"
    empty.write_bytes(b"")
    assert load_velodyne_points(empty).shape == (0, 4)  # a scan with no points is valid


def test_flo_with_wrong_magic_or_size_names_the_file(tmp_path):
    good = tmp_path / "good.flo"
    write_flo(good, np.zeros((3, 4, 2), np.float32))
    data = good.read_bytes()
    cases = {
        "magic.flo": struct.pack("<f", 1.0) + data[4:],
        "short.flo": data[:-4],
        "long.flo": data + b"\0\0\0\0",
        "header.flo": data[:7],
        "negative.flo": data[:4] + struct.pack("<ii", -3, 4) + data[12:],
        "huge.flo": data[:4] + struct.pack("<ii", 1 << 30, 1 << 30) + data[12:],
    }
    for name, payload in cases.items():
        path = tmp_path / name
        path.write_bytes(payload)
        expect_error_naming(path, lambda p=path: read_flo(p))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tiny")
    config = SyntheticConfig(
        height=32, width=64, num_sequences=2, frames_per_sequence=4, num_test_sequences=1
    )
    generate_dataset(out, config)
    return out


def copy_tree(source: Path, destination: Path) -> Path:
    import shutil

    shutil.copytree(source, destination)
    return destination


def test_split_naming_a_missing_frame_names_the_file(dataset, tmp_path):
    raw = dataset / "raw"
    folder = next(p for p in raw.iterdir() if p.name != "splits")
    drive = next(p for p in folder.iterdir() if p.is_dir()).relative_to(raw)
    split = tmp_path / "split.txt"
    split.write_text(f"{drive} 0000000099 l\n")
    missing = raw / drive / "image_02" / "data" / "0000000099.png"
    error = expect_error_naming(missing, lambda: KittiRawDataset(raw, split, 32, 64), "missing")
    assert f"{drive} 99 l" in str(error)  # the split line that named it


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads directories whatever their mode")
def test_unreadable_directory_names_the_folder(dataset, tmp_path):
    tree = copy_tree(dataset / "flow" / "training", tmp_path / "training")
    (tree / "image_2").chmod(0)
    try:
        with pytest.raises(DataFormatError) as info:
            KittiFlowDataset(tree)
        assert "image_2" in str(info.value)
        assert any("image_2" in str(p.path) for p in check_dataset(tree))
    finally:
        (tree / "image_2").chmod(0o755)


def test_check_data_reports_a_clean_tree_as_clean(dataset, capsys):
    assert check_dataset(dataset) == []
    assert main(["check-data", str(dataset)]) == 0
    assert "no problems" in capsys.readouterr().out


def test_check_data_reports_every_bad_file_at_once(dataset, tmp_path, capsys):
    tree = copy_tree(dataset, tmp_path / "tree")
    raw_images = sorted((tree / "raw").rglob("image_02/data/*.png"))
    truncated, removed = raw_images[1], raw_images[2]
    truncated.write_bytes(truncated.read_bytes()[:30])
    removed.unlink()
    flow_png = sorted((tree / "flow" / "training" / "flow_occ").glob("*.png"))[0]
    write_png(flow_png, np.zeros((32, 64, 3), np.uint8))  # 8-bit where 16-bit is needed
    pair_image = sorted((tree / "flow" / "training" / "image_2").glob("*_11.png"))[0]
    pair_image.unlink()
    # The generator writes no velodyne data: add a good and a truncated scan to the drive.
    scans = raw_images[0].parents[2] / "velodyne_points" / "data"
    scans.mkdir(parents=True)
    good_scan, cut_scan = scans / "0000000000.bin", scans / "0000000001.bin"
    good_scan.write_bytes(velodyne_bytes(SCAN))
    cut_scan.write_bytes(velodyne_bytes(SCAN)[:-13])  # a whole number of floats, not of points
    bad_flo = tmp_path / "tree" / "extra.flo"
    bad_flo.write_bytes(b"PIEH" + b"\0" * 20)
    split = tree / "raw" / "splits" / "eigen" / "test_files.txt"
    split.write_text(split.read_text() + "not a split line\n")

    problems = check_dataset(tree)
    paths = {p.path for p in problems}
    assert all(isinstance(p, Problem) for p in problems)
    expected = {truncated, removed, flow_png, pair_image, bad_flo, split, cut_scan}
    assert expected <= paths, f"missing {expected - paths} in {[str(p) for p in problems]}"
    assert good_scan not in paths
    # the removed frame is reported as named by a split line, not only as absent
    assert any(p.path == removed and "split" in p.message for p in problems)

    with pytest.raises(SystemExit) as exit_info:
        main(["check-data", str(tree)])
    assert exit_info.value.code == 1
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == len(problems)
    assert all(any(str(path) in line for line in lines) for path in expected)


def test_check_data_reports_an_unreadable_directory(dataset, tmp_path, monkeypatch):
    tree = copy_tree(dataset / "flow" / "training", tmp_path / "training")
    blocked = tree / "flow_noc"
    real_scandir = os.scandir

    def scandir(path="."):
        if Path(path) == blocked:
            raise PermissionError(13, "Permission denied", str(path))
        return real_scandir(path)

    monkeypatch.setattr(os, "scandir", scandir)
    problems = check_dataset(tree)
    assert any(p.path == blocked and "cannot read directory" in p.message for p in problems)


def test_check_data_on_a_missing_root(tmp_path):
    assert check_dataset(tmp_path / "nope") == [Problem(tmp_path / "nope", "not a directory")]
