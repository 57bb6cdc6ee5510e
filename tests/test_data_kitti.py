"""Readers read what the generator wrote (both layouts); splits, calib, velodyne, jitter, bad files."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from flowdepth.data import (
    DataFormatError,
    KittiFlowDataset,
    KittiRawDataset,
    generate_depth_map,
    load_gt_depths,
    read_kitti_depth,
    read_kitti_flow,
    read_png,
    read_split,
    scale_intrinsics,
    write_split,
)
from flowdepth.data.augment import ColorJitter, adjust_hue
from flowdepth.data.calib import write_cam_to_cam, write_velo_to_cam
from flowdepth.data.synthetic import SyntheticConfig, drive_folder, generate_dataset
from flowdepth.data.synthetic.render import pair_truth, render_frame
from flowdepth.data.synthetic.scene import make_sequence

CONFIG = SyntheticConfig(
    height=32,
    width=96,
    num_sequences=3,
    num_test_sequences=1,
    frames_per_sequence=5,
    seed=1,
    val_every=4,
)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("synthetic")
    summary = generate_dataset(out, CONFIG)
    return out, summary


def _split(out, name):
    return out / "raw" / "splits" / name


def test_summary_and_splits(dataset):
    out, summary = dataset
    train = read_split(_split(out, "eigen_zhou/train_files.txt"))
    val = read_split(_split(out, "eigen_zhou/val_files.txt"))
    test = read_split(_split(out, "eigen/test_files.txt"))
    assert (summary.num_train, summary.num_val, summary.num_test) == (
        len(train),
        len(val),
        len(test),
    )
    assert len(train) + len(val) == 2 * 3 and len(test) == 3  # frames 1..3 of each sequence
    assert not set(train) & set(val)
    assert test[0] == (drive_folder(CONFIG, 2), 1, "l")
    line = _split(out, "eigen/test_files.txt").read_text().splitlines()[0]
    assert line == "2000_01_01/2000_01_01_drive_0003_sync 0000000001 l"
    assert summary.num_flow_pairs == 4 and summary.total_bytes > 0


def test_raw_dataset_reads_generated_snippets(dataset):
    out, _ = dataset
    ds = KittiRawDataset(
        out / "raw", _split(out, "eigen/test_files.txt"), 32, 96, frame_offsets=(0, -1, 1)
    )
    item = ds[1]  # drive 3, frame 2
    assert item["color"].shape == (3, 3, 32, 96) and item["color"].dtype == torch.float32
    assert torch.equal(item["color_aug"], item["color"]) and not item["flipped"]
    folder = out / "raw" / drive_folder(CONFIG, 2) / "image_02" / "data"
    for position, frame in enumerate((2, 1, 3)):
        expected = torch.from_numpy(read_png(folder / f"{frame:010d}.png")).permute(2, 0, 1) / 255.0
        torch.testing.assert_close(item["color"][position], expected.float())
    K = torch.tensor(
        [[0.58 * 96, 0, 0.5 * 96, 0], [0, 1.92 * 32, 0.5 * 32, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    )
    torch.testing.assert_close(item["K"], K)
    torch.testing.assert_close(item["inv_K"] @ item["K"], torch.eye(4), atol=1e-5, rtol=0)
    sequence = make_sequence(CONFIG, 2)
    exact = render_frame(sequence, 2, CONFIG).depth
    assert item["depth_gt"].shape == (1, 32, 96)
    np.testing.assert_allclose(item["depth_gt"][0].numpy(), exact, atol=0.5 / 256 + 1e-4)


def test_raw_dataset_resizes_and_scales_intrinsics(dataset):
    out, _ = dataset
    ds = KittiRawDataset(
        out / "raw", _split(out, "eigen_zhou/train_files.txt"), 16, 48, frame_offsets=(0,)
    )
    item = ds[0]
    assert item["color"].shape == (1, 3, 16, 48)
    assert abs(float(item["K"][0, 0]) - 0.58 * 48) < 1e-4 and abs(float(item["K"][1, 2]) - 8) < 1e-5
    assert item["depth_gt"].shape == (1, 32, 96)  # GT stays at file resolution
    half = scale_intrinsics(item["K"], 1)
    torch.testing.assert_close(half[:2], item["K"][:2] / 2)
    torch.testing.assert_close(half[2:], item["K"][2:])
    kitti = KittiRawDataset(
        out / "raw", [ds.entries[0]], 16, 48, frame_offsets=(0,), intrinsics="kitti"
    )
    assert float(kitti[0]["K"][1, 1]) == pytest.approx(1.92 * 16)


def test_raw_dataset_train_flip_and_jitter(dataset):
    out, _ = dataset
    split = _split(out, "eigen_zhou/train_files.txt")
    plain = KittiRawDataset(out / "raw", split, 32, 96)
    train = KittiRawDataset(out / "raw", split, 32, 96, is_train=True)
    torch.manual_seed(0)
    flips = []
    for _ in range(12):
        item = train[0]
        flips.append(bool(item["flipped"]))
        reference = plain[0]
        expected = reference["color"].flip(-1) if item["flipped"] else reference["color"]
        torch.testing.assert_close(item["color"], expected)
        assert not torch.equal(item["color_aug"], item["color"])
        if item["flipped"]:
            assert float(item["K"][0, 2]) == pytest.approx(96 - 1 - float(reference["K"][0, 2]))
            torch.testing.assert_close(item["depth_gt"], reference["depth_gt"].flip(-1))
    assert any(flips) and not all(flips)


def test_color_jitter_semantics():
    torch.manual_seed(0)
    images = torch.rand(3, 3, 8, 8)
    jitter = ColorJitter.sample()
    assert 0.8 <= jitter.brightness <= 1.2 and -0.1 <= jitter.hue <= 0.1
    assert sorted(jitter.order) == [0, 1, 2, 3]
    together = jitter(images)
    for frame in range(3):  # one draw, the same for every frame of the snippet
        torch.testing.assert_close(together[frame], jitter(images[frame]))
    red = torch.zeros(3, 2, 2)
    red[0] = 1.0
    green = adjust_hue(red, 1.0 / 3.0)
    torch.testing.assert_close(
        green,
        torch.stack([torch.zeros(2, 2), torch.ones(2, 2), torch.zeros(2, 2)]),
        atol=1e-5,
        rtol=0,
    )
    torch.testing.assert_close(adjust_hue(images[0], 0.0), images[0], atol=1e-5, rtol=0)
    identity = ColorJitter(
        order=(0, 1, 2, 3), brightness=1.0, contrast=1.0, saturation=1.0, hue=0.0
    )
    torch.testing.assert_close(identity(images), images, atol=1e-5, rtol=0)


def test_flow_dataset_reads_generated_pairs(dataset):
    out, _ = dataset
    ds = KittiFlowDataset(out / "flow")
    assert len(ds) == 4
    item = ds[2]  # drive 3, frames 2 -> 3
    assert item["image1"].shape == item["image2"].shape == (3, 32, 96)
    assert item["flow_occ"].shape == item["flow_noc"].shape == (2, 32, 96)
    assert item["valid_occ"].dtype == torch.bool and item["valid_noc"].shape == (1, 32, 96)
    assert item["obj_map"].shape == (1, 32, 96) and item["obj_map"].dtype == torch.int64
    sequence = make_sequence(CONFIG, 2)
    render = render_frame(sequence, 2, CONFIG)
    truth = pair_truth(sequence, 2, render, CONFIG)
    np.testing.assert_array_equal(item["valid_occ"][0].numpy(), truth.valid_occ)
    np.testing.assert_array_equal(item["valid_noc"][0].numpy(), truth.valid_noc)
    np.testing.assert_array_equal(item["obj_map"][0].numpy(), truth.object_map)
    flow = item["flow_occ"].permute(1, 2, 0).numpy()
    assert np.abs(flow - truth.flow)[truth.valid_occ].max() <= 0.5 / 64 + 1e-6
    torch.testing.assert_close(
        item["image1"], torch.from_numpy(render.image).permute(2, 0, 1) / 255.0
    )
    pairs = (out / "flow" / "training" / "pairs.txt").read_text().splitlines()
    assert pairs[2] == f"000002 {drive_folder(CONFIG, 2)} 0000000002"


def test_gt_depths_npz_matches_test_split(dataset):
    out, _ = dataset
    depths = load_gt_depths(_split(out, "eigen/gt_depths.npz"))
    test = read_split(_split(out, "eigen/test_files.txt"))
    assert len(depths) == len(test)
    for (folder, frame, _), depth in zip(test, depths, strict=True):
        assert depth.dtype == np.float32 and depth.shape == (32, 96)
        png = read_kitti_depth(
            out / "raw" / folder / "proj_depth/groundtruth/image_02" / f"{frame:010d}.png"
        )
        np.testing.assert_allclose(png, depth, atol=0.5 / 256 + 1e-4)


def test_files_give_rigid_flow_consistent_with_gt(dataset):
    """Depth PNG + poses.txt + calib from disk reproduce the flow PNG on static pixels."""
    out, _ = dataset
    folder = out / "raw" / drive_folder(CONFIG, 2)
    poses = np.loadtxt(folder / "poses.txt").reshape(-1, 3, 4)
    pose = [np.vstack([p, [0, 0, 0, 1]]) for p in poses]
    K = (
        KittiRawDataset(out / "raw", [(drive_folder(CONFIG, 2), 1, "l")], 32, 96)[0]["K"]
        .double()
        .numpy()[:3, :3]
    )
    depth = read_kitti_depth(folder / "proj_depth/groundtruth/image_02/0000000001.png").astype(
        np.float64
    )
    flow, valid = read_kitti_flow(out / "flow/training/flow_occ/000001_10.png")
    obj = read_png(out / "flow/training/obj_map/000001_10.png")
    v, u = np.mgrid[0:32, 0:96].astype(np.float64)
    points = (np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T) * depth[..., None]
    relative = np.linalg.inv(pose[2]) @ pose[1]
    moved = (points @ relative[:3, :3].T + relative[:3, 3]) @ K.T
    rigid = moved[..., :2] / moved[..., 2:] - np.stack([u, v], -1)
    static = valid & (obj == 0) & (depth < CONFIG.sky_depth - 1)
    assert static.mean() > 0.3
    assert np.linalg.norm(flow - rigid, axis=-1)[static].max() < 0.1


def test_generate_depth_map_projects_velodyne_points(tmp_path):
    K = np.array([[10.0, 0, 5.0], [0, 10.0, 4.0], [0, 0, 1]])
    write_cam_to_cam(tmp_path / "calib_cam_to_cam.txt", K, width=10, height=8)
    velo_to_cam = np.array([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]])  # x fwd, y left, z up
    write_velo_to_cam(tmp_path / "calib_velo_to_cam.txt", velo_to_cam, np.zeros(3))
    points = np.array(
        [
            [10.0, 0.0, 0.0, 0.3],  # -> camera (0, 0, 10) -> pixel (5, 4) -> minus 1: (4, 3)
            [5.0, 0.0, 0.0, 0.1],  # same pixel, nearer: kept
            [4.0, -0.8, 0.4, 0.5],  # camera (0.8, -0.4, 4) -> (7, 3) -> (6, 2)
            [-3.0, 0.0, 0.0, 0.5],  # behind the velodyne: dropped
            [2.0, 5.0, 0.0, 0.5],  # far left, outside the image: dropped
        ],
        np.float32,
    )
    points.tofile(tmp_path / "0000000000.bin")
    depth = generate_depth_map(tmp_path, tmp_path / "0000000000.bin", cam=2)
    assert depth.shape == (8, 10) and depth.dtype == np.float32
    expected = np.zeros((8, 10), np.float32)
    expected[3, 4], expected[2, 6] = 5.0, 4.0
    np.testing.assert_array_equal(depth, expected)
    (tmp_path / "bad.bin").write_bytes(np.zeros(5, np.float32).tobytes())
    with pytest.raises(DataFormatError, match=r"bad\.bin.*multiple of 4"):
        generate_depth_map(tmp_path, tmp_path / "bad.bin")


# ----------------------------------------------------------------------------- bad files


def test_split_naming_a_missing_frame(dataset, tmp_path):
    out, _ = dataset
    split = tmp_path / "split.txt"
    write_split(split, [(drive_folder(CONFIG, 0), 4, "l")])  # frame 5 (offset +1) does not exist
    with pytest.raises(DataFormatError, match=r"0000000005\.png: missing frame 5 \(offset \+1\)"):
        KittiRawDataset(out / "raw", split, 32, 96)
    with pytest.raises(DataFormatError, match="drive_0009"):
        KittiRawDataset(out / "raw", ["2000_01_01/2000_01_01_drive_0009_sync 1 l"], 32, 96)


def test_malformed_split_and_npz(tmp_path):
    (tmp_path / "split.txt").write_text(
        "2011_09_26/2011_09_26_drive_0002_sync 0000000069 l\nbroken line\n"
    )
    with pytest.raises(DataFormatError, match=r"split\.txt: line 2"):
        read_split(tmp_path / "split.txt")
    with pytest.raises(FileNotFoundError, match="nope.txt"):
        read_split(tmp_path / "nope.txt")
    np.savez(tmp_path / "gt.npz", depths=np.zeros(2))
    with pytest.raises(DataFormatError, match=r"gt\.npz: no 'data' array"):
        load_gt_depths(tmp_path / "gt.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(DataFormatError, match=r"junk\.npz"):
        load_gt_depths(tmp_path / "junk.npz")


def test_flow_dataset_missing_files(dataset, tmp_path):
    out, _ = dataset
    import shutil

    copy = tmp_path / "flow"
    shutil.copytree(out / "flow", copy)
    (copy / "training" / "image_2" / "000001_11.png").unlink()
    with pytest.raises(FileNotFoundError, match="000001_11.png"):
        KittiFlowDataset(copy)
    (copy / "training" / "image_2" / "000001_10.png").unlink()
    (copy / "training" / "flow_noc" / "000002_10.png").unlink()
    with pytest.raises(DataFormatError, match=r"flow_noc/000002_10\.png"):
        KittiFlowDataset(copy)
    with pytest.raises(DataFormatError, match="no image_2"):
        KittiFlowDataset(tmp_path / "empty")
