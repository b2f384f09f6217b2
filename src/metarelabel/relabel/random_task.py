"""Collection-time relabeling (HFR's data flow) and its simplest instance, ``random-relabel``.

HFR (Wan, Peng, Gangwani, ICLR 2022) and the baselines of its code relabel *at collection time, per collected
path*: with probability ``relabel.relabel_prob`` a collected path is handed to another train task (0.5 for HFR and
HIPI, as ``collect_data_new``'s coin; 1 for ``random-relabel``, whose branch there relabels every path),
its rewards recomputed under that task by the pure reward function, and stored in that task's RL buffer (and encoder
buffer, in the collection phases that write it) *instead of* its own. The original path always goes into a
separate *sampler* buffer of its own task, which the collection-time posterior reads, so that collection only sees
real data. The sampler buffer of a task is cleared when the task is collected again (its first path of an
iteration), as PEARL clears its encoder buffer. The initial pool is never relabelled.

:class:`CollectionTimeRelabeler` implements that data flow once (``route``, ``collection_context``, the sampler
buffer, the checkpointed state); a subclass only says where the relabelled paths go (:meth:`assign`).
:class:`RandomRelabeling` sends each one to a uniformly random train task (HFR's ``random`` baseline); its
:class:`RandomRelabelConfig` relabels every path by default, as that baseline does.

Sampling for the gradient steps is PEARL's own: the relabelling already happened in the buffers.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from metarelabel.config.schema import StrategyConfig, in_unit_interval
from metarelabel.data.replay import TaskReplay
from metarelabel.data.types import Episodes, MetaBatch, Transitions
from metarelabel.relabel.base import Relabeler, StrategyContext, standard_batches


@dataclass(frozen=True)
class CollectionRelabelConfig(StrategyConfig):
    """Settings shared by the collection-time relabelers (HFR's ``collect_data_new``)."""

    relabel_prob: float = 0.5
    """Probability that a collected path is relabelled to another task (HFR's code for hfr-q, hfr-bellman and
    hipi: 0.5)."""

    def check(self) -> None:
        in_unit_interval("relabel_prob", self.relabel_prob)


@dataclass(frozen=True)
class RandomRelabelConfig(CollectionRelabelConfig):
    """``random-relabel``: HFR's data flow, every relabelled path to a uniformly random train task."""

    relabel_prob: float = 1.0
    """Probability that a collected path is relabelled (HFR's ``random`` branch relabels every path: 1; 0.5 gives
    HFR's own share)."""


def take_episodes(eps: Episodes, idx: np.ndarray) -> Episodes:
    """The episodes ``idx`` (an index array) of ``eps``."""
    out: dict[str, Any] = {}
    for f in fields(Episodes):
        v = getattr(eps, f.name)
        out[f.name] = {k: r[idx] for k, r in v.items()} if f.name == "rewards" else v[idx]
    return Episodes(**out)


def concat_episodes(parts: list[Episodes]) -> Episodes:
    """Episodes of equal padded length, concatenated along the episode axis."""
    out: dict[str, Any] = {}
    for f in fields(Episodes):
        vs = [getattr(p, f.name) for p in parts]
        if f.name == "rewards":
            out[f.name] = {k: np.concatenate([v[k] for v in vs]) for k in vs[0]}
        else:
            out[f.name] = np.concatenate(vs)
    return Episodes(**out)


def relabel_episodes(ctx: StrategyContext, eps: Episodes, tasks: np.ndarray) -> Episodes:
    """``eps`` with every reward kind and the success flags recomputed under ``tasks`` ``[n, task_dim]``.

    Terminations are kept as collected: in every family of the library they depend on the state only.
    """
    t = np.asarray(tasks)[:, None, :]
    fam = ctx.family
    rewards = {
        k: (np.asarray(ctx.reward_fn(t, eps.obs, eps.action, eps.next_obs, k)) * eps.valid).astype(np.float32)
        for k in fam.reward_kinds
    }
    success = np.asarray(fam.success(t, eps.obs, eps.action, eps.next_obs), bool) & eps.valid
    out = {f.name: getattr(eps, f.name) for f in fields(Episodes)}
    out.update(rewards=rewards, success=success)
    return Episodes(**out)


class CollectionTimeRelabeler(Relabeler):
    """HFR's data flow: relabel collected paths with probability ``relabel_prob`` (see the module docstring).

    Subclasses implement :meth:`assign`. Diagnostics (``relabel/...``, per iteration): the share of the
    iteration's non-initial paths that were relabelled and, of those, the share whose chosen task was their own.
    """

    name = "collection-time"
    config_class = CollectionRelabelConfig
    cfg: CollectionRelabelConfig

    def __init__(self, cfg: StrategyConfig, ctx: StrategyContext) -> None:
        super().__init__(cfg, ctx)
        fam = ctx.family
        n = len(ctx.train_tasks)
        self.sampler = TaskReplay(
            n, ctx.encoder.capacity, fam.obs_dim, fam.action_dim, fam.reward_kinds, initial_capacity=256
        )
        self.cleared_at = np.full(n, -2, np.int64)
        """Per task: the iteration whose collection last cleared its sampler buffer (-1: the initial pool)."""
        self.counts = np.zeros(3)
        """This iteration's [paths routed, paths relabelled, relabelled paths kept in their own task (HIPI: shares
        of their transitions)]."""
        self.counts_iteration = -1

    # ------------------------------------------------------------------ collection time

    def assign(self, task_ids: np.ndarray, episodes: Episodes) -> tuple[np.ndarray, Episodes]:
        """Where relabelled paths go: ``(rows [m], episodes (m))`` with rewards recomputed under ``rows``' tasks."""
        raise NotImplementedError

    def route(
        self, task_ids: np.ndarray, episodes: Episodes, iteration: int, phase: str
    ) -> tuple[np.ndarray, Episodes] | None:
        task_ids = np.asarray(task_ids)
        if phase != "extra":
            key = -1 if phase == "initial" else iteration
            fresh = np.unique(task_ids[self.cleared_at[task_ids] != key])
            if fresh.size:
                self.sampler.clear(fresh)
                self.cleared_at[fresh] = key
            self.sampler.add(task_ids, episodes)
        if phase == "initial":
            return None
        if self.counts_iteration != iteration:
            self.counts[:] = 0
            self.counts_iteration = iteration
        relabel = self.rng.random(len(task_ids)) < self.cfg.relabel_prob
        self.counts[0] += len(task_ids)
        if not relabel.any():
            return None
        self.counts[1] += int(relabel.sum())
        rows, moved = self.assign(task_ids[relabel], take_episodes(episodes, np.flatnonzero(relabel)))
        keep = np.flatnonzero(~relabel)
        return np.concatenate([task_ids[keep], rows]), concat_episodes([take_episodes(episodes, keep), moved])

    def collection_context(
        self, task_ids: np.ndarray, size: int, rng: np.random.Generator, reward_kind: str
    ) -> Transitions | None:
        if (self.sampler.sizes[task_ids] == 0).any():
            return None  # a task with no original path this iteration: the encoder buffer's context
        return self.sampler.sample_context(task_ids, size, rng, reward_kind)

    # ------------------------------------------------------------------ gradient steps: PEARL's sampling

    def sample(
        self, task_ids: np.ndarray, rng: np.random.Generator, iteration: int
    ) -> tuple[MetaBatch, dict[str, float]]:
        rl, context = standard_batches(self.ctx, task_ids, rng)
        relabeled = np.zeros(len(task_ids), dtype=bool)
        routed, moved, own = (float(x) for x in self.counts)
        info = {
            "relabel/path_fraction": moved / routed if routed else float("nan"),
            "relabel/own_task_share": own / moved if moved else float("nan"),
        }
        return MetaBatch(task_ids, self.ctx.train_tasks[task_ids], relabeled, rl, context), info

    # ------------------------------------------------------------------ state

    def state_dict(self) -> dict[str, Any]:
        return {
            "sampler": self.sampler.state_dict(),
            "cleared_at": self.cleared_at.copy(),
            "counts": self.counts.copy(),
            "counts_iteration": self.counts_iteration,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.sampler.load_state_dict(state["sampler"])
        self.cleared_at = np.asarray(state["cleared_at"], np.int64).copy()
        self.counts = np.asarray(state["counts"], np.float64).copy()
        self.counts_iteration = int(state["counts_iteration"])


class RandomRelabeling(CollectionTimeRelabeler):
    """HFR's ``random`` baseline: a relabelled path goes to a uniformly random train task."""

    name = "random-relabel"
    config_class = RandomRelabelConfig

    def assign(self, task_ids: np.ndarray, episodes: Episodes) -> tuple[np.ndarray, Episodes]:
        rows = self.rng.integers(0, len(self.ctx.train_tasks), size=len(task_ids))
        self.counts[2] += int((rows == task_ids).sum())
        return rows, relabel_episodes(self.ctx, episodes, self.ctx.train_tasks[rows])
