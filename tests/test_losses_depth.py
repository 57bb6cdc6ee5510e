"""monodepth2 depth loss on a rendered toy scene: a textured fronto-parallel plane seen by a
camera translating sideways, so that every term has an exact expected behaviour."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from flowdepth.geometry import disp_to_depth
from flowdepth.losses import depth_loss, edge_aware_smoothness

HEIGHT, WIDTH = 16, 24
FX, FY, CX, CY = 40.0, 40.0, 11.5, 7.5
PLANE_DEPTH = 8.0
BASELINE = 0.4  # FX * BASELINE / PLANE_DEPTH = 2 pixels of motion between frames
MIN_DEPTH, MAX_DEPTH = 0.1, 100.0


def texture(shift: float) -> torch.Tensor:
    """(1, 3, H, W) smooth colour pattern, shifted right by ``shift`` pixels."""
    ys, xs = torch.meshgrid(
        torch.arange(HEIGHT, dtype=torch.float64),
        torch.arange(WIDTH, dtype=torch.float64) - shift,
        indexing="ij",
    )
    channels = [
        0.5 + 0.25 * torch.sin(0.9 * xs + 0.4 * ys + phase) + 0.15 * torch.cos(0.5 * ys - 0.6 * xs)
        for phase in (0.0, 1.3, 2.6)
    ]
    return torch.stack(channels).unsqueeze(0)


def camera() -> tuple[torch.Tensor, torch.Tensor]:
    K = torch.eye(4, dtype=torch.float64)
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = FX, FY, CX, CY
    return K.unsqueeze(0), torch.linalg.inv(K).unsqueeze(0)


def pose(tx: float) -> torch.Tensor:
    T = torch.eye(4, dtype=torch.float64).unsqueeze(0)
    T[:, 0, 3] = tx
    return T


def scene():
    """Frame t, sources [t-1, t+1] and the true poses T_t->source."""
    shift = FX * BASELINE / PLANE_DEPTH
    # The source camera sits at -tx in frame t's coordinates when T translates by +tx, so
    # the plane point at pixel x appears at x + FX * tx / Z there: the source is f(x - shift).
    sources = [texture(-shift), texture(shift)]
    return texture(0.0), sources, [pose(-BASELINE), pose(BASELINE)]


def disparity_for(depth: float, height: int = HEIGHT, width: int = WIDTH) -> torch.Tensor:
    """(1, 1, h, w) sigmoid disparity that disp_to_depth maps to a constant ``depth``."""
    min_disp, max_disp = 1 / MAX_DEPTH, 1 / MIN_DEPTH
    value = (1 / depth - min_disp) / (max_disp - min_disp)
    return torch.full((1, 1, height, width), value, dtype=torch.float64)


def pyramid(depth: float) -> list[torch.Tensor]:
    return [disparity_for(depth, HEIGHT >> s, WIDTH >> s) for s in range(4)]


def seeded(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def test_helpers_build_the_intended_disparity():
    _, depth = disp_to_depth(disparity_for(PLANE_DEPTH), MIN_DEPTH, MAX_DEPTH)
    torch.testing.assert_close(depth, torch.full_like(depth, PLANE_DEPTH))


@pytest.mark.parametrize("automask", [True, False])
def test_true_depth_and_pose_beat_wrong_depth(automask):
    color, sources, poses = scene()
    K, inv_K = camera()

    def loss_at(depth):
        loss, _ = depth_loss(
            color, sources, pyramid(depth), K, inv_K, poses, automask=automask, generator=seeded()
        )
        return loss.item()

    true_loss = loss_at(PLANE_DEPTH)
    # Exact: the columns one source loses past its border, the other source still sees,
    # and the per-pixel minimum over sources picks that one.
    assert true_loss < 1e-6
    for wrong in (0.5 * PLANE_DEPTH, 0.75 * PLANE_DEPTH, 1.5 * PLANE_DEPTH, 3 * PLANE_DEPTH):
        assert loss_at(wrong) > true_loss + 0.02, wrong


def test_wrong_pose_loses_to_true_pose():
    color, sources, poses = scene()
    K, inv_K = camera()
    right, _ = depth_loss(color, sources, pyramid(PLANE_DEPTH), K, inv_K, poses, generator=seeded())
    swapped, _ = depth_loss(
        color, sources, pyramid(PLANE_DEPTH), K, inv_K, poses[::-1], generator=seeded()
    )
    assert swapped > right + 0.02


def test_terms_add_up_and_smoothness_uses_the_scales_own_resolution():
    color, sources, poses = scene()
    K, inv_K = camera()
    torch.manual_seed(3)
    disps = [torch.rand(1, 1, HEIGHT >> s, WIDTH >> s, dtype=torch.float64) for s in range(4)]
    loss, terms = depth_loss(color, sources, disps, K, inv_K, poses, generator=seeded())
    assert loss.dim() == 0
    torch.testing.assert_close(loss, terms["reprojection"] + terms["smoothness"])
    torch.testing.assert_close(
        loss, sum(terms[f"scale{s}"] for s in range(4)) / 4, rtol=1e-12, atol=1e-12
    )
    expected_smoothness = (
        sum(
            1e-3
            / 2**s
            * edge_aware_smoothness(
                disps[s], F.interpolate(color, disps[s].shape[-2:], mode="area")
            )
            for s in range(4)
        )
        / 4
    )
    torch.testing.assert_close(terms["smoothness"], expected_smoothness)
    assert 0 <= terms["automask_fraction"] <= 1
    assert not any(t.requires_grad for t in terms.values())


def test_automask_hides_a_camera_that_did_not_move():
    # The frames are identical (static camera) but the pose claims motion: without
    # auto-masking every pixel is penalised, with it the identity reprojection wins.
    color, _, poses = scene()
    K, inv_K = camera()
    sources = [color.clone(), color.clone()]
    disps = pyramid(PLANE_DEPTH)
    _, unmasked = depth_loss(color, sources, disps, K, inv_K, poses, automask=False)
    _, masked = depth_loss(color, sources, disps, K, inv_K, poses, generator=seeded())
    assert unmasked["reprojection"] > 0.05
    assert abs(masked["reprojection"].item()) < 1e-4  # only the 1e-5 tie-break noise is left
    assert masked["automask_fraction"].item() > 0.99
    assert unmasked["automask_fraction"].item() == 0


def test_tie_break_noise_is_reproducible_with_a_generator():
    color, sources, poses = scene()
    K, inv_K = camera()
    disps = pyramid(1.5 * PLANE_DEPTH)
    first, _ = depth_loss(color, sources, disps, K, inv_K, poses, generator=seeded(7))
    again, _ = depth_loss(color, sources, disps, K, inv_K, poses, generator=seeded(7))
    other, _ = depth_loss(color, sources, disps, K, inv_K, poses, generator=seeded(8))
    assert torch.equal(first, again)
    assert abs(first.item() - other.item()) < 1e-4


def test_gradient_step_on_depth_lowers_the_loss_and_moves_towards_the_truth():
    color, sources, poses = scene()
    K, inv_K = camera()
    logit = torch.logit(disparity_for(1.4 * PLANE_DEPTH)).requires_grad_()
    loss, _ = depth_loss(
        color, sources, [torch.sigmoid(logit)], K, inv_K, poses, generator=seeded()
    )
    loss.backward()
    with torch.no_grad():
        stepped = logit - 0.05 * logit.grad / logit.grad.abs().mean()
    new_loss, _ = depth_loss(
        color, sources, [torch.sigmoid(stepped)], K, inv_K, poses, generator=seeded()
    )
    assert new_loss < loss
    _, new_depth = disp_to_depth(torch.sigmoid(stepped), MIN_DEPTH, MAX_DEPTH)
    assert new_depth.mean() < 1.4 * PLANE_DEPTH


def test_gradient_step_on_pose_lowers_the_loss():
    color, sources, poses = scene()
    K, inv_K = camera()
    tx = torch.tensor(0.6 * BASELINE, dtype=torch.float64, requires_grad=True)

    def loss_for(offset):
        T = torch.eye(4, dtype=torch.float64).unsqueeze(0).repeat(1, 1, 1)
        T = T + F.pad(offset.view(1, 1, 1), (3, 0, 0, 3))  # puts offset at T[0, 0, 3]
        loss, _ = depth_loss(
            color, [sources[1]], pyramid(PLANE_DEPTH), K, inv_K, [T], generator=seeded()
        )
        return loss

    loss = loss_for(tx)
    loss.backward()
    with torch.no_grad():
        stepped = tx - 0.02 * tx.grad.sign()
        assert tx.grad < 0  # the translation should grow towards BASELINE
    assert loss_for(stepped) < loss


def test_argument_errors_are_explicit():
    color, sources, poses = scene()
    K, inv_K = camera()
    with pytest.raises(ValueError, match="sources and poses"):
        depth_loss(color, sources, pyramid(PLANE_DEPTH), K, inv_K, poses[:1])
    with pytest.raises(ValueError, match="disps"):
        depth_loss(color, sources, [], K, inv_K, poses)
    with pytest.raises(ValueError, match=r"sources\[1\]"):
        depth_loss(color, [sources[0], sources[1][..., :-1]], pyramid(PLANE_DEPTH), K, inv_K, poses)
