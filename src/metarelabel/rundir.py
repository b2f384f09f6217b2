"""The run directory's guards: its path checked before any work, the owner's lock and run dir held while a run is
under way, the resume-time check of ``progress.csv``, and the one-line message of an environment fault (a failed
write, exhausted memory). Used by :func:`metarelabel.train.train`; see ``docs/reliability.md``."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from metarelabel.config.schema import ConfigError
from metarelabel.runlock import LOCK_FILE, RunLock

__all__ = ["EnvironmentFault", "RunGuard", "check_progress", "check_run_dir", "fault_message", "has_run_files"]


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


def check_progress(run_dir: Path, n_rows: int) -> None:
    """Refuse (ConfigError, before anything is rewritten) a ``progress.csv`` the checkpoint cannot continue."""
    path = run_dir / "progress.csv"
    if not path.is_file():
        if n_rows:
            raise ConfigError(f"cannot resume {run_dir}: progress.csv is missing, the checkpoint expects {n_rows} rows")
        return
    data = path.read_bytes()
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
