"""HFR, hindsight foresight relabeling (Wan, Peng, Gangwani, ICLR 2022), as its code does it.

Data flow (``relabel/random_task.py``): at collection time each collected path is, with probability
``relabel.relabel_prob`` (0.5, the code's coin in ``collect_data_new``), given to one train task chosen as below
and stored in that task's buffers instead of its own; the original always goes to its task's sampler buffer (the
collection-time posterior's context).

Choosing the task, for a path ``tau`` and every train task ``k`` at once (one encoder pass and one Q pass for all
``P`` paths x ``N`` candidates):

* **hindsight**: the path's rewards recomputed under ``k`` with the pure reward (``reward_fn``, the context's reward
  kind), and ``z_k`` sampled from the agent's posterior given the whole relabelled path;
* **foresight utility** ``hfr-q`` (default): ``U(tau, k) = mean_{s0} min_i Q_i(s0, a, z_k)``, ``a ~ pi(.|s0, z_k)``,
  over ``utility_batch_size`` start states ``s0`` of task ``k`` (first observations of stored episodes of its RL
  buffer): the value of the policy after it adapted on ``tau``, in task ``k`` (no entropy term; Q includes the
  reward scale);
* ``hfr-bellman``: ``U(tau, k) = -(MSBE(Q_1) + MSBE(Q_2))`` on ``utility_batch_size`` transitions of task ``k``'s RL
  buffer, with ``z_k``;
* **normaliser**: ``log Z_k = log (1/S) sum_i exp(U_i)``, ``S = log_z_samples`` (20), each ``U_i`` the same utility
  with ``z`` inferred from a fresh horizon-sized context of task ``k``'s *own* sampler buffer. It is computed once
  per iteration, after collection (the first gradient step of the iteration), so the paths of iteration ``t`` are
  relabelled with the estimate of ``t - 1`` (0 in iteration 0), as in the code;
* **assignment**: ``p(k | tau) = softmax_k(U(tau, k) - log Z_k)``, sampled (``use_softmax``) or its argmax. Tasks
  with no stored episode yet are not candidates.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, Protocol, cast

import numpy as np
import torch

from metarelabel.config.schema import ConfigError, StrategyConfig
from metarelabel.data.types import Episodes, MetaBatch, Transitions
from metarelabel.relabel.base import StrategyContext
from metarelabel.relabel.random_task import CollectionRelabelConfig, CollectionTimeRelabeler, relabel_episodes


class ValueAgent(Protocol):
    """What HFR and HIPI read of the agent: PEARL's policy, twin Q and target V (``agents/pearl.py``)."""

    qf: torch.nn.Module
    target_vf: torch.nn.Module
    cfg: Any
    device: torch.device

    def act(
        self, obs: torch.Tensor, z: torch.Tensor, deterministic: bool, generator: torch.Generator | None
    ) -> Any: ...

    def online_belief(self, n: int) -> Any: ...

    def infer(self, context: Any) -> Any: ...


def value_agent(ctx: StrategyContext) -> ValueAgent:
    """The context's agent, checked to have PEARL's value networks."""
    agent = ctx.agent
    if agent is None or not all(hasattr(agent, a) for a in ("qf", "target_vf", "cfg")):
        raise TypeError("this strategy reads the agent's twin Q and target V (a PEARL agent)")
    return cast(ValueAgent, agent)


MAX_UTILITY_BATCH = 65_536
"""Most start states or transitions per task in one utility evaluation (``utility_batch_size``)."""
MAX_LOG_Z_SAMPLES = 4_096
"""Most latent samples per task in the estimate of ``log Z`` (``log_z_samples``)."""


@dataclass(frozen=True)
class HFRConfig(CollectionRelabelConfig):
    """HFR: relabel probability, utility, assignment and the partition estimate."""

    utility: Literal["hfr-q", "hfr-bellman"] = "hfr-q"
    """Foresight utility: value at the candidate task's start states (hfr-q) or negative Bellman error."""
    use_softmax: bool = True
    """Sample the task from softmax(U - log Z) (true, the code's default) or take its argmax."""
    utility_batch_size: int = 64
    """Start states (hfr-q) or transitions (hfr-bellman) per candidate task in a utility."""
    log_z_samples: int = 20
    """Utility samples per task in the partition estimate log Z_k (the code: 20)."""

    def check(self) -> None:
        super().check()
        for name, most in (("utility_batch_size", MAX_UTILITY_BATCH), ("log_z_samples", MAX_LOG_Z_SAMPLES)):
            v = getattr(self, name)
            if v < 1:
                raise ConfigError(f"{name}: must be >= 1, got {v!r}")
            if v > most:  # each task's batch (or samples) is gathered at once, for every candidate task
                raise ConfigError(f"{name}: at most {most} (one array per candidate task holds that many), got {v!r}")


