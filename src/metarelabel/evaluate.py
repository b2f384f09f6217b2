"""PEARL's online-adaptation evaluation protocol (oyster ``collect_paths``), all tasks and runs in parallel.

For each task and each of ``num_evals`` runs: start from the prior and an empty context; play whole trajectories
until the run has at least ``num_steps_per_eval`` transitions (as oyster: a run on a family whose episodes end
early plays more trajectories; on a family without early termination it plays ``ceil(num_steps_per_eval /
horizon)``); z is redrawn before every trajectory; the first ``num_exp_traj_eval`` trajectories draw z from the
prior (posterior-sampling exploration), every later one from the agent's belief given all the context gathered so
far in that run. Returns are in the ``eval`` reward kind, the context carries the ``context`` reward kind.

Reported per task set (``test`` = held-out tasks, ``train`` = train tasks drawn with replacement, as the
reference; reported apart):

* ``AverageReturn_all_{test,train}_tasks``: mean over tasks of the mean over runs of the **last** trajectory's
  return (the reference's column);
* ``eval_{set}/return_ep{k}``: the mean return of adaptation trajectory ``k`` (the online curve), for the
  ``ceil(num_steps_per_eval / horizon)`` trajectories that every run plays;
* ``eval_{set}/success_last``: share of runs whose last trajectory succeeded (``TaskFamily.episode_success``);
* ``eval_{set}/success_any``: share of runs with a successful trajectory.

An agent that adapts by gradient steps (``Agent.adapts_at_test_time``, MQL) is evaluated one run at a time: after
the run's ``num_exp_traj_eval`` exploration trajectories, :meth:`Agent.adapt` adapts its weights on their context,
the run's remaining trajectories are played by the adapted agent, and every weight and optimizer state is restored
before the next run.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from metarelabel.agents.base import Agent
from metarelabel.collect import RolloutRng, rollout
from metarelabel.config.schema import EvalConfig
from metarelabel.data.types import Episodes, TorchTransitions, Transitions
from metarelabel.envs.base import BatchedEnv, TaskFamily, TaskSplit


@dataclass(frozen=True)
class AdaptationResult:
    """Raw results of online adaptation: ``[n_tasks, num_evals, n_traj]`` arrays.

    Runs may play different numbers of trajectories (on families whose episodes end early): ``played`` marks the
    trajectories a run played; the others have return NaN and success False. ``n_nominal`` trajectories, the
    protocol's ``ceil(num_steps_per_eval / horizon)``, are played by every run.
    """

    returns: np.ndarray
    success: np.ndarray
    played: np.ndarray
    n_nominal: int

    @property
    def last_return(self) -> np.ndarray:
        """``[n_tasks, num_evals]`` return of each run's last trajectory."""
        return np.take_along_axis(self.returns, self._last[..., None], -1)[..., 0]

    @property
    def last_success(self) -> np.ndarray:
        """``[n_tasks, num_evals]`` whether each run's last trajectory succeeded."""
        return np.take_along_axis(self.success, self._last[..., None], -1)[..., 0]

    @property
    def any_success(self) -> np.ndarray:
        """``[n_tasks, num_evals]`` whether some trajectory of each run succeeded."""
        return (self.success & self.played).any(-1)

    @property
    def curve(self) -> np.ndarray:
        """``[n_nominal]`` mean return of each of the trajectories every run plays."""
        return self.returns[..., : self.n_nominal].mean(axis=(0, 1))

    @property
    def _last(self) -> np.ndarray:
        return self.played.sum(-1) - 1

    def summary(self, prefix: str, legacy_name: str) -> dict[str, float]:
        """Flat scalars (see the module docstring)."""
        per_traj = self.curve
        out = {legacy_name: float(self.last_return.mean(axis=1).mean())}
        for k, r in enumerate(per_traj):
            out[f"{prefix}/return_ep{k + 1:02d}"] = float(r)
        out[f"{prefix}/return_first"] = float(per_traj[0])
        out[f"{prefix}/success_last"] = float(self.last_success.mean())
        out[f"{prefix}/success_any"] = float(self.any_success.mean())
        return out

    def to_json(self) -> dict[str, list]:
        """``returns`` and ``success`` as nested lists, ``None`` where a run played no such trajectory."""

        def nested(a: np.ndarray, cast: type) -> list:
            return [
                [
                    [cast(v) if p else None for v, p in zip(run, prun, strict=True)]
                    for run, prun in zip(t, pt, strict=True)
                ]
                for t, pt in zip(a, self.played, strict=True)
            ]

        return {"returns": nested(self.returns, float), "success": nested(self.success, bool)}

    @classmethod
    def from_json(cls, returns: list, success: list, n_nominal: int) -> AdaptationResult:
        """The inverse of :meth:`to_json` (``eval.json``'s ``returns[set]`` and ``success[set]``): a trajectory is
        played where its return is not ``None``."""
        played = np.array([[[v is not None for v in run] for run in t] for t in returns], dtype=bool)
        if played.ndim != 3 or np.asarray(success, dtype=object).shape != played.shape:
            raise ValueError(f"returns and success must be [tasks, runs, trajectories] alike, got {played.shape}")
        if not 1 <= n_nominal <= int(played.sum(-1).min()):
            raise ValueError(f"n_nominal must be in [1, the fewest trajectories a run played], got {n_nominal}")
        ret = np.array([[[np.nan if v is None else v for v in run] for run in t] for t in returns], dtype=np.float64)
        suc = np.array([[[bool(v) for v in run] for run in t] for t in success], dtype=bool) & played
        return cls(ret, suc, played, n_nominal)


