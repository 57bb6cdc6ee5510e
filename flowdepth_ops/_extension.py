"""Loads the compiled C++/OpenMP extension ``flowdepth_ops._C``.

Importing ``_C`` registers the ``torch.ops.flowdepth_ops.*`` operators. When it is missing
(not built) or broken (built against another torch), the package still imports and the
dispatcher falls back to the reference implementation.
"""

from __future__ import annotations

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


LOADED, STATUS = _load()
