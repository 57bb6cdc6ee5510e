"""Visualisation: flow colour wheel, colormaps, mask overlays, error maps, panels, ablation chart."""

from .charts import bubble_chart
from .colormaps import colorize, colorize_signed, get_lut
from .flow_color import flow_legend, flow_to_color, make_colorwheel
from .panels import error_map, make_panel, mask_overlay, prediction_panel, save_png, to_uint8_image

__all__ = [
    "bubble_chart",
    "colorize",
    "colorize_signed",
    "error_map",
    "flow_legend",
    "flow_to_color",
    "get_lut",
    "make_colorwheel",
    "make_panel",
    "mask_overlay",
    "prediction_panel",
    "save_png",
    "to_uint8_image",
]
