"""MQL's sampling: PEARL's RL batch with each transition's history window (``Transitions.history``).

Nothing is relabelled. Each RL transition of a slot comes with the ``H + 1`` elements ``(a, r, s)`` of its episode
ending at itself, oldest first, zero before the episode's start (``H`` = the agent's ``history_length``; ``r`` of
the context reward kind, as the rollouts' windows): the actor and critic read the first ``H`` (the history before
``s``), the TD target the last ``H`` (the history before ``s'``). The context batch is drawn as PEARL's (MQL does not
use it). :meth:`HistorySampling.adaptation_data` draws meta-training transitions the same way for MQL's test-time
adaptation.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from metarelabel.data.replay import TaskReplay
from metarelabel.data.types import MetaBatch, Transitions
from metarelabel.relabel.base import Relabeler


def history_windows(buf: TaskReplay, task_ids: np.ndarray, slots: np.ndarray, h: int, kind: str) -> np.ndarray:
    """``[M, B, (h + 1) * d]`` windows of the stored transitions at ``[task_ids[:, None], slots]`` (see the module
    docstring), read from the episode bounds of ``buf``."""
    cap = buf.capacity
    start = buf.gather_field("ep_start", task_ids, slots) % cap
    offset = (slots - start) % cap  # position of each transition in its episode
    back = np.arange(h, -1, -1)  # element i is h - i steps back
    ok = offset[..., None] >= back
    win_slots = np.where(ok, (slots[..., None] - back) % cap, slots[..., None])  # [M, B, h + 1]; padding: itself
    m, b = slots.shape
    tr = buf.gather(task_ids, win_slots.reshape(m, b * (h + 1)), kind)
    el = np.concatenate([tr.action, tr.reward[..., None], tr.obs], -1).reshape(m, b, h + 1, -1)
    el = np.where(ok[..., None], el, 0.0).astype(np.float32)
    return el.reshape(m, b, -1)


class HistorySampling(Relabeler):
    """PEARL's sampling plus the history windows MQL's recurrent context trains on."""

    name = "mql-history"

    @property
    def history_length(self) -> int:
        return int(getattr(getattr(self.ctx.agent, "cfg", None), "history_length", 0))

    def draw(self, task_ids: np.ndarray, n: int, rng: np.random.Generator, kind: str) -> Transitions:
        """``n`` RL transitions per task with their windows (one ``rng.integers`` call, as the RL buffer's)."""
        rl = self.ctx.rl
        slots = rl.sample_indices(task_ids, n, rng)
        tr = rl.gather(task_ids, slots, kind)
        hist = history_windows(rl, task_ids, slots, self.history_length, self.ctx.context_reward)
        return Transitions(**{**tr.__dict__, "history": hist})

    def sample(
        self, task_ids: np.ndarray, rng: np.random.Generator, iteration: int
    ) -> tuple[MetaBatch, dict[str, float]]:
        v = self.ctx
        rl = self.draw(task_ids, v.batch_size, rng, v.rl_reward)
        context = v.encoder.sample_context(task_ids, v.context_size, rng, v.context_reward)
        relabeled = np.zeros(len(task_ids), dtype=bool)
        return MetaBatch(task_ids, v.train_tasks[task_ids], relabeled, rl, context), {}

    def adaptation_data(self) -> Callable[[int], Transitions]:
        every = np.arange(len(self.ctx.train_tasks))

        def draw(n: int) -> Transitions:
            ids = every[self.ctx.rl.sizes[every] > 0]
            return self.draw(ids, n, self.rng, self.ctx.rl_reward)

        return draw
