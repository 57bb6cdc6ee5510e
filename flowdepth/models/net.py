"""``FlowDepthNet``: the paper's network (Fig. 2) with every ablation variant I-VI.

Data flow of one call, top-down (shared-encoder variants II-VI):

1. The shared ResNet-18 encodes frame t and frame t+1 (one batch of 2B frames).
2. For each level (1/32, 1/16, 1/8, 1/4):
   a. depth decoder ``upconv(i, 0)`` gives Φ_depth for both frames;
   b. each running flow branch (student, and in training the EMA teacher) fuses
      Φ_en ⊕ Φ_depth (D2F), builds dual-head masks, warps frame t+1 by the coarser flow,
      correlates and estimates this level's flow (t -> t+1, and t+1 -> t when asked);
   c. F2D refines Φ_depth of frame t with the flow t -> t+1 of the branch that feeds it
      (the teacher with EMA, else the student);
   d. the depth decoder upsamples, adds the skip and predicts the disparity.
3. The last depth level (1/2 -> 1/1) and the x4 flow upsampling finish the outputs.

F2D refines frame t only (the paper's Φ̃_t): frame t+1's depth features, which D2F reads,
come from the same decoder without refinement, so ``disp_t1`` carries no F2D. This keeps
inference at one flow direction (the paper's FPS: F2D costs 7 %, not a second flow pass), and
makes every output independent of ``backward``, which only adds the t+1 -> t flow (its pairs
read frame t+1's unrefined and frame t's refined depth features).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Iterator, Sequence

import torch
from torch import nn

from .baseline import MonodepthPWCBaseline
from .config import VARIANT_FLAGS, ModelConfig
from .depth_decoder import DepthDecoder
from .ema import EMATeacher
from .encoder import ResnetEncoder, load_torchvision_resnet18
from .exchange import F2DBlock
from .flow_branch import DEPTH_CHANNELS, BranchState, FlowBranch, LevelResult
from .layers import FramePairing, check_network_frames, upsample_flow
from .outputs import FlowDepthOutput

# Depth-decoder levels (1/32, 1/16, 1/8, 1/4 of the input) decoded jointly with flow levels 0-3.
JOINT_DEPTH_LEVELS = (4, 3, 2, 1)


class FlowDepthNet(nn.Module):
    """Joint monocular depth and optical flow network, variants I-VI.

    Forward:
        image_t, image_t1: (B, 3, H, W) float in [0, 1], H and W multiples of 32.
        backward: also return the flow t+1 -> t (for the occlusion check).

    Returns:
        :class:`FlowDepthOutput` (pyramids finest first; see its docstring for the layout).

    In ``train()`` mode the student flow is returned (it is what the loss trains); with EMA
    the teacher runs alongside, without gradients, and feeds F2D. In ``eval()`` mode the
    teacher alone runs (the student is dropped, as in the paper).
    """

    @classmethod
    def from_pretrained(
        cls, path: str, config: ModelConfig | str | None = None, map_location="cpu"
    ) -> FlowDepthNet:
        """The network stored in a weights file (``.safetensors``, ``.pt``; see
        :mod:`flowdepth.models.weights`), in eval mode; ``config`` (a :class:`ModelConfig` or
        a variant name) for a plain state dict without one."""
        from .weights import load_weights

        return load_weights(path, config, map_location)

    def save_pretrained(self, path: str) -> None:
        """Write the weights and config to ``path`` (``.safetensors``, ``.pt`` or ``.pth``)."""
        from .weights import save_weights

        save_weights(self, path)

    def __init__(self, config: ModelConfig | None = None):
        super().__init__()
        self.config = config if config is not None else ModelConfig.variant("VI")
        cfg = self.config
        self.f2d: nn.ModuleList | None = None
        self.teacher: EMATeacher | None = None
        self.f2d_active = True
        if not cfg.shared_encoder:
            self.baseline = MonodepthPWCBaseline(cfg.max_displacement, cfg.cost_volume_norm)
            if cfg.pretrained_encoder_path is not None:
                load_torchvision_resnet18(self.baseline.depth_encoder, cfg.pretrained_encoder_path)
            return
        self.encoder = ResnetEncoder()
        if cfg.pretrained_encoder_path is not None:
            load_torchvision_resnet18(self.encoder, cfg.pretrained_encoder_path)
        self.depth_decoder = DepthDecoder(self.encoder.num_ch_enc)
        self.flow_branch = FlowBranch(
            cfg.fused_channels,
            use_depth=cfg.d2f,
            dual_head=cfg.dual_head,
            heads=cfg.heads,
            mask_hidden_channels=cfg.mask_hidden_channels,
            mask_activation=cfg.mask_activation,
            max_displacement=cfg.max_displacement,
            normalise_fusion_inputs=cfg.d2f_input_norm,
            normalise_cost_features=cfg.cost_volume_norm,
        )
        self.f2d = nn.ModuleList(F2DBlock(c) for c in DEPTH_CHANNELS) if cfg.f2d else None
        self.teacher = (
            EMATeacher(self.flow_branch, cfg.ema_decay, cfg.ema_window) if cfg.ema else None
        )

    # ----------------------------------------------------------------- public API
    def forward(
        self,
        image_t: torch.Tensor,
        image_t1: torch.Tensor,
        backward: bool = False,
        flow: bool = True,
    ) -> FlowDepthOutput:
        check_network_frames(image_t, image_t1)
        if not self.config.shared_encoder:
            return self.baseline(image_t, image_t1, backward=backward and flow, flow=flow)
        return self._run(
            image_t, image_t1, backward=backward and flow, with_disp_t1=True, flow=flow
        )

    def enable_f2d(self, enabled: bool) -> None:
        """Switch the F2D refinement on or off (no-op without F2D).

        The trainer switches it on for the stage that trains F2D (the paper adds F2D in
        stage 3) and off before: a stage without F2D then runs no EMA teacher (it only feeds
        F2D), and the depth stage runs no flow branch at all. Off and on agree for an
        untrained :class:`F2DBlock`, which starts as the identity.
        """
        self.f2d_active = enabled

    def predict(
        self, image_t: torch.Tensor, image_t1: torch.Tensor, fast: bool = True
    ) -> FlowDepthOutput:
        """Inference outputs only: ``disp_t`` and ``flow`` (``disp_t1`` empty, no masks).

        Call in ``eval()`` mode (ideally under ``torch.inference_mode()``) so the EMA teacher
        runs. The frame-t+1 depth decoder still runs to 1/4 because D2F reads its features.
        ``fast`` runs the flow estimators in their stacked form (:mod:`.stacked`): the same
        outputs up to float32 round-off; ``fast=False`` is the plain module-by-module path.
        """
        check_network_frames(image_t, image_t1)
        return self._predict(image_t, image_t1, fast, None)

    def predict_sequence(
        self, frames: Sequence[torch.Tensor], fast: bool = True
    ) -> list[FlowDepthOutput]:
        """``predict`` of every consecutive pair ``(frames[k], frames[k+1])``, encoding each frame once.

        Args:
            frames: T >= 2 tensors (B, 3, H, W) in [0, 1], one shape.

        Returns:
            T - 1 outputs, pair k as ``predict(frames[k], frames[k+1], fast)`` returns it (up
            to float32 round-off). The shared encoder (variants II-VI) or PWC-Net's feature
            pyramid (variant I) runs once per frame; frame t+1's features serve both its pairs.
        """
        frames = list(frames)
        if len(frames) < 2:
            raise ValueError(f"predict_sequence needs at least 2 frames, got {len(frames)}")
        for image_t, image_t1 in zip(frames[:-1], frames[1:], strict=True):
            check_network_frames(image_t, image_t1)  # all of them before any work
        return list(self.iter_predict_sequence(frames, fast))

    def iter_predict_sequence(
        self, frames: Iterable[torch.Tensor], fast: bool = True
    ) -> Iterator[FlowDepthOutput]:
        """:meth:`predict_sequence` as a generator: reads one frame ahead and holds only the
        previous frame's features, so a video of any length runs in constant memory.

        Yields one output per consecutive pair; fewer than 2 frames yield nothing.
        """
        encode = self.encoder if self.config.shared_encoder else self.baseline.pwc.pyramid
        previous_image, previous = None, None
        for image_t1 in frames:
            if previous_image is None:
                check_network_frames(image_t1, image_t1)  # the first frame on its own
                previous_image, previous = image_t1, encode(image_t1)
                continue
            check_network_frames(previous_image, image_t1)
            current = encode(image_t1)
            yield self._predict(
                previous_image, image_t1, fast, self._pair_features(previous, current)
            )
            previous_image, previous = image_t1, current

    def _pair_features(
        self, first: list[torch.Tensor], second: list[torch.Tensor]
    ) -> list[torch.Tensor]:
        """Both frames' encoder features per level as one (2B, ...) batch, as the joint decode
        reads them; for the shared encoder the finest level (1/2) keeps frame t's rows only:
        inference decodes frame t+1's depth no further than 1/4, so nothing reads the rest, and
        not copying it saves the largest concatenation of a pair (42 MB at 320x1024)."""
        pair = [torch.cat([a, b]) for a, b in zip(first[1:], second[1:], strict=True)]
        finest = first[0] if self.config.shared_encoder else torch.cat([first[0], second[0]])
        return [finest, *pair]

    def _predict(self, image_t, image_t1, fast: bool, features) -> FlowDepthOutput:
        if not self.config.shared_encoder:
            out = self.baseline(
                image_t, image_t1, backward=False, with_disp_t1=False, fast=fast, pyramid=features
            )
        else:
            out = self._run(
                image_t, image_t1, backward=False, with_disp_t1=False, fast=fast, features=features
            )
        return FlowDepthOutput(disp_t=out.disp_t, disp_t1=[], flow=out.flow)

    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        """Trainable parameters by training stage; the EMA teacher never appears.

        Keys: ``"encoder"``, ``"depth"`` (depth decoder), ``"flow"`` (the student flow
        branch: D2F fusion, mask nets, estimators, context; for variant I the whole
        PWC-Net), ``"f2d"`` (empty without F2D).
        """
        if not self.config.shared_encoder:
            base = self.baseline
            return {
                "encoder": list(base.depth_encoder.parameters()),
                "depth": list(base.depth_decoder.parameters()),
                "flow": list(base.pwc.parameters()),
                "f2d": [],
            }
        return {
            "encoder": list(self.encoder.parameters()),
            "depth": list(self.depth_decoder.parameters()),
            "flow": list(self.flow_branch.parameters()),
            "f2d": [] if self.f2d is None else list(self.f2d.parameters()),
        }

    def depth_network(self) -> nn.ModuleDict:
        """The depth encoder and depth decoder as ``{"encoder", "depth_decoder"}``, the same
        structure in every variant (variant I's separate depth net, or the shared encoder), so
        a depth stage trained in one variant's network can start another's flow stage."""
        if not self.config.shared_encoder:
            encoder, decoder = self.baseline.depth_encoder, self.baseline.depth_decoder
        else:
            encoder, decoder = self.encoder, self.depth_decoder
        return nn.ModuleDict({"encoder": encoder, "depth_decoder": decoder})

    def update_teacher(self, step: int) -> None:
        """EMA step of the teacher after optimiser step ``step`` (from 0); no-op without EMA."""
        if self.teacher is not None:
            self.teacher.update(self.flow_branch, step)

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """``nn.Module.load_state_dict`` that names this variant when keys do not match."""
        if strict:
            own = set(self.state_dict().keys())
            given = set(state_dict.keys())
            missing, unexpected = sorted(own - given), sorted(given - own)
            if missing or unexpected:
                raise RuntimeError(
                    f"checkpoint does not fit FlowDepthNet variant {self.config.name or self.config}: "
                    f"missing keys ({len(missing)}): {missing[:20]}"
                    f"{' ...' if len(missing) > 20 else ''}; "
                    f"unexpected keys ({len(unexpected)}): {unexpected[:20]}"
                    f"{' ...' if len(unexpected) > 20 else ''}"
                )
        return super().load_state_dict(state_dict, strict=strict, assign=assign)

    # ----------------------------------------------------------------- internals
    def _branches(self, flow: bool) -> tuple[FlowBranch, FlowBranch | None, list[FlowBranch]]:
        """(branch whose flow is returned, branch feeding F2D or None, branches to run)."""
        output_branch = f2d_branch = self.flow_branch
        if self.teacher is not None:
            f2d_branch = self.teacher.teacher
            if not self.training:
                output_branch = f2d_branch
        if self.f2d is None or not self.f2d_active:
            f2d_branch = None
        running = [output_branch] if flow else []
        if f2d_branch is not None and f2d_branch not in running:
            running.append(f2d_branch)
        return output_branch, f2d_branch, running

    def _run(
        self,
        image_t: torch.Tensor,
        image_t1: torch.Tensor,
        backward: bool,
        with_disp_t1: bool,
        fast: bool = False,
        features: list[torch.Tensor] | None = None,
        flow: bool = True,
    ) -> FlowDepthOutput:
        """The joint decode, coarse to fine. At each flow level (1/32 ... 1/4) the depth
        decoder's feature of that level goes to every running flow branch (D2F), F2D refines it
        with the flow of the branch that feeds F2D, and the depth decoder climbs one level; the
        last depth level (1/2 -> 1) follows. ``features``: precomputed
        ``self.encoder(torch.cat([image_t, image_t1]))``, (2B, C_l, H_l, W_l) per level; without
        ``with_disp_t1`` the finest level may hold frame t's B rows only (nothing reads the
        others)."""
        batch = image_t.shape[0]
        pairing = FramePairing(batch, bidirectional=backward)
        if features is None:
            features = self.encoder(torch.cat([image_t, image_t1]))
        output_branch, f2d_branch, running = self._branches(flow)
        states = [BranchState() for _ in running]

        x = features[-1]
        disps: list[torch.Tensor] = []
        for flow_level, depth_level in enumerate(JOINT_DEPTH_LEVELS):
            depth_feature = self.depth_decoder.level_feature(depth_level, x)
            steps = self._step_branches(
                running, states, flow_level, features[depth_level], depth_feature, pairing, fast
            )
            if f2d_branch is not None:
                fed = steps[running.index(f2d_branch)]
                depth_feature = self._refine_depth(flow_level, depth_feature, fed, batch)
            if depth_level == 1 and not with_disp_t1:
                # frame t+1's depth is needed no further than D2F's last read (1/4)
                depth_feature, features = depth_feature[:batch], [f[:batch] for f in features]
            x, disp = self.depth_decoder.level_output(depth_level, depth_feature, features)
            if disp is not None:
                disps.insert(0, disp)
        x, disp = self.depth_decoder.level_output(
            0, self.depth_decoder.level_feature(0, x), features
        )
        disps.insert(0, disp)
        output_state = states[running.index(output_branch)] if flow else None
        return self._outputs(batch, disps, output_state, backward, with_disp_t1)

    def _step_branches(
        self,
        running: list[FlowBranch],
        states: list[BranchState],
        flow_level: int,
        features: torch.Tensor,
        depth_feature: torch.Tensor,
        pairing: FramePairing,
        fast: bool,
    ) -> list[LevelResult]:
        """One flow level of every running branch (the student with gradients; in training,
        the EMA teacher feeding F2D without)."""
        steps = []
        for branch, state in zip(running, states, strict=True):
            no_grad = branch is not self.flow_branch and self.training
            with torch.no_grad() if no_grad else contextlib.nullcontext():
                steps.append(
                    branch.step(
                        flow_level,
                        features,
                        depth_feature if self.config.d2f else None,
                        pairing,
                        state,
                        stacked=fast,
                    )
                )
        return steps

    def _refine_depth(
        self, flow_level: int, depth_feature: torch.Tensor, fed: LevelResult, batch: int
    ) -> torch.Tensor:
        """F2D: frame t's depth feature (rows [0, B)) refined with the flow level ``fed``;
        pair rows [0, B) are t -> t+1 in both pairings, frame t+1's rows pass unchanged."""
        refined_t = self.f2d[flow_level](
            depth_feature[:batch], fed.first[:batch], fed.second[:batch], fed.flow[:batch]
        )
        return torch.cat([refined_t, depth_feature[batch:]])

    def _outputs(
        self,
        batch: int,
        disps: list[torch.Tensor],
        state: BranchState | None,
        backward: bool,
        with_disp_t1: bool,
    ) -> FlowDepthOutput:
        """Split the pair rows [0, B) / [B, 2B) into frame t's and frame t+1's outputs; the
        flows finest first, the full-resolution one upsampled x4 from 1/4."""
        flows: list[torch.Tensor] = []
        masks = None
        if state is not None:
            flows = state.flows[::-1]
            flows.insert(0, upsample_flow(flows[0], 4))
            masks = state.mask_pyramid[::-1] if self.config.dual_head else None
        return FlowDepthOutput(
            disp_t=[d[:batch] for d in disps],
            disp_t1=[d[batch:] for d in disps] if with_disp_t1 else [],
            flow=[f[:batch] for f in flows],
            flow_backward=[f[batch:] for f in flows] if backward else None,
            masks_t=None if masks is None else [m[:batch] for m in masks],
            masks_t1=None if masks is None else [m[batch:] for m in masks],
        )


def count_parameters(model: nn.Module) -> int:
    """Trainable parameters as the paper counts them: no pose net, no EMA teacher copy.

    For a :class:`FlowDepthNet` this is the size of :meth:`FlowDepthNet.parameter_groups`;
    for any other module, its parameters that require gradients.
    """
    if isinstance(model, FlowDepthNet):
        unique = {id(p): p for group in model.parameter_groups().values() for p in group}
        return sum(p.numel() for p in unique.values())
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


__all__ = ["VARIANT_FLAGS", "FlowDepthNet", "FlowDepthOutput", "ModelConfig", "count_parameters"]
