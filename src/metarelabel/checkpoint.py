"""The checkpoint file: a checksummed header, then a ``torch.save`` payload that loads with ``weights_only=True``.

A checkpoint file is::

    metarelabel-checkpoint\\n
    {"format": 4, "sha256": "<hex of the payload>", "size": <bytes of the payload>}\\n
    <payload: torch.save of the state>

The payload holds only what PyTorch's restricted unpickler accepts (``weights_only=True``): tensors, dicts, lists,
tuples, strings, numbers, booleans and None. NumPy arrays are stored as ``{"__ndarray__": uint8 tensor, "dtype",
"shape"}`` and rebuilt on load, so loading never imports or calls anything named in the file: a crafted file cannot
run code. The SHA-256 of the payload is checked before the payload is unpickled, so a damaged file (a flipped bit,
a truncated copy) is refused instead of loading changed numbers. Files are written atomically
(:func:`metarelabel.io.atomic_write_bytes`: temporary file, fsync, rename, fsync of the directory).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from metarelabel.io import atomic_write_bytes

__all__ = ["CHECKPOINT_FORMAT", "MAGIC", "CheckpointError", "read_checkpoint", "write_checkpoint"]

CHECKPOINT_FORMAT = 4
"""4: checksummed header, payload loadable with ``weights_only=True`` (NumPy arrays as tensors), the last
evaluation's raw results. 3: per-algorithm config sections, the behaviour policy's pre-tanh action in the buffers,
the strategy's torch generator."""

MAGIC = b"metarelabel-checkpoint\n"
_HEADER_MAX = 4096
_ND = "__ndarray__"


class CheckpointError(ValueError):
    """A checkpoint cannot be used: truncated, corrupted, from another config or format version, or unsafe."""


def _encode(obj: Any) -> Any:
    """``obj`` with every NumPy array (and NumPy scalar) replaced by a tensor-holding marker dict."""
    import torch

    if isinstance(obj, np.ndarray | np.generic):
        a = np.asarray(obj)
        if a.dtype.hasobject:
            raise TypeError(f"checkpoints cannot hold NumPy arrays of dtype {a.dtype}")
        flat = np.ascontiguousarray(a).reshape(-1).view(np.uint8)
        return {_ND: torch.from_numpy(flat.copy()), "dtype": a.dtype.str, "shape": list(a.shape)}
    if isinstance(obj, dict):
        if _ND in obj:
            raise TypeError(f"checkpoint dicts cannot use the reserved key {_ND!r}")
        return type(obj)((k, _encode(v)) for k, v in obj.items())
    if isinstance(obj, list):
        return [_encode(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(_encode(v) for v in obj)
    return obj


def _decode(obj: Any) -> Any:
    if isinstance(obj, dict):
        if _ND in obj:
            flat = obj[_ND].cpu().numpy()
            return flat.view(np.dtype(obj["dtype"])).reshape(obj["shape"])
        return type(obj)((k, _decode(v)) for k, v in obj.items())
    if isinstance(obj, list):
        return [_decode(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(_decode(v) for v in obj)
    return obj


def encode_checkpoint(state: dict[str, Any]) -> bytes:
    """The bytes of a checkpoint file holding ``state`` (header and payload)."""
    import torch

    buf = io.BytesIO()
    torch.save(_encode(state), buf)
    payload = buf.getvalue()
    header = {"format": CHECKPOINT_FORMAT, "sha256": hashlib.sha256(payload).hexdigest(), "size": len(payload)}
    return MAGIC + json.dumps(header).encode() + b"\n" + payload


def write_checkpoint(state: dict[str, Any], path: str | os.PathLike[str]) -> None:
    """Atomically write ``state`` to ``path`` as a checksummed checkpoint file."""
    atomic_write_bytes(path, encode_checkpoint(state))


def read_checkpoint(path: str | os.PathLike[str], map_location: Any = "cpu") -> dict[str, Any]:
    """Read, verify and safely unpickle a checkpoint file.

    Raises:
        CheckpointError: the file is unreadable, not a checkpoint of this format, fails its checksum, or holds
            anything beyond plain containers, numbers, strings and tensors. The message names the file.
    """
    import pickle

    import torch

    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise CheckpointError(f"checkpoint {path} cannot be read ({e.strerror or e})") from e
    if not data.startswith(MAGIC):
        if data.startswith(b"PK\x03\x04"):
            raise CheckpointError(
                f"checkpoint {path} was written by an earlier version of metarelabel (format 3 or older, no "
                f"checksum); this version reads format {CHECKPOINT_FORMAT} only: retrain, or use the version "
                "that wrote it"
            )
        raise CheckpointError(f"{path} is not a metarelabel checkpoint")
    end = data.find(b"\n", len(MAGIC), len(MAGIC) + _HEADER_MAX)
    try:
        if end < 0:
            raise ValueError("no header line")
        header = json.loads(data[len(MAGIC) : end])
        fmt, digest, size = header["format"], header["sha256"], header["size"]
    except (ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"checkpoint {path} has a damaged header ({e})") from e
    if fmt != CHECKPOINT_FORMAT:
        raise CheckpointError(f"checkpoint {path} has format version {fmt}, this version reads {CHECKPOINT_FORMAT}")
    payload = data[end + 1 :]
    if len(payload) != size:
        raise CheckpointError(f"checkpoint {path} is truncated or corrupted ({len(payload)} of {size} bytes)")
    if hashlib.sha256(payload).hexdigest() != digest:
        raise CheckpointError(f"checkpoint {path} is corrupted (its SHA-256 does not match its header)")
    try:
        state = torch.load(io.BytesIO(payload), map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"checkpoint {path} holds objects a checkpoint may not hold, refused ({first})") from e
    except Exception as e:  # torch raises many types for a damaged payload
        raise CheckpointError(f"checkpoint {path} is truncated or corrupted ({type(e).__name__}: {e})") from e
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a metarelabel checkpoint of format {CHECKPOINT_FORMAT}")
    try:
        return _decode(state)
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise CheckpointError(f"checkpoint {path} has a damaged array ({e})") from e
