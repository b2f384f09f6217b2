"""Public extension points and plugins: the example plugin package (examples/plugin) is installed into a temporary
directory with pip and found through its ``metarelabel.plugins`` entry point by ``list``, ``train``, ``sweep`` and
``eval`` in fresh processes; the loader reports a broken plugin on one line; registration checks its input; the
plugin's strategy relabels as it says."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest

from metarelabel import plugins
from metarelabel.algorithms import ALGORITHMS, STRATEGIES, get_strategy
from metarelabel.config.presets import PRESETS, make_config
from metarelabel.envs import registry
from metarelabel.extend import register_family, register_strategy
from metarelabel.logger import read_progress
from metarelabel.relabel import NoRelabel
from tests.test_config_cli import TINY

ROOT = Path(__file__).resolve().parents[1]
PLUGIN = ROOT / "examples" / "plugin"
CLI = "import json, sys; from metarelabel.cli import main; print('exit', [main(a) for a in json.loads(sys.argv[1])])"
"""A fresh process that runs ``metarelabel`` commands (a JSON list of argument lists) and prints their exit codes."""


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """The example plugin, installed with pip into a temporary target directory (the shared venv is untouched)."""
    tmp = tmp_path_factory.mktemp("plugin")
    src = shutil.copytree(PLUGIN, tmp / "src")  # build in a copy: pip leaves build/ and egg-info next to the source
    target = tmp / "site"
    cmd = [sys.executable, "-m", "pip", "install", "--quiet", "--disable-pip-version-check", "--no-deps"]
    cmd += ["--no-build-isolation", "--no-index", "--target", str(target), str(src)]
    subprocess.run(cmd, check=True, capture_output=True)
    assert (next(target.glob("*.dist-info")) / "entry_points.txt").read_text().count("metarelabel.plugins") == 1
    return target


def _cli(site: Path, *commands: list[str], cwd: Path) -> str:
    """stdout of ``commands`` run one after the other in one fresh process; every one must exit 0."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "src"), str(site)])}
    env.pop(plugins.DISABLE_ENV, None)
    cmd = [sys.executable, "-c", CLI, json.dumps(commands)]
    out = subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True)
    assert out.returncode == 0 and f"exit {[0] * len(commands)}" in out.stdout, out.stderr[-3000:] + out.stdout
    return out.stdout


def test_installed_plugin_is_listed_trained_swept_and_evaluated_through_the_cli(site, tmp_path):
    run = tmp_path / "run"
    tiny = [f"{k}={v}" for k, v in TINY.items()]
    train = ["train", "--family", "example-line", "--algo", "pearl-swap", "--run-dir", str(run), "relabel.k=1.0"]
    out = _cli(site, ["list"], [*train, *tiny, "--quiet"], cwd=tmp_path)
    assert "example-line" in out and "presets: fast, paper" in out
    assert "pearl-swap" in out and "TaskSwapRelabeling" in out
    cols = read_progress(run / "progress.csv")
    assert len(cols["Iteration"]) == 2 and (cols["relabel/fraction"] == 1.0).all()
    spec = tmp_path / "sweep.toml"
    fixed = "\n".join(f'"{k}" = "{v}"' for k, v in TINY.items())
    spec.write_text(
        f'family = "example-line"\npreset = "fast"\nalgos = ["pearl-swap", "htr-ser"]\nseeds = [0, 1]\n'
        f'root = "{tmp_path / "sw"}"\n[axes]\n"relabel.k" = [0.2, 0.8]\n[overrides]\n{fixed}\n'
    )
    # another fresh process: evaluate the run, plan a sweep over the plugin's family and algorithm
    out = _cli(site, ["eval", str(run), "--num-evals", "1"], ["sweep", str(spec), "--dry-run"], cwd=tmp_path)
    assert "Evaluation of" in out and "test " in out
    assert out.count("pearl-swap/") == 4 and "k=0.8" in out
    # (a sweep's spawned workers rebuild each point's config with from_dict, which loads the plugins the same way)


@pytest.fixture
def restore_registries():
    """Registries and the loader's state as they were before the test (which may register or load plugins)."""
    tables = (registry.FAMILIES, PRESETS, ALGORITHMS, STRATEGIES, plugins.LOADED, plugins.PLUGIN_ERRORS)
    saved = [dict(t) for t in tables]
    state = dict(plugins._state)
    yield
    for table, before in zip(tables, saved, strict=True):
        table.clear()
        table.update(before)
    plugins._state.update(state)


