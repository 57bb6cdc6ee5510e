"""The ablation bubble chart (paper Fig. 1 style): flow error vs depth error, bubble area ~ parameters.

matplotlib is an optional dependency (``pip install flowdepth[viz]``); it is imported only when a
chart is drawn, with the non-interactive Agg backend.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

VIZ_EXTRA_HINT = "the ablation chart needs matplotlib: pip install flowdepth[viz]"
AXIS_LABELS = {
    "epe": "EPE (px)",
    "epe_noc": "EPE-noc (px)",
    "fl_all": "Fl-all (%)",
    "abs_rel": "abs rel",
    "sq_rel": "sq rel",
    "rmse": "rmse (m)",
    "rmse_log": "rmse log",
}


def _import_pyplot() -> Any:
    try:
        import matplotlib
    except ImportError as err:
        raise ImportError(VIZ_EXTRA_HINT) from err
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def bubble_chart(
    rows: Sequence[Mapping[str, Any]],
    path: str | Path,
    *,
    x: str = "epe_noc",
    y: str = "abs_rel",
    size: str = "params",
    label: str = "model",
    title: str = "Ablation: flow vs depth error (bubble area ~ parameters)",
    dpi: int = 120,
) -> Path:
    """Draw one bubble per row at (``row[x]``, ``row[y]``) with area proportional to ``row[size]``.

    Lower-left is better on both axes. Rows missing ``x`` or ``y`` are skipped.

    Args:
        rows: Table I rows (see ``flowdepth.evaluate.report``): ``epe_noc``, ``abs_rel``, ``params``.
        path: output PNG (parent folders created).

    Returns:
        the path written.

    Raises:
        ImportError: matplotlib is not installed (the message says how to install it).
        ValueError: no row has both coordinates.
    """
    points = [r for r in rows if r.get(x) is not None and r.get(y) is not None]
    if not points:
        raise ValueError(f"no row has both {x!r} and {y!r}; nothing to plot")
    plt = _import_pyplot()

    sizes = [float(r.get(size) or 0.0) for r in points]
    largest = max(sizes) or 1.0
    areas = [
        80.0 + 1400.0 * (s / largest) ** 2 for s in sizes
    ]  # relative size differences are small
    fig, ax = plt.subplots(figsize=(6.4, 4.8))
    xs = [float(r[x]) for r in points]
    ys = [float(r[y]) for r in points]
    colours = plt.cm.viridis([i / max(len(points) - 1, 1) for i in range(len(points))])
    ax.scatter(xs, ys, s=areas, c=colours, alpha=0.6, edgecolors="black", linewidths=0.8)
    for r, px, py, s in zip(points, xs, ys, sizes, strict=True):
        text = str(r.get(label, ""))
        if s:
            text += f" ({s / 1e6:.2f}M)"
        ax.annotate(text, (px, py), textcoords="offset points", xytext=(8, 8), fontsize=9)
    ax.set_xlabel(AXIS_LABELS.get(x, x) + "  (lower is better)")
    ax.set_ylabel(AXIS_LABELS.get(y, y) + "  (lower is better)")
    ax.set_title(title, fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.margins(0.2)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
