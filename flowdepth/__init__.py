"""flowdepth: joint self-supervised monocular depth and optical flow estimation."""

__version__ = "0.1.0"
