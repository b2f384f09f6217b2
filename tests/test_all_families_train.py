"""PEARL runs end to end on every registered task family (tiny budget: the wiring, not the learning)."""

from __future__ import annotations

import json

import pytest

from metarelabel import apply_overrides, make_config, train
from metarelabel.envs.registry import family_names
from tests.test_config_cli import TINY


@pytest.mark.parametrize("family", family_names())
def test_pearl_end_to_end(tmp_path, family):
    cfg = make_config(family, preset="fast")
    overrides = {
        **TINY,
        "collect.num_iterations": "1",
        "collect.num_tasks_sample": "1",
        "eval.num_steps_per_eval": "1",
        "tensorboard": "false",
    }
    if family in ("cheetah-dir", "ant-dir"):  # two-task families: the split is fixed at 2 / 2
        overrides.pop("env.n_train_tasks")
        overrides.pop("env.n_test_tasks")
    result = train(apply_overrides(cfg, overrides), run_dir=tmp_path / "run", quiet=True)
    summary = json.loads((result.run_dir / "eval.json").read_text())["summary"]
    assert "AverageReturn_all_test_tasks" in summary
    assert result.final_eval["AverageReturn_all_test_tasks"] == summary["AverageReturn_all_test_tasks"]
