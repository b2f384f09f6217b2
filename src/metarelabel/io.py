"""Crash-safe file writing utilities.

Every writer here follows the same protocol: the payload is written to a temporary file in the
target's directory, flushed and ``os.fsync``-ed, then moved onto the target with ``os.replace``
(atomic on POSIX and Windows), and finally the directory itself is fsync-ed so the rename survives a
power loss. If anything fails, the temporary file is removed and the exception re-raised; the
previous version of the target (if any) is left untouched.

Heavy dependencies (torch) are imported lazily so this module stays cheap to import.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = [
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_write_json",
    "atomic_torch_save",
    "json_default",
]

_DEFAULT_MODE = 0o644


def _fsync_dir(directory: Path) -> None:
    """Fsyncs a directory so that a rename inside it is durable (best effort, POSIX only)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # e.g. Windows, where directories cannot be opened.
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _atomic_write(path: str | os.PathLike[str], write: Callable[[IO[bytes]], None]) -> None:
    """Atomically replaces ``path`` with whatever ``write`` writes into the binary file object it gets.

    Args:
        path: Target file. Its parent directory must exist.
        write: Callback that writes the full payload into the given (binary, writable) file object.

    Raises:
        Exception: Whatever ``write`` (or the file system) raises; the temp file is removed first and the
            previous content of ``path`` is preserved.
    """
    target = Path(path)
    directory = target.parent if str(target.parent) else Path(".")
    try:
        mode = os.stat(target).st_mode & 0o777
    except FileNotFoundError:
        mode = _DEFAULT_MODE
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp_name, mode)
        os.replace(tmp_name, target)
    except BaseException:
        try:
            os.unlink(tmp_name)
        except FileNotFoundError:
            pass
        raise
    _fsync_dir(directory)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Atomically writes ``data`` to ``path``.

    Args:
        path: Target file; its parent directory must exist.
        data: Bytes to write.
    """
    view = memoryview(data)

    def write(f: IO[bytes]) -> None:
        f.write(view)

    _atomic_write(path, write)


def atomic_write_text(path: str | os.PathLike[str], text: str, encoding: str = "utf-8") -> None:
    """Atomically writes ``text`` to ``path`` (no newline translation).

    Args:
        path: Target file; its parent directory must exist.
        text: Text to write.
        encoding: Text encoding.
    """
    atomic_write_bytes(path, text.encode(encoding))


def json_default(obj: Any) -> Any:
    """``json.dumps`` fallback converting numpy scalars/arrays and paths to plain JSON types.

    Args:
        obj: Object the standard encoder could not serialise.

    Returns:
        A JSON-serialisable equivalent.

    Raises:
        TypeError: If ``obj`` has no known conversion.
    """
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, set | frozenset):
        return sorted(obj, key=repr)
    raise TypeError(f"Object of type {type(obj).__name__} is not JSON serializable")


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> None:
    """Atomically writes ``obj`` as JSON (indent 2, insertion key order, trailing newline).

    Numpy scalars and arrays (and ``os.PathLike``) are converted via :func:`json_default`. The object is
    fully serialised before the target directory is touched, so a serialisation error never modifies
    anything on disk.

    Args:
        path: Target file; its parent directory must exist.
        obj: JSON-serialisable object.

    Raises:
        TypeError: If ``obj`` contains something that cannot be serialised.
    """
    text = json.dumps(obj, indent=2, sort_keys=False, default=json_default)
    atomic_write_text(path, text + "\n")


def atomic_torch_save(obj: Any, path: str | os.PathLike[str]) -> None:
    """Atomically saves ``obj`` with ``torch.save`` (same argument order as ``torch.save``).

    Args:
        obj: Object to pickle with torch (state dicts, tensors, ...).
        path: Target file; its parent directory must exist.
    """
    import torch

    _atomic_write(path, lambda f: torch.save(obj, f))
