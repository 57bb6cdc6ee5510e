"""Loads the compiled C++/OpenMP extension ``flowdepth_ops._C``.

Importing ``_C`` registers the ``torch.ops.flowdepth_ops.*`` operators. When it is missing
(not built) or broken (built against another torch), the package still imports and the
dispatcher falls back to the reference implementation.

``FLOWDEPTH_REQUIRE_CPP=1`` makes a missing or broken ``_C`` an ``ImportError`` instead: CI
sets it, so that a failed build cannot pass as a green run of the reference compared with
itself (the C++ tests skip without ``_C``).
"""

from __future__ import annotations

import os

REQUIRE_ENV_VAR = "FLOWDEPTH_REQUIRE_CPP"
BUILD_HINT = (
    "build it with `pip install -e . --no-build-isolation` in the repository root "
    "(after torch is installed)"
)


def _load() -> tuple[bool, str]:
    try:
        from . import _C  # noqa: F401 - imported for its operator registrations
    except (ImportError, OSError) as error:
        return (
            False,
            f"the C++ extension flowdepth_ops._C is not importable ({error}); {BUILD_HINT}",
        )
    return True, "C++/OpenMP extension flowdepth_ops._C"


def required() -> bool:
    """Whether ``FLOWDEPTH_REQUIRE_CPP`` is set (to anything but empty, 0, false or off)."""
    return os.environ.get(REQUIRE_ENV_VAR, "").strip().lower() not in ("", "0", "false", "off")


LOADED, STATUS = _load()
if not LOADED and required():
    raise ImportError(
        f"{REQUIRE_ENV_VAR}={os.environ[REQUIRE_ENV_VAR]} requires the C++ backend, but {STATUS}"
    )
