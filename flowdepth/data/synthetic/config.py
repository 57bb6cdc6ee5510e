"""Options of the synthetic driving-scene generator."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields


@dataclass(frozen=True)
class SyntheticConfig:
    """What :func:`flowdepth.data.synthetic.generate_dataset` renders.

    The defaults give a small dataset (12 sequences of 24 frames at 128x416, the last 2 held
    out for testing) that renders in well under a minute on a 2-core CPU. Fewer training
    sequences are cheaper to render but too few scenes to learn flow that carries over to
    the test scenes: trained on 3, the network predicted nearly zero flow on the held-out
    one. Sizes are in pixels, distances in metres, speeds in metres per frame (KITTI records
    at 10 Hz, so 1 m/frame is 36 km/h).
    """

    height: int = 128
    width: int = 416
    num_sequences: int = 12
    frames_per_sequence: int = 24
    num_test_sequences: int = 2  # the last sequences: eigen test split + KITTI-flow pairs
    seed: int = 0
    num_moving_objects: int = 3  # per sequence, independently moving boxes (cars)
    num_static_objects: int = 4  # per sequence, parked boxes
    val_every: int = 10  # every val_every-th train-sequence frame goes to the val split
    # KITTI-like normalised intrinsics: fx / W, fy / H, cx / W, cy / H (monodepth2's K)
    fx: float = 0.58
    fy: float = 1.92
    cx: float = 0.5
    cy: float = 0.5
    camera_height: float = 1.65
    min_speed: float = 0.6
    max_speed: float = 1.2
    sky_depth: float = 200.0  # depth written for sky pixels (KITTI depth PNGs hold < 256 m)
    supersample: int = 1  # colour rays per pixel along each axis (anti-aliasing)
    date: str = "2000_01_01"  # the DATE folder name of the KITTI-raw-like tree

    def __post_init__(self) -> None:
        positive = ("height", "width", "num_sequences", "frames_per_sequence", "supersample")
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"SyntheticConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.height < 8 or self.width < 8:
            raise ValueError(f"image must be at least 8x8, got {self.height}x{self.width}")
        if self.frames_per_sequence < 3:
            raise ValueError(
                f"frames_per_sequence must be >= 3 (snippets t-1, t, t+1), got "
                f"{self.frames_per_sequence}"
            )
        if not 0 <= self.num_test_sequences <= self.num_sequences:
            raise ValueError(
                f"num_test_sequences must be in 0..num_sequences, got {self.num_test_sequences}"
            )
        if self.num_moving_objects < 0 or self.num_static_objects < 0 or self.val_every < 1:
            raise ValueError("object counts must be >= 0 and val_every >= 1")
        if not 0 < self.min_speed <= self.max_speed:
            raise ValueError(
                f"need 0 < min_speed <= max_speed, got {self.min_speed}, {self.max_speed}"
            )
        if not 0 < self.sky_depth < 256:
            raise ValueError(f"sky_depth must be in (0, 256) m, got {self.sky_depth}")
        if len(self.date) != 10 or self.date[4] != "_" or self.date[7] != "_":
            raise ValueError(f"date must look like YYYY_MM_DD, got {self.date!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in fields(cls)]
