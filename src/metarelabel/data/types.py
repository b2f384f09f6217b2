"""Typed containers for experience. Shapes are documented per field; ``T`` is the task (meta-batch) axis."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np
import torch


@dataclass(frozen=True)
class Episodes:
    """``n`` episodes of equal padded length ``L``, as collected by the batched env (numpy, float32).

    Attributes:
        obs: ``[n, L, obs_dim]``.
        action: ``[n, L, action_dim]`` normalised actions in ``[-1, 1]``.
        rewards: reward kind -> ``[n, L]``.
        next_obs: ``[n, L, obs_dim]``.
        terminated: ``[n, L]`` bool, MDP terminal (no bootstrap).
        truncated: ``[n, L]`` bool, cut by the horizon (bootstrap continues).
        log_prob: ``[n, L]`` log-probability of the action under the behaviour policy.
        success: ``[n, L]`` bool, the step's next state is in the task's success region.
        valid: ``[n, L]`` bool, the step happened (False after an early termination). Valid steps form a prefix.
    """

    obs: np.ndarray
    action: np.ndarray
    rewards: dict[str, np.ndarray]
    next_obs: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    log_prob: np.ndarray
    success: np.ndarray
    valid: np.ndarray

    @property
    def n(self) -> int:
        return int(self.obs.shape[0])

    @property
    def lengths(self) -> np.ndarray:
        """``[n]`` number of valid steps per episode."""
        return self.valid.sum(axis=1)


@dataclass(frozen=True)
class Transitions:
    """A batch of transitions grouped by task: every array is ``[T, B, ...]`` (numpy; see TorchTransitions).

    Attributes:
        obs: ``[T, B, obs_dim]``.
        action: ``[T, B, action_dim]``.
        reward: ``[T, B]`` reward of the kind that was asked for at sampling time (or relabelled).
        next_obs: ``[T, B, obs_dim]``.
        terminated: ``[T, B]`` float (1.0 = terminal, do not bootstrap).
        truncated: ``[T, B]`` float (1.0 = last step of a horizon-cut episode).
        log_prob: ``[T, B]`` behaviour policy log-probability of ``action``.
    """

    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    log_prob: np.ndarray

    def to_torch(self, device: torch.device) -> TorchTransitions:
        """Convert every field to a float32 tensor on ``device`` (one copy per field)."""
        out = {}
        for f in fields(self):
            t = torch.from_numpy(np.ascontiguousarray(getattr(self, f.name), dtype=np.float32))
            out[f.name] = t.to(device=device, non_blocking=True)
        return TorchTransitions(**out)

    def with_reward(self, reward: np.ndarray) -> Transitions:
        return replace(self, reward=reward)


@dataclass(frozen=True)
class TorchTransitions:
    """:class:`Transitions` as float32 tensors ``[T, B, ...]`` on the training device (same fields)."""

    obs: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    log_prob: torch.Tensor


def context_tensor(batch: TorchTransitions, use_next_obs: bool) -> torch.Tensor:
    """Encoder input ``[T, B, obs + act + 1 (+ obs)]``: PEARL's context transition (s, a, r[, s'])."""
    parts = [batch.obs, batch.action, batch.reward.unsqueeze(-1)]
    if use_next_obs:
        parts.append(batch.next_obs)
    return torch.cat(parts, dim=-1)
