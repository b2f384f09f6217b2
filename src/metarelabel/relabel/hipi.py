"""HIPI relabeling (Eysenbach et al., 2020) as HFR's code uses it as a baseline: per-transition task assignment.

Same data flow as HFR (``relabel/random_task.py``): with probability ``relabel.relabel_prob`` a collected path is
relabelled at collection time; the original always goes to its task's sampler buffer. A relabelled path is split
*per transition*: transition ``t`` goes to task ``k`` with probability

    ``q(k | s_t, a_t) = softmax_k(Q(s_t, a_t, z_k) - log Z_k(tau))``,
    ``log Z_k(tau) = logsumexp_t' Q(s_t', a_t', z_k)``

where ``Q = min_i Q_i`` and the per-task normaliser runs over the path's valid transitions. ``z_k`` represents task
``k`` as PEARL does: sampled from the posterior given a fresh ``embedding_batch_size`` context of task ``k``'s own
sampler buffer (one per task and call; tasks with no sampler data yet are not candidates). The transitions a task
receives from one path are stored as one episode of that task, in their order, with rewards recomputed under it
(its last step is marked as a horizon cut unless it was terminal). One encoder pass and one Q pass score all
transitions under all candidates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from metarelabel.config.schema import StrategyConfig
from metarelabel.data.types import Episodes
from metarelabel.relabel.base import StrategyContext
from metarelabel.relabel.hfr import min_q, sample_rows, value_agent
from metarelabel.relabel.random_task import CollectionRelabelConfig, CollectionTimeRelabeler, relabel_episodes


@dataclass(frozen=True)
class HIPIConfig(CollectionRelabelConfig):
    """HIPI: the relabel probability of a collected path (its transitions are then assigned one by one)."""


def transition_distribution(q: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``[P, L, N]`` per-transition task distribution from ``q`` ``[P, L, N]`` (``valid`` ``[P, L]``):
    ``softmax_k(q[p, t, k] - logsumexp_{t' valid} q[p, t', k])``; invalid steps get a uniform row."""
    q = np.asarray(q, np.float64)
    masked = np.where(valid[..., None], q, -np.inf)
    m = masked.max(1, keepdims=True)
    log_z = m + np.log(np.exp(masked - m).sum(1, keepdims=True))  # [P, 1, N]
    x = np.where(valid[..., None], q - log_z, 0.0)
    x = x - x.max(-1, keepdims=True)
    e = np.exp(x)
    return e / e.sum(-1, keepdims=True)


def split_by_task(eps: Episodes, dest: np.ndarray, n_tasks: int) -> tuple[np.ndarray, np.ndarray, Episodes]:
    """Group the valid transitions of each path by their destination ``dest`` ``[P, L]`` (task index).

    Returns ``(source path [M], task index [M], pieces)``: one piece per (path, task) pair that received
    transitions, in path then task order, its transitions in their original order, padded to ``L``.
    """
    p_idx, t_idx = np.nonzero(eps.valid)
    key = p_idx * n_tasks + dest[p_idx, t_idx]
    order = np.argsort(key, kind="stable")
    key, p_idx, t_idx = key[order], p_idx[order], t_idx[order]
    uniq, piece, counts = np.unique(key, return_inverse=True, return_counts=True)
    pos = np.arange(key.size) - np.repeat(np.cumsum(counts) - counts, counts)
    m, length = uniq.size, eps.valid.shape[1]
    out = {}
    for name in ("obs", "action", "pre_tanh", "next_obs", "terminated", "truncated", "log_prob", "success"):
        src = getattr(eps, name)
        arr = np.zeros((m, length, *src.shape[2:]), src.dtype)
        arr[piece, pos] = src[p_idx, t_idx]
        out[name] = arr
    valid = np.zeros((m, length), bool)
    valid[piece, pos] = True
    last = counts - 1
    rows = np.arange(m)
    out["truncated"][rows, last] |= ~out["terminated"][rows, last]
    rewards = {k: np.zeros((m, length), np.float32) for k in eps.rewards}
    pieces = Episodes(rewards=rewards, valid=valid, **out)
    return uniq // n_tasks, uniq % n_tasks, pieces


class HIPIRelabeling(CollectionTimeRelabeler):
    """HIPI: each transition of a relabelled path goes to a task drawn from a softmax over tasks of Q."""

    name = "hipi"
    config_class = HIPIConfig
    cfg: HIPIConfig

    def __init__(self, cfg: StrategyConfig, ctx: StrategyContext) -> None:
        super().__init__(cfg, ctx)
        self.agent = value_agent(ctx)

    def scores(self, episodes: Episodes) -> tuple[np.ndarray, np.ndarray]:
        """``(cands [N'], Q [P, L, N'])``: ``min_i Q_i(s_t, a_t, z_k)`` of every transition under every candidate."""
        with torch.no_grad():
            v = self.ctx
            cands = np.flatnonzero(self.sampler.sizes > 0)
            context = self.sampler.sample_context(cands, v.context_size, self.rng, v.context_reward)
            z = self.agent.infer(context.to_torch(v.device)).sample(v.torch_rng)  # [N', latent]
            p, length, n = episodes.n, episodes.valid.shape[1], len(cands)

            def grid(x: np.ndarray) -> torch.Tensor:
                t = torch.as_tensor(x, dtype=torch.float32, device=v.device)
                return t[:, :, None, :].expand(p, length, n, x.shape[-1])

            zz = z[None, None].expand(p, length, n, z.shape[-1])
            q = min_q(self.agent, grid(episodes.obs), grid(episodes.action), zz)
            return cands, q.double().cpu().numpy()

    def assign(self, task_ids: np.ndarray, episodes: Episodes) -> tuple[np.ndarray, Episodes]:
        cands, q = self.scores(episodes)
        prob = transition_distribution(q, episodes.valid)  # [P, L, N']
        p, length, n = prob.shape
        dest = sample_rows(prob.reshape(p * length, n), self.rng).reshape(p, length)
        _, k, pieces = split_by_task(episodes, dest, n)
        rows = cands[k]
        own = (cands[dest] == task_ids[:, None]) & episodes.valid
        self.counts[2] += float((own.sum(1) / np.maximum(episodes.lengths, 1)).sum())
        return rows, relabel_episodes(self.ctx, pieces, self.ctx.train_tasks[rows])