def episode_context(eps: Episodes, reward_kind: str, device: torch.device) -> TorchTransitions:
    """``[n, L, ...]`` context transitions of collected episodes, with the ``reward_kind`` reward."""
    return Transitions(
        obs=eps.obs,
        action=eps.action,
        reward=eps.rewards[reward_kind],
        next_obs=eps.next_obs,
        terminated=eps.terminated,
        truncated=eps.truncated,
        log_prob=eps.log_prob,
        pre_tanh=eps.pre_tanh,
    ).to_torch(device)


def adapt_online(
    family: TaskFamily,
    env: BatchedEnv,
    agent: Agent,
    tasks: np.ndarray,
    cfg: EvalConfig,
    context_reward: str,
    eval_reward: str,
    rng: RolloutRng,
    adapt: Callable[[TorchTransitions, torch.Tensor], Any] | None = None,
) -> AdaptationResult:
    """Run the online-adaptation protocol on ``tasks`` ``[n_tasks, task_dim]``, ``cfg.num_evals`` runs each.

    ``env`` must have ``n_tasks * cfg.num_evals`` slots. ``adapt(context [n, L, ...], valid [n, L])`` is called
    once, with the exploration trajectories' context, before the first trajectory that uses the belief.
    """
    with torch.no_grad():
        n_tasks = tasks.shape[0]
        n = n_tasks * cfg.num_evals
        if env.n != n:
            raise ValueError(f"env has {env.n} slots, evaluation needs {n}")
        slot_tasks = np.repeat(tasks, cfg.num_evals, axis=0)
        belief = agent.online_belief(n)
        returns: list[np.ndarray] = []
        success: list[np.ndarray] = []
        played: list[np.ndarray] = []
        steps = np.zeros(n, np.int64)  # transitions each run has played
        prior = agent.prior(n)
        pending: list[tuple[Episodes, np.ndarray]] = []
        k = 0
        while (active := steps < cfg.num_steps_per_eval).any():
            if adapt is not None and k == cfg.num_exp_traj_eval and pending:
                ctx = [episode_context(e, context_reward, agent.device) for e, _ in pending]
                valid = torch.from_numpy(np.concatenate([e.valid & a[:, None] for e, a in pending], 1)).to(agent.device)
                adapt(_cat_steps(ctx), valid)
            if k >= cfg.num_exp_traj_eval:
                # fold the trajectories gathered since the last inference into the running belief
                for eps, was_active in pending:
                    valid = torch.from_numpy(eps.valid & was_active[:, None]).to(agent.device)
                    belief.observe(episode_context(eps, context_reward, agent.device), valid)
                pending = []
                z = belief.current().sample(rng.torch)
            else:
                z = prior.sample(rng.torch)
            # every slot steps (one batched env); the trajectories of runs that already have enough are discarded
            eps = rollout(
                env,
                agent,
                slot_tasks,
                z,
                family.horizon,
                rng,
                deterministic=cfg.deterministic,
                context_reward=context_reward,
            )
            returns.append(np.where(active, (eps.rewards[eval_reward] * eps.valid).sum(1).astype(np.float64), np.nan))
            success.append(family.episode_success(eps.success, eps.valid) & active)
            played.append(active)
            steps += np.where(active, eps.valid.sum(1), 0)
            pending.append((eps, active))
            k += 1
        shape = (n_tasks, cfg.num_evals, k)
        return AdaptationResult(
            np.stack(returns, -1).reshape(shape),
            np.stack(success, -1).reshape(shape),
            np.stack(played, -1).reshape(shape),
            math.ceil(cfg.num_steps_per_eval / family.horizon),
        )


