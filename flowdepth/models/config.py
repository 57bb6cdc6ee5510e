"""``ModelConfig``: the switches of paper Table I (variants I-VI) and the sizes the paper leaves open."""

from __future__ import annotations

from dataclasses import dataclass

MASK_ACTIVATIONS = ("sigmoid", "softmax")  # per head (paper Eq. 2), or over the K heads

VARIANT_FLAGS = {
    #       shared, d2f,   f2d,   ema,   dual_head
    "I": (False, False, False, False, False),
    "II": (True, True, False, False, False),
    "III": (True, True, True, False, False),
    "IV": (True, True, True, True, False),
    "V": (True, True, False, False, True),
    "VI": (True, True, True, True, True),
}


@dataclass(frozen=True)
class ModelConfig:
    """Architecture switches (paper Table I) and the sizes the paper leaves open.

    Attributes:
        shared_encoder: one ResNet-18 for depth and flow; ``False`` is the separate
            monodepth2 + PWC-Net baseline (variant I), which takes no other flag.
        d2f: the flow branch's 1x1 fusion also reads depth-decoder features.
        f2d: flow-to-depth refinement of the depth features at the 4 flow levels.
        ema: mean-teacher copy of the flow branch; it feeds F2D and runs at inference.
        dual_head: K-head masks and Ψ = M ⊗ Φ in the cost volume.
        ema_decay: upper bound of the EMA coefficient.
        ema_window: the teacher averages this fraction of the steps so far (see ``ema.py``).
        pretrained_encoder_path: local torchvision ResNet-18 state dict, or ``None`` (random).
        fused_channels: D2F output channels at 1/32, 1/16, 1/8, 1/4 (open in the paper;
            chosen to bring the parameter counts close to Table I).
        mask_hidden_channels: first conv width of each mask net (open in the paper).
        mask_activation: ``"sigmoid"`` per head (paper Eq. 2) or ``"softmax"`` over the K
            heads (a documented deviation that keeps the masks from collapsing together).
        heads: K of the dual-head mechanism.
        max_displacement: cost-volume range.
        min_depth, max_depth: the depth range the sigmoid disparity maps to (monodepth2's
            ``disp_to_depth``); losses and evaluation read them from here.
        d2f_input_norm: D2F divides the encoder and depth features by their per-sample RMS
            before the 1x1 fusion (a documented deviation: without it the depth features,
            which grow as stage 1 trains the decoder, blow up the untrained flow branch).
        cost_volume_norm: every cost volume (variant I's too) correlates features scaled to
            unit RMS at each pixel (:func:`flowdepth.models.exchange.pixel_normalise`), so a
            perfect match scores 1 whatever the features' scale (a documented deviation:
            without it the flow branch learns flow from the first frame alone at CPU budgets).
    """

    shared_encoder: bool = True
    d2f: bool = True
    f2d: bool = True
    ema: bool = True
    dual_head: bool = True
    ema_decay: float = 0.999
    ema_window: float = 0.1
    pretrained_encoder_path: str | None = None
    fused_channels: tuple[int, ...] = (32, 24, 16, 16)
    mask_hidden_channels: int = 16
    mask_activation: str = "softmax"
    heads: int = 2
    max_displacement: int = 4
    min_depth: float = 0.1
    max_depth: float = 100.0
    d2f_input_norm: bool = True
    cost_volume_norm: bool = True

    @classmethod
    def variant(cls, name: str, **overrides) -> ModelConfig:
        """The configuration of ablation variant ``name`` ("I" .. "VI"), with field overrides."""
        key = name.strip().upper()
        if key not in VARIANT_FLAGS:
            raise ValueError(f"unknown variant {name!r}; expected one of {list(VARIANT_FLAGS)}")
        shared, d2f, f2d, ema, dual_head = VARIANT_FLAGS[key]
        return cls(
            shared_encoder=shared, d2f=d2f, f2d=f2d, ema=ema, dual_head=dual_head, **overrides
        )

    def __post_init__(self):
        # configs read from JSON/YAML carry lists; keep the dataclass hashable and comparable
        object.__setattr__(self, "fused_channels", tuple(self.fused_channels))
        if not self.shared_encoder and (self.d2f or self.f2d or self.ema or self.dual_head):
            raise ValueError(
                "shared_encoder=False is the separate baseline (variant I); it has no "
                "d2f/f2d/ema/dual_head"
            )
        if len(self.fused_channels) != 4 or min(self.fused_channels) < 1:
            raise ValueError(f"fused_channels needs 4 positive values, got {self.fused_channels}")
        if not 0 < self.min_depth < self.max_depth:
            raise ValueError(
                f"need 0 < min_depth < max_depth, got {self.min_depth}, {self.max_depth}"
            )
        if self.mask_activation not in MASK_ACTIVATIONS:
            raise ValueError(
                f"mask_activation must be one of {MASK_ACTIVATIONS}, got {self.mask_activation!r}"
            )
        if self.heads < 1 or self.mask_hidden_channels < 1 or self.max_displacement < 0:
            raise ValueError("heads, mask_hidden_channels must be >= 1, max_displacement >= 0")

    @property
    def name(self) -> str | None:
        """The Table I variant these flags match (sizes aside), or ``None``."""
        flags = (self.shared_encoder, self.d2f, self.f2d, self.ema, self.dual_head)
        return next((k for k, v in VARIANT_FLAGS.items() if v == flags), None)
