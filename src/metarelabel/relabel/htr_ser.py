"""HTR with Single Episode Relabeling (Packer et al. 2021, §4.2 and appendix B.2).

Per task slot of the meta-batch, with probability K: pick one whole stored episode of the slot's task (from the RL
buffer), take a hindsight task from a state reached in it, and draw **both** the context batch and the RL batch from
that one episode, with every reward recomputed under the hindsight task. Otherwise the slot is sampled as in PEARL.

The hindsight task is the family's :meth:`~metarelabel.envs.base.TaskFamily.hindsight_goal` of the slot's own task:
on a family whose whole task is a goal it is the task reached; on a goal-and-dynamics family (``reacher3d-goal-params``,
``ant-goal-params-sparse``, ``point-robot-params``, ...) the goal moves to the one reached and the dynamics parameters
stay the slot's, under which the episode was collected (the HTR baseline of DRaT's Fig. 2, which relabels the goal of
a state reached in one episode).

Settings (:class:`SERConfig`):

* ``relabel.hindsight_state = "final"``: the task achieved by the episode's last transition;
  ``"future"``: the task achieved by a uniformly random transition of the episode (HER's "future" strategy seen
  from the episode's start).
* ``relabel.only_unrewarded``: relabel only slots whose task has never been rewarded in the training data collected
  so far (paper §4.4). "Rewarded" means an episode entered the true task's success region (where the sparse reward
  pays), not ``reward != 0``, which a survive bonus or a control cost would make true on every step.
* ``relabel.k_anneal_iterations``: anneal K linearly to 0 over that many iterations (paper §4.4).

Note: the paper's Algorithm 1 writes the test as ``p_h >= K`` (relabel with probability 1 - K) while its text and
experiments call K the relabeling probability; we follow the text: K = 1 relabels every slot, K = 0 none.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from metarelabel.config.schema import StrategyConfig
from metarelabel.data.types import Episodes, MetaBatch
from metarelabel.relabel.base import (
    Relabeler,
    RelabelProbabilityConfig,
    StrategyContext,
    relabel_rewards,
    replace_slots,
    reward_diagnostics,
    standard_batches,
)


@dataclass(frozen=True)
class SERConfig(RelabelProbabilityConfig):
    """HTR with Single Episode Relabeling: K, its annealing, and how the hindsight task is chosen."""

    hindsight_state: Literal["final", "future"] = "final"
    """Hindsight task from the episode's last transition (final) or a uniformly random one (future)."""
    only_unrewarded: bool = False
    """Relabel only tasks none of whose collected episodes entered the true success region yet (HTR §4.4)."""


class SingleEpisodeRelabeling(Relabeler):
    """HTR, Single Episode Relabeling: context and RL batch from one stored episode, under the task it achieved."""

    name = "htr-ser"
    config_class = SERConfig
    requires = frozenset({"hindsight_goal"})
    cfg: SERConfig

    def __init__(self, cfg: StrategyConfig, ctx: StrategyContext) -> None:
        super().__init__(cfg, ctx)
        self.true_rewarded = np.zeros(len(self.ctx.train_tasks), dtype=bool)
        """[n_train] some collected episode of the task entered its true success region."""

    def observe(self, task_ids: np.ndarray, episodes: Episodes) -> None:
        # "rewarded" = entered the true task's success region, where the sparse reward pays (not reward != 0: a
        # survive bonus or a control cost makes every sparse reward non-zero on some families)
        got = (episodes.success & episodes.valid).any(axis=1)
        np.logical_or.at(self.true_rewarded, task_ids, got)

    def sample(
        self, task_ids: np.ndarray, rng: np.random.Generator, iteration: int
    ) -> tuple[MetaBatch, dict[str, float]]:
        v = self.ctx
        k = self.cfg.k_at(iteration)
        relabel = self.rng.random(len(task_ids)) < k
        if self.cfg.only_unrewarded:
            relabel &= ~self.true_rewarded[task_ids]
        rl, ctx = standard_batches(v, task_ids, rng)
        tasks = v.train_tasks[task_ids].copy()
        if relabel.any():
            ids = task_ids[relabel]
            start, length = v.rl.episode_index(ids, self.rng)
            # the hindsight task: achieved by the last (or a random) transition of the episode
            if self.cfg.hindsight_state == "final":
                step = length - 1
            else:
                step = (self.rng.random(len(ids)) * length).astype(np.int64)
            cap = v.rl.capacity
            goal_tr = v.rl.gather(ids, ((start + step) % cap)[:, None], v.rl_reward)
            hind = v.family.hindsight_goal(
                tasks[relabel], goal_tr.obs[:, 0], goal_tr.action[:, 0], goal_tr.next_obs[:, 0]
            )
            # RL and context transitions: uniform with replacement within the one episode
            rl_idx = (self.rng.random((len(ids), v.batch_size)) * length[:, None]).astype(np.int64)
            ctx_idx = (self.rng.random((len(ids), v.context_size)) * length[:, None]).astype(np.int64)
            rl_h = relabel_rewards(v, v.rl.gather(ids, (start[:, None] + rl_idx) % cap, v.rl_reward), hind, v.rl_reward)
            ctx_h = relabel_rewards(
                v, v.rl.gather(ids, (start[:, None] + ctx_idx) % cap, v.context_reward), hind, v.context_reward
            )
            rl = replace_slots(rl, relabel, rl_h)
            ctx = replace_slots(ctx, relabel, ctx_h)
            tasks[relabel] = hind
        info = reward_diagnostics(self.ctx, rl, relabel, tasks)
        info["relabel/k"] = k
        return MetaBatch(task_ids, tasks, relabel, rl, ctx), info

    def state_dict(self) -> dict[str, Any]:
        return {"true_rewarded": self.true_rewarded.copy()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.true_rewarded = np.asarray(state["true_rewarded"], dtype=bool).copy()
