"""One owner per run directory: an advisory ``flock`` on ``<run_dir>/run.lock``.

:func:`metarelabel.train.train` takes the lock for a fresh start, a resume and a sweep point, and holds it until it
returns. The lock belongs to an open file descriptor, so the kernel releases it when the process ends in any way,
``kill -9`` included: a lock file left behind by a dead process is stale by construction and the next owner simply
takes it (and rewrites the pid and host recorded in it, which only serve the error message). A second process
asking for a held lock is refused at once with :class:`RunDirBusy`.

Limits: ``flock`` is advisory (a program that does not ask is not stopped) and on some network file systems it
only excludes processes of the same host. Where ``fcntl`` does not exist (Windows) no lock is taken.
"""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path
from types import TracebackType

from metarelabel.config.schema import ConfigError

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX
    fcntl = None  # type: ignore[assignment]

__all__ = ["LOCK_FILE", "RunDirBusy", "RunLock"]

LOCK_FILE = "run.lock"


class RunDirBusy(ConfigError):
    """The run directory is in use by another process (exit status 2 from the CLI)."""


def _holder(fd: int) -> str:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        info = json.loads(os.read(fd, 4096).decode("utf-8"))
        return f"pid {info['pid']} on {info['host']} (since {info['since']})"
    except (OSError, ValueError, KeyError, TypeError):
        return "another process"


class RunLock:
    """An exclusive lock on a run directory, held from :meth:`acquire` until :meth:`release` (or process death)."""

    def __init__(self, run_dir: Path, fd: int | None) -> None:
        self.run_dir = run_dir
        self._fd = fd

    @classmethod
    def acquire(cls, run_dir: Path | str) -> RunLock:
        """Take the lock of ``run_dir`` (an existing directory) or raise :class:`RunDirBusy` naming the holder."""
        run_dir = Path(run_dir)
        if fcntl is None:  # pragma: no cover
            return cls(run_dir, None)
        fd = os.open(run_dir / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            who = _holder(fd)
            os.close(fd)
            raise RunDirBusy(
                f"run directory {run_dir} is in use by {who}; wait for it to end or stop it, then retry"
            ) from None
        except BaseException:
            os.close(fd)
            raise
        info = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps(info).encode(), 0)
        except OSError:  # a full disk must not stop the lock from working: the flock itself is what counts
            pass
        return cls(run_dir, fd)

    def release(self) -> None:
        """Give the lock back (idempotent). The lock file stays: deleting it would race with a new owner."""
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor releases the flock
            self._fd = None

    def __enter__(self) -> RunLock:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.release()
