"""The last mile of hostile conditions (issue 35, docs/reliability.md): a run directory whose files were turned into
something else (a symlink, a FIFO, a device, a directory), checkpoints with a valid checksum but a wrong structure,
a deleted ``last.pt``, non-finite actions from a diverged agent, and settings that make huge arrays."""

from __future__ import annotations

import os
import shutil
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from metarelabel import apply_overrides, make_config, validate
from metarelabel.api import load_run
from metarelabel.checkpoint import CheckpointError, encode_checkpoint, read_checkpoint
from metarelabel.cli import main
from metarelabel.collect import NonFiniteError, NonFiniteRollout, RolloutRng, rollout
from metarelabel.config.schema import ConfigError
from metarelabel.runlock import RunLock
from metarelabel.train import train
from tests.test_config_cli import TINY, tiny_config, tiny_overrides
from tests.test_hostile import copy_run, one_error_line

WAIT_S = 60.0
"""How long a refusal may take before the test calls it a hang."""


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    """A finished tiny run (2 iterations); tests copy it before changing anything."""
    run = tmp_path_factory.mktemp("finished") / "run"
    train(tiny_config(), run_dir=run, quiet=True)
    return run


def run_within(fn: Any, fifos: list[Path] = ()) -> Any:
    """``fn()`` in a thread; fails (after unblocking any reader of ``fifos``) if it has not returned in WAIT_S."""
    out: dict[str, Any] = {}

    def target() -> None:
        try:
            out["value"] = fn()
        except BaseException as e:  # re-raised in the caller
            out["error"] = e

    t = threading.Thread(target=target, daemon=True)
    t.start()
    t.join(WAIT_S)
    if t.is_alive():
        for f in fifos:  # give a blocked reader its EOF so the thread can end
            with open(f, "wb"):
                pass
        t.join(10)
        pytest.fail(f"blocked for more than {WAIT_S:.0f} s (on a FIFO?)")
    if "error" in out:
        raise out["error"]
    return out["value"]


def snapshot(run: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(run)): p.read_bytes()
        for p in sorted(run.rglob("*"))
        if p.is_file() and not p.is_symlink() and p.name not in ("run.lock", "meta.json")
    }


# --------------------------------------------------------------------------------------------------- the lock


def test_a_symlinked_run_lock_is_refused_and_its_target_untouched(tmp_path, finished_run, capsys):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    run = copy_run(finished_run, tmp_path / "run")
    (run / "run.lock").symlink_to(victim)
    assert run_within(lambda: main(["train", "--resume", str(run), "--quiet"])) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "run.lock is a symlink" in line
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    (fresh / "run.lock").symlink_to(victim)  # a directory holding only its lock is a fresh start
    overrides = [f"{k}={v}" for k, v in TINY.items()]
    assert run_within(lambda: main(["train", "--run-dir", str(fresh), "--quiet", *overrides])) == 2
    assert "run.lock is a symlink" in one_error_line(capsys.readouterr().err)
    (fresh / "run.lock").unlink()
    os.link(victim, fresh / "run.lock")  # a hard link writes into the victim just as well
    assert run_within(lambda: main(["train", "--run-dir", str(fresh), "--quiet", *overrides])) == 2
    assert "hard link" in one_error_line(capsys.readouterr().err)
    assert victim.read_text() == "precious\n", "the lock wrote through a link"


@pytest.mark.parametrize("kind", ["fifo", "directory", "device"])
def test_a_run_lock_that_is_not_a_regular_file_is_refused(tmp_path, kind):
    lock = tmp_path / "run.lock"
    if kind == "fifo":
        os.mkfifo(lock)
    elif kind == "directory":
        lock.mkdir()
    else:
        lock.symlink_to("/dev/null")
    with pytest.raises(ConfigError, match="run.lock is a"):
        run_within(lambda: RunLock.acquire(tmp_path), [lock] if kind == "fifo" else [])


# --------------------------------------------------------------------------------------------- special files


def make_special(path: Path, kind: str, outside: Path) -> None:
    """Turn ``path`` into a FIFO, a symlink to a device, a directory, or a symlink out of the run directory."""
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        shutil.copy(path, outside)  # the same bytes outside the run directory: only the link is wrong
        path.unlink()
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "device":
        path.symlink_to("/dev/zero")  # reading it never ends
    elif kind == "directory":
        path.mkdir()
    else:
        outside.touch()
        path.symlink_to(outside)


