"""``python -m flowdepth.train`` (also the module torchrun starts on every rank)."""

from __future__ import annotations

import sys

from .cli import main


def _entry() -> int:
    try:
        main()
    except KeyboardInterrupt:
        print("flowdepth train: interrupted", file=sys.stderr)
        return 130
    except ValueError as error:  # config, checkpoint and non-finite-loss errors
        print(f"flowdepth train: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(_entry())