def _cat_steps(parts: list[TorchTransitions]) -> TorchTransitions:
    """Context batches ``[n, L_i, ...]`` joined along the step axis."""
    names = ("obs", "action", "reward", "next_obs", "terminated", "truncated", "log_prob", "pre_tanh")
    return TorchTransitions(**{f: torch.cat([getattr(p, f) for p in parts], 1) for f in names})


def adapt_one_run_at_a_time(
    family: TaskFamily,
    make_env: Callable[[int], BatchedEnv],
    agent: Agent,
    tasks: np.ndarray,
    cfg: EvalConfig,
    context_reward: str,
    eval_reward: str,
    rng: RolloutRng,
    train_data: Any,
) -> AdaptationResult:
    """The protocol for an agent that adapts its weights (see the module docstring): one run at a time, each
    adapted after its exploration trajectories and rolled back (weights and optimizers) after it."""
    one = replace(cfg, num_evals=1)
    env = make_env(1)
    runs: list[AdaptationResult] = []
    for task in tasks:
        for _ in range(cfg.num_evals):
            saved = copy.deepcopy(agent.full_state())

            def adapt(ctx: TorchTransitions, valid: torch.Tensor) -> None:
                agent.adapt(ctx, valid, train_data, rng.torch)

            runs.append(adapt_online(family, env, agent, task[None], one, context_reward, eval_reward, rng, adapt))
            agent.load_full_state(saved)
    k = max(r.returns.shape[-1] for r in runs)

    def stack(name: str, fill: Any) -> np.ndarray:
        arrs = [getattr(r, name)[0, 0] for r in runs]
        out = np.stack([np.pad(a, (0, k - a.size), constant_values=fill) for a in arrs])
        return out.reshape(len(tasks), cfg.num_evals, k)

    return AdaptationResult(
        stack("returns", np.nan), stack("success", False), stack("played", False), runs[0].n_nominal
    )


def evaluate_train_test(
    family: TaskFamily,
    make_env: Callable[[int], BatchedEnv],
    agent: Agent,
    split: TaskSplit,
    cfg: EvalConfig,
    context_reward: str,
    eval_reward: str,
    rng: RolloutRng,
    train_data: Any = None,
) -> dict[str, AdaptationResult]:
    """The protocol on the test tasks and on train tasks drawn with replacement (``rng.env``), reported apart.

    ``make_env(n)`` gives a batched env with ``n`` slots. The train tasks are drawn before any rollout.
    ``train_data`` is what an agent that adapts at test time adapts with (the strategy's ``adaptation_data``).
    """
    n_train = cfg.n_train_tasks or split.test.shape[0]
    train_ids = rng.env.integers(0, split.train.shape[0], size=n_train)
    results = {}
    for name, tasks in (("test", split.test), ("train", split.train[train_ids])):
        if agent.adapts_at_test_time:
            results[name] = adapt_one_run_at_a_time(
                family, make_env, agent, tasks, cfg, context_reward, eval_reward, rng, train_data
            )
            continue
        env = make_env(tasks.shape[0] * cfg.num_evals)
        results[name] = adapt_online(family, env, agent, tasks, cfg, context_reward, eval_reward, rng)
    return results


def summarize(results: dict[str, AdaptationResult]) -> dict[str, float]:
    """The flat scalars of every task set (``AverageReturn_all_<set>_tasks``, ``eval_<set>/...``)."""
    row: dict[str, float] = {}
    for name, res in results.items():
        row.update(res.summary(f"eval_{name}", f"AverageReturn_all_{name}_tasks"))
    return row