KINDS = ["fifo", "device", "directory", "symlink-out"]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("name", ["checkpoints/last.pt", "progress.csv", "meta.json", "config.json"])
def test_a_special_file_in_a_run_is_refused_on_resume_without_blocking(tmp_path, finished_run, capsys, name, kind):
    run = copy_run(finished_run, tmp_path / "run")
    path = run / name
    make_special(path, kind, tmp_path / "outside")
    before = snapshot(run)
    fifos = [path] if kind == "fifo" else []
    assert run_within(lambda: main(["train", "--resume", str(run), "--quiet"]), fifos) == 2
    line = one_error_line(capsys.readouterr().err)
    assert Path(name).name in line and "refused" in line, line
    assert snapshot(run) == before, "a refused resume changed the run"


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("name", ["checkpoints/last.pt", "config.json"])
def test_a_special_file_in_a_run_is_refused_by_eval_without_blocking(tmp_path, finished_run, capsys, name, kind):
    run = copy_run(finished_run, tmp_path / "run")
    path = run / name
    make_special(path, kind, tmp_path / "outside")
    fifos = [path] if kind == "fifo" else []
    assert run_within(lambda: main(["eval", str(run)]), fifos) == 2
    line = one_error_line(capsys.readouterr().err)
    assert Path(name).name in line and "refused" in line, line
    with pytest.raises((ConfigError, CheckpointError), match="refused"):
        run_within(lambda: load_run(run), fifos)


def test_a_symlink_inside_the_run_directory_is_followed(tmp_path, finished_run):
    run = copy_run(finished_run, tmp_path / "run")
    ckpt = run / "checkpoints" / "last.pt"
    ckpt.rename(run / "checkpoints" / "it2.pt")
    ckpt.symlink_to("it2.pt")
    assert load_run(run).split.test.shape[0] == 2
    train(None, run_dir=run, resume=True, quiet=True)  # finished: nothing retrained


# --------------------------------------------------------------------------------------------- crafted checkpoints


def _first_weight(state: dict[str, Any]) -> str:
    return next(k for k, v in state["agent"]["modules"].items() if v.ndim == 2)


def _craft(state: dict[str, Any], how: str) -> None:
    if how.startswith("no-"):
        del state[how[3:]]
    elif how == "wrong-shaped-weight":
        k = _first_weight(state)
        w = state["agent"]["modules"][k]
        state["agent"]["modules"][k] = torch.zeros(w.shape[0] + 1, w.shape[1])
    elif how == "missing-weight":
        del state["agent"]["modules"][_first_weight(state)]
    elif how == "wrong-shaped-adam-moment":
        entry = next(iter(state["agent"]["critic_optim"]["state"].values()))
        entry["exp_avg"] = torch.zeros(3, 3, 3)
    elif how == "float-iteration":
        state["iteration"] = 1.5
    elif how == "string-iteration":
        state["iteration"] = "1"
    elif how == "negative-iteration":
        state["iteration"], state["log_rows"] = -1, -1
    elif how == "negative-iteration-only":  # the old code resumed this and appended duplicate rows
        state["iteration"] = -1
    elif how == "iteration-past-the-end":
        state["iteration"], state["log_rows"] = 7, 7
    elif how == "log-rows-not-iteration":
        state["log_rows"] = 0
    elif how == "unknown-phase":
        state["phase"] = "explode"
    elif how == "wrong-shaped-split":
        state["split"]["test"] = np.zeros((5, 7))
    elif how == "truncated-rng-state":
        name = next(k for k, v in state["rngs"].items() if isinstance(v, torch.Tensor))
        state["rngs"][name] = state["rngs"][name][:10]
    elif how == "extra-key":
        state["surprise"] = 1
    elif how == "buffers-of-the-wrong-kind":
        state["rl_buffer"] = [1, 2, 3]
    elif how == "wrong-shaped-buffer":
        state["rl_buffer"]["obs"] = np.zeros((1, 1, 1), np.float32)
    else:
        raise AssertionError(how)


CRAFTED = [
    "no-agent",
    "no-rngs",
    "no-split",
    "wrong-shaped-weight",
    "missing-weight",
    "wrong-shaped-adam-moment",
    "float-iteration",
    "string-iteration",
    "negative-iteration",
    "negative-iteration-only",
    "iteration-past-the-end",
    "log-rows-not-iteration",
    "unknown-phase",
    "wrong-shaped-split",
    "truncated-rng-state",
    "extra-key",
    "buffers-of-the-wrong-kind",
    "wrong-shaped-buffer",
]


