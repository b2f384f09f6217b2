"""Runs under hostile conditions: crafted and damaged checkpoints, two owners of one run directory, finished runs
resumed, write failures, damaged run files, and malformed command lines (docs/reliability.md)."""

from __future__ import annotations

import errno
import hashlib
import importlib
import io
import json
import os
import platform
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import metarelabel.checkpoint as ckpt_mod
import metarelabel.io as io_mod
import metarelabel.logger as logger_mod
from metarelabel.agents.pearl import PearlAgent
from metarelabel.api import load_run
from metarelabel.checkpoint import MAGIC, CheckpointError, encode_checkpoint, read_checkpoint, write_checkpoint
from metarelabel.cli import main
from metarelabel.experiments.sweep import ERROR_FILE, execute_point
from metarelabel.train import train
from tests.test_config_cli import TINY, tiny_config

train_mod = importlib.import_module("metarelabel.train")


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
    from metarelabel.extrapolate import main as extrapolate_main

    assert extrapolate_main([str(run)]) == 2
    one_error_line(capsys.readouterr().err)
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


# --------------------------------------------------------------------------------------------------- environment faults


def test_full_disk_exits_3_in_one_line_and_keeps_the_last_checkpoint(tmp_path, monkeypatch, capsys):
    run = tmp_path / "run"
    real = ckpt_mod.atomic_write_bytes
    calls = {"n": 0}

    def fills_up(path, data):
        calls["n"] += 1
        if calls["n"] == 2:  # the second checkpoint
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        real(path, data)

    monkeypatch.setattr(ckpt_mod, "atomic_write_bytes", fills_up)
    overrides = [f"{k}={v}" for k, v in {**TINY, "collect.num_iterations": "3", "checkpoint_every": "1"}.items()]
    assert main(["train", "--run-dir", str(run), "--quiet", *overrides]) == 3
    line = one_error_line(capsys.readouterr().err)
    assert "No space left on device" in line and f"{run / 'checkpoints' / 'last.pt'} is intact" in line
    assert read_checkpoint(run / "checkpoints" / "last.pt")["iteration"] == 1
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["last.pt"]
    monkeypatch.setattr(ckpt_mod, "atomic_write_bytes", real)
    assert main(["train", "--resume", str(run), "--quiet"]) == 0


def test_read_only_run_directory_exits_3(tmp_path, finished_run, monkeypatch, capsys):
    run = copy_run(finished_run, tmp_path / "run")
    (run / "eval.json").unlink()

    def read_only(*a, **k):
        raise OSError(errno.EROFS, "Read-only file system", k.get("dir", "?"))

    monkeypatch.setattr(io_mod.tempfile, "mkstemp", read_only)
    assert main(["train", "--resume", str(run), "--quiet"]) == 3
    assert "Read-only file system" in one_error_line(capsys.readouterr().err)
    monkeypatch.undo()
    read_checkpoint(run / "checkpoints" / "last.pt")
    logger_fail = tmp_path / "run2"

    def disk_full(f, data):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(logger_mod, "_write_all", disk_full)
    assert main(["train", "--run-dir", str(logger_fail), "--quiet", *[f"{k}={v}" for k, v in TINY.items()]]) == 3
    assert "no checkpoint was written yet" in one_error_line(capsys.readouterr().err)


@pytest.mark.parametrize(
    "content",
    [b"\xff\xfe\x00garbage", b"{", b"[]", b'{"seed": "x"}', b'{"env": {"family": "no-such-family"}}', b"[" * 100_000],
    ids=["not-utf8", "truncated", "array", "bad-type", "unregistered-family", "deep"],
)
def test_garbage_config_json_on_resume_and_eval(tmp_path, finished_run, capsys, content):
    run = copy_run(finished_run, tmp_path / "run")
    (run / "config.json").write_bytes(content)
    for argv in (["train", "--resume", str(run), "--quiet"], ["eval", str(run)]):
        assert main(argv) == 2
        assert "config.json" in one_error_line(capsys.readouterr().err)


@pytest.mark.parametrize("damage", ["short", "short-partial", "not-utf8", "missing"])
def test_damaged_progress_csv_is_refused_before_it_is_rewritten(tmp_path, finished_run, capsys, damage):
    run = copy_run(finished_run, tmp_path / "run")
    (run / "eval.json").unlink()
    progress = run / "progress.csv"
    header, first, *_ = progress.read_bytes().splitlines(keepends=True)
    content = {
        "short": header,
        "short-partial": header + first[:10],
        "not-utf8": header + b"\xff\xfe" + first + first,
        "missing": None,
    }[damage]
    if content is None:
        progress.unlink()
    else:
        progress.write_bytes(content)
    assert main(["train", "--resume", str(run), "--quiet"]) == 2
    assert "progress.csv" in one_error_line(capsys.readouterr().err)
    assert (progress.read_bytes() if progress.exists() else None) == content, "refused without rewriting"


def test_interrupt_during_start_up_or_final_plot_is_one_line(tmp_path, monkeypatch, capsys):
    overrides = [f"{k}={v}" for k, v in TINY.items()]

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(train_mod.Trainer, "create", interrupted)
    assert main(["train", "--run-dir", str(tmp_path / "a"), *overrides]) == 130
    assert capsys.readouterr().err.strip() == "metarelabel: interrupted"
    assert not (tmp_path / "a").exists(), "nothing written before the work started"
    monkeypatch.undo()
    import metarelabel.experiments.plot as plot_mod

    monkeypatch.setattr(plot_mod, "plot_runs", interrupted)
    assert main(["train", "--run-dir", str(tmp_path / "b"), "--quiet", *overrides]) == 130
    assert capsys.readouterr().err.strip() == "metarelabel: interrupted"
    json.loads((tmp_path / "b" / "eval.json").read_text())  # whole


