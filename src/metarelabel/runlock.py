"""One owner per run directory: an advisory ``flock`` on ``<run_dir>/run.lock``.

:func:`metarelabel.train.train` takes the lock for a fresh start, a resume and a sweep point, and holds it until it
returns. The lock belongs to an open file descriptor, so the kernel releases it when the process ends in any way,
``kill -9`` included: a lock file left behind by a dead process is stale by construction and the next owner simply
takes it (and rewrites the pid and host recorded in it, which only serve the error message). A second process
asking for a held lock is refused at once with :class:`RunDirBusy`.

The lock file is opened without following a symlink (``O_NOFOLLOW``), created exclusively when it is absent, and
must be a regular file with one link: a ``run.lock`` that is a symlink, a hard link to another file, a FIFO, a
device or a directory is refused (:class:`UnsafeLockFile`, one line) before anything is written, so the lock can
never be turned into a write to another file, and a FIFO cannot block the open (``O_NONBLOCK``).

Limits: ``flock`` is advisory (a program that does not ask is not stopped) and on some network file systems it
only excludes processes of the same host. Where ``fcntl`` does not exist (Windows) no lock is taken.
"""

from __future__ import annotations

import errno
import json
import os
import socket
import stat
import time
from pathlib import Path
from types import TracebackType

from metarelabel.config.schema import ConfigError

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX
    fcntl = None  # type: ignore[assignment]

__all__ = ["LOCK_FILE", "RunDirBusy", "RunLock", "UnsafeLockFile", "file_kind"]

LOCK_FILE = "run.lock"


class RunDirBusy(ConfigError):
    """The run directory is in use by another process (exit status 2 from the CLI)."""


class UnsafeLockFile(ConfigError):
    """``run.lock`` is not a plain file of its own (a symlink, a hard link, a FIFO, a device): refused (exit 2)."""


_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_NONBLOCK = getattr(os, "O_NONBLOCK", 0)


def file_kind(mode: int) -> str:
    """What a file of ``mode`` (an ``st_mode``) is, in words ("a FIFO"), for the one-line refusals."""
    for test, name in (
        (stat.S_ISLNK, "a symlink"),
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
        (stat.S_ISDIR, "a directory"),
    ):
        if test(mode):
            return name
    return "not a regular file"


def _open_lock_file(path: Path) -> int:
    """A descriptor of ``path`` opened read-write, never through a symlink and never blocking; UnsafeLockFile for
    anything but a regular file with a single link."""
    flags = os.O_RDWR | _NOFOLLOW | _NONBLOCK | getattr(os, "O_CLOEXEC", 0)
    refuse = f"run directory {path.parent}: {LOCK_FILE} is {{}}; refused (remove it, then retry)"
    try:
        fd = os.open(path, flags | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        try:
            mode = os.lstat(path).st_mode
        except FileNotFoundError:  # removed meanwhile: create it again
            return _open_lock_file(path)
        if not stat.S_ISREG(mode):  # checked before opening: a FIFO or device is never opened
            raise UnsafeLockFile(refuse.format(file_kind(mode))) from None
        try:
            fd = os.open(path, flags)
        except OSError as e:
            if e.errno == errno.ELOOP:  # replaced by a symlink meanwhile
                raise UnsafeLockFile(refuse.format("a symlink")) from None
            raise
    try:
        st = os.fstat(fd)  # what was opened, whatever happened to the name meanwhile
        if not stat.S_ISREG(st.st_mode):
            raise UnsafeLockFile(refuse.format(file_kind(st.st_mode)))
        if st.st_nlink != 1:
            raise UnsafeLockFile(refuse.format(f"a hard link ({st.st_nlink} names for one file)"))
    except BaseException:
        os.close(fd)
        raise
    return fd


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
        """Take the lock of ``run_dir`` (an existing directory) or raise :class:`RunDirBusy` naming the holder
        (:class:`UnsafeLockFile` for a ``run.lock`` that is not a plain file of its own)."""
        run_dir = Path(run_dir)
        if fcntl is None:  # pragma: no cover
            return cls(run_dir, None)
        fd = _open_lock_file(run_dir / LOCK_FILE)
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
