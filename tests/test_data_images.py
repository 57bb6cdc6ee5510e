"""Frames of any format: JPEG and 8-bit PNG through Pillow, 16-bit PNG through our own codec,
and a monodepth2-prepared JPEG KITTI-raw tree, built from the real frames, that trains and
evaluates."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from flowdepth.data import DataFormatError, KittiRawDataset
from flowdepth.data.check import check_dataset
from flowdepth.data.images import read_image
from flowdepth.data.png import decode_png, encode_png, read_png, to_rgb8, write_png
from flowdepth.data.splits import write_split
from flowdepth.evaluate.runner import evaluate_model
from flowdepth.train import Trainer, load_config

DRIVE = "2011_09_26/2011_09_26_drive_0001_sync"


def write_jpeg(path: Path, rgb: np.ndarray, quality: int = 95) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rgb).save(path, quality=quality)
    return path


def test_jpeg_of_a_real_frame_reads_close_to_its_png(shared_data, tmp_path):
    frame = read_image(shared_data / "kitti_flow_pair" / "frame1.png")
    jpeg = read_image(write_jpeg(tmp_path / "frame1.jpg", frame))
    assert jpeg.shape == frame.shape and jpeg.dtype == np.uint8
    error = np.abs(jpeg.astype(np.int16) - frame).mean()
    # lossy: 5.6 grey levels on average at quality 95, most of it from the 4:2:0 chroma
    # subsampling (Pillow's default, as ImageMagick's) at KITTI's sharp colour edges
    assert 0 < error < 8, error
    np.testing.assert_array_equal(jpeg, np.asarray(Image.open(tmp_path / "frame1.jpg")))
    same_jpeg_as_jpeg_suffix = write_jpeg(tmp_path / "frame1.JPEG", frame)
    np.testing.assert_array_equal(read_image(same_jpeg_as_jpeg_suffix), jpeg)


@pytest.mark.parametrize(
    "name", ["kitti_flow_pair/frame1.png", "middlebury_rubberwhale/frame10.png"]
)
def test_eight_bit_pngs_read_by_pillow_equal_our_decoder(shared_data, name):
    """Real 8-bit PNGs (the Middlebury one has Average and Paeth rows): Pillow and the own
    decoder give the same pixels."""
    path = shared_data / name
    np.testing.assert_array_equal(read_image(path), to_rgb8(read_png(path)))


@pytest.mark.parametrize("channels", [1, 2, 3, 4])
def test_every_eight_bit_layout_reads_like_our_decoder(tmp_path, channels):
    pixels = np.random.default_rng(channels).integers(0, 256, (5, 7, channels), np.uint8)
    pixels = pixels[..., 0] if channels == 1 else pixels
    path = tmp_path / "image.png"
    write_png(path, pixels)
    np.testing.assert_array_equal(read_image(path), to_rgb8(decode_png(path.read_bytes())))


def test_sixteen_bit_png_keeps_our_rounding(tmp_path):
    """A 16-bit RGB PNG goes through the own decoder (Pillow would cut it to 8 bits its way)."""
    samples = np.array([[[0, 257, 65535], [128, 32896, 65279]]], np.uint16)
    write_png(tmp_path / "deep.png", samples)
    np.testing.assert_array_equal(read_image(tmp_path / "deep.png"), [[[0, 1, 255], [0, 128, 254]]])


def test_broken_jpeg_and_png_name_the_file(tmp_path):
    frame = np.random.default_rng(0).integers(0, 256, (16, 16, 3), np.uint8)
    data = (write_jpeg(tmp_path / "whole.jpg", frame)).read_bytes()
    (tmp_path / "cut.jpg").write_bytes(data[:40])
    with pytest.raises(DataFormatError, match=r"cut\.jpg"):
        read_image(tmp_path / "cut.jpg")
    (tmp_path / "text.png").write_bytes(b"not an image at all, just text" * 3)
    with pytest.raises(DataFormatError, match=r"text\.png"):
        read_image(tmp_path / "text.png")
    (tmp_path / "cut.png").write_bytes(encode_png(frame)[:60])
    with pytest.raises(DataFormatError, match=r"cut\.png"):
        read_image(tmp_path / "cut.png")


@pytest.fixture(scope="module")
def jpeg_kitti(tmp_path_factory):
    """A monodepth2-prepared tree from the real KITTI pair: JPEG frames in
    ``raw/<date>/<drive>/image_02/data``, train and eigen test splits, ground-truth depth (a
    made-up ramp: the sample has no depth), and the pair with its real flow ground truth in a
    KITTI-2015 ``flow/training`` tree."""
    shared = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti_flow_pair"
    if not shared.is_dir():
        pytest.skip(f"real sample data not found at {shared}")
    root = tmp_path_factory.mktemp("jpeg_kitti")
    raw = root / "raw"
    first, second = read_image(shared / "frame1.png"), read_image(shared / "frame2.png")
    # three frames (there and back) so the training snippet has monodepth2's -1, 0, +1
    for index, frame in enumerate((first, second, first)):
        write_jpeg(raw / DRIVE / "image_02" / "data" / f"{index:010d}.jpg", frame)
    write_split(raw / "splits" / "eigen_zhou" / "train_files.txt", [(DRIVE, 1, "l")])
    write_split(raw / "splits" / "eigen" / "test_files.txt", [(DRIVE, 0, "l")])
    height, width = first.shape[:2]
    ramp = np.linspace(5.0, 60.0, height, dtype=np.float32)[:, None].repeat(width, axis=1)
    np.savez(raw / "splits" / "eigen" / "gt_depths.npz", data=np.stack([ramp]))
    training = root / "flow" / "training"
    for name, target in (
        ("frame1.png", "image_2/000000_10.png"),
        ("frame2.png", "image_2/000000_11.png"),
    ):
        (training / target).parent.mkdir(parents=True, exist_ok=True)
        (training / target).write_bytes((shared / name).read_bytes())
    for folder in ("flow_occ", "flow_noc"):
        (training / folder).mkdir(parents=True)
        (training / folder / "000000_10.png").write_bytes((shared / "flow_gt.png").read_bytes())
    return root


def test_jpeg_tree_is_detected_and_checks_clean(jpeg_kitti):
    raw = jpeg_kitti / "raw"
    dataset = KittiRawDataset(raw, [(DRIVE, 0, "l")], 64, 192, frame_offsets=(0, 1))
    assert dataset.img_ext == ".jpg"
    assert dataset[0]["color"].shape == (2, 3, 64, 192)
    assert check_dataset(jpeg_kitti) == []
    (raw / DRIVE / "image_02" / "data" / "0000000001.jpg").write_bytes(b"\xff\xd8 broken")
    try:
        problems = check_dataset(jpeg_kitti)
        assert [p.path.name for p in problems] == ["0000000001.jpg"], problems
    finally:
        write_jpeg(
            raw / DRIVE / "image_02" / "data" / "0000000001.jpg",
            read_image(jpeg_kitti / "flow" / "training" / "image_2" / "000000_11.png"),
        )


def test_jpeg_tree_trains_a_few_steps_and_evaluates(jpeg_kitti, tmp_path):
    torch.set_num_threads(1)
    config = load_config(
        None,
        [
            f"data.root={json.dumps(str(jpeg_kitti / 'raw'))}",
            f"output_dir={json.dumps(str(tmp_path / 'run'))}",
            "data.height=64",
            "data.width=192",
            "variant=II",
            "batch_size=1",
            "threads=1",
            "progress=false",
            "device=cpu",
            *(f"stages.{i}.max_steps={n}" for i, n in enumerate((2, 2, 1))),
        ],
    )
    assert config.data.img_ext is None  # detected
    trainer = Trainer(config)
    trainer.fit()
    metrics = evaluate_model(trainer.model, jpeg_kitti, 64, 192, fps_iters=1)
    for key in ("abs_rel", "epe", "epe_noc", "zero_flow_epe"):
        assert np.isfinite(metrics[key]), (key, metrics)
    assert metrics["zero_flow_epe"] > 1.0  # the real pair's ground truth moves
