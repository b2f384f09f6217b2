"""``none``: PEARL's own sampling, nothing relabelled."""

from __future__ import annotations

import numpy as np

from metarelabel.data.types import MetaBatch
from metarelabel.relabel.base import Relabeler, standard_batches


class NoRelabel(Relabeler):
    """PEARL exactly: RL batch from the task's RL buffer, independent context batch from its encoder buffer."""

    name = "none"
    relabels = False

    def sample(
        self, task_ids: np.ndarray, rng: np.random.Generator, iteration: int
    ) -> tuple[MetaBatch, dict[str, float]]:
        rl, ctx = standard_batches(self.ctx, task_ids, rng)
        relabeled = np.zeros(len(task_ids), dtype=bool)
        return MetaBatch(task_ids, self.ctx.train_tasks[task_ids], relabeled, rl, ctx), {}
