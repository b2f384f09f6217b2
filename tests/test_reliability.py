"""Runs that survive: exact resume, clean interruption, failed writes, NaN detection, strict input checking."""

from __future__ import annotations

import importlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from metarelabel import apply_overrides, make_config, validate
from metarelabel.agents.pearl import PearlAgent
from metarelabel.algorithms import ALGORITHMS
from metarelabel.checkpoint import encode_checkpoint, read_checkpoint
from metarelabel.cli import main
from metarelabel.config import all_keys
from metarelabel.train import CheckpointError, EnvironmentFault, NonFiniteError, TrainingInterrupted, train
from tests.test_config_cli import TINY, tiny_config

train_mod = importlib.import_module("metarelabel.train")  # the package re-exports the function `train`

LONGER = {"collect.num_iterations": "6", "collect.num_train_steps_per_itr": "10", "checkpoint_every": "2"}


def rows(run: Path) -> list[str]:
    """progress.csv rows without the timing columns."""
    header, *body = (run / "progress.csv").read_text().splitlines()
    keep = [i for i, c in enumerate(header.split(",")) if not c.startswith("time/")]
    return [",".join(r.split(",")[i] for i in keep) for r in body]


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("ref") / "run"
    train(tiny_config(**LONGER), run_dir=run, quiet=True)
    return run


def test_interrupt_mid_training_then_resume_is_exact(tmp_path, reference_run, monkeypatch):
    """SIGINT between two gradient steps of iteration 3 -> checkpoint -> resume -> identical rows."""
    run = tmp_path / "run"
    real_step = train_mod.Trainer.train_step
    calls = {"n": 0}

    def step_then_signal(self):
        real_step(self)
        calls["n"] += 1
        if calls["n"] == 35:  # iteration 3, step 5 of 10
            os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(train_mod.Trainer, "train_step", step_then_signal)
    with pytest.raises(TrainingInterrupted):
        train(tiny_config(**LONGER), run_dir=run, quiet=True)
    monkeypatch.setattr(train_mod.Trainer, "train_step", real_step)
    assert len(rows(run)) == 3
    state = read_checkpoint(run / "checkpoints" / "last.pt")
    assert (state["iteration"], state["phase"], state["train_done"]) == (3, "train", 5)
    train(None, run_dir=run, resume=True, quiet=True)
    assert rows(run) == rows(reference_run)


def test_an_htr_ec_run_resumes_exactly(tmp_path, monkeypatch):
    """Episode Clustering's pooled cell buffers go through the checkpoint: interrupted mid-iteration and resumed,
    an htr-ec run writes the rows of the uninterrupted one (relabelling at K = 0.5 from iteration 0)."""
    over = {**TINY, **LONGER, "relabel.k": "0.5"}
    cfg = apply_overrides(make_config("point-robot-far", preset="fast", algo="htr-ec"), over)
    ref = tmp_path / "ref"
    train(cfg, run_dir=ref, quiet=True)
    run = tmp_path / "run"
    real_step = train_mod.Trainer.train_step
    calls = {"n": 0}

    def step_then_signal(self):
        real_step(self)
        calls["n"] += 1
        if calls["n"] == 25:  # iteration 2, step 5 of 10
            os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(train_mod.Trainer, "train_step", step_then_signal)
    with pytest.raises(TrainingInterrupted):
        train(cfg, run_dir=run, quiet=True)
    monkeypatch.setattr(train_mod.Trainer, "train_step", real_step)
    assert read_checkpoint(run / "checkpoints" / "last.pt")["iteration"] == 2
    train(None, run_dir=run, resume=True, quiet=True)
    assert rows(run) == rows(ref)
    assert any(float(x) > 0 for x in _column(ref, "relabel/ec_cells"))


def _column(run: Path, name: str) -> list[str]:
    header, *body = (run / "progress.csv").read_text().splitlines()
    i = header.split(",").index(name)
    return [r.split(",")[i] for r in body]


def _launch(run: Path) -> subprocess.Popen:
    overrides = [f"{k}={v}" for k, v in {**TINY, **LONGER, "collect.num_iterations": "40"}.items()]
    return subprocess.Popen(
        [sys.executable, "-m", "metarelabel.cli", "train", "--run-dir", str(run), "--quiet", *overrides],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait_rows(run: Path, n: int, timeout: float = 120.0) -> None:
    t = time.time()
    while time.time() - t < timeout:
        p = run / "progress.csv"
        if p.exists() and len(p.read_text().splitlines()) > n:
            return
        time.sleep(0.05)
    raise AssertionError("run made no progress")


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_killed_process_resumes_to_identical_rows(tmp_path, sig):
    """kill -9 (lose everything since the last checkpoint) or SIGTERM (checkpoint first), then --resume."""
    ref = tmp_path / "ref"
    ref_proc = _launch(ref)
    run = tmp_path / "run"
    proc = _launch(run)
    _wait_rows(run, 7)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    if sig == signal.SIGTERM:
        assert proc.returncode == 128 + signal.SIGTERM, err
        assert "resume with" in err
    else:
        assert proc.returncode == -signal.SIGKILL
    assert ref_proc.wait(timeout=300) == 0
    assert main(["train", "--resume", str(run), "--quiet"]) == 0
    assert rows(run) == rows(ref)
    assert len(rows(run)) == 40


def test_failed_checkpoint_write_keeps_last_good(tmp_path, monkeypatch):
    run = tmp_path / "run"
    cfg = tiny_config(**{**LONGER, "checkpoint_every": "1"})
    real_replace = os.replace
    count = {"n": 0}

    def replace_fails_on_second_checkpoint(src, dst):
        if str(dst).endswith("last.pt"):
            count["n"] += 1
            if count["n"] == 2:
                raise OSError(28, "No space left on device")
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace_fails_on_second_checkpoint)
    with pytest.raises(EnvironmentFault, match="No space"):
        train(cfg, run_dir=run, quiet=True)
    monkeypatch.setattr(os, "replace", real_replace)
    state = read_checkpoint(run / "checkpoints" / "last.pt")
    assert state["iteration"] == 1
    assert [p.name for p in (run / "checkpoints").iterdir()] == ["last.pt"], "no temp file left behind"
    # and the run resumes from it
    train(None, run_dir=run, resume=True, quiet=True)
    assert len(rows(run)) == 6