@pytest.mark.parametrize("how", CRAFTED)
def test_a_crafted_checkpoint_with_a_valid_checksum_is_refused_on_resume(tmp_path, finished_run, capsys, how):
    run = copy_run(finished_run, tmp_path / "run")
    ckpt = run / "checkpoints" / "last.pt"
    state = read_checkpoint(ckpt)
    _craft(state, how)
    ckpt.write_bytes(encode_checkpoint(state))  # a valid header and checksum around the changed state
    before = snapshot(run)
    assert main(["train", "--resume", str(run), "--quiet"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert str(ckpt) in line and "does not fit its run" in line, line
    assert snapshot(run) == before, "a refused checkpoint changed the run (progress.csv rows appended?)"


@pytest.mark.parametrize("how", ["no-agent", "no-split", "wrong-shaped-weight", "missing-weight", "float-iteration"])
def test_a_crafted_checkpoint_with_a_valid_checksum_is_refused_by_eval(tmp_path, finished_run, capsys, how):
    run = copy_run(finished_run, tmp_path / "run")
    ckpt = run / "checkpoints" / "last.pt"
    state = read_checkpoint(ckpt)
    _craft(state, how)
    ckpt.write_bytes(encode_checkpoint(state))
    assert main(["eval", str(run)]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert str(ckpt) in line and "does not fit its run" in line, line


def test_a_genuine_checkpoint_passes_the_schema(tmp_path, finished_run):
    run = copy_run(finished_run, tmp_path / "run")
    ckpt = run / "checkpoints" / "last.pt"
    state = read_checkpoint(ckpt)
    assert state["iteration"] == state["log_rows"] == 2
    load_run(run)  # eval of the genuine checkpoint
    train(None, run_dir=run, resume=True, quiet=True)


# --------------------------------------------------------------------------------------------- a deleted last.pt


def test_a_run_whose_last_checkpoint_was_deleted_is_refused_not_restarted(tmp_path, finished_run, capsys):
    run = copy_run(finished_run, tmp_path / "run")
    (run / "checkpoints" / "last.pt").unlink()
    before = snapshot(run)
    assert main(["train", "--resume", str(run), "--quiet"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "last.pt is missing" in line and "progress.csv has 2 rows" in line and "--run-dir" in line, line
    assert snapshot(run) == before


def test_a_run_stopped_before_its_first_row_still_restarts(tmp_path, finished_run):
    run = copy_run(finished_run, tmp_path / "run")
    (run / "checkpoints" / "last.pt").unlink()
    header = (run / "progress.csv").read_bytes().split(b"\n")[0] + b"\n"
    (run / "progress.csv").write_bytes(header)  # killed before the first row (and checkpoint): nothing is lost
    train(None, run_dir=run, resume=True, quiet=True)
    assert read_checkpoint(run / "checkpoints" / "last.pt")["iteration"] == 2


# --------------------------------------------------------------------------------------------- non-finite actions


def test_non_finite_actions_of_a_diverged_mier_stop_training_with_the_nan_guard(tmp_path, capsys):
    run = tmp_path / "run"
    over = {**tiny_overrides("mier"), "collect.num_steps_posterior": "0", "tensorboard": "false"}
    args = ["train", "--algo", "mier", "--run-dir", str(run), "--quiet", *[f"{k}={v}" for k, v in over.items()]]
    assert main([*args, "agent.fast_adapt_lr=1e308"]) == 1
    line = one_error_line(capsys.readouterr().err)
    assert "non-finite action in collection at iteration 0" in line and "diagnostic" in line, line
    assert (run / "checkpoints" / "diagnostic_it0.pt").is_file()
    assert not (run / "checkpoints" / "last.pt").exists()


def test_eval_of_a_checkpoint_with_nan_weights_stops_with_the_nan_guard(tmp_path, finished_run, capsys):
    run = copy_run(finished_run, tmp_path / "run")
    ckpt = run / "checkpoints" / "last.pt"
    state = read_checkpoint(ckpt)
    for k, v in state["agent"]["modules"].items():
        if k.startswith("policy") and v.is_floating_point():
            state["agent"]["modules"][k] = v * float("nan")
    ckpt.write_bytes(encode_checkpoint(state))
    with pytest.raises(NonFiniteError, match=r"non-finite action in the evaluation of .*parameter policy") as e:
        load_run(run).evaluate()
    assert "\n" not in str(e.value)
    assert main(["eval", str(run)]) == 1  # and through the CLI: the same one line, the NaN guard's status
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("metarelabel: error: non-finite action in the evaluation of")


class _Agent:
    """Wraps a real agent; its actions are replaced by ``value`` from step ``at`` on."""

    def __init__(self, agent: Any, value: float, at: int) -> None:
        self._agent, self.value, self.at, self.t = agent, value, at, 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self._agent, name)

    def act(self, *a: Any, **k: Any) -> Any:
        out = self._agent.act(*a, **k)
        self.t += 1
        if self.t > self.at:
            out.action[0, 0] = self.value
        return out


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_rollout_stops_at_a_non_finite_action_before_the_env_sees_it(value):
    from metarelabel.algorithms import get_algorithm
    from metarelabel.envs.registry import make_family

    cfg = tiny_config()
    family = make_family(cfg.env.family, **cfg.env.params)
    agent = get_algorithm(cfg.algo).agent.build(family.obs_dim, family.action_dim, cfg.agent, torch.device("cpu"))
    env = family.make_env(2)
    seen: list[np.ndarray] = []
    real_step = env.step
    env.step = lambda a: (seen.append(a.copy()), real_step(a))[1]  # type: ignore[method-assign]
    tasks = family.sample_tasks(np.random.default_rng(0), 2, 1).train
    gen = torch.Generator()
    rng = RolloutRng(np.random.default_rng(0), gen)
    with pytest.raises(NonFiniteRollout, match="non-finite action at step 3") as e:
        rollout(env, _Agent(agent, value, 3), tasks, agent.prior(2).sample(gen), family.horizon, rng)  # type: ignore[arg-type]
    assert e.value.what == "action" and len(seen) == 3 and all(np.isfinite(a).all() for a in seen)


# --------------------------------------------------------------------------------------------- array sizes


@pytest.mark.parametrize(
    ("algo", "key", "value"),
    [
        ("htr-ec", "relabel.ec_exploration_ratio", "1e12"),
        ("htr-ec", "relabel.ec_exploration_ratio", "101"),
        ("htr-ec", "relabel.ec_max_cells", "2147483647"),
        ("hfr", "relabel.utility_batch_size", "2147483647"),
        ("hfr", "relabel.log_z_samples", "100000"),
    ],
)
def test_settings_that_size_an_array_are_bounded_at_validation(tmp_path, monkeypatch, capsys, algo, key, value):
    import importlib

    train_mod = importlib.import_module("metarelabel.train")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(train_mod.Trainer, "collect_iteration", lambda self: pytest.fail("work started"))
    over = [f"{k}={v}" for k, v in tiny_overrides(algo).items()]
    assert main(["train", "--algo", algo, "--quiet", *over, f"{key}={value}"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert key in line and "at most" in line, line
    assert list(tmp_path.iterdir()) == [], "nothing written"


def test_the_bounds_admit_the_defaults_and_their_edges():
    for algo, over in (
        ("htr-ec", {"relabel.ec_exploration_ratio": "100", "relabel.ec_max_cells": "65536"}),
        ("hfr", {"relabel.utility_batch_size": "65536", "relabel.log_z_samples": "4096"}),
    ):
        validate(
            apply_overrides(make_config("point-robot", preset="fast", algo=algo), {**tiny_overrides(algo), **over})
        )


def test_a_non_finite_value_in_the_evaluation_of_a_training_run_stops_it_with_the_nan_guard(tmp_path, monkeypatch):
    import importlib

    train_mod = importlib.import_module("metarelabel.train")

    def diverged(*a: Any, **k: Any) -> Any:
        raise NonFiniteRollout("observation", 4)

    monkeypatch.setattr(train_mod, "evaluate_train_test", diverged)
    run = tmp_path / "run"
    with pytest.raises(NonFiniteError, match=r"non-finite observation in evaluation at iteration 0; no checkpoint"):
        train(tiny_config(), run_dir=run, quiet=True)
    assert (run / "checkpoints" / "diagnostic_it0.pt").is_file()
