"""``flowdepth params``: parameter counts of variants I-VI beside the paper's Table I."""

from __future__ import annotations


def format_parameter_table(rows: list[dict]) -> str:
    """Markdown table of ``parameter_table()`` rows (variant, ours and paper in M, diff %)."""
    lines = ["| variant | ours (M) | paper (M) | diff |", "|---|---:|---:|---:|"]
    for row in rows:
        lines.append(
            f"| {row['variant']} | {row['ours']:.2f} | {row['paper']:.2f} | {row['diff_pct']:+.1f} % |"
        )
    return "\n".join(lines)


def print_parameter_table() -> None:
    from ..models.params import NOTE, parameter_table

    print(format_parameter_table(parameter_table()))
    print()
    print(NOTE)
