"""Synthetic generator: physics of the ground truth (four checks of the flow, depth and occlusion truth) and determinism."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from flowdepth.data.synthetic import SyntheticConfig, generate_dataset
from flowdepth.data.synthetic.render import pair_truth, render_frame, surface_points_world
from flowdepth.data.synthetic.scene import make_sequence
from flowdepth_ops import backward_warp

# Big enough that the motion (not bilinear interpolation at aliased object edges) dominates
# the identity L1: at 48x160 the ratio of the reconstruction check is ~0.3, at 96x320 ~0.17, at 128x416 ~0.1.
CONFIG = SyntheticConfig(height=96, width=320, num_sequences=2, frames_per_sequence=8, seed=3)
FRAMES = (1, 5)


@pytest.fixture(scope="module")
def rendered():
    """Sequences 0 and 1 of CONFIG: the sequence, renders of all frames, truths of FRAMES."""
    out = []
    for index in range(2):
        sequence = make_sequence(CONFIG, index)
        renders = {
            f: render_frame(sequence, f, CONFIG) for f in {*FRAMES, *(f + 1 for f in FRAMES)}
        }
        truths = {f: pair_truth(sequence, f, renders[f], CONFIG) for f in FRAMES}
        out.append((sequence, renders, truths))
    return out


def _tensor(array: np.ndarray) -> torch.Tensor:
    array = np.asarray(array, np.float64)
    return torch.from_numpy(array if array.ndim == 2 else np.moveaxis(array, -1, 0).copy())[None]


def _rigid_flow(
    depth: np.ndarray, K: np.ndarray, pose0: np.ndarray, pose1: np.ndarray
) -> np.ndarray:
    """Flow (H, W, 2) of a static scene with z-depth ``depth`` seen from T_wc pose0 then pose1."""
    H, W = depth.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(K).T
    points = rays * depth[..., None]
    relative = np.linalg.inv(pose1) @ pose0
    moved = points @ relative[:3, :3].T + relative[:3, 3]
    projected = moved @ K.T
    return projected[..., :2] / projected[..., 2:3] - np.stack([u, v], axis=-1)


def test_warping_next_frame_by_gt_flow_reconstructs_frame(rendered):
    for _, renders, truths in rendered:
        for frame, truth in truths.items():
            image0 = _tensor(renders[frame].image / 255.0)
            image1 = _tensor(renders[frame + 1].image / 255.0)
            warped = backward_warp(image1, _tensor(truth.flow))
            noc = torch.from_numpy(truth.valid_noc)
            identity = (image1 - image0).abs().mean(1)[0][noc].mean()
            reconstructed = (warped - image0).abs().mean(1)[0][noc].mean()
            assert noc.float().mean() > 0.5
            assert reconstructed <= identity / 3, (frame, float(reconstructed), float(identity))


def test_static_flow_equals_rigid_flow_from_depth_pose_and_K(rendered):
    for sequence, renders, truths in rendered:
        K = sequence.cameras[0].K
        for frame, truth in truths.items():
            render = renders[frame]
            rigid = _rigid_flow(
                render.depth, K, sequence.cameras[frame].pose, sequence.cameras[frame + 1].pose
            )
            static = (truth.object_map == 0) & ~render.sky & truth.valid_occ
            assert static.mean() > 0.3
            error = np.linalg.norm(truth.flow - rigid, axis=-1)[static]
            assert error.max() < 0.05
            assert np.abs(truth.flow[static]).max() > 2.0  # the camera really moves


def test_occluded_pixels_are_those_failing_the_depth_test(rendered):
    """Independent check on the *rendered* frame t+1: where a pixel's landing point falls
    between four pixel centres that show one face of one primitive, interpolate that face's
    inverse depth (exact on a plane); the pixel is occluded exactly when this rendered
    surface lies in front of the point's own depth at t+1."""
    for sequence, renders, truths in rendered:
        for frame, truth in truths.items():
            render, nxt = renders[frame], renders[frame + 1]
            H, W = render.depth.shape
            camera1 = sequence.cameras[frame + 1]
            points = surface_points_world(sequence, frame, render.hits, frame + 1)
            z1 = camera1.to_camera(points)[:, 2].reshape(H, W)
            v, u = np.mgrid[0:H, 0:W].astype(np.float64)
            qu, qv = u + truth.flow[..., 0], v + truth.flow[..., 1]
            inside = truth.valid_occ & (qu >= 0) & (qu <= W - 1) & (qv >= 0) & (qv <= H - 1)
            assert not np.any(truth.valid_noc & ~inside)  # out of the image => occluded

            x0 = np.clip(np.floor(qu), 0, W - 2).astype(int)
            y0 = np.clip(np.floor(qv), 0, H - 2).astype(int)
            fx, fy = qu - x0, qv - y0
            label = nxt.hits.primitive.reshape(H, W) * 4 + nxt.hits.face_axis.reshape(H, W)
            ys, xs = (y0, y0, y0 + 1, y0 + 1), (x0, x0 + 1, x0, x0 + 1)
            one_face = np.all(
                [label[y, x] == label[y0, x0] for y, x in zip(ys, xs, strict=True)], axis=0
            )
            inverse = [1.0 / nxt.depth[y, x] for y, x in zip(ys, xs, strict=True)]
            sampled = 1.0 / (
                (inverse[0] * (1 - fx) + inverse[1] * fx) * (1 - fy)
                + (inverse[2] * (1 - fx) + inverse[3] * fx) * fy
            )
            judged = inside & ~render.sky & one_face & ~nxt.sky[y0, x0]
            assert judged.sum() > 0.5 * (inside & ~render.sky).sum()
            fails = sampled < z1 * (1 - 1e-6)  # the rendered surface is in front of the point
            np.testing.assert_array_equal(truth.valid_noc[judged], ~fails[judged])
            assert (judged & fails).sum() > 0  # the frames do contain occlusions