def test_corrupted_or_foreign_checkpoint_is_refused(tmp_path, capsys):
    run = tmp_path / "run"
    train(tiny_config(), run_dir=run, quiet=True)
    ckpt = run / "checkpoints" / "last.pt"
    good = ckpt.read_bytes()
    ckpt.write_bytes(good[: len(good) // 2])
    assert main(["train", "--resume", str(run)]) == 2
    assert "truncated or corrupted" in capsys.readouterr().err
    ckpt.write_bytes(good)
    cfg = json.loads((run / "config.json").read_text())
    cfg["agent"]["kl_lambda"] = 0.123
    (run / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="another config"):
        train(None, run_dir=run, resume=True, quiet=True)
    state = read_checkpoint(ckpt)
    state["format"] = 999
    data = encode_checkpoint(state).replace(b'"format": 4', b'"format": 999', 1)
    ckpt.write_bytes(data)
    cfg["agent"]["kl_lambda"] = state["config"]["agent"]["kl_lambda"]
    (run / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="format version 999"):
        train(None, run_dir=run, resume=True, quiet=True)


def test_nan_stops_with_named_loss_and_diagnostic_checkpoint(tmp_path, monkeypatch):
    run = tmp_path / "run"
    real_update = PearlAgent.update
    calls = {"n": 0}

    def poisoned(self, *a, **k):
        info = real_update(self, *a, **k)
        calls["n"] += 1
        if calls["n"] > 3:  # iteration 1 (3 steps per iteration)
            info["train/qf_loss"] = info["train/qf_loss"] * float("nan")
        return info

    monkeypatch.setattr(PearlAgent, "update", poisoned)
    with pytest.raises(NonFiniteError, match=r"loss train/qf_loss at iteration 1"):
        train(tiny_config(**{"collect.num_iterations": "3", "checkpoint_every": "1"}), run_dir=run, quiet=True)
    assert (run / "checkpoints" / "diagnostic_it1.pt").exists()
    assert read_checkpoint(run / "checkpoints" / "last.pt")["iteration"] == 1


def test_existing_run_dir_needs_resume_or_overwrite(tmp_path, capsys):
    run = tmp_path / "run"
    train(tiny_config(), run_dir=run, quiet=True)
    overrides = [f"{k}={v}" for k, v in TINY.items()]
    assert main(["train", "--run-dir", str(run), *overrides]) == 2
    assert "--resume" in capsys.readouterr().err
    assert main(["train", "--resume", str(run), "seed=3"]) == 2


KEYS = sorted({k for a in ALGORITHMS for k in all_keys(make_config("point-robot-far", algo=a))})
BAD_VALUES = st.one_of(
    st.sampled_from(["-1", "0", "-0.5", "1.5", "nan", "abc", "", "[1, 2]", "{}", "none", "1e400", "-1e9"]),
    st.text(max_size=8),
)


@settings(
    max_examples=int(os.environ.get("FUZZ_EXAMPLES", "150")),
    deadline=None,
    derandomize=not os.environ.get("FUZZ_EXAMPLES"),
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(
    key=st.one_of(st.sampled_from(KEYS), st.text(min_size=1, max_size=20).filter(lambda k: "=" not in k)),
    value=BAD_VALUES,
)
def test_fuzzed_config_input_exits_2_without_traceback(key, value, monkeypatch, capsys):
    """Random keys and values: either the config is valid (then it would train) or exit 2 with one line."""
    reached = {}

    def fake_train(cfg, **kw):
        validate(cfg)  # what train() does first, before any work
        reached["cfg"] = cfg

    monkeypatch.setattr(train_mod, "train", fake_train)
    code = main(["train", f"{key}={value}"])
    err = capsys.readouterr().err
    if "cfg" in reached:  # a value that is genuinely valid for that key
        assert code == 0
    else:
        assert code == 2, err
        assert err.startswith("metarelabel: error:") and "Traceback" not in err
        assert len(err.strip().splitlines()) == 1


def test_checkpoint_without_buffers_is_smaller_and_not_resumable(tmp_path):
    full, light = tmp_path / "full", tmp_path / "light"
    train(tiny_config(), run_dir=full, quiet=True)
    train(tiny_config(checkpoint_buffers="false"), run_dir=light, quiet=True)
    assert (light / "checkpoints/last.pt").stat().st_size < (full / "checkpoints/last.pt").stat().st_size
    with pytest.raises(CheckpointError, match="no replay buffers"):
        train(None, run_dir=light, resume=True, quiet=True)
