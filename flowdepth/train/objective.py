"""The training objective: one batch -> network + pose -> weighted depth and flow losses.

Wrapping network, pose net and losses in one ``nn.Module`` lets DistributedDataParallel see
a single forward per step (its gradient hooks then cover the pose net too).

Frames follow monodepth2: the networks see the colour-jittered ``color_aug`` frames, the
losses compare the un-jittered ``color`` frames. Poses: for a source frame before t the pose
net reads ``(I_s, I_t)`` and the transform is inverted; for a later frame it reads
``(I_t, I_s)`` as is, giving ``T_t->s`` in both cases.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from flowdepth.losses import depth_loss, supervised_flow_loss, unsupervised_flow_loss
from flowdepth.models.pose import transformation_from_parameters
from flowdepth_ops import backward_warp

from .config import LossConfig
from .matching_pairs import known_flow_pair
from .precision import as_float32, network_autocast


class TrainingObjective(nn.Module):
    """``forward(batch) -> (loss, terms)`` for one training step.

    Args:
        model: the depth + flow network (``FlowDepthNet`` or the variant-I baseline).
        pose_net: ``PoseNet``; ``pose_net(I_a, I_b) -> (axisangle, translation)``.
        losses: loss weights and switches.
        frame_offsets: the dataset's frame order, e.g. ``(0, -1, 1)``.
        precision: ``"float32"`` or ``"bfloat16"`` (the networks under autocast, their outputs
            cast to float32 before every loss; see :mod:`flowdepth.train.precision`).
    """

    def __init__(
        self,
        model: nn.Module,
        pose_net: nn.Module,
        losses: LossConfig,
        frame_offsets: Sequence[int],
        precision: str = "float32",
    ) -> None:
        super().__init__()
        self.model = model
        self.pose_net = pose_net
        self.losses = losses
        self.frame_offsets = tuple(frame_offsets)
        self.precision = precision

    def _network(self, network: nn.Module, *args, **kwargs):
        """``network(*args, **kwargs)`` in the run's precision, its outputs in float32."""
        with network_autocast(self.precision, args[0].device):
            return as_float32(network(*args, **kwargs))

    def _frame(self, frames: torch.Tensor, offset: int) -> torch.Tensor:
        return frames[:, self.frame_offsets.index(offset)]

    def _poses(self, frames_aug: torch.Tensor) -> list[torch.Tensor]:
        image_t = self._frame(frames_aug, 0)
        poses = []
        for offset in self.frame_offsets:
            if offset == 0:
                continue
            source = self._frame(frames_aug, offset)
            if offset < 0:
                axisangle, translation = self._network(self.pose_net, source, image_t)
            else:
                axisangle, translation = self._network(self.pose_net, image_t, source)
            poses.append(
                transformation_from_parameters(
                    axisangle[:, 0], translation[:, 0], invert=offset < 0
                )
            )
        return poses

    def forward(
        self,
        batch: dict[str, torch.Tensor],
        *,
        flow_loss: bool,
        occlusion: bool = True,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Total loss and its detached terms.

        Args:
            batch: ``"color"`` and ``"color_aug"`` (B, T, 3, H, W) in [0, 1] ordered as
                ``frame_offsets``; ``"K"``, ``"inv_K"`` (B, 4, 4) in pixels of (H, W);
                optionally ``"flow_gt"`` (B, 2, H, W) and ``"flow_valid"`` (B, 1, H, W).
            flow_loss: add the flow loss (stages ``flow`` and ``f2d``).
            occlusion: mask the unsupervised flow loss with the forward-backward check;
                off, every pixel counts in both directions (the warm-up of
                ``LossConfig.flow_occlusion_after``).
            generator: RNG of the depth loss's tie-break noise.

        Returns:
            ``(loss, terms)``: scalar loss; ``terms`` maps ``"loss"``, ``"depth"``,
            ``"depth/<term>"`` and (with ``flow_loss``) ``"flow"``, ``"flow/<term>"`` to
            detached scalars.
        """
        color, color_aug = batch["color"], batch["color_aug"]
        image_t, image_t1 = self._frame(color_aug, 0), self._frame(color_aug, 1)
        shift = self._pair_shift(image_t1) if flow_loss else None
        if shift is not None:
            image_t1 = shift_frame(image_t1, shift)
        output = self._network(self.model, image_t, image_t1, backward=flow_loss, flow=flow_loss)

        sources = [self._frame(color, o) for o in self.frame_offsets if o != 0]
        depth, depth_terms = depth_loss(
            self._frame(color, 0),
            sources,
            output.disp_t,
            batch["K"],
            batch["inv_K"],
            self._poses(color_aug),
            min_depth=self.model.config.min_depth,
            max_depth=self.model.config.max_depth,
            smoothness_weight=self.losses.depth_smoothness,
            automask=self.losses.automask,
            generator=generator,
        )
        loss = self.losses.depth_weight * depth
        terms = {"depth": depth.detach(), **{f"depth/{k}": v for k, v in depth_terms.items()}}
        if flow_loss:
            flow, flow_terms = self._flow_loss(batch, output, occlusion, shift)
            loss = loss + self.losses.flow_weight * flow
            terms["flow"] = flow.detach()
            terms.update({f"flow/{k}": v for k, v in flow_terms.items()})
            if self.losses.flow_matching_weight > 0:
                matching = self._matching_loss(image_t)
                loss = loss + self.losses.flow_matching_weight * matching
                terms["flow/matching_epe"] = matching.detach()
        terms["loss"] = loss.detach()
        return loss, terms

    def _pair_shift(self, frames: torch.Tensor) -> torch.Tensor | None:
        """(B, 2, 1, 1) whole-pixel shifts of frame t+1 (``LossConfig.flow_pair_shift``), or None;
        drawn from torch's global generator, so the depth loss's ``generator`` is untouched."""
        limit = self.losses.flow_pair_shift
        if limit == 0:
            return None
        shape = (frames.shape[0], 2, 1, 1)
        shift = torch.randint(-limit, limit + 1, shape)
        return shift.to(device=frames.device, dtype=frames.dtype)

    def _matching_loss(self, image_t: torch.Tensor) -> torch.Tensor:
        """Supervised multi-scale EPE on ``(J, image_t)`` pairs of known random flow
        (:func:`~flowdepth.train.matching_pairs.known_flow_pair`)."""
        first, flow, valid = known_flow_pair(image_t, self.losses.flow_matching_motion)
        output = self._network(self.model, first, image_t, flow=True)
        loss, _ = supervised_flow_loss(output.flow, flow, valid)
        return loss

    def _flow_loss(
        self,
        batch: dict[str, torch.Tensor],
        output,
        occlusion: bool,
        shift: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict]:
        mode = self.losses.flow_supervision
        has_gt = "flow_gt" in batch
        if mode == "supervised" and not has_gt:
            raise ValueError(
                "loss.flow_supervision='supervised' needs batches with 'flow_gt'; this "
                "dataset has none (use 'unsupervised' or 'auto')"
            )
        if mode == "supervised" or (mode == "auto" and has_gt):
            flow_gt = batch["flow_gt"] if shift is None else batch["flow_gt"] + shift
            return supervised_flow_loss(output.flow, flow_gt, batch.get("flow_valid"))
        image_t, image_t1 = self._frame(batch["color"], 0), self._frame(batch["color"], 1)
        if shift is not None:
            image_t1 = shift_frame(image_t1, shift)
        options = {
            "smooth_weight": self.losses.flow_smoothness,
            "census": self.losses.flow_census,
            "photometric_upsample": self.losses.flow_photometric_upsample,
        }
        # flow[0] is flow[1] (the finest estimate) bilinearly upsampled x4: with upsampled
        # photometric levels, flow[1] would repeat flow[0]'s term, so it is left out.
        flows, flows_backward = output.flow, output.flow_backward
        if self.losses.flow_photometric_upsample > 1:
            flows, flows_backward = flows[:1] + flows[2:], flows_backward[:1] + flows_backward[2:]
        if occlusion:
            return unsupervised_flow_loss(image_t, image_t1, flows, flows_backward, **options)
        # Both directions without the mask: a fresh network's forward and backward flows
        # disagree everywhere, so the check would mask every pixel and leave only smoothness.
        forward, forward_terms = unsupervised_flow_loss(image_t, image_t1, flows, **options)
        backward, backward_terms = unsupervised_flow_loss(
            image_t1, image_t, flows_backward, **options
        )
        terms = {k: (forward_terms[k] + backward_terms[k]) / 2 for k in forward_terms}
        return (forward + backward) / 2, terms


def shift_frame(frame: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """``frame (B, C, H, W)`` translated by ``shift (B, 2, 1, 1)`` whole pixels (u along W, v
    along H; border padding), so that ``out(p + shift) = frame(p)``: the flow from any first
    frame to ``out`` is the flow to ``frame`` plus ``shift``."""
    flow = (-shift).expand(-1, -1, *frame.shape[-2:]).contiguous()
    return backward_warp(frame, flow, "border")
