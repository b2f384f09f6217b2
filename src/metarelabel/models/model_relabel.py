"""Relabeling stored transitions with a learned model for a new task (MIER §4.3; REFERENCE Part B §1.5).

``Relabel(D, theta, phi_T) = {(s, a, s', r) | (s, a) in D; (s', r) ~ p(s', r | s, a; theta, phi_T)}``, one model
step from each stored state, so model errors do not compound. Two variants:

* ``model`` (the paper and the reference's default): the action is drawn from the current policy at ``phi``,
  ``(s', r)`` are *sampled* from the adapted model, and ``terminated`` is the family's pure termination function of
  ``(s, a, s')`` under the new task;
* ``off_policy`` (the reference's ``off_policy_relabelling``, used for its reward-only OOD configs): the stored
  ``(a, s', terminated)`` are kept and only ``r`` is replaced by the model's sampled reward.

Any method with a :class:`~metarelabel.models.mier_model.MierModel`-like ``predict`` can call it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal, Protocol

import numpy as np
import torch

from metarelabel.agents.base import Action
from metarelabel.data.types import TorchTransitions

RelabelMode = Literal["model", "off_policy"]


class Predictor(Protocol):
    def predict(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        phi: torch.Tensor,
        sample: bool = True,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]: ...


ActFn = Callable[[torch.Tensor, torch.Tensor], Action]
"""``act(obs [N, obs_dim], phi [N, context_dim]) -> Action`` (stochastic; the agent's ``act``)."""
TerminationFn = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""``terminated(tasks, obs, action, next_obs) -> bool [...]`` (``TaskFamily.terminated``)."""


def model_relabel(
    model: Predictor,
    phi: torch.Tensor,
    batch: TorchTransitions,
    task: np.ndarray,
    mode: RelabelMode,
    act: ActFn,
    terminated: TerminationFn,
    generator: torch.Generator | None = None,
    sample: bool = True,
) -> TorchTransitions:
    """``batch`` ``[T, N, ...]`` (stored transitions of other tasks) relabelled for a new task.

    Args:
        model: the adapted model.
        phi: ``[T, context_dim]`` the new task's adapted context, one row per slot of ``batch``.
        batch: stored transitions; only ``obs`` is read in ``model`` mode.
        task: ``[task_dim]`` the new task (for the termination function).
        mode: ``model`` or ``off_policy`` (module docstring).
        act: the policy (``model`` mode).
        terminated: the family's pure termination function (``model`` mode).
        generator: RNG of the policy's and the model's samples.
        sample: draw ``(s', r)`` from the model's Gaussian (the reference) rather than taking its mean.

    Returns:
        Transitions with the model's rewards (and, in ``model`` mode, the policy's actions, their behaviour
        log-probability and pre-tanh value, the model's next states and the family's termination).
    """
    with torch.no_grad():
        t, n = batch.reward.shape
        if mode == "off_policy":
            reward, _ = model.predict(batch.obs, batch.action, phi, sample, generator)
            return TorchTransitions(
                obs=batch.obs,
                action=batch.action,
                reward=reward,
                next_obs=batch.next_obs,
                terminated=batch.terminated,
                truncated=torch.zeros_like(batch.reward),
                log_prob=batch.log_prob,
                pre_tanh=batch.pre_tanh,
            )
        if mode != "model":
            raise ValueError(f"unknown relabel mode {mode!r}; allowed: model, off_policy")
        flat_obs = batch.obs.reshape(t * n, -1)
        flat_phi = phi.unsqueeze(1).expand(t, n, phi.shape[-1]).reshape(t * n, -1)
        a = act(flat_obs, flat_phi)
        action = a.action.reshape(t, n, -1)
        reward, next_obs = model.predict(batch.obs, action, phi, sample, generator)
        done = terminated(task, batch.obs.cpu().numpy(), action.cpu().numpy(), next_obs.cpu().numpy())
        return TorchTransitions(
            obs=batch.obs,
            action=action,
            reward=reward,
            next_obs=next_obs,
            terminated=torch.as_tensor(np.asarray(done, np.float32), device=batch.obs.device),
            truncated=torch.zeros_like(reward),
            log_prob=a.log_prob.reshape(t, n),
            pre_tanh=a.pre_tanh.reshape(t, n, -1),
        )
