"""The run directory's guards: its path checked before any work, the owner's lock and run dir held while a run is
under way, the resume-time check of ``progress.csv``, and the one-line message of an environment fault (a failed
write, exhausted memory). Used by :func:`metarelabel.train.train`; see ``docs/reliability.md``."""

from __future__ import annotations

import os
import stat
from dataclasses import dataclass
from pathlib import Path

from metarelabel.config.schema import ConfigError
from metarelabel.runlock import LOCK_FILE, RunLock, file_kind

__all__ = [
    "RUN_DIRS",
    "RUN_FILES",
    "EnvironmentFault",
    "NotPlainFile",
    "RunGuard",
    "check_progress",
    "check_run_dir",
    "check_run_files",
    "fault_message",
    "has_run_files",
    "plain_file_problem",
    "progress_rows",
    "read_plain_file",
]

RUN_FILES = ("config.json", "meta.json", "tasks.npz", "progress.csv", "eval.json", "checkpoints/last.pt")
"""The files of a run directory that a resume reads or rewrites in place: each must be a regular file."""
RUN_DIRS = ("checkpoints", "tb")
"""The directories of a run that a resume writes into."""


class NotPlainFile(ValueError):
    """A path where a run expects a regular file is something else (its message says what); callers re-raise it
    as their own one-line error."""


def plain_file_problem(path: Path, within: Path | None = None, directory: bool = False) -> str | None:
    """Why ``path`` cannot be used as a regular file (``directory``: as a directory), or None (also when absent).

    Refused: a FIFO, a device, a socket, a directory (a file, for ``directory``), a dangling symlink and, with
    ``within``, a symlink that leads out of ``within``. Only ``lstat`` and ``stat`` are called: nothing is opened,
    so a FIFO cannot block.
    """
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return None
    except OSError as e:
        return f"cannot be examined ({e.strerror or e})"
    want = stat.S_ISDIR if directory else stat.S_ISREG
    if stat.S_ISLNK(st.st_mode):
        try:
            target = path.resolve(strict=True)
            st = os.stat(path)
        except (OSError, RuntimeError):
            return "a dangling or looping symlink"
        if within is not None and not target.is_relative_to(Path(within).resolve()):
            return f"a symlink out of the run directory (to {target})"
    if not want(st.st_mode):
        return "a regular file, not a directory" if directory and stat.S_ISREG(st.st_mode) else file_kind(st.st_mode)
    return None


def read_plain_file(path: Path, within: Path | None = None) -> bytes:
    """The bytes of the regular file ``path``; NotPlainFile (saying what it is) for anything else.

    The name is checked with :func:`plain_file_problem`, then opened non-blocking and checked again with ``fstat``
    (what was opened, even if the name changed meanwhile), so a FIFO or a device is never read from.
    """
    why = plain_file_problem(path, within)
    if why is not None:
        raise NotPlainFile(why)
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            raise NotPlainFile(file_kind(mode))
        with os.fdopen(fd, "rb", closefd=False) as f:
            return f.read()
    finally:
        os.close(fd)


def check_run_files(run_dir: Path) -> None:
    """ConfigError (one line, nothing read or written) if a file or directory of the run that a resume reads or
    writes in place is a FIFO, a device, the wrong kind, or a symlink out of ``run_dir``."""
    for names, directory in ((RUN_FILES, False), (RUN_DIRS, True)):
        for name in names:
            why = plain_file_problem(run_dir / name, run_dir, directory)
            if why is not None:
                raise ConfigError(f"cannot resume {run_dir}: {name} is {why}; refused")


class EnvironmentFault(RuntimeError):
    """The environment failed the run (a write failed, memory ran out); exit status 3 from the CLI."""


@dataclass
class RunGuard:
    """What :func:`train` holds while a run is under way, released however it ends."""

    lock: RunLock | None = None
    run_dir: Path | None = None


def out_of_memory(e: BaseException) -> bool:
    msg = str(e)
    return any(s in msg for s in ("out of memory", "DefaultCPUAllocator", "can't allocate memory"))


def fault_message(e: BaseException, guard: RunGuard) -> str:
    if isinstance(e, OSError):
        where = f" ({e.filename})" if e.filename else ""
        cause = f"{e.strerror or e}{where}"
    else:
        cause = f"out of memory ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})"
    if guard.run_dir is None:
        return f"{cause}; nothing was written"
    ckpt = guard.run_dir / "checkpoints" / "last.pt"
    if ckpt.is_file():
        return f"{cause}; the last good checkpoint {ckpt} is intact: metarelabel train --resume {guard.run_dir}"
    return f"{cause}; no checkpoint was written yet"


def has_run_files(run_dir: Path) -> bool:
    return any(p.name != LOCK_FILE for p in run_dir.iterdir())


def check_run_dir(run_dir: Path | str) -> Path:
    """``run_dir`` as a Path, or ConfigError: empty, too long, not a directory, or under a file."""
    if not str(run_dir).strip():
        raise ConfigError("run directory: the path is empty")
    path = Path(run_dir)
    if "\0" in str(path) or any(len(os.fsencode(part)) > 255 for part in path.parts):
        raise ConfigError(f"run directory {str(path)[:80]!r}...: a path component is too long or invalid")
    if len(os.fsencode(path.absolute())) > 4000:
        raise ConfigError(f"run directory {str(path)[:80]!r}...: the path is too long")
    if path.exists() and not path.is_dir():
        raise ConfigError(f"run directory {path} exists and is not a directory")
    for parent in path.absolute().parents:
        if parent.exists():
            if not parent.is_dir():
                raise ConfigError(f"run directory {path}: {parent} is not a directory")
            break
    return path


def progress_rows(run_dir: Path) -> int:
    """Complete data rows of ``run_dir/progress.csv`` (0 when it is absent or not a regular file)."""
    path = run_dir / "progress.csv"
    try:
        return max(read_plain_file(path, run_dir).count(b"\n") - 1, 0) if path.exists() else 0
    except (NotPlainFile, OSError):
        return 0


def check_progress(run_dir: Path, n_rows: int) -> None:
    """Refuse (ConfigError, before anything is rewritten) a ``progress.csv`` the checkpoint cannot continue."""
    path = run_dir / "progress.csv"
    why = plain_file_problem(path, run_dir)
    if why is not None:
        raise ConfigError(f"cannot resume {run_dir}: progress.csv is {why}; refused")
    if not path.is_file():
        if n_rows:
            raise ConfigError(f"cannot resume {run_dir}: progress.csv is missing, the checkpoint expects {n_rows} rows")
        return
    try:
        data = read_plain_file(path, run_dir)
    except NotPlainFile as e:
        raise ConfigError(f"cannot resume {run_dir}: progress.csv is {e}; refused") from None
    try:
        data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(
            f"cannot resume {run_dir}: progress.csv is not UTF-8 text ({e.reason} at byte {e.start})"
        ) from None
    complete = data.count(b"\n")
    if max(complete - 1, 0) < n_rows:
        raise ConfigError(
            f"cannot resume {run_dir}: progress.csv has {max(complete - 1, 0)} complete rows, the checkpoint "
            f"expects {n_rows}; restore it, or start over with --overwrite"
        )