# --------------------------------------------------------------------------------------------- pure pieces


def min_q(agent: ValueAgent, obs: torch.Tensor, action: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """``[...]`` ``min_i Q_i(s, a, z)`` for ``[..., dim]`` inputs."""
    shape = obs.shape[:-1]
    x = torch.cat([obs, action, z], -1).reshape(-1, obs.shape[-1] + action.shape[-1] + z.shape[-1])
    return agent.qf(x).squeeze(-1).min(0).values.reshape(shape)


def start_state_utility(
    agent: ValueAgent, s0: torch.Tensor, z: torch.Tensor, generator: torch.Generator | None
) -> torch.Tensor:
    """``hfr-q``: ``[P, N]`` mean over ``s0`` ``[N, U, obs]`` of ``min_i Q_i(s0, a, z)``, ``a ~ pi(.|s0, z)``,
    for latents ``z`` ``[P, N, latent]``."""
    p, n, u = z.shape[0], s0.shape[0], s0.shape[1]
    obs = s0.unsqueeze(0).expand(p, n, u, s0.shape[-1])
    zz = z.unsqueeze(2).expand(p, n, u, z.shape[-1])
    a = agent.act(obs.reshape(p * n * u, -1), zz.reshape(p * n * u, -1), False, generator).action
    return min_q(agent, obs, a.reshape(p, n, u, -1), zz).mean(-1)


def bellman_utility(agent: ValueAgent, batch: Transitions, z: torch.Tensor, device: torch.device) -> torch.Tensor:
    """``hfr-bellman``: ``[P, N]`` ``-(MSBE(Q_1) + MSBE(Q_2))`` on ``batch`` ``[N, U, ...]`` (task ``k``'s own data)
    under latents ``z`` ``[P, N, latent]``; target ``reward_scale * r + (1 - done) * discount * V_target(s', z)``."""
    b = batch.to_torch(device)
    p, (n, u) = z.shape[0], b.reward.shape

    def rows(x: torch.Tensor) -> torch.Tensor:
        return x.unsqueeze(0).expand(p, *x.shape)

    zz = z.unsqueeze(2).expand(p, n, u, z.shape[-1])
    obs, act, nxt = rows(b.obs), rows(b.action), rows(b.next_obs)
    cfg = agent.cfg
    v_next = agent.target_vf(torch.cat([nxt, zz], -1)).squeeze(-1)
    y = cfg.reward_scale * rows(b.reward) + (1.0 - rows(b.terminated)) * cfg.discount * v_next
    q = agent.qf(torch.cat([obs, act, zz], -1).reshape(p * n * u, -1)).squeeze(-1).reshape(2, p, n, u)
    return -(q - y).pow(2).mean(-1).sum(0)


def log_partition(utilities: np.ndarray) -> np.ndarray:
    """``[N]`` ``log (1/S) sum_i exp(U_i)`` of ``[N, S]`` utility samples (a stable log-mean-exp)."""
    u = np.asarray(utilities, np.float64)
    m = u.max(-1, keepdims=True)
    return (m[..., 0] + np.log(np.exp(u - m).mean(-1))).astype(np.float64)


def task_distribution(utility: np.ndarray, log_z: np.ndarray) -> np.ndarray:
    """``[P, N]`` ``softmax_k(U(tau, k) - log Z_k)`` (temperature 1); ``-inf`` utilities get probability 0."""
    x = np.asarray(utility, np.float64) - np.asarray(log_z, np.float64)[None, :]
    x = x - x.max(-1, keepdims=True)
    e = np.exp(x)
    return e / e.sum(-1, keepdims=True)


def sample_rows(prob: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One index per row of ``[P, N]`` probabilities (inverse CDF, one uniform per row)."""
    cdf = np.cumsum(prob, -1)
    u = rng.random((prob.shape[0], 1)) * cdf[:, -1:]
    return np.minimum((cdf <= u).sum(-1), prob.shape[1] - 1)


def path_context(ctx: StrategyContext, eps: Episodes, tasks: np.ndarray) -> tuple[Transitions, np.ndarray]:
    """Each of ``P`` paths under each of ``N`` tasks ``[N, task_dim]``: ``[P*N, L, ...]`` context transitions with
    the context reward recomputed, and the ``[P*N, L]`` valid mask."""
    p, n, kind = eps.n, len(tasks), ctx.context_reward
    r = ctx.reward_fn(tasks[None, :, None, :], eps.obs[:, None], eps.action[:, None], eps.next_obs[:, None], kind)
    r = (np.asarray(r, np.float32) * eps.valid[:, None]).reshape(p * n, -1)

    def rep(x: np.ndarray) -> np.ndarray:
        return np.repeat(x, n, axis=0)

    tr = Transitions(
        obs=rep(eps.obs),
        action=rep(eps.action),
        reward=r,
        next_obs=rep(eps.next_obs),
        terminated=rep(eps.terminated).astype(np.float32),
        truncated=rep(eps.truncated).astype(np.float32),
        log_prob=rep(eps.log_prob),
        pre_tanh=rep(eps.pre_tanh),
    )
    return tr, rep(eps.valid)


# --------------------------------------------------------------------------------------------- the strategy


class HindsightForesightRelabeling(CollectionTimeRelabeler):
    """HFR (see the module docstring)."""

    name = "hfr"
    config_class = HFRConfig
    cfg: HFRConfig

    def __init__(self, cfg: StrategyConfig, ctx: StrategyContext) -> None:
        super().__init__(cfg, ctx)
        self.agent = value_agent(ctx)
        self.log_z = np.zeros(len(ctx.train_tasks))
        self.log_z_iteration = -1

    # -- the utility of latents z [P, N, latent] in every candidate task (rows `cands` of the train tasks)

    def utility(self, z: torch.Tensor, cands: np.ndarray) -> torch.Tensor:
        with torch.no_grad():
            v, u = self.ctx, self.cfg.utility_batch_size
            if self.cfg.utility == "hfr-q":
                start, _ = v.rl.episode_index(np.repeat(cands, u), self.rng)
                obs = v.rl.gather_field("obs", np.repeat(cands, u), (start % v.rl.capacity)[:, None])
                s0 = torch.as_tensor(obs.reshape(len(cands), u, -1), dtype=torch.float32, device=v.device)
                return start_state_utility(self.agent, s0, z, v.torch_rng)
            batch = v.rl.sample(cands, u, self.rng, v.rl_reward)
            return bellman_utility(self.agent, batch, z, v.device)

    def candidates(self) -> np.ndarray:
        """Train tasks that can be scored: an episode stored in the RL buffer (hfr-q needs its start state)."""
        return np.flatnonzero(self.ctx.rl.episode_counts > 0)

    def scores(self, episodes: Episodes) -> tuple[np.ndarray, np.ndarray]:
        """``(cands [N'], U [P, N'])``: the foresight utility of every path under every candidate task."""
        with torch.no_grad():
            v = self.ctx
            cands = self.candidates()
            context, valid = path_context(v, episodes, v.train_tasks[cands])
            belief = self.agent.online_belief(len(valid))
            belief.observe(context.to_torch(v.device), torch.as_tensor(valid, device=v.device))
            z = belief.current().sample(v.torch_rng).reshape(episodes.n, len(cands), -1)
            return cands, self.utility(z, cands).double().cpu().numpy()

    def assign(self, task_ids: np.ndarray, episodes: Episodes) -> tuple[np.ndarray, Episodes]:
        cands, u = self.scores(episodes)
        prob = task_distribution(u, self.log_z[cands])
        pick = sample_rows(prob, self.rng) if self.cfg.use_softmax else prob.argmax(-1)
        rows = cands[pick]
        self.counts[2] += int((rows == task_ids).sum())
        return rows, relabel_episodes(self.ctx, episodes, self.ctx.train_tasks[rows])

    def update_log_z(self) -> None:
        """``log Z_k`` of every task with a sampler buffer and a stored episode (others keep their estimate)."""
        with torch.no_grad():
            v, s = self.ctx, self.cfg.log_z_samples
            have = self.candidates()
            have = have[self.sampler.sizes[have] > 0]
            if have.size == 0:
                return
            ctx = self.sampler.sample_context(np.repeat(have, s), v.family.horizon, self.rng, v.context_reward)
            z = self.agent.infer(ctx.to_torch(v.device)).sample(v.torch_rng)  # [N*S, latent]
            # [S, N, latent]: sample i of task k is scored on task k's own start states (or transitions)
            zz = z.reshape(len(have), s, -1).transpose(0, 1)
            self.log_z[have] = log_partition(self.utility(zz, have).double().cpu().numpy().T)

    def sample(
        self, task_ids: np.ndarray, rng: np.random.Generator, iteration: int
    ) -> tuple[MetaBatch, dict[str, float]]:
        if self.log_z_iteration != iteration:  # after this iteration's collection, before its training
            self.update_log_z()
            self.log_z_iteration = iteration
        batch, info = super().sample(task_ids, rng, iteration)
        info["relabel/log_z_mean"] = float(self.log_z.mean())
        return batch, info

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "log_z": self.log_z.copy(), "log_z_iteration": self.log_z_iteration}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.log_z = np.asarray(state["log_z"], np.float64).copy()
        self.log_z_iteration = int(state["log_z_iteration"])
