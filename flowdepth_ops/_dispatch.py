"""Backend selection: a device -> backend-order table and one registry per backend.

Auto order (``AUTO_ORDER``): CPU tensors -> ``cpp`` then ``reference``; CUDA tensors ->
``triton`` then ``reference``; any other device -> ``reference``. Each op module registers its
implementations with the backends (``CPP.register("correlation", fn, dtypes)``); the Triton
package registers its own when it is first imported. ``FLOWDEPTH_OPS_BACKEND=reference|cpp|
triton`` forces one backend (read on every call); a forced backend that cannot take the inputs
raises instead of falling back. When the C++ extension is missing the reference runs, with one
warning (with ``FLOWDEPTH_REQUIRE_CPP=1`` importing flowdepth_ops fails instead, see
``_extension``).

The Triton backend (``flowdepth_ops.triton``) is imported only when a CUDA tensor arrives or
it is forced, so CPU-only paths never touch triton.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from types import ModuleType

import torch

from . import _extension

ENV_VAR = "FLOWDEPTH_OPS_BACKEND"
FLOAT_DTYPES = frozenset({torch.float16, torch.bfloat16, torch.float32, torch.float64})
# What every C++ kernel is compiled for (AT_DISPATCH_FLOATING_TYPES); the cost volumes, the
# warp and the dual-head product register bfloat16 as well.
CPP_DTYPES = frozenset({torch.float32, torch.float64})
# Backends tried in order for tensors on each device; devices not listed get the reference.
AUTO_ORDER: dict[str, tuple[str, ...]] = {
    "cpu": ("cpp", "reference"),
    "cuda": ("triton", "reference"),
}
OTHER_DEVICES_ORDER = ("reference",)


@dataclass(frozen=True)
class Reason:
    """Why a backend cannot run a call; ``error`` is the exception type a forced call raises."""

    message: str
    error: type[Exception] = RuntimeError


@dataclass(frozen=True)
class Implementation:
    function: Callable
    dtypes: frozenset[torch.dtype]


@dataclass
class Backend:
    """One backend: where it runs, whether it can run here, and the ops registered with it.

    ``devices`` and ``availability`` are functions (the Triton backend's answers depend on the
    environment and on importing its package); ``load`` imports whatever registers the
    backend's ops, before the first lookup.
    """

    name: str
    devices: Callable[[], frozenset[str]]
    availability: Callable[[], tuple[bool, str]] = lambda: (True, "always available")
    load: Callable[[], object] = lambda: None
    implementations: dict[str, Implementation] = field(default_factory=dict)

    def register(
        self, op: str, function: Callable, dtypes: frozenset[torch.dtype] = FLOAT_DTYPES
    ) -> None:
        """Run ``op`` with ``function`` on this backend for inputs of ``dtypes``."""
        self.implementations[op] = Implementation(function, frozenset(dtypes))

    def implementation(self, op: str) -> Callable | None:
        entry = self._entry(op)
        return None if entry is None else entry.function

    def dtypes_for(self, op: str) -> frozenset[torch.dtype]:
        """The dtypes this backend runs ``op`` in (empty when it has no implementation)."""
        entry = self._entry(op)
        return frozenset() if entry is None else entry.dtypes

    def not_supported_reasons(self, op: str, tensors: tuple[torch.Tensor, ...]) -> list[Reason]:
        """Every reason this backend cannot run ``op`` on ``tensors`` (empty: it can)."""
        available, why = self.availability()
        if not available:
            return [Reason(f"{self.name}: not available: {why}")]
        reasons = []
        device, devices = tensors[0].device.type, self.devices()
        if device not in devices:
            message = f"{self.name}: device {device!r} not in {sorted(devices)}"
            reasons.append(Reason(message, ValueError))
        entry = self._entry(op)
        if entry is None:
            return [*reasons, Reason(f"{self.name}: has no implementation of {op}")]
        if tensors[0].dtype not in entry.dtypes:
            names = sorted(str(d).removeprefix("torch.") for d in entry.dtypes)
            message = f"{self.name}: dtype {tensors[0].dtype} not supported (only {names})"
            reasons.append(Reason(message, TypeError))
        return reasons

    def _entry(self, op: str) -> Implementation | None:
        self.load()
        return self.implementations.get(op)


class _TritonPackage:
    """Imports ``flowdepth_ops.triton`` (which registers its ops) once, on demand."""

    def __init__(self) -> None:
        self.module: ModuleType | None = None
        self.import_error = ""

    def load(self) -> ModuleType | None:
        if self.module is None and not self.import_error:
            # A plain import statement (not importlib): torch.compile(fullgraph=True) traces
            # it when the first call happens inside a compiled region. Importing
            # flowdepth_ops.triton is cheap and does not import triton itself.
            try:
                import flowdepth_ops.triton as triton_backend

                self.module = triton_backend
            except ImportError as error:
                self.import_error = f"flowdepth_ops.triton is not importable ({error})"
        return self.module

    def availability(self) -> tuple[bool, str]:
        module = self.load()
        return (False, self.import_error) if module is None else module.is_available()

    def devices(self) -> frozenset[str]:
        module = self.load()
        interpreting = module is not None and module.interpreting()
        return frozenset({"cuda", "cpu"}) if interpreting else frozenset({"cuda"})


_triton_package = _TritonPackage()
REFERENCE = Backend("reference", devices=lambda: frozenset({"cpu", "cuda", "mps", "meta", "xpu"}))
CPP = Backend(
    "cpp",
    devices=lambda: frozenset({"cpu"}),
    availability=lambda: (_extension.LOADED, _extension.STATUS),
)
TRITON = Backend(
    "triton",
    devices=_triton_package.devices,
    availability=_triton_package.availability,
    load=_triton_package.load,
)
BACKENDS: dict[str, Backend] = {"cpp": CPP, "triton": TRITON, "reference": REFERENCE}
_warned_missing_extension = False


def forced_backend() -> str | None:
    """The backend named by ``FLOWDEPTH_OPS_BACKEND``, or None for automatic choice."""
    name = os.environ.get(ENV_VAR, "").strip().lower()
    if not name or name == "auto":
        return None
    if name not in BACKENDS:
        raise ValueError(f"{ENV_VAR} must be one of {sorted(BACKENDS)} or 'auto', got {name!r}")
    return name


def select(op: str, *tensors: torch.Tensor) -> Callable:
    """The implementation of ``op`` that runs ``tensors`` (already validated by the op)."""
    forced = forced_backend()
    if forced is not None:
        return _forced_implementation(BACKENDS[forced], op, tensors)
    all_reasons: list[Reason] = []
    for name in AUTO_ORDER.get(tensors[0].device.type, OTHER_DEVICES_ORDER):
        backend = BACKENDS[name]
        reasons = backend.not_supported_reasons(op, tensors)
        if not reasons:
            return backend.implementation(op)
        if backend is CPP and not _extension.LOADED:
            _warn_missing_extension()
        all_reasons += reasons
    raise RuntimeError(
        f"no flowdepth_ops backend can run {op}: " + "; ".join(r.message for r in all_reasons)
    )


def available_backends() -> dict[str, tuple[bool, str]]:
    """Each backend's name -> (available here, why or why not).

    The Triton entry imports ``flowdepth_ops.triton``; that imports triton itself only where
    the backend could run (a CUDA device, or ``TRITON_INTERPRET=1``), to check it imports.
    """
    return {name: backend.availability() for name, backend in BACKENDS.items()}


def _forced_implementation(backend: Backend, op: str, tensors: tuple) -> Callable:
    reasons = backend.not_supported_reasons(op, tensors)
    if reasons:
        error = reasons[0].error if len({r.error for r in reasons}) == 1 else RuntimeError
        lines = "; ".join(r.message for r in reasons)
        raise error(f"{ENV_VAR}={backend.name} cannot run {op}: {lines}")
    return backend.implementation(op)


def _warn_missing_extension() -> None:
    global _warned_missing_extension
    if _warned_missing_extension or torch.compiler.is_compiling():
        return
    _warned_missing_extension = True
    warnings.warn(
        f"flowdepth_ops is using the slow pure-torch reference: {_extension.STATUS}",
        RuntimeWarning,
        stacklevel=4,
    )
