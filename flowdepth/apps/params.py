"""``flowdepth params``: parameter counts of variants I-VI beside the paper's Table I."""

from __future__ import annotations


def format_parameter_table(rows: list[dict]) -> str:
    """Markdown table of ``parameter_table()`` rows (variant, ours, paper, diff %)."""
    lines = ["| variant | ours (M) | paper (M) | diff |", "|---|---:|---:|---:|"]
    for row in rows:
        lines.append(
            f"| {row['variant']} | {row['ours'] / 1e6:.2f} | {row['paper'] / 1e6:.2f} | "
            f"{row['diff_percent']:+.1f} % |"
        )
    return "\n".join(lines)


def print_parameter_table() -> None:
    from ..models.params import parameter_table

    print("Parameters without the pose network and the EMA teacher copy:")
    print(format_parameter_table(parameter_table()))
