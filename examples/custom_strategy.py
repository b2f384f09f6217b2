"""A new relabeling strategy and the algorithm that uses it, outside the library (docs/extending.md).

The strategy: with probability K, a task slot of the meta-batch is trained on *another* train task's experience,
relabelled under the slot's own task with the run's reward function (random cross-task relabeling, the simplest
baseline of the relabeling papers). A ``fit`` hook keeps a running estimate of how often relabelled transitions are
rewarded: its value is logged each iteration and saved in checkpoints.

Run it: ``python examples/custom_strategy.py`` (a short PEARL run on the far-goal point robot, about a minute).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from metarelabel import Algorithm, apply_overrides, make_config, register_algorithm, train
from metarelabel.agents.pearl import PearlAgent
from metarelabel.config import ConfigError
from metarelabel.data import MetaBatch
from metarelabel.relabel import (
    Relabeler,
    RelabelProbabilityConfig,
    relabel_rewards,
    replace_slots,
    reward_diagnostics,
    standard_batches,
)


@dataclass(frozen=True)
class RandomRelabelConfig(RelabelProbabilityConfig):
    """Random cross-task relabeling: K (inherited) and the rate of the reward-rate estimate."""

    ema: float = 0.05
    """Step size of the running estimate of the relabelled reward rate (0 < ema <= 1)."""

    def check(self) -> None:
        super().check()
        if not 0.0 < self.ema <= 1.0:
            raise ConfigError(f"ema: must be in (0, 1], got {self.ema!r}")


class RandomTaskRelabeling(Relabeler):
    """With probability K, a slot's RL and context batches come from another train task, relabelled under its own."""

    name = "random-relabel"
    config_class = RandomRelabelConfig
    requires = frozenset()  # only the pure reward, which every family has
    cfg: RandomRelabelConfig

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.reward_rate = 0.0

    def sample(self, task_ids: np.ndarray, rng: np.random.Generator, iteration: int) -> tuple[MetaBatch, dict]:
        c = self.ctx
        relabel = self.rng.random(len(task_ids)) < self.cfg.k_at(iteration)
        rl, context = standard_batches(c, task_ids, rng)
        n_train = len(c.train_tasks)
        if relabel.any() and n_train > 1:
            own = task_ids[relabel]
            source = (own + self.rng.integers(1, n_train, size=own.size)) % n_train  # any task but the slot's own
            targets = c.train_tasks[own]
            rl_x = c.rl.sample(source, c.batch_size, self.rng, c.rl_reward)
            ctx_x = c.rl.sample(source, c.context_size, self.rng, c.context_reward)
            rl = replace_slots(rl, relabel, relabel_rewards(c, rl_x, targets, c.rl_reward))
            context = replace_slots(context, relabel, relabel_rewards(c, ctx_x, targets, c.context_reward))
        else:
            relabel[:] = False
        tasks = c.train_tasks[task_ids]  # the slot's task is its own: only the data is borrowed
        info = reward_diagnostics(self.ctx, rl, relabel, tasks)
        info["relabel/k"] = self.cfg.k_at(iteration)
        return MetaBatch(task_ids, tasks, relabel, rl, context), info

    def fit(self, batch: MetaBatch, iteration: int) -> dict[str, float]:
        if batch.relabeled.any():
            rate = float((batch.rl.reward[batch.relabeled] != 0).mean())
            self.reward_rate += self.cfg.ema * (rate - self.reward_rate)
        return {"relabel/reward_rate_ema": self.reward_rate}

    def state_dict(self) -> dict[str, Any]:
        return {"reward_rate": self.reward_rate}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.reward_rate = float(state["reward_rate"])


# The one registry line: an algorithm is an agent plus a strategy.
ALGORITHM = register_algorithm(
    Algorithm("pearl-random", PearlAgent, RandomTaskRelabeling, "PEARL + random cross-task relabeling (example)"),
    overwrite=True,
)


def demo(run_dir: Path | str, **overrides: Any) -> Path:
    """Train ``pearl-random`` on the far-goal sparse point robot (fast preset) into ``run_dir``."""
    cfg = make_config("point-robot-far", preset="fast", algo="pearl-random")
    cfg = apply_overrides(cfg, {"relabel.k": 0.5, "collect.num_iterations": 10, **overrides})
    return train(cfg, run_dir=run_dir, overwrite=True).run_dir


if __name__ == "__main__":
    demo("runs/examples/pearl-random")
