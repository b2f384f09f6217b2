"""Output paths of ``eval --json``, ``plot -o`` and ``report -o`` (docs/reliability.md, "Output files"): checked
before any work, one line and the documented status when they cannot be written (2: the path cannot mean what it
must; 3: no file can be created there), and written atomically, so a write that fails after the work leaves no
partial file."""

from __future__ import annotations

import errno
import os
import tempfile
from pathlib import Path

import pytest

import metarelabel.api as api_mod
import metarelabel.experiments.plot as plot_mod
import metarelabel.experiments.report as report_mod
import metarelabel.io as io_mod
from metarelabel.cli import main
from metarelabel.train import train
from tests.test_config_cli import tiny_config


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("outputs") / "run"
    train(tiny_config(), run_dir=run, quiet=True)
    return run


def no_work(monkeypatch) -> None:
    """Every command's work fails the test: a refusal must come before it."""

    def work(*a, **k):
        pytest.fail("the work started before the output was checked")

    monkeypatch.setattr(api_mod, "load_run", work)  # eval: loading the checkpoint is its first step
    monkeypatch.setattr(plot_mod, "plot_runs", work)
    monkeypatch.setattr(report_mod, "write_report", work)


def argv(command: str, run: Path, out: Path) -> list[str]:
    return {
        "eval": ["eval", str(run), "--json", str(out)],
        "plot": ["plot", str(run), "-o", str(out)],
        "report": ["report", str(run), "-o", str(out)],
    }[command]


def one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("metarelabel: error:") and "Traceback" not in err, err
    return lines[0]


@pytest.fixture
def read_only(tmp_path, monkeypatch) -> Path:
    """A directory chmod-ed read-only. Root writes there anyway (CI runs as root), so for root the refusal any
    other user gets from the kernel is injected into the temporary-file creation (the probe's and the write's)."""
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o555)
    if os.geteuid() == 0:
        real = tempfile.mkstemp

        def denied(*a, dir=None, **k):
            if dir is not None and Path(dir).absolute() == d.absolute():
                raise PermissionError(errno.EACCES, "Permission denied", str(Path(dir) / "tmp"))
            return real(*a, dir=dir, **k)

        monkeypatch.setattr(tempfile, "mkstemp", denied)
    yield d
    d.chmod(0o755)


@pytest.mark.parametrize(
    ("command", "where"),
    [("eval", "file-in-it"), ("plot", "file-in-it"), ("report", "file-in-it"), ("report", "it-itself")],
)
def test_a_read_only_place_is_refused_before_any_work_with_status_3(
    finished_run, read_only, monkeypatch, capsys, command, where
):
    """``report -o`` names a directory: a missing one under the read-only place, or the read-only place itself."""
    name = {"eval": "e.json", "plot": "c.png", "report": "report"}[command]
    out = read_only if where == "it-itself" else read_only / name
    no_work(monkeypatch)
    assert main(argv(command, finished_run, out)) == 3
    line = one_error_line(capsys.readouterr().err)
    assert f"cannot write into {read_only}" in line and "Permission denied" in line and "nothing was run" in line
    assert list(read_only.iterdir()) == [], "nothing left behind, not even the probe"


@pytest.mark.parametrize("command", ["eval", "plot", "report"])
def test_a_path_that_is_a_directory_is_refused_before_any_work_with_status_2(
    finished_run, tmp_path, monkeypatch, capsys, command
):
    no_work(monkeypatch)
    if command == "report":  # its -o is a directory: one of the files it writes must not be one
        out = tmp_path / "rep"
        (out / "report.csv").mkdir(parents=True)
        says = "is in the way"
    else:
        out = tmp_path / ("e.json" if command == "eval" else "c.png")
        out.mkdir()
        says = "not a directory"
    assert main(argv(command, finished_run, out)) == 2
    assert says in one_error_line(capsys.readouterr().err)


@pytest.mark.parametrize("command", ["eval", "plot", "report"])
def test_a_missing_parent_that_cannot_be_created_is_refused_before_any_work(
    finished_run, tmp_path, monkeypatch, capsys, command
):
    """Under a file: no directory can be made there. eval and plot want their directory to exist already (a typo
    in it is refused too); report creates its directory, when it can."""
    no_work(monkeypatch)
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    name = {"eval": "e.json", "plot": "c.png", "report": "report"}[command]
    assert main(argv(command, finished_run, blocker / "sub" / name)) == 2
    line = one_error_line(capsys.readouterr().err)
    assert ("does not exist" if command != "report" else f"{blocker} is not a directory") in line
    assert blocker.read_text() == "x"
    assert main(argv(command, finished_run, tmp_path / ("x" * 300) / name)) == 2  # no file system takes it
    one_error_line(capsys.readouterr().err)


@pytest.mark.parametrize("command", ["eval", "plot", "report"])
def test_a_write_that_fails_after_the_work_is_one_line_with_status_3_and_leaves_no_partial_file(
    finished_run, tmp_path, monkeypatch, capsys, command
):
    """The disk fills up while the output is written: half of it was written when ENOSPC came."""
    real = io_mod._atomic_write

    def disk_full(path, write):
        def half(f):
            f.write(b"half a file")
            raise OSError(errno.ENOSPC, "No space left on device", str(path))

        real(path, half)

    monkeypatch.setattr(io_mod, "_atomic_write", disk_full)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    name = {"eval": "e.json", "plot": "c.png", "report": "report"}[command]
    assert main(argv(command, finished_run, out_dir / name)) == 3
    line = one_error_line(capsys.readouterr().err)
    assert "No space left on device" in line and "no partial file is left" in line
    left = [p for p in out_dir.rglob("*") if p.is_file()]
    assert left == [], f"half-written or temporary files left: {left}"
