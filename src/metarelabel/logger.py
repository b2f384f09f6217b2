"""Per-run scalar logging to ``progress.csv`` (and optionally TensorBoard and Weights & Biases).

The CSV is the source of truth: every row is encoded and handed to the OS in a single ``write`` on an
unbuffered file, then ``os.fsync``-ed, so a crash leaves at most one incomplete trailing line, which
:meth:`RunLogger.truncate_after` (and resuming) removes. Its column set is fixed by the first row.

Typical exact-resume pattern::

    logger = RunLogger(run_dir, resume=True)
    logger.truncate_after(checkpoint["n_log_rows"])  # drop rows logged after the checkpoint
    ...
    logger.log(row, step)
    checkpoint["n_log_rows"] = logger.n_rows
"""

from __future__ import annotations

import csv
import io
import math
import numbers
import os
import secrets
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from metarelabel.io import atomic_write_bytes

__all__ = ["RunLogger", "read_progress", "PROGRESS_FILE", "TB_DIR", "WANDB_ID_FILE"]

PROGRESS_FILE = "progress.csv"
TB_DIR = "tb"
WANDB_ID_FILE = "wandb_id.txt"
"""The W&B run id of a run directory, so that a resumed run continues the same W&B run."""


def _csv_line(values: list[Any]) -> bytes:
    """Encodes one CSV record (terminated by ``\\n``) as UTF-8."""
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(values)
    return buf.getvalue().encode("utf-8")


def _unwrap(value: Any) -> Any:
    """Turns 0-d numpy/torch scalars into Python scalars; leaves everything else alone."""
    if isinstance(value, np.generic):
        return value.item()
    if not isinstance(value, str | bytes) and getattr(value, "ndim", None) == 0 and hasattr(value, "item"):
        return value.item()
    return value


