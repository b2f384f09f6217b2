"""``task-swap``: with probability K, a slot trains on its own task's data relabelled under another train task.

The slot's RL and context batches are drawn as PEARL draws them (its own task's buffers); for a swapped slot the
task it is trained under becomes a uniformly drawn *other* train task, and both batches' rewards are recomputed
under it with the run's reward function. The strategy needs nothing of a family but its pure reward.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from metarelabel.data import MetaBatch, Transitions
from metarelabel.relabel import (
    Relabeler,
    RelabelProbabilityConfig,
    relabel_rewards,
    replace_slots,
    reward_diagnostics,
    standard_batches,
)


@dataclass(frozen=True)
class TaskSwapConfig(RelabelProbabilityConfig):
    """Task-swap relabeling: the per-slot swap probability K (``relabel.k``) and its annealing."""


def _rows(t: Transitions, mask: np.ndarray) -> Transitions:
    """The slots of ``t`` ``[T, ...]`` where ``mask`` ``[T]`` holds."""
    return Transitions(**{f.name: None if (v := getattr(t, f.name)) is None else v[mask] for f in fields(t)})


class TaskSwapRelabeling(Relabeler):
    """See the module docstring."""

    name = "task-swap"
    config_class = TaskSwapConfig
    requires = frozenset()
    cfg: TaskSwapConfig

    def sample(self, task_ids: np.ndarray, rng: np.random.Generator, iteration: int) -> tuple[MetaBatch, dict]:
        c = self.ctx
        rl, context = standard_batches(c, task_ids, rng)
        n_train = len(c.train_tasks)
        swap = self.rng.random(len(task_ids)) < self.cfg.k_at(iteration)
        if n_train < 2:
            swap[:] = False
        tasks = c.train_tasks[task_ids].copy()
        if swap.any():
            other = (task_ids[swap] + self.rng.integers(1, n_train, size=int(swap.sum()))) % n_train
            tasks[swap] = c.train_tasks[other]
            rl = replace_slots(rl, swap, relabel_rewards(c, _rows(rl, swap), tasks[swap], c.rl_reward))
            ctx_rows = relabel_rewards(c, _rows(context, swap), tasks[swap], c.context_reward)
            context = replace_slots(context, swap, ctx_rows)
        info = reward_diagnostics(c, rl, swap, tasks)
        info["relabel/k"] = self.cfg.k_at(iteration)
        return MetaBatch(task_ids, tasks, swap, rl, context), info
