"""HTR with Episode Clustering (Packer et al. 2021, §4.3, appendix B.3, Algorithm 2).

Relabeling happens at data-generation time. Every collected episode is mapped to a hindsight task, the one its last
transition achieved. That task is discretised into a grid cell of side ``relabel.ec_cell_size`` in task space. The
episode, with its rewards recomputed under the cell's task (the cell centre), goes into that cell's *hindsight
buffer*. At sampling time, each task slot of the meta-batch swaps its real task buffer for a random non-empty
hindsight buffer with probability K. Its RL batch and its context batch are then both drawn from that buffer, as
PEARL draws them from a task's buffers.

Balance (the appendix warns that it matters): the real task buffers hold mostly low-reward exploratory
episodes, while a hindsight buffer built only from episodes that reached its cell would hold only successes. So
with each episode that reaches a cell, ``relabel.ec_exploration_ratio`` other episodes of the same collection batch
are added to that cell's buffer as well, relabelled under the cell's task (mostly zero reward). The ratio is an
expected count: its fractional part is realised at random. A ratio of 1 makes a hindsight buffer about half
successes.

The hindsight buffers are this strategy's own storage. The real buffers are never written.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from metarelabel.config.schema import ConfigError, StrategyConfig, non_negative
from metarelabel.data.replay import PooledTaskReplay
from metarelabel.data.types import Episodes, MetaBatch
from metarelabel.relabel.base import (
    Relabeler,
    RelabelProbabilityConfig,
    StrategyContext,
    replace_slots,
    reward_diagnostics,
    standard_batches,
)

MAX_EC_CELLS = 65_536
"""Most hindsight buffers: the cell table ``[ec_max_cells, task_dim]`` and the pool's slot map are allocated when
the strategy is built."""
MAX_EXPLORATION_RATIO = 100.0
"""Most episodes copied into a cell per collected episode that reaches it (``np.repeat`` makes that many copies)."""


@dataclass(frozen=True)
class ECConfig(RelabelProbabilityConfig):
    """HTR with Episode Clustering: K, its annealing, and the grid of hindsight buffers."""

    ec_cell_size: float = 0.2
    """Side of the grid cells that discretise the task space into hindsight tasks."""
    ec_max_cells: int = 1024
    """Most hindsight buffers kept; episodes of further cells are dropped (counted)."""
    ec_buffer_size: int = 20_000
    """Capacity of each hindsight buffer (a ring: the most recent transitions)."""
    ec_exploration_ratio: float = 1.0
    """Other episodes added (relabelled) per episode that reached a cell, to keep exploratory data."""

    def check(self) -> None:
        super().check()
        if not self.ec_cell_size > 0:
            raise ConfigError(f"ec_cell_size: must be > 0, got {self.ec_cell_size!r}")
        for name in ("ec_max_cells", "ec_buffer_size"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name}: must be > 0, got {getattr(self, name)!r}")
        if self.ec_max_cells > MAX_EC_CELLS:  # the cell table and the pool's slot map are allocated up front
            raise ConfigError(
                f"ec_max_cells: at most {MAX_EC_CELLS} hindsight buffers (their tables are allocated at the start), "
                f"got {self.ec_max_cells!r}"
            )
        non_negative("ec_exploration_ratio", self.ec_exploration_ratio)
        if self.ec_exploration_ratio > MAX_EXPLORATION_RATIO:  # episodes copied per collected episode
            raise ConfigError(
                f"ec_exploration_ratio: at most {MAX_EXPLORATION_RATIO:g} episodes copied per episode that reaches a "
                f"cell (each copy is a whole episode; a larger ratio only repeats them), got "
                f"{self.ec_exploration_ratio!r}"
            )


class EpisodeClustering(Relabeler):
    """HTR, Episode Clustering: episodes relabelled into grid-cell hindsight buffers as they are collected."""

    name = "htr-ec"
    config_class = ECConfig
    requires = frozenset({"hindsight_task"})
    cfg: ECConfig

    def __init__(self, cfg: StrategyConfig, ctx: StrategyContext) -> None:
        super().__init__(cfg, ctx)
        fam = self.ctx.family
        # pooled: a few cells fill and most hold little, so memory follows the rows written (data/replay.py)
        self.buffers = PooledTaskReplay(
            self.cfg.ec_max_cells,
            self.cfg.ec_buffer_size,
            fam.obs_dim,
            fam.action_dim,
            fam.reward_kinds,
            initial_capacity=min(256, self.cfg.ec_buffer_size),
        )
        self.cell_keys: dict[tuple[int, ...], int] = {}
        self.cell_tasks = np.zeros((self.cfg.ec_max_cells, fam.task_dim))
        self.dropped = 0  # episodes whose cell could not get a buffer (ec_max_cells reached)

    def cell_key(self, tasks: np.ndarray) -> np.ndarray:
        """``[n, task_dim]`` integer grid cell of each task."""
        return np.floor(np.asarray(tasks) / self.cfg.ec_cell_size).astype(np.int64)

    def _row(self, key: np.ndarray) -> int:
        k = tuple(int(x) for x in key)
        row = self.cell_keys.get(k)
        if row is None:
            if len(self.cell_keys) >= self.cfg.ec_max_cells:
                return -1
            row = len(self.cell_keys)
            self.cell_keys[k] = row
            self.cell_tasks[row] = (np.asarray(key, dtype=np.float64) + 0.5) * self.cfg.ec_cell_size
        return row

    def observe(self, task_ids: np.ndarray, episodes: Episodes) -> None:
        fam = self.ctx.family
        n = episodes.n
        rows_n = np.arange(n)
        last = episodes.lengths - 1
        hind = fam.hindsight_task(
            episodes.obs[rows_n, last], episodes.action[rows_n, last], episodes.next_obs[rows_n, last]
        )
        cells = np.array([self._row(k) for k in self.cell_key(hind)], dtype=np.int64)
        # (buffer row, episode index) pairs: each episode into its own cell, plus exploratory episodes
        dest, src = [cells], [rows_n]
        ratio = self.cfg.ec_exploration_ratio
        if n > 1 and ratio > 0:
            extra = np.floor(ratio).astype(int) + (self.rng.random(n) < ratio - np.floor(ratio))
            owner = np.repeat(rows_n, extra)
            other = (owner + 1 + self.rng.integers(0, n - 1, size=owner.size)) % n  # any episode but the owner
            dest.append(cells[owner])
            src.append(other)
        d, s = np.concatenate(dest), np.concatenate(src)
        keep = d >= 0
        self.dropped += int((~keep[:n]).sum())
        d, s = d[keep], s[keep]
        if d.size == 0:
            return
        tasks = self.cell_tasks[d][:, None, :]
        obs, act, nxt = episodes.obs[s], episodes.action[s], episodes.next_obs[s]
        valid = episodes.valid[s]
        reward = self.ctx.reward_fn
        rewards = {k: (reward(tasks, obs, act, nxt, k) * valid).astype(np.float32) for k in fam.reward_kinds}
        succ = fam.success(tasks, obs, act, nxt) & valid
        relabelled = Episodes(
            obs=obs,
            action=act,
            rewards=rewards,
            next_obs=nxt,
            pre_tanh=episodes.pre_tanh[s],
            terminated=episodes.terminated[s],
            truncated=episodes.truncated[s],
            log_prob=episodes.log_prob[s],
            success=succ,
            valid=valid,
        )
        self.buffers.add(d, relabelled)

    def sample(
        self, task_ids: np.ndarray, rng: np.random.Generator, iteration: int
    ) -> tuple[MetaBatch, dict[str, float]]:
        v = self.ctx
        k = self.cfg.k_at(iteration)
        relabel = self.rng.random(len(task_ids)) < k
        rl, ctx = standard_batches(v, task_ids, rng)
        tasks = v.train_tasks[task_ids].copy()
        filled = np.flatnonzero(self.buffers.sizes > 0)
        if filled.size == 0:
            relabel[:] = False
        if relabel.any():
            rows = filled[self.rng.integers(0, filled.size, size=int(relabel.sum()))]
            rl = replace_slots(rl, relabel, self.buffers.sample(rows, v.batch_size, self.rng, v.rl_reward))
            ctx = replace_slots(ctx, relabel, self.buffers.sample(rows, v.context_size, self.rng, v.context_reward))
            tasks[relabel] = self.cell_tasks[rows]
        info = reward_diagnostics(self.ctx, rl, relabel, tasks)
        info["relabel/k"] = k
        info["relabel/ec_cells"] = float(filled.size)
        return MetaBatch(task_ids, tasks, relabel, rl, ctx), info

    def state_dict(self) -> dict[str, Any]:
        return {
            "buffers": self.buffers.state_dict(),
            "cell_keys": [list(k) for k in self.cell_keys],
            "cell_rows": list(self.cell_keys.values()),
            "cell_tasks": self.cell_tasks.copy(),
            "dropped": self.dropped,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.buffers.load_state_dict(state["buffers"])
        self.cell_keys = {tuple(k): int(r) for k, r in zip(state["cell_keys"], state["cell_rows"], strict=True)}
        self.cell_tasks = np.asarray(state["cell_tasks"]).copy()
        self.dropped = int(state["dropped"])
