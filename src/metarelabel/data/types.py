"""Typed containers for experience. Shapes are documented per field; ``T`` is the task (meta-batch) axis.

The field lists are the dataclasses' own: storage (``data/replay.py``), slot replacement (``relabel/base.py``) and
device transfer iterate over :func:`dataclasses.fields`, so adding a field is one line here (plus, for a stored
per-step field, its ``metadata``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any, Literal

import numpy as np
import torch

StepDim = Literal["obs", "action", "scalar"]


def _step(dim: StepDim, dtype: type) -> dict[str, Any]:
    """Metadata of a per-step field of :class:`Episodes` that the replay stores: trailing size, storage dtype."""
    return {"step": dim, "dtype": dtype}


@dataclass(frozen=True)
class Episodes:
    """``n`` episodes of equal padded length ``L``, as collected by the batched env (numpy, float32).

    Attributes:
        obs: ``[n, L, obs_dim]``.
        action: ``[n, L, action_dim]`` normalised actions in ``[-1, 1]``.
        pre_tanh: ``[n, L, action_dim]`` the behaviour policy's action before the tanh squashing, so that the
            density of ``action`` under another policy is computed without ``atanh`` of saturated actions.
        rewards: reward kind -> ``[n, L]``.
        next_obs: ``[n, L, obs_dim]``.
        terminated: ``[n, L]`` bool, MDP terminal (no bootstrap).
        truncated: ``[n, L]`` bool, cut by the horizon (bootstrap continues).
        log_prob: ``[n, L]`` log-probability of the action under the behaviour policy.
        success: ``[n, L]`` bool, the step's next state is in the task's success region.
        valid: ``[n, L]`` bool, the step happened (False after an early termination). Valid steps form a prefix.
    """

    obs: np.ndarray = field(metadata=_step("obs", np.float32))
    action: np.ndarray = field(metadata=_step("action", np.float32))
    pre_tanh: np.ndarray = field(metadata=_step("action", np.float32))
    rewards: dict[str, np.ndarray] = field()
    next_obs: np.ndarray = field(metadata=_step("obs", np.float32))
    terminated: np.ndarray = field(metadata=_step("scalar", np.bool_))
    truncated: np.ndarray = field(metadata=_step("scalar", np.bool_))
    log_prob: np.ndarray = field(metadata=_step("scalar", np.float32))
    success: np.ndarray = field(metadata=_step("scalar", np.bool_))
    valid: np.ndarray = field()

    @property
    def n(self) -> int:
        return int(self.obs.shape[0])

    @property
    def lengths(self) -> np.ndarray:
        """``[n]`` number of valid steps per episode."""
        return self.valid.sum(axis=1)


STEP_FIELDS: dict[str, tuple[StepDim, type]] = {
    f.name: (f.metadata["step"], f.metadata["dtype"]) for f in fields(Episodes) if "step" in f.metadata
}
"""Per-step fields the replay stores, name -> (trailing size, storage dtype), in declaration order."""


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
        pre_tanh: ``[T, B, action_dim]`` behaviour policy's pre-tanh action.
        weight: optional ``[T, B]`` per-transition weight of the critic loss (importance weights; None = 1).
        bootstrap: optional ``[T, B]`` value that replaces the critic's bootstrap ``V_target(s', z)`` in its target
            where it is finite (NaN = keep the critic's own); None = nowhere.
        history: optional ``[T, B, H * (action_dim + 1 + obs_dim)]`` the ``H`` transitions ``(a, r, s)`` of the same
            episode before each one, oldest first, zero before the episode's start (a recurrent context, MQL).
    """

    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    log_prob: np.ndarray
    pre_tanh: np.ndarray
    weight: np.ndarray | None = None
    bootstrap: np.ndarray | None = None
    history: np.ndarray | None = None

    def to_torch(self, device: torch.device) -> TorchTransitions:
        """Convert every field to a float32 tensor on ``device`` (one copy per field; None stays None)."""
        out: dict[str, torch.Tensor | None] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if v is None:
                out[f.name] = None
                continue
            t = torch.from_numpy(np.ascontiguousarray(v, dtype=np.float32))
            out[f.name] = t.to(device=device, non_blocking=True)
        return TorchTransitions(**out)  # type: ignore[arg-type]

    def with_reward(self, reward: np.ndarray) -> Transitions:
        return replace(self, reward=reward)


OPTIONAL_FILL: dict[str, float] = {"weight": 1.0, "bootstrap": float("nan"), "history": 0.0}
"""Value of each optional :class:`Transitions` field that means "not given" (used when slots are mixed)."""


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
    pre_tanh: torch.Tensor
    weight: torch.Tensor | None = None
    bootstrap: torch.Tensor | None = None
    history: torch.Tensor | None = None


@dataclass(frozen=True)
class MetaBatch:
    """One gradient step's data, ``T`` task slots (numpy).

    Attributes:
        task_ids: ``[T]`` train task each slot was drawn from.
        tasks: ``[T, task_dim]`` the task each slot is trained under (the true task, or a hindsight task).
        relabeled: ``[T]`` bool, the slot's task is a hindsight (relabelled or transferred) task.
        rl: ``[T, B, ...]`` RL batch.
        context: ``[T, Nc, ...]`` context batch (the same task per slot as ``rl``).
    """

    task_ids: np.ndarray
    tasks: np.ndarray
    relabeled: np.ndarray
    rl: Transitions
    context: Transitions

    def to_torch(self, device: torch.device) -> TorchMetaBatch:
        return TorchMetaBatch(
            task_ids=torch.as_tensor(np.asarray(self.task_ids, dtype=np.int64), device=device),
            tasks=torch.as_tensor(np.asarray(self.tasks, dtype=np.float32), device=device),
            relabeled=torch.as_tensor(np.asarray(self.relabeled, dtype=bool), device=device),
            rl=self.rl.to_torch(device),
            context=self.context.to_torch(device),
        )


@dataclass(frozen=True)
class TorchMetaBatch:
    """:class:`MetaBatch` on the training device: what :meth:`metarelabel.agents.base.Agent.update` takes."""

    task_ids: torch.Tensor
    tasks: torch.Tensor
    relabeled: torch.Tensor
    rl: TorchTransitions
    context: TorchTransitions


def context_tensor(batch: TorchTransitions, use_next_obs: bool) -> torch.Tensor:
    """Encoder input ``[T, B, obs + act + 1 (+ obs)]``: PEARL's context transition (s, a, r[, s'])."""
    parts = [batch.obs, batch.action, batch.reward.unsqueeze(-1)]
    if use_next_obs:
        parts.append(batch.next_obs)
    return torch.cat(parts, dim=-1)
