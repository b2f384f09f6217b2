"""The relabeling layer: how a meta-batch is drawn (and possibly relabelled) for one PEARL gradient step.

A strategy is a :class:`Relabeler`: it reads the replay buffers through a :class:`ReplayView`, never writes into
them, and returns a :class:`MetaBatch` whose rewards are recomputed with the task family's pure reward function.
Strategies that relabel at data-generation time (Episode Clustering) see every collected batch of episodes through
:meth:`Relabeler.observe` and keep whatever they derive from it in their own storage.

Adding a strategy: one file defining a :class:`Relabeler` subclass, plus one line in ``relabel/registry.py``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from metarelabel.config import RelabelConfig
from metarelabel.data.replay import TaskReplay
from metarelabel.data.types import Episodes, Transitions
from metarelabel.envs.base import TaskFamily


@dataclass(frozen=True)
class ReplayView:
    """Read-only access to what a strategy may sample from.

    Attributes:
        family: the task family (pure ``reward``, ``hindsight_task``).
        train_tasks: ``[n_train, task_dim]`` the true train tasks (row = task id of the buffers).
        rl: the RL replay (everything collected per task).
        encoder: the encoder replay (each task's latest collection round).
        batch_size: RL transitions per task slot.
        context_size: context transitions per task slot.
        rl_reward, context_reward: reward kinds of the RL and context batches.
    """

    family: TaskFamily
    train_tasks: np.ndarray
    rl: TaskReplay
    encoder: TaskReplay
    batch_size: int
    context_size: int
    rl_reward: str
    context_reward: str


@dataclass(frozen=True)
class MetaBatch:
    """One gradient step's data, ``T`` task slots.

    Attributes:
        task_ids: ``[T]`` train task each slot was drawn from.
        tasks: ``[T, task_dim]`` the task each slot is trained under (the true task, or a hindsight task).
        relabeled: ``[T]`` bool, the slot's task is a hindsight task.
        rl: ``[T, B, ...]`` RL batch.
        context: ``[T, Nc, ...]`` context batch (the same task per slot as ``rl``).
    """

    task_ids: np.ndarray
    tasks: np.ndarray
    relabeled: np.ndarray
    rl: Transitions
    context: Transitions


class Relabeler(ABC):
    """Base class of relabeling strategies.

    Args:
        cfg: the ``relabel`` section of the run config.
        view: the buffers and sizes to sample from.
        rng: the strategy's own random stream (relabel decisions, episode picks, clustering), so that a strategy
            that relabels nothing consumes exactly the randomness of ``none``.
    """

    name: ClassVar[str]

    def __init__(self, cfg: RelabelConfig, view: ReplayView, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.view = view
        self.rng = rng

    def k_at(self, iteration: int) -> float:
        """The relabeling probability in effect at ``iteration`` (linear annealing to 0 if configured)."""
        if self.cfg.k_anneal_iterations <= 0:
            return self.cfg.k
        return self.cfg.k * max(0.0, 1.0 - iteration / self.cfg.k_anneal_iterations)

    def observe(self, task_ids: np.ndarray, episodes: Episodes) -> None:  # noqa: B027 - optional hook
        """Called with every batch of collected episodes after it was stored. Default: nothing."""

    @abstractmethod
    def sample(
        self, task_ids: np.ndarray, rng: np.random.Generator, iteration: int
    ) -> tuple[MetaBatch, dict[str, float]]:
        """Draw the meta-batch for task slots ``task_ids`` ``[T]``.

        Args:
            task_ids: ``[T]`` train task of each slot (drawn by the training loop).
            rng: PEARL's sampling stream (standard RL and context draws use it, in PEARL's order).
            iteration: current meta-training iteration.

        Returns:
            The meta-batch and scalar diagnostics (``relabel/...``).
        """

    def state_dict(self) -> dict[str, Any]:
        """Strategy state for checkpoints (default: none)."""
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:  # noqa: B027 - optional hook
        """Restore :meth:`state_dict`."""


def standard_batches(
    view: ReplayView, task_ids: np.ndarray, rng: np.random.Generator
) -> tuple[Transitions, Transitions]:
    """PEARL's sampling: RL batch from the RL buffer, then an independent context batch from the encoder buffer."""
    rl = view.rl.sample(task_ids, view.batch_size, rng, view.rl_reward)
    ctx = view.encoder.sample_context(task_ids, view.context_size, rng, view.context_reward)
    return rl, ctx


def relabel_rewards(view: ReplayView, batch: Transitions, tasks: np.ndarray, kind: str) -> Transitions:
    """``batch`` ``[T, N, ...]`` with rewards recomputed under ``tasks`` ``[T, task_dim]`` by the family's reward."""
    r = view.family.reward(tasks[:, None, :], batch.obs, batch.action, batch.next_obs, kind)
    return batch.with_reward(np.asarray(r, dtype=np.float32))


def replace_slots(batch: Transitions, mask: np.ndarray, rows: Transitions) -> Transitions:
    """Replace the slots of ``batch`` ``[T, ...]`` where ``mask`` ``[T]`` holds by ``rows`` ``[mask.sum(), ...]``."""
    out = {}
    for name in ("obs", "action", "reward", "next_obs", "terminated", "truncated", "log_prob"):
        arr = np.array(getattr(batch, name), copy=True)
        arr[mask] = getattr(rows, name)
        out[name] = arr
    return Transitions(**out)


def reward_diagnostics(rl: Transitions, relabeled: np.ndarray, tasks: np.ndarray) -> dict[str, float]:
    """Diagnostics of the paper's Figs. 9-10: relabelled-task distance and where non-zero reward comes from."""
    nonzero = np.asarray(rl.reward) != 0
    n_hind = float(nonzero[relabeled].sum())
    n_true = float(nonzero[~relabeled].sum())
    total = n_hind + n_true
    out = {
        "relabel/fraction": float(relabeled.mean()),
        "relabel/nonzero_reward_hindsight": n_hind / nonzero.size,
        "relabel/nonzero_reward_true": n_true / nonzero.size,
        "relabel/hindsight_reward_share": n_hind / total if total > 0 else 0.0,
    }
    out["relabel/task_distance"] = (
        float(np.linalg.norm(tasks[relabeled], axis=-1).mean()) if relabeled.any() else float("nan")
    )
    return out
