"""Runs under hostile conditions: crafted and damaged checkpoints, two owners of one run directory, finished runs
resumed, write failures, damaged run files, and malformed command lines (docs/reliability.md)."""

from __future__ import annotations

import hashlib
import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from metarelabel.api import load_run
from metarelabel.checkpoint import MAGIC, CheckpointError, encode_checkpoint, read_checkpoint, write_checkpoint
from metarelabel.cli import main
from metarelabel.train import train
from tests.test_config_cli import tiny_config


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    """A finished tiny run; tests copy it before changing anything."""
    run = tmp_path_factory.mktemp("finished") / "run"
    train(tiny_config(), run_dir=run, quiet=True)
    return run


def copy_run(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("run.lock"))
    return dst


def one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("metarelabel: error:") and "Traceback" not in err, err
    return lines[0]


# --------------------------------------------------------------------------------------------------- checkpoints


class Payload:
    """Unpickling this runs code: it writes ``marker``."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (exec, (f"open({str(self.marker)!r}, 'w').write('ran')",))


def with_header(payload: bytes) -> bytes:
    """A file of the current format around ``payload``, with a correct checksum (what an attacker would write)."""
    header = {"format": 4, "sha256": hashlib.sha256(payload).hexdigest(), "size": len(payload)}
    return MAGIC + json.dumps(header).encode() + b"\n" + payload


@pytest.mark.parametrize("framed", [False, True], ids=["bare-pickle", "valid-header"])
def test_malicious_checkpoint_runs_no_code(tmp_path, finished_run, capsys, framed):
    run = copy_run(finished_run, tmp_path / "run")
    marker = tmp_path / "pwned"
    buf = io.BytesIO()
    torch.save({"format": 4, "agent": Payload(marker), "config_hash": "x"}, buf)
    (run / "checkpoints" / "last.pt").write_bytes(with_header(buf.getvalue()) if framed else buf.getvalue())
    assert main(["train", "--resume", str(run), "--quiet"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert str(run / "checkpoints" / "last.pt") in line
    assert main(["eval", str(run)]) == 2
    one_error_line(capsys.readouterr().err)
    with pytest.raises(CheckpointError, match="may not hold" if framed else "earlier version"):
        load_run(run)
    assert not marker.exists(), "the checkpoint's payload ran"


def test_flipped_bytes_are_refused_naming_the_file(tmp_path, finished_run, capsys):
    run = copy_run(finished_run, tmp_path / "run")
    ckpt = run / "checkpoints" / "last.pt"
    data = bytearray(ckpt.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 16] = bytes(b ^ 0xFF for b in data[mid : mid + 16])
    ckpt.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="SHA-256"):
        read_checkpoint(ckpt)
    for argv in (["train", "--resume", str(run), "--quiet"], ["eval", str(run)]):
        assert main(argv) == 2
        line = one_error_line(capsys.readouterr().err)
        assert str(ckpt) in line and "corrupted" in line


def test_checkpoint_round_trips_arrays_and_refuses_old_format(tmp_path):
    state = {
        "format": 4,
        "b": np.array([True, False]),
        "f": np.arange(6, dtype=np.float32).reshape(2, 3),
        "i": np.array(7, dtype=np.int64),
        "u": np.array(["ab", "c"]),
        "s": np.float64(2.5),
        "nested": [{"t": torch.arange(3)}, (np.zeros((0, 2)),)],
        "rng": np.random.default_rng(3).bit_generator.state,
    }
    path = tmp_path / "c.pt"
    write_checkpoint(state, path)
    back = read_checkpoint(path)
    for k in ("b", "f", "i", "u"):
        assert back[k].dtype == state[k].dtype and back[k].shape == state[k].shape
        assert (back[k] == state[k]).all()
    assert float(back["s"]) == 2.5 and torch.equal(back["nested"][0]["t"], torch.arange(3))
    assert back["nested"][1][0].shape == (0, 2)
    assert back["rng"] == state["rng"]  # 128-bit Python ints survive
    assert [p.name for p in tmp_path.iterdir()] == ["c.pt"], "no temporary file left"
    torch.save({"format": 3}, path)  # what version 3 wrote: a bare torch zip
    with pytest.raises(CheckpointError, match="earlier version"):
        read_checkpoint(path)
    path.write_bytes(encode_checkpoint(state)[:-10])
    with pytest.raises(CheckpointError, match="truncated"):
        read_checkpoint(path)