def test_nan_at_iteration_0_does_not_point_to_a_missing_checkpoint(tmp_path, monkeypatch, capsys):
    real = PearlAgent.update

    def poisoned(self, *a, **k):
        info = real(self, *a, **k)
        info["train/qf_loss"] = info["train/qf_loss"] * float("nan")
        return info

    monkeypatch.setattr(PearlAgent, "update", poisoned)
    assert main(["train", "--run-dir", str(tmp_path / "r"), "--quiet", *[f"{k}={v}" for k, v in TINY.items()]]) == 1
    line = capsys.readouterr().err.strip()
    assert "iteration 0" in line and "no checkpoint written before" in line and "last.pt" not in line


@pytest.mark.parametrize(
    "args",
    [
        ["agent.policy_lr=inf"],
        ["agent.reward_scale=1e400"],
        ["agent.kl_lambda=inf"],
        ["agent.policy_mean_reg=nan"],
        ["relabel.k=nan", "--algo", "htr-ec"],
        ["--seed", "-1"],
        ["seed=18446744073709551616"],
        ["agent.net_size=1099511627776"],
        ["agent.net_size=1000000", "agent.n_layers=3"],
        ["--family", ""],
        ["--algo", ""],
        ["--run-dir", ""],
        ["--run-dir", "/dev/null"],
        ["--run-dir", "/dev/null/run"],
        ["--run-dir", "x" * 300],
        ["device=cuda:99"],
        ["--device", "gpu"],
    ],
)
def test_values_that_cannot_work_are_refused_before_any_work(tmp_path, monkeypatch, capsys, args):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(train_mod.Trainer, "collect_iteration", lambda self: pytest.fail("work started"))
    assert main(["train", "--quiet", *[f"{k}={v}" for k, v in TINY.items()], *args]) == 2
    one_error_line(capsys.readouterr().err)
    assert list(tmp_path.iterdir()) == [], "nothing written"


# --------------------------------------------------------------------------------------------------- command line


def test_overrides_anywhere_and_device_flag(monkeypatch):
    seen = {}

    def fake_train(cfg, **kw):
        seen["cfg"], seen["kw"] = cfg, kw

    monkeypatch.setattr(train_mod, "train", fake_train)
    argv = ["train", "agent.kl_lambda=0.5", "--run-dir", "X", "collect.meta_batch=3", "--device", "cpu", "seed=4"]
    assert main(argv) == 0
    cfg = seen["cfg"]
    assert (cfg.agent.kl_lambda, cfg.collect.meta_batch, cfg.seed, cfg.device) == (0.5, 3, 4, "cpu")
    assert seen["kw"]["run_dir"] == "X"
    assert main(["train", "a=1", "--run-dir", "X", "--bogus"]) == 2
    assert main(["list", "a=1"]) == 2


def test_unavailable_device_is_one_line(finished_run, capsys):
    dev = "cuda:99" if torch.cuda.is_available() else "cuda"
    assert main(["eval", str(finished_run), "--device", dev]) == 2
    assert "CUDA" in one_error_line(capsys.readouterr().err)
    assert main(["eval", str(finished_run), "--seed", "-1"]) == 2
    one_error_line(capsys.readouterr().err)


def test_version_module_entry_and_meta_json(finished_run, capsys):
    from metarelabel import __version__

    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"metarelabel {__version__}"
    out = subprocess.run(
        [sys.executable, "-m", "metarelabel", "--version"], capture_output=True, text=True, env=_env(), check=True
    )
    assert out.stdout.strip() == f"metarelabel {__version__}"
    meta = json.loads((finished_run / "meta.json").read_text())
    assert meta["library"]["version"] == __version__
    assert meta["python"] == platform.python_version()
    for name, mod in (("torch", torch), ("numpy", np)):
        assert meta["packages"][name] == mod.__version__
    assert set(meta["packages"]) == {"torch", "numpy", "gymnasium", "mujoco"}
    head = subprocess.run(
        ["git", "-C", str(Path(__file__).parent), "rev-parse", "HEAD"], capture_output=True, text=True
    )
    if head.returncode == 0:
        assert meta["library"]["git_commit"] == head.stdout.strip()
        assert isinstance(meta["library"]["git_dirty"], bool)


def test_output_and_config_paths_mean_what_they_say(tmp_path, finished_run, capsys):
    assert main(["plot", str(finished_run), "-o", str(tmp_path)]) == 2  # a directory
    one_error_line(capsys.readouterr().err)
    assert main(["plot", str(finished_run), "-o", str(tmp_path / "curve")]) == 2  # no image suffix
    assert ".png" in one_error_line(capsys.readouterr().err)
    assert not (tmp_path / "curve.png").exists()
    assert main(["plot", str(finished_run), "-o", str(tmp_path / "curve.png")]) == 0
    assert capsys.readouterr().out.strip() == f"wrote {tmp_path / 'curve.png'}" and (tmp_path / "curve.png").is_file()
    (tmp_path / "latin1.json").write_bytes('{"seed": "\xe9"}'.encode("latin-1"))
    (tmp_path / "deep.json").write_text("[" * 100_000)
    for config, says in (
        (tmp_path, "no such file"),
        (tmp_path / "latin1.json", "UTF-8"),
        (tmp_path / "deep.json", "JSON"),
    ):
        assert main(["train", "--config", str(config), "--run-dir", str(tmp_path / "r")]) == 2
        assert says in one_error_line(capsys.readouterr().err)
    assert not (tmp_path / "r").exists()