def _format_value(value: Any) -> Any:
    """Converts a (unwrapped) logged value to something ``csv.writer`` renders sensibly."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return int(value)
    if isinstance(value, float):
        return repr(value)  # 'nan', 'inf', '-inf' or the shortest round-tripping repr.
    if isinstance(value, str):
        # Keep one record per physical line (truncation and partial-line detection rely on it).
        return value.replace("\r", " ").replace("\n", " ")
    return value


def _is_scalar_number(value: Any) -> bool:
    return isinstance(value, numbers.Real)


def _write_all(f: Any, data: bytes) -> None:
    """Writes ``data`` to a raw (unbuffered) file, normally in a single ``write`` syscall."""
    view = memoryview(data)
    while view:
        n = f.write(view)
        if n is None:  # Non-blocking file; cannot happen for regular files.
            raise OSError("short write to progress file")
        view = view[n:]


class RunLogger:
    """Writes a run's scalar rows to ``run_dir/progress.csv`` and ``run_dir/tb`` (TensorBoard).

    Attributes:
        run_dir: The run directory.
        path: Path of ``progress.csv``.
        columns: The CSV columns (``None`` until the first row is logged or a header is read on resume).
        n_rows: Number of complete data rows in ``progress.csv``.
    """

    def __init__(
        self,
        run_dir: Path,
        tensorboard: bool = True,
        resume: bool = False,
        wandb_config: dict[str, Any] | None = None,
    ) -> None:
        """Opens the logger.

        Args:
            run_dir: Run directory (created if missing).
            tensorboard: Also write scalars to a tensorboardX ``SummaryWriter`` in ``run_dir/tb``.
            resume: Continue an existing ``progress.csv`` (same columns; a trailing partial line left by a
                crash is dropped). If False, an existing ``progress.csv`` is overwritten. On resume the
                TensorBoard writer is created at the first :meth:`log` call with ``purge_step`` set to that
                step, so TensorBoard hides events from the crashed run at or after it.
            wandb_config: if given, also log to Weights & Biases (``wandb.init`` in ``run_dir``, with this dict,
                the run's resolved config, as the W&B config): every row's finite numeric scalars at ``step``, the
                same ones TensorBoard gets. Project from ``WANDB_PROJECT`` (default ``metarelabel``); ``WANDB_MODE=
                offline`` logs without a network (``wandb sync`` uploads later). The W&B run id is kept in
                ``run_dir/wandb_id.txt``: a resumed run continues the same W&B run.
        """
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.run_dir / PROGRESS_FILE
        self.columns: list[str] | None = None
        self.n_rows = 0
        self._tensorboard = tensorboard
        self._resume = resume
        self._tb: Any = None
        self._wandb: Any = None
        self._closed = False

        if resume and self.path.exists():
            header, rows, partial = self._read_lines()
            if partial:
                self._rewrite(header, rows)
            if header is not None:
                self.columns = next(csv.reader([header.decode("utf-8")]))
            self.n_rows = len(rows)
        elif not resume and self.path.exists():
            self.path.unlink()
        self._file: Any = open(self.path, "ab", buffering=0)  # noqa: SIM115 - closed in close().
        if tensorboard and not resume:
            self._open_tb(purge_step=None)
        if wandb_config is not None:
            self._open_wandb(wandb_config)

    # ------------------------------------------------------------------ internals
    def _open_tb(self, purge_step: int | None) -> None:
        from tensorboardX import SummaryWriter

        self._tb = SummaryWriter(logdir=str(self.run_dir / TB_DIR), purge_step=purge_step, flush_secs=30)

    def _open_wandb(self, config: dict[str, Any]) -> None:
        import wandb

        id_file = self.run_dir / WANDB_ID_FILE
        run_id = id_file.read_text().strip() if id_file.is_file() else secrets.token_hex(4)
        if not id_file.is_file():
            id_file.write_text(run_id + "\n")
        self._wandb = wandb.init(
            project=os.environ.get("WANDB_PROJECT", "metarelabel"),
            dir=str(self.run_dir),
            name=self.run_dir.name,
            id=run_id,
            resume="allow",
            config=config,
            reinit="create_new",
        )

    def _read_lines(self) -> tuple[bytes | None, list[bytes], bool]:
        """Returns (header line, complete data lines, whether a partial trailing line was present)."""
        data = self.path.read_bytes()
        lines = data.split(b"\n")
        partial = lines[-1] != b""  # Last element is b"" iff the file ends with a newline (or is empty).
        complete = [line + b"\n" for line in lines[:-1]]
        if not complete:
            return None, [], partial
        return complete[0], complete[1:], partial

    def _rewrite(self, header: bytes | None, rows: list[bytes]) -> None:
        atomic_write_bytes(self.path, (header or b"") + b"".join(rows))

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"RunLogger for {self.run_dir} is closed")

    # ------------------------------------------------------------------ public API
    def log(self, row: dict[str, float | int], step: int) -> None:
        """Appends one row to ``progress.csv`` and writes its numeric scalars to TensorBoard.

        Args:
            row: Mapping column -> value. The first row logged fixes the columns (insertion order); later
                rows may omit columns (written empty) but not add new ones. Non-finite floats are allowed.
            step: Global step for TensorBoard.

        Raises:
            ValueError: If ``row`` has keys that are not among the columns, or is empty on the first call.
            RuntimeError: If the logger is closed.
        """
        self._check_open()
        row = {k: _unwrap(v) for k, v in row.items()}
        payload = b""
        if self.columns is None:
            if not row:
                raise ValueError("the first logged row must have at least one key (it fixes the columns)")
            self.columns = [str(k) for k in row]
            payload += _csv_line(self.columns)
        else:
            known = set(self.columns)
            extra = [k for k in row if k not in known]
            if extra:
                raise ValueError(f"row has keys not in the progress.csv columns (fixed by the first row): {extra}")
        payload += _csv_line([_format_value(row.get(c)) for c in self.columns])
        _write_all(self._file, payload)
        os.fsync(self._file.fileno())
        self.n_rows += 1

        if self._tensorboard:
            if self._tb is None:
                self._open_tb(purge_step=int(step))
            for key, value in row.items():
                # NaN marks "not measured this row" (e.g. evaluation columns between evaluations): TB skips it
                if _is_scalar_number(value) and math.isfinite(float(value)):
                    self._tb.add_scalar(str(key), float(value), global_step=int(step))
        if self._wandb is not None:
            scalars = {str(k): float(v) for k, v in row.items() if _is_scalar_number(v) and math.isfinite(float(v))}
            self._wandb.log(scalars, step=int(step))

    def truncate_after(self, n_rows: int) -> None:
        """Atomically rewrites ``progress.csv`` keeping the header and the first ``n_rows`` data rows.

        A trailing partial line (no newline, e.g. from a crash mid-write) is always dropped.

        Args:
            n_rows: Number of complete data rows to keep.

        Raises:
            ValueError: If ``n_rows`` is negative or larger than the number of complete rows on disk.
        """
        self._check_open()
        if n_rows < 0:
            raise ValueError(f"n_rows must be >= 0, got {n_rows}")
        header, rows, partial = self._read_lines()
        if n_rows > len(rows):
            raise ValueError(f"cannot keep {n_rows} rows: {self.path} only has {len(rows)} complete data rows")
        if n_rows == len(rows) and not partial:
            return
        self._file.close()
        try:
            self._rewrite(header, rows[:n_rows])
        finally:
            self._file = open(self.path, "ab", buffering=0)  # noqa: SIM115
        self.n_rows = n_rows

    def flush(self) -> None:
        """Flushes the TensorBoard writer (CSV rows are already durable)."""
        if self._tb is not None:
            self._tb.flush()

    def close(self) -> None:
        """Closes the CSV file and the TensorBoard writer. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._file.close()
        if self._tb is not None:
            self._tb.close()
            self._tb = None
        if self._wandb is not None:
            self._wandb.finish()
            self._wandb = None

    def __enter__(self) -> RunLogger:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best-effort cleanup
        try:
            self.close()
        except Exception:
            pass


def _to_float(s: str) -> float:
    return math.nan if s == "" else float(s)


def read_progress(path: Path) -> dict[str, np.ndarray]:
    """Reads a ``progress.csv`` into columns.

    Numeric columns become float64 arrays (empty cells -> nan); a column with any non-empty cell that is
    not a number is returned as an array of ``str``. A trailing line without newline is ignored if its
    field count does not match the header (a partial row from a crash).

    Args:
        path: Path to the CSV file.

    Returns:
        Mapping column name -> 1-D array, in header order. Empty for an empty file.
    """
    with open(path, encoding="utf-8", newline="") as f:
        text = f.read()
    lines = text.split("\n")
    records = list(csv.reader(lines[:-1] if lines[-1] == "" else lines))
    if not records:
        return {}
    header, rows = records[0], records[1:]
    if rows and not text.endswith("\n") and len(rows[-1]) != len(header):
        rows = rows[:-1]
    ncol = len(header)
    cells = [[(r[i] if i < len(r) else "") for r in rows] for i in range(ncol)]
    out: dict[str, np.ndarray] = {}
    for name, col in zip(header, cells, strict=True):
        try:
            out[name] = np.array([_to_float(s) for s in col], dtype=np.float64)
        except ValueError:
            out[name] = np.array(col, dtype=str)
    return out
