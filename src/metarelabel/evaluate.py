"""PEARL's online-adaptation evaluation protocol (oyster ``collect_paths``), all tasks and runs in parallel.

For each task and each of ``num_evals`` runs: start from the prior and an empty context; play
``ceil(num_steps_per_eval / horizon)`` trajectories; z is redrawn before every trajectory; the first
``num_exp_traj_eval`` trajectories draw z from the prior (posterior-sampling exploration), every later one from the
posterior of all the context gathered so far in that run. Returns are in the ``eval`` reward kind, the context
carries the ``context`` reward kind.

Reported per task set (``test`` = held-out tasks, ``train`` = train tasks drawn with replacement, as the
reference; reported apart):

* ``AverageReturn_all_{test,train}_tasks``: mean over tasks of the mean over runs of the **last** trajectory's
  return (the reference's column);
* ``eval_{set}/return_ep{k}``: the same for every adaptation trajectory ``k`` (the online curve);
* ``eval_{set}/success_last``: share of runs whose last trajectory entered the success region;
* ``eval_{set}/success_any``: share of runs that entered it in any trajectory.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from metarelabel.agents.base import Agent
from metarelabel.collect import RolloutRng, rollout
from metarelabel.config.schema import EvalConfig
from metarelabel.data.types import Episodes, TorchTransitions
from metarelabel.envs.base import BatchedEnv, TaskFamily, TaskSplit


@dataclass(frozen=True)
class AdaptationResult:
    """Raw results of online adaptation: ``[n_tasks, num_evals, n_traj]`` arrays."""

    returns: np.ndarray
    success: np.ndarray

    def summary(self, prefix: str, legacy_name: str) -> dict[str, float]:
        """Flat scalars (see the module docstring)."""
        per_traj = self.returns.mean(axis=(0, 1))
        out = {legacy_name: float(self.returns[..., -1].mean(axis=1).mean())}
        for k, r in enumerate(per_traj):
            out[f"{prefix}/return_ep{k + 1:02d}"] = float(r)
        out[f"{prefix}/return_first"] = float(per_traj[0])
        out[f"{prefix}/success_last"] = float(self.success[..., -1].mean())
        out[f"{prefix}/success_any"] = float(self.success.any(-1).mean())
        return out


def episode_context(eps: Episodes, reward_kind: str, device: torch.device) -> TorchTransitions:
    """``[n, L, ...]`` context transitions of collected episodes, with the ``reward_kind`` reward."""

    def t(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32)).to(device)

    return TorchTransitions(
        obs=t(eps.obs),
        action=t(eps.action),
        reward=t(eps.rewards[reward_kind]),
        next_obs=t(eps.next_obs),
        terminated=t(eps.terminated),
        truncated=t(eps.truncated),
        log_prob=t(eps.log_prob),
        pre_tanh=t(eps.pre_tanh),
    )


@torch.no_grad()
def adapt_online(
    family: TaskFamily,
    env: BatchedEnv,
    agent: Agent,
    tasks: np.ndarray,
    cfg: EvalConfig,
    context_reward: str,
    eval_reward: str,
    rng: RolloutRng,
) -> AdaptationResult:
    """Run the online-adaptation protocol on ``tasks`` ``[n_tasks, task_dim]``, ``cfg.num_evals`` runs each.

    ``env`` must have ``n_tasks * cfg.num_evals`` slots.
    """
    n_tasks = tasks.shape[0]
    n = n_tasks * cfg.num_evals
    if env.n != n:
        raise ValueError(f"env has {env.n} slots, evaluation needs {n}")
    slot_tasks = np.repeat(tasks, cfg.num_evals, axis=0)
    n_traj = math.ceil(cfg.num_steps_per_eval / family.horizon)
    belief = agent.online_belief(n)
    returns = np.zeros((n, n_traj))
    success = np.zeros((n, n_traj), bool)
    prior = agent.prior(n)
    pending: list[Episodes] = []
    for k in range(n_traj):
        if k >= cfg.num_exp_traj_eval:
            # fold the trajectories gathered since the last inference into the running belief
            for eps in pending:
                valid = torch.from_numpy(eps.valid).to(agent.device)
                belief.observe(episode_context(eps, context_reward, agent.device), valid)
            pending = []
            z = belief.current().sample(rng.torch)
        else:
            z = prior.sample(rng.torch)
        eps = rollout(env, agent, slot_tasks, z, family.horizon, rng, deterministic=cfg.deterministic)
        returns[:, k] = (eps.rewards[eval_reward] * eps.valid).sum(1)
        success[:, k] = family.episode_success(eps.success, eps.valid)
        pending.append(eps)
    shape = (n_tasks, cfg.num_evals, n_traj)
    return AdaptationResult(returns.reshape(shape), success.reshape(shape))


def evaluate_train_test(
    family: TaskFamily,
    make_env: Callable[[int], BatchedEnv],
    agent: Agent,
    split: TaskSplit,
    cfg: EvalConfig,
    context_reward: str,
    eval_reward: str,
    rng: RolloutRng,
) -> dict[str, AdaptationResult]:
    """The protocol on the test tasks and on train tasks drawn with replacement (``rng.env``), reported apart.

    ``make_env(n)`` gives a batched env with ``n`` slots. The train tasks are drawn before any rollout.
    """
    n_train = cfg.n_train_tasks or split.test.shape[0]
    train_ids = rng.env.integers(0, split.train.shape[0], size=n_train)
    results = {}
    for name, tasks in (("test", split.test), ("train", split.train[train_ids])):
        env = make_env(tasks.shape[0] * cfg.num_evals)
        results[name] = adapt_online(family, env, agent, tasks, cfg, context_reward, eval_reward, rng)
    return results


def summarize(results: dict[str, AdaptationResult]) -> dict[str, float]:
    """The flat scalars of every task set (``AverageReturn_all_<set>_tasks``, ``eval_<set>/...``)."""
    row: dict[str, float] = {}
    for name, res in results.items():
        row.update(res.summary(f"eval_{name}", f"AverageReturn_all_{name}_tasks"))
    return row
