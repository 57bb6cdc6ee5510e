"""View-synthesis geometry: back-projection, projection, rigid flow, warping by depth + pose."""

from __future__ import annotations

import pytest
import torch

from flowdepth.geometry import (
    backproject_depth,
    disp_to_depth,
    pixel_grid,
    project_points,
    rigid_flow,
    synthesize_view,
)

FX, FY, CX, CY = 50.0, 40.0, 11.5, 7.5


def intrinsics(batch: int = 2, dtype=torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    K = torch.eye(4, dtype=dtype)
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = FX, FY, CX, CY
    K = K.expand(batch, 4, 4).clone()
    return K, torch.linalg.inv(K)


def translation(tx: float, ty: float = 0.0, tz: float = 0.0, batch: int = 2, dtype=torch.float64):
    T = torch.eye(4, dtype=dtype).expand(batch, 4, 4).clone()
    T[:, 0, 3], T[:, 1, 3], T[:, 2, 3] = tx, ty, tz
    return T


def test_disp_to_depth_maps_the_sigmoid_range_onto_the_depth_range():
    disp = torch.tensor([0.0, 1.0, 0.5], dtype=torch.float64).view(1, 1, 1, 3)
    scaled, depth = disp_to_depth(disp, min_depth=0.1, max_depth=100.0)
    assert depth[0, 0, 0, 0].item() == pytest.approx(100.0)
    assert depth[0, 0, 0, 1].item() == pytest.approx(0.1)
    assert scaled[0, 0, 0, 2].item() == pytest.approx(0.01 + 0.5 * (10.0 - 0.01))
    torch.testing.assert_close(scaled * depth, torch.ones_like(depth))


def test_backprojection_inverts_the_pinhole_model():
    K, inv_K = intrinsics()
    depth = torch.rand(2, 1, 6, 9, dtype=torch.float64) * 10 + 1
    points = backproject_depth(depth, inv_K)
    assert points.shape == (2, 4, 6, 9)
    torch.testing.assert_close(points[:, 2:3], depth)
    torch.testing.assert_close(points[:, 3], torch.ones(2, 6, 9, dtype=torch.float64))
    grid = pixel_grid(6, 9, dtype=torch.float64)
    torch.testing.assert_close(points[:, 0:1], (grid[:, 0:1] - CX) * depth / FX)
    torch.testing.assert_close(points[:, 1:2], (grid[:, 1:2] - CY) * depth / FY)
    identity = translation(0.0)
    torch.testing.assert_close(
        project_points(points, K, identity), grid.expand(2, 2, 6, 9), atol=1e-5, rtol=0
    )


def test_rigid_flow_of_identity_pose_is_zero():
    K, inv_K = intrinsics()
    depth = torch.rand(2, 1, 5, 7, dtype=torch.float64) * 20 + 0.5
    flow = rigid_flow(depth, translation(0.0), K, inv_K)
    assert flow.shape == (2, 2, 5, 7)
    # Not exactly 0: monodepth2's 1e-7 guard in the division shifts pixels by ~1e-7 * x / Z.
    assert flow.abs().max().item() < 1e-5


def test_rigid_flow_of_x_translation_with_constant_depth_is_fx_tx_over_z():
    K, inv_K = intrinsics()
    depth_value, tx = 4.0, 0.3
    depth = torch.full((2, 1, 5, 7), depth_value, dtype=torch.float64)
    flow = rigid_flow(depth, translation(tx), K, inv_K)
    expected_u = torch.full((2, 5, 7), FX * tx / depth_value, dtype=torch.float64)
    torch.testing.assert_close(flow[:, 0], expected_u, atol=1e-5, rtol=0)
    assert flow[:, 1].abs().max().item() < 1e-5


def test_rigid_flow_of_forward_motion_expands_from_the_principal_point():
    K, inv_K = intrinsics(batch=1)
    depth = torch.full((1, 1, 16, 24), 10.0, dtype=torch.float64)
    # Camera moves forward by 1: points come closer, z_src = z - 1 (T is t -> source).
    flow = rigid_flow(depth, translation(0.0, tz=-1.0, batch=1), K, inv_K)
    grid = pixel_grid(16, 24, dtype=torch.float64)
    centred = grid - torch.tensor([CX, CY], dtype=torch.float64).view(1, 2, 1, 1)
    torch.testing.assert_close(flow, centred * (10.0 / 9.0 - 1.0), atol=1e-5, rtol=0)


def test_synthesize_view_reconstructs_a_shifted_source():
    K, inv_K = intrinsics()
    depth_value, tx = 5.0, 0.2  # fx * tx / Z = 2 pixels
    depth = torch.full((2, 1, 6, 10), depth_value, dtype=torch.float64)
    target = torch.rand(2, 3, 6, 10, dtype=torch.float64)
    source = torch.zeros_like(target)
    source[..., 2:] = target[..., :-2]  # the point at x in frame t is at x + 2 in the source
    reconstruction = synthesize_view(source, depth, translation(tx), K, inv_K)
    close = {"atol": 1e-5, "rtol": 0}  # the 1e-7 projection guard moves samples by ~1e-7 px
    torch.testing.assert_close(reconstruction[..., :-2], target[..., :-2], **close)
    # Border padding: samples past the right edge repeat the last column of the source.
    torch.testing.assert_close(
        reconstruction[..., -2:], source[..., -1:].expand(2, 3, 6, 2), **close
    )


def test_gradients_reach_depth_and_pose():
    K, inv_K = intrinsics()
    depth = (torch.rand(2, 1, 6, 8, dtype=torch.float64) + 2).requires_grad_()
    T = translation(0.1).requires_grad_()
    source = torch.rand(2, 3, 6, 8, dtype=torch.float64)
    synthesize_view(source, depth, T, K, inv_K).sum().backward()
    assert depth.grad is not None and depth.grad.abs().sum() > 0
    assert T.grad is not None and T.grad[:, :3, 3].abs().sum() > 0


def test_shape_errors_name_the_argument():
    K, inv_K = intrinsics()
    with pytest.raises(ValueError, match="depth"):
        backproject_depth(torch.ones(2, 2, 4, 4, dtype=torch.float64), inv_K)
    with pytest.raises(ValueError, match="inv_K"):
        backproject_depth(torch.ones(2, 1, 4, 4, dtype=torch.float64), inv_K[:, :3, :3])
    with pytest.raises(ValueError, match="T"):
        rigid_flow(
            torch.ones(2, 1, 4, 4, dtype=torch.float64), torch.eye(4).expand(3, 4, 4), K, inv_K
        )
