"""The worked example of docs/extending.md runs: a new strategy with its own settings and fit hook, registered as
a new algorithm, trains end to end and relabels as it says."""

from __future__ import annotations

import runpy
from pathlib import Path

import numpy as np
import pytest

from metarelabel import apply_overrides, make_config, validate
from metarelabel.algorithms import ALGORITHMS
from metarelabel.cli import main
from metarelabel.config import ConfigError
from metarelabel.logger import read_progress
from tests.test_config_cli import TINY

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.fixture
def example():
    """Load examples/custom_strategy.py (which registers its algorithm) and restore the registry afterwards."""
    before = dict(ALGORITHMS)
    try:
        yield runpy.run_path(str(EXAMPLES / "custom_strategy.py"), run_name="custom_strategy")
    finally:
        ALGORITHMS.clear()
        ALGORITHMS.update(before)


def test_custom_strategy_trains_and_logs_its_fit_diagnostics(example, tmp_path, capsys):
    run = example["demo"](tmp_path / "run", **{**TINY, "relabel.k": "1.0"})
    cols = read_progress(run / "progress.csv")
    assert len(cols["Iteration"]) == 2 and (cols["relabel/fraction"] == 1.0).all()
    assert np.isfinite(cols["relabel/reward_rate_ema"]).all()
    assert main(["list"]) == 0 and "pearl-random" in capsys.readouterr().out
    cfg = make_config("point-robot-far", algo="pearl-random")
    with pytest.raises(ConfigError, match="not a setting of pearl-random"):
        apply_overrides(cfg, {"relabel.hindsight_state": "future"})
    with pytest.raises(ConfigError, match=r"relabel.ema: must be in \(0, 1\]"):
        validate(apply_overrides(cfg, {"relabel.ema": "0"}))


def test_custom_strategy_relabels_other_tasks_data_under_the_slot_task(example):
    from metarelabel.train import Trainer

    cfg = apply_overrides(make_config("point-robot-far", algo="pearl-random"), {**TINY, "relabel.k": "1.0"})
    tr = Trainer.create(cfg)
    tr.collect_iteration()
    ids = np.array([0, 1, 2, 3])
    batch, info = tr.relabeler.sample(ids, np.random.default_rng(0), iteration=0)
    assert batch.relabeled.all() and info["relabel/fraction"] == 1.0
    np.testing.assert_array_equal(batch.tasks, tr.split.train[ids])
    for part, kind in ((batch.rl, cfg.reward.rl), (batch.context, cfg.reward.context)):
        expected = tr.family.reward(batch.tasks[:, None, :], part.obs, part.action, part.next_obs, kind)
        np.testing.assert_allclose(part.reward, expected, atol=1e-6)
    before = tr.relabeler.reward_rate
    tr.relabeler.fit(batch, 0)
    state = tr.relabeler.state_dict()
    assert state["reward_rate"] == pytest.approx(before + 0.05 * (float((batch.rl.reward != 0).mean()) - before))
