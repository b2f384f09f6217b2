"""SAC with twin Q, no V network and automatic entropy tuning (softlearning v2), as small pure loss functions.

Used by MIER (REFERENCE Part B §1.3); any agent whose critic bootstraps from ``min_i Q_target_i(s', a') - alpha log
pi(a' | s')`` can reuse them. Inputs are flat ``[N, ...]`` rows with the task latent already attached to the states
(``FlatBatch.z``); the latent carries no gradient here (MIER's context is a value, not a learned encoder output).

* :func:`twin_q_target`: ``y = scale * r + (1 - terminated) * gamma * (min_i Q'_i(s', a') - alpha * log pi(a'|s'))``
  with ``a' ~ pi(. | s')``;
* :func:`twin_q_loss`: ``sum_i 0.5 * mean (Q_i(s, a) - y)^2`` (softlearning's ``0.5 * MSE`` per critic);
* :func:`policy_loss`: ``mean(alpha * log pi(a~|s) - min_i Q_i(s, a~))`` with a reparameterised ``a~``;
* :func:`temperature_loss`: ``-mean(log_alpha * (log pi(a~|s) + target_entropy))`` (the log-probability detached).
"""

from __future__ import annotations

import torch

from metarelabel.agents.losses import FlatBatch
from metarelabel.agents.networks import EnsembleMLP, PolicyOutput, TanhGaussianPolicy


def twin_q_target(
    reward: torch.Tensor,
    terminated: torch.Tensor,
    q_next: torch.Tensor,
    log_pi_next: torch.Tensor,
    alpha: torch.Tensor | float,
    discount: float,
    reward_scale: float = 1.0,
) -> torch.Tensor:
    """``[N]`` soft Bellman target from ``[E, N]`` target-critic values ``q_next`` of ``(s', a')`` and ``[N]``
    ``log pi(a' | s')`` (see the module docstring)."""
    soft_v = q_next.min(0).values - alpha * log_pi_next
    return reward_scale * reward + (1.0 - terminated) * discount * soft_v


def twin_q_loss(
    qf: EnsembleMLP,
    target_qf: EnsembleMLP,
    policy: TanhGaussianPolicy,
    fb: FlatBatch,
    alpha: torch.Tensor,
    discount: float,
    reward_scale: float,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Twin-Q regression on :func:`twin_q_target` (computed without autograd); ``fb.weight`` weighs the rows."""
    with torch.no_grad():
        nxt = torch.cat([fb.next_obs, fb.z], -1)
        out = policy(nxt, generator=generator)
        q_next = target_qf(torch.cat([nxt, out.action], -1)).squeeze(-1)
        y = twin_q_target(fb.reward, fb.terminated, q_next, out.log_prob, alpha, discount, reward_scale)
    q = qf(torch.cat([fb.obs, fb.z, fb.action], -1)).squeeze(-1)  # [E, N]; input [s, z, a] everywhere
    err = 0.5 * (q - y).pow(2)
    if fb.weight is not None:
        err = err * fb.weight
    loss = err.mean(-1).sum()
    return loss, {"train/qf_loss": loss.detach(), "train/q_mean": q.detach().mean(), "train/q_target": y.mean()}


def policy_loss(
    policy_out: PolicyOutput, qf: EnsembleMLP, obs: torch.Tensor, z: torch.Tensor, alpha: torch.Tensor
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``mean(alpha * log pi(a~|s, z) - min_i Q_i(s, a~, z))``; Q's weights are detached (no Q gradient)."""
    q = qf(torch.cat([obs, z, policy_out.action], -1), detach_params=True).squeeze(-1)
    loss = (alpha * policy_out.log_prob - q.min(0).values).mean()
    return loss, {"train/policy_loss": loss.detach(), "train/log_pi": policy_out.log_prob.detach().mean()}


def temperature_loss(
    log_alpha: torch.Tensor, log_pi: torch.Tensor, target_entropy: float
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``-mean(log_alpha * (log pi + target_entropy))`` with ``log_pi`` detached: raises alpha while the policy's
    entropy ``-log pi`` is below the target."""
    loss = -(log_alpha * (log_pi.detach() + target_entropy)).mean()
    return loss, {"train/alpha": log_alpha.detach().exp(), "train/alpha_loss": loss.detach()}
