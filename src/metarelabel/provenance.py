"""Where a run came from: ``meta.json`` beside ``config.json`` (library version, git commit, package versions).

``config.json`` defines the experiment and is compared between runs; ``meta.json`` records the code and
environment that produced it, so that a run can be traced to the code that made it::

    {"library": {"version": "0.1.0", "git_commit": "406b601...", "git_dirty": false},
     "python": "3.11.9", "packages": {"torch": "2.3.1", "numpy": "1.26.4", "gymnasium": "0.29.1", "mujoco": "3.1.6"},
     "platform": "Linux-...", "started": "2026-12-15T19:30:00+0000", "resumes": [...]}

``git_commit`` and ``git_dirty`` (tracked files modified) are None when the package is not in a git work tree or git
is not installed. Each ``--resume`` appends the same record (without ``resumes``) to ``resumes``.
"""

from __future__ import annotations

import json
import platform
import subprocess
import time
from importlib import metadata
from pathlib import Path
from typing import Any

from metarelabel.io import atomic_write_json

__all__ = ["META_FILE", "PACKAGES", "run_metadata", "write_run_meta"]

META_FILE = "meta.json"
PACKAGES = ("torch", "numpy", "gymnasium", "mujoco")


def _git(*args: str) -> str | None:
    src = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "-C", str(src), *args], capture_output=True, text=True, timeout=10, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def _version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def run_metadata() -> dict[str, Any]:
    """The record of the code and environment of this process (see the module docstring)."""
    from metarelabel._version import __version__

    commit = _git("rev-parse", "HEAD")
    status = _git("status", "--porcelain", "--untracked-files=no") if commit else None
    return {
        "library": {
            "version": __version__,
            "git_commit": commit,
            "git_dirty": None if status is None else bool(status),
        },
        "python": platform.python_version(),
        "packages": {name: _version(name) for name in PACKAGES},
        "platform": platform.platform(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def write_run_meta(run_dir: Path, resumed: bool = False, extra: dict[str, Any] | None = None) -> None:
    """Write ``run_dir/meta.json`` (a fresh start), or append this process's record to its ``resumes``.

    ``extra`` is merged into this process's record (e.g. ``agent_precision``: what ``agent.precision`` resolved to).
    """
    path = run_dir / META_FILE
    record = {**run_metadata(), **(extra or {})}
    if resumed:
        try:
            meta = json.loads(path.read_text(encoding="utf-8"))
            if not isinstance(meta, dict):
                raise ValueError("not an object")
        except (OSError, ValueError):  # missing (a run of an older version) or damaged: start a new record
            meta = {"resumes": []}
        if not isinstance(meta.get("resumes"), list):
            meta["resumes"] = []
        meta["resumes"].append(record)
    else:
        meta = {**record, "resumes": []}
    atomic_write_json(path, meta)
