"""Checkpoints that load with ``torch.load(weights_only=True)`` and detect tampering.

A checkpoint is a plain nested structure of tensors, dicts, lists, tuples, ints, floats,
strings, bools and None (nothing else survives ``weights_only=True``, which is the point: a
checkpoint can never run code when it is loaded). Writing is atomic: the bytes go to a temp
file in the same folder, are flushed to disk, and ``os.replace`` swaps it in, so a crash
mid-write leaves the previous checkpoint intact.

Integrity: ``"sha256"`` holds a digest over every other entry (tensor dtypes, shapes and
bytes; scalars by value), computed by :func:`content_digest`. Loading recomputes it and
refuses a file whose content no longer matches, e.g. one edited and re-saved by hand.

RNG states are stored as tensors (:func:`capture_rng_state`) so they survive the same loader.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import random
import shutil
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

FORMAT = "flowdepth-checkpoint"
FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint is missing, corrupt, tampered with or belongs to another model."""


def content_digest(payload: Any) -> str:
    """sha256 over a nested structure of tensors / containers / scalars, order-sensitive."""
    digest = hashlib.sha256()
    _feed(digest, payload)
    return digest.hexdigest()


def _feed(digest: Any, value: Any) -> None:
    if isinstance(value, torch.Tensor):
        tensor = value.detach().cpu().contiguous()
        digest.update(f"T{tensor.dtype}{tuple(tensor.shape)}".encode())
        if tensor.numel():
            digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    elif isinstance(value, dict):
        digest.update(f"D{len(value)}".encode())
        for key in sorted(value, key=repr):
            _feed(digest, key)
            _feed(digest, value[key])
    elif isinstance(value, list | tuple):
        digest.update(f"{'L' if isinstance(value, list) else 'U'}{len(value)}".encode())
        for item in value:
            _feed(digest, item)
    elif value is None or isinstance(value, bool | int | float | str):
        digest.update(f"S{type(value).__name__}:{value!r};".encode())
    else:
        raise TypeError(
            f"checkpoint entries must be tensors, containers or scalars, got {type(value).__name__}"
        )


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> Path:
    """Write ``payload`` (plus format tag and digest) atomically to ``path``; returns it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    body = {"format": FORMAT, "format_version": FORMAT_VERSION, **payload}
    body["sha256"] = content_digest(body)
    handle, temp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(handle, "wb") as stream:
            torch.save(body, stream)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(temp_name, path)
    except BaseException:
        Path(temp_name).unlink(missing_ok=True)
        raise
    return path


def copy_checkpoint(source: str | Path, destination: str | Path) -> Path:
    """Atomically make ``destination`` a copy of checkpoint ``source``.

    A hard link when the file system allows it (no bytes copied; a later atomic save to
    either name replaces that name only), else a byte copy through a temp file.
    """
    source, destination = Path(source), Path(destination)
    temp = destination.with_name(f".{destination.name}.{os.getpid()}.link")
    temp.unlink(missing_ok=True)
    try:
        try:
            os.link(source, temp)
        except OSError:
            with temp.open("wb") as stream, source.open("rb") as original:
                shutil.copyfileobj(original, stream, 16 << 20)
                stream.flush()
                os.fsync(stream.fileno())
        os.replace(temp, destination)
    except BaseException:
        temp.unlink(missing_ok=True)
        raise
    return destination


def _first_line(error: BaseException) -> str:
    """The first line of an exception's message, or its type name when the message is empty."""
    return (str(error).splitlines() or [type(error).__name__])[0]


def load_checkpoint(path: str | Path, *, expected_variant: str | None = None) -> dict[str, Any]:
    """Load and verify a checkpoint written by :func:`save_checkpoint`.

    Raises:
        CheckpointError: the file is missing, not a torch file, holds objects that
            ``weights_only=True`` refuses, is not a flowdepth checkpoint, fails its digest
            check, or was trained with another variant than ``expected_variant``.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        body = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        raise CheckpointError(
            f"checkpoint {path} was refused by torch.load(weights_only=True): it holds objects "
            f"other than tensors and plain containers ({_first_line(error)})"
        ) from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError) as error:
        raise CheckpointError(
            f"checkpoint {path} is corrupt or truncated ({_first_line(error)})"
        ) from None
    if not isinstance(body, dict) or body.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a flowdepth training checkpoint")
    if body.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {path} has format version {body.get('format_version')}, "
            f"this flowdepth reads version {FORMAT_VERSION}"
        )
    stored = body.pop("sha256", None)
    if stored is None or content_digest(body) != stored:
        raise CheckpointError(
            f"checkpoint {path} failed its integrity check: its content does not match the "
            "sha256 recorded when it was written (modified or damaged file)"
        )
    if expected_variant is not None and body.get("variant") != expected_variant:
        raise CheckpointError(
            f"checkpoint {path} belongs to variant {body.get('variant')}, but this run uses "
            f"variant {expected_variant}; set variant={body.get('variant')} or start a new run"
        )
    return body


# --- RNG states as tensors ---------------------------------------------------------------------


def capture_rng_state() -> dict[str, Any]:
    """torch (CPU and CUDA), numpy and python RNG states as tensors and scalars."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "kind": str(kind),
            "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "python": {
            "version": int(version),
            "internal": torch.tensor(internal, dtype=torch.int64),
            "gauss_next": gauss_next,
        },
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = list(torch.cuda.get_rng_state_all())
    return state


def restore_rng_state(state: dict[str, Any]) -> None:
    """Inverse of :func:`capture_rng_state`."""
    torch.set_rng_state(state["torch"])
    numpy_state = state["numpy"]
    np.random.set_state(
        (
            numpy_state["kind"],
            numpy_state["keys"].numpy().astype(np.uint32),
            numpy_state["pos"],
            numpy_state["has_gauss"],
            numpy_state["cached_gaussian"],
        )
    )
    python_state = state["python"]
    random.setstate(
        (
            python_state["version"],
            tuple(int(v) for v in python_state["internal"].tolist()),
            python_state["gauss_next"],
        )
    )
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
