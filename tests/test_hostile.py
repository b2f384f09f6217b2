"""Runs under hostile conditions: crafted and damaged checkpoints, two owners of one run directory, finished runs
resumed, write failures, damaged run files, and malformed command lines (docs/reliability.md)."""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from metarelabel.api import load_run
from metarelabel.checkpoint import MAGIC, CheckpointError, encode_checkpoint, read_checkpoint, write_checkpoint
from metarelabel.cli import main
from metarelabel.experiments.sweep import ERROR_FILE, execute_point
from metarelabel.train import train
from tests.test_config_cli import TINY, tiny_config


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


# --------------------------------------------------------------------------------------------------- one owner

HOLD = (
    "import sys, time; from metarelabel.runlock import RunLock; lock = RunLock.acquire(sys.argv[1]); "
    "print('held', flush=True); time.sleep(120)"
)


def _env() -> dict[str, str]:
    src = str(Path(__file__).resolve().parents[1] / "src")
    return {**os.environ, "PYTHONPATH": os.pathsep.join([src, os.environ.get("PYTHONPATH", "")])}


def test_a_directory_in_use_is_refused_and_kill_9_leaves_no_stale_lock(tmp_path, finished_run, capsys):
    run = copy_run(finished_run, tmp_path / "run")
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(run)], stdout=subprocess.PIPE, text=True, env=_env())
    try:
        assert holder.stdout.readline().strip() == "held"
        assert main(["train", "--resume", str(run), "--quiet"]) == 2
        line = one_error_line(capsys.readouterr().err)
        assert f"in use by pid {holder.pid}" in line
        overrides = [f"{k}={v}" for k, v in TINY.items()]
        assert main(["train", "--run-dir", str(run), "--overwrite", "--quiet", *overrides]) == 2
        assert f"in use by pid {holder.pid}" in one_error_line(capsys.readouterr().err)
        res = execute_point({"run_dir": str(run), "action": "resume", "config": {}, "label": "p"})
        assert res["status"] == "failed" and "RunDirBusy" in res["error"]
        assert not (run / ERROR_FILE).exists(), "nothing written into a directory another process owns"
        assert (run / "config.json").is_file() and (run / "checkpoints" / "last.pt").is_file()
    finally:
        holder.kill()  # SIGKILL: no clean-up code runs in the holder
        holder.wait()
    assert str(holder.pid) in (run / "run.lock").read_text(), "the dead holder's record is still in the file"
    assert main(["train", "--resume", str(run), "--quiet"]) == 0  # ... and yet the lock is free


def test_two_fresh_starts_on_one_directory_one_wins(tmp_path):
    run = tmp_path / "run"
    overrides = [f"{k}={v}" for k, v in TINY.items()]
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "metarelabel", "train", "--run-dir", str(run), "--quiet", f"seed={s}", *overrides],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=_env(),
        )
        for s in (0, 1)
    ]
    outs = [p.communicate(timeout=300) for p in procs]
    codes = sorted(p.returncode for p in procs)
    assert codes == [0, 2], outs
    loser = next(i for i, p in enumerate(procs) if p.returncode == 2)
    winner = 1 - loser
    assert "in use by" in outs[loser][1] or "exists" in outs[loser][1]
    assert json.loads((run / "config.json").read_text())["seed"] == winner


# --------------------------------------------------------------------------------------------------- finished runs


def test_resuming_a_finished_run_keeps_its_results(tmp_path, finished_run, capsys):
    run = copy_run(finished_run, tmp_path / "run")
    before = {n: (run / n).read_bytes() for n in ("eval.json", "progress.csv", "config.json")}
    assert main(["train", "--resume", str(run), "--quiet"]) == 0
    assert "already finished" in capsys.readouterr().out
    assert {n: (run / n).read_bytes() for n in before} == before
    (run / "eval.json").unlink()  # a signal after the final checkpoint, before eval.json
    assert main(["train", "--resume", str(run), "--quiet"]) == 0
    assert (run / "eval.json").read_bytes() == before["eval.json"], "rewritten whole, from the stored evaluation"
    meta = json.loads((run / "meta.json").read_text())
    assert len(meta["resumes"]) == 2


def test_eval_json_records_the_protocol_it_ran(tmp_path, finished_run, capsys):
    out = tmp_path / "e.json"
    assert main(["eval", str(finished_run), "--num-evals", "4", "--steps-per-eval", "40", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["protocol"]["num_evals"] == 4 and data["protocol"]["num_steps_per_eval"] == 40
    for split in ("train", "test"):
        assert {len(task) for task in data["returns"][split]} == {4}
    assert main(["eval", str(finished_run), "--json", str(tmp_path / "missing" / "e.json")]) == 2
    assert "does not exist" in one_error_line(capsys.readouterr().err)
    assert main(["eval", str(finished_run), "--json", str(tmp_path)]) == 2
    assert "not a directory" in one_error_line(capsys.readouterr().err)