CALLS: list[str] = []


def fake_register() -> None:
    """An entry point's target: registers a family without presets (the generic ones apply)."""
    from metarelabel.envs.point_robot import PointRobot

    CALLS.append("called")
    register_family("fake-robot", PointRobot)


def _entry_points(*specs: tuple[str, str]):
    return lambda: [metadata.EntryPoint(n, v, plugins.ENTRY_POINT_GROUP) for n, v in specs]


def test_loader_calls_each_plugin_once_and_reports_a_broken_one_on_one_line(restore_registries, monkeypatch):
    monkeypatch.setattr(
        plugins, "_entry_points", _entry_points(("good", "tests.test_plugins:fake_register"), ("bad", "no_such_mod:x"))
    )
    monkeypatch.delenv(plugins.DISABLE_ENV, raising=False)
    plugins._state["done"] = False
    CALLS.clear()
    with pytest.warns(plugins.PluginWarning, match=r"plugin 'bad' \(no_such_mod:x\) failed to load: ModuleNotFound"):
        assert "fake-robot" in registry.family_names()
    assert CALLS == ["called"] and list(plugins.LOADED) == ["good"] and "\n" not in plugins.PLUGIN_ERRORS["bad"]
    registry.family_names()
    make_config("point-robot")
    assert CALLS == ["called"]  # once per process
    cfg = make_config("fake-robot", preset="fast")  # the generic fast preset: family defaults, dense reward
    assert cfg.env.n_train_tasks is None and cfg.reward.rl == cfg.reward.eval == "dense"
    assert cfg.collect.num_iterations == 40 and make_config("fake-robot", preset="paper").agent.net_size == 300


def test_plugins_can_be_switched_off(restore_registries, monkeypatch):
    monkeypatch.setattr(plugins, "_entry_points", _entry_points(("good", "tests.test_plugins:fake_register")))
    monkeypatch.setenv(plugins.DISABLE_ENV, "1")
    plugins._state["done"] = False
    CALLS.clear()
    assert "fake-robot" not in registry.family_names() and CALLS == []


def test_registration_checks_its_input_and_leaves_the_registries_unchanged_on_error(restore_registries):
    from metarelabel.envs.point_robot import PointRobot

    before = (set(registry.FAMILIES), set(PRESETS))
    with pytest.raises(TypeError, match="presets of 'x'"):
        register_family("x", PointRobot, presets={"fast": "not callable"})  # type: ignore[dict-item]
    with pytest.raises(ValueError, match="already registered"):
        register_family("point-robot", PointRobot)
    assert (set(registry.FAMILIES), set(PRESETS)) == before
    with pytest.raises(ValueError, match="already registered"):

        class Other(NoRelabel):
            name = "htr-ec"

        register_strategy(Other)
    with pytest.raises(TypeError, match="Relabeler subclass"):
        register_strategy(int)  # type: ignore[arg-type]
    assert get_strategy("none") is NoRelabel
    with pytest.raises(Exception, match="did you mean 'htr-ec'"):
        get_strategy("htr-ecc")


def test_plugin_strategy_swaps_tasks_and_recomputes_rewards_under_them(restore_registries, monkeypatch):
    from metarelabel import apply_overrides
    from metarelabel.train import Trainer

    monkeypatch.syspath_prepend(str(PLUGIN))
    import metarelabel_example_plugin

    metarelabel_example_plugin.register()
    cfg = apply_overrides(make_config("example-line", algo="pearl-swap"), {**TINY, "relabel.k": "0.5"})
    tr = Trainer.create(cfg)
    tr.collect_iteration()
    ids = np.array([0, 1, 2, 3, 0, 1, 2, 3])
    batch, info = tr.relabeler.sample(ids, np.random.default_rng(0), iteration=0)
    own = tr.split.train[ids]
    swapped = batch.relabeled
    assert 0 < swapped.sum() < len(ids) and info["relabel/fraction"] == swapped.mean()
    np.testing.assert_array_equal(batch.tasks[~swapped], own[~swapped])
    assert (batch.tasks[swapped] != own[swapped]).all()  # another train task, never the slot's own
    assert all(any((t == tr.split.train).all(-1)) for t in batch.tasks)
    assert cfg.reward.rl == cfg.reward.context == "dense"
    for part in (batch.rl, batch.context):
        expected = -np.abs(part.next_obs[..., 0] - batch.tasks[:, None, 0])  # dense -|x' - g|, by hand
        np.testing.assert_allclose(part.reward, expected, atol=1e-6)