def test_moving_objects_flow_differs_from_rigid_flow(rendered):
    seen = 0
    for sequence, renders, truths in rendered:
        K = sequence.cameras[0].K
        for frame, truth in truths.items():
            render = renders[frame]
            rigid = _rigid_flow(
                render.depth, K, sequence.cameras[frame].pose, sequence.cameras[frame + 1].pose
            )
            for obj in range(1, int(truth.object_map.max()) + 1):
                pixels = (truth.object_map == obj) & truth.valid_occ
                if pixels.sum() < 10:
                    continue
                seen += 1
                difference = np.linalg.norm(truth.flow - rigid, axis=-1)[pixels]
                assert np.median(difference) > 0.3, (obj, float(np.median(difference)))
    assert seen >= 2


def test_scene_has_depth_structure_and_texture(rendered):
    sequence, renders, _ = rendered[0]
    render = renders[FRAMES[0]]
    assert render.image.dtype == np.uint8 and render.image.shape == (96, 320, 3)
    assert render.image.std() > 20
    ground = render.depth[-1]  # bottom row: the road just in front of the car
    assert 1.5 < ground.min() < 8
    assert render.sky.any() and np.all(render.depth[render.sky] == CONFIG.sky_depth)


def _tree(folder):
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_same_seed_gives_byte_identical_files(tmp_path):
    config = SyntheticConfig(
        height=24, width=64, num_sequences=3, frames_per_sequence=4, num_test_sequences=2, seed=11
    )
    generate_dataset(tmp_path / "a", config)
    generate_dataset(tmp_path / "b", config, workers=2)
    first, second = _tree(tmp_path / "a"), _tree(tmp_path / "b")
    assert first.keys() == second.keys() and len(first) > 20
    assert all(first[name] == second[name] for name in first)
    other = dataclasses.replace(config, seed=12)
    generate_dataset(tmp_path / "c", other)
    image = Path("raw/2000_01_01/2000_01_01_drive_0001_sync/image_02/data/0000000000.png")
    assert _tree(tmp_path / "c")[image] != first[image]


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(height=4),
        dict(frames_per_sequence=2),
        dict(num_sequences=4, num_test_sequences=5),
        dict(min_speed=2.0, max_speed=1.0),
        dict(sky_depth=300.0),
        dict(date="2000-01-01"),
    ],
)
def test_config_rejects_bad_values(kwargs):
    with pytest.raises(ValueError):
        SyntheticConfig(**kwargs)


def test_generate_command_takes_every_config_field(tmp_path, capsys):
    from flowdepth.cli import main

    argv = ["generate", "--out", str(tmp_path), "--height", "16", "--width", "48"]
    argv += ["--num-sequences", "2", "--frames-per-sequence", "3", "--seed", "5"]
    assert main(argv + ["--sky-depth", "150", "--date", "2001_02_03", "--workers", "2"]) == 0
    assert "wrote 6 frames" in capsys.readouterr().out
    config = (tmp_path / "synthetic_config.json").read_text()
    assert '"seed": 5' in config and '"height": 16' in config and '"sky_depth": 150.0' in config
    assert (tmp_path / "flow/training/image_2/000001_11.png").is_file()


def test_an_interrupted_rendering_is_not_taken_for_a_finished_dataset(tmp_path, monkeypatch):
    """The config file marks a finished dataset; a rendering stopped half-way (Ctrl-C during
    ``flowdepth demo``) must leave no config file, so the next run renders again."""
    from flowdepth.data.synthetic import holds_dataset, write

    config = SyntheticConfig(height=16, width=48, num_sequences=2, frames_per_sequence=3)
    generate_dataset(tmp_path, config)
    assert holds_dataset(tmp_path, config)
    assert not holds_dataset(tmp_path, dataclasses.replace(config, seed=1))

    def stopped(job):
        raise KeyboardInterrupt

    monkeypatch.setattr(write, "_write_sequence", stopped)
    with pytest.raises(KeyboardInterrupt):
        generate_dataset(tmp_path, config)
    assert not holds_dataset(tmp_path, config)
