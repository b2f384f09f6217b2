"""Vectorised data collection: ``n`` episodes, each under its own task, one policy forward per step for all.

Nothing here writes to a buffer: :func:`rollout` returns :class:`~metarelabel.data.Episodes` and the caller decides
where they go. A non-finite action (a diverged agent), observation or reward stops the rollout with
:class:`NonFiniteError` before it reaches the environment or a buffer: one ``isfinite`` over each step's batched
arrays, the cheapest place that sees every value collection and evaluation produce.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from metarelabel.agents.base import Agent
from metarelabel.data.types import Episodes
from metarelabel.envs.base import BatchedEnv


class NonFiniteError(RuntimeError):
    """A loss, a parameter, an action, an observation or a reward became NaN or infinite (the NaN guard)."""


class NonFiniteRollout(NonFiniteError):
    """A rollout met a non-finite value; ``what`` names it (``action``, ``observation``, ``reward dense``). The
    trainer turns it into the NaN guard's message with the iteration and the diagnostic checkpoint."""

    def __init__(self, what: str, step: int) -> None:
        self.what, self.step = what, step
        super().__init__(f"non-finite {what} at step {step} of an episode (the agent or the environment diverged)")


def _check_finite(x: np.ndarray, alive: np.ndarray, what: str, step: int) -> None:
    """NonFiniteRollout if a slot still playing has a non-finite value in ``x`` ``[n, ...]``."""
    if not np.isfinite(x).all() and not np.isfinite(x[alive]).all():  # the fancy index only on the slow path
        raise NonFiniteRollout(what, step)


@dataclass
class RolloutRng:
    """The RNGs of acting: ``env`` for initial states, ``torch`` for latents and actions."""

    env: np.random.Generator
    torch: torch.Generator


def rollout(
    env: BatchedEnv,
    agent: Agent,
    tasks: np.ndarray,
    z: torch.Tensor,
    horizon: int,
    rng: RolloutRng,
    deterministic: bool = False,
    context_reward: str | None = None,
) -> Episodes:
    """Run one episode in each of ``env.n`` parallel environments with a fixed latent per episode.

    Args:
        env: batched environment with ``n`` slots.
        agent: acts with ``pi(a | s, z)`` (its behaviour log-probability and pre-tanh action are stored).
        tasks: ``[n, task_dim]`` task of each slot.
        z: ``[n, latent]`` latent each slot acts with for the whole episode.
        horizon: number of steps (the family's horizon).
        rng: RNGs for the initial state and the policy's noise.
        deterministic: act with the mean action.
        context_reward: the reward kind :meth:`Agent.advance` sees after every step (None: it is not called; the
            latent stays fixed, as PEARL's).

    Returns:
        The ``n`` episodes, padded to ``horizon`` (``valid`` marks steps before an early termination).

    Raises:
        NonFiniteRollout: an action, next observation or reward of a slot still playing is NaN or infinite
            (checked at every step, before the action reaches the environment).
    """
    n = env.n
    obs = env.reset(tasks, rng.env)
    _check_finite(obs, np.ones(n, bool), "observation", 0)
    obs_buf = np.zeros((n, horizon, obs.shape[-1]), np.float32)
    next_buf = np.zeros_like(obs_buf)
    act_buf = np.zeros((n, horizon, agent.action_dim), np.float32)
    pre_buf = np.zeros_like(act_buf)
    lp_buf = np.zeros((n, horizon), np.float32)
    rew_buf: dict[str, np.ndarray] = {}
    term = np.zeros((n, horizon), bool)
    trunc = np.zeros((n, horizon), bool)
    succ = np.zeros((n, horizon), bool)
    valid = np.zeros((n, horizon), bool)
    alive = np.ones(n, bool)
    device = agent.device
    for t in range(horizon):
        out = agent.act(torch.from_numpy(obs).to(device), z, deterministic, rng.torch)
        a_np = out.action.cpu().numpy()
        _check_finite(a_np, alive, "action", t)
        res = env.step(a_np)
        _check_finite(res.next_obs, alive, "observation", t)
        obs_buf[:, t] = obs
        act_buf[:, t] = a_np
        pre_buf[:, t] = out.pre_tanh.cpu().numpy()
        lp_buf[:, t] = out.log_prob.cpu().numpy()
        next_buf[:, t] = res.next_obs
        for kind, r in res.rewards.items():
            _check_finite(np.asarray(r), alive, f"reward {kind}", t)
            if kind not in rew_buf:
                rew_buf[kind] = np.zeros((n, horizon), np.float32)
            rew_buf[kind][:, t] = r
        valid[:, t] = alive
        term[:, t] = res.terminated & alive
        trunc[:, t] = res.truncated & alive
        succ[:, t] = res.success & alive
        alive = alive & ~res.terminated
        if context_reward is not None:
            r_t = torch.from_numpy(np.asarray(res.rewards[context_reward], np.float32)).to(device)
            z = agent.advance(z, torch.from_numpy(obs).to(device), out.action, r_t)
        obs = res.next_obs
        if not alive.any():
            break
    # the last valid step of an episode that was not terminated is a truncation (horizon cut)
    last = valid.sum(1) - 1
    rows = np.arange(n)
    trunc[rows, last] |= ~term[rows, last]
    for r in rew_buf.values():
        r *= valid
    return Episodes(
        obs=obs_buf,
        action=act_buf,
        pre_tanh=pre_buf,
        rewards=rew_buf,
        next_obs=next_buf,
        terminated=term,
        truncated=trunc,
        log_prob=lp_buf,
        success=succ,
        valid=valid,
    )
