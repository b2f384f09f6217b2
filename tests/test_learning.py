"""Learning test (runs in CI): PEARL with dense reward on the point robot must learn to adapt within minutes.

Reference points for the threshold, dense return over a 20-step episode, mean over the 20 test tasks:
an untrained agent scores about -19; the best task-agnostic policy (no adaptation; found when the latent
collapses) about -15.7. Passing needs the posterior to carry the task.
"""

from __future__ import annotations

import pytest

from metarelabel import apply_overrides, make_config, train

THRESHOLD = -13.0


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:agent.precision=bf16")  # emulated (slower) where the CPU has no native bf16
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_pearl_dense_point_robot_learns(tmp_path, precision):
    """fp32, and the bf16 autocast mode against the same threshold (docs/performance.md)."""
    cfg = make_config("point-robot", preset="fast", seed=0)
    cfg = apply_overrides(
        cfg,
        {
            "agent.precision": precision,
            "collect.num_iterations": "32",
            "eval.every": "100",
            "eval.num_evals": "2",
            "progress_bar": "false",
            "tensorboard": "false",
        },
    )
    result = train(cfg, run_dir=tmp_path / "run", quiet=True)
    ret = result.final_eval["AverageReturn_all_test_tasks"]
    first = result.final_eval["eval_test/return_first"]
    assert ret > THRESHOLD, f"test return {ret:.2f} <= {THRESHOLD}"
    # adaptation, not just a better task-agnostic policy: the last trajectory beats the prior-z first one
    assert ret > first + 1.0, f"no adaptation: last {ret:.2f} vs first {first:.2f}"
