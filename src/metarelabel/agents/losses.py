"""PEARL's losses as small pure functions of (modules, batch, z, config) -> (loss, info).

``info`` holds detached scalar tensors (no device sync per step); the caller averages them for logging.

Gradient routing is the reference's (oyster ``sac.py::_take_step``): the encoder is trained by the Q loss and the
KL term only; the policy and V see ``z.detach()``; the policy's Q term uses detached Q weights, so it produces no
Q gradient that would be thrown away. Shapes: ``T`` tasks, ``B`` transitions per task, ``N = T*B``. Every
reduction runs over the trailing dimensions only, so the same code serves the seed-batched step, whose tensors have
a leading run dimension ``S`` (``[S, N, ...]``) and whose losses are ``[S]``, one per run.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from metarelabel.agents.networks import MLP, EnsembleMLP, PolicyOutput
from metarelabel.agents.posterior import Posterior
from metarelabel.config.schema import AgentConfig
from metarelabel.data.types import TorchTransitions


@dataclass(frozen=True)
class FlatBatch:
    """The RL batch flattened to ``[N, ...]`` with each row's task latent attached."""

    obs: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor
    z: torch.Tensor
    """``[N, latent]`` z of each row's task (with gradient to the encoder)."""
    weight: torch.Tensor | None = None
    """``[N]`` per-row weight of the critic loss, or None (all 1)."""
    bootstrap: torch.Tensor | None = None
    """``[N]`` replacement of ``V_target(s', z)`` in the critic target where finite (NaN: keep), or None."""


def flatten(batch: TorchTransitions, z: torch.Tensor) -> FlatBatch:
    """``[T, B, ...]`` -> ``[T*B, ...]``; ``z`` ``[T, latent]`` is broadcast to every row of its task.

    Leading dimensions before ``T`` (the run dimension of the seed-batched step) are kept.
    """
    *lead, t, b = batch.reward.shape
    n = (*lead, t * b)
    zz = z.unsqueeze(-2).expand(*lead, t, b, z.shape[-1]).reshape(*n, -1)
    return FlatBatch(
        obs=batch.obs.reshape(*n, -1),
        action=batch.action.reshape(*n, -1),
        reward=batch.reward.reshape(n),
        next_obs=batch.next_obs.reshape(*n, -1),
        terminated=batch.terminated.reshape(n),
        z=zz,
        weight=None if batch.weight is None else batch.weight.reshape(n),
        bootstrap=None if batch.bootstrap is None else batch.bootstrap.reshape(n),
    )


def kl_loss(posterior: Posterior, cfg: AgentConfig) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``kl_lambda * sum_tasks KL(q(z|c) || N(0, I))`` (a sum over tasks, as the reference)."""
    kl = posterior.kl_to_unit()
    return cfg.kl_lambda * kl.sum(-1), {"train/kl_div": kl.mean(-1).detach()}


def critic_loss(
    qf: EnsembleMLP, target_vf: MLP, fb: FlatBatch, cfg: AgentConfig
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Twin-Q regression on ``y = reward_scale * r + (1 - terminated) * gamma * v'``.

    ``v' = V_target(s', z)``, except on rows where ``fb.bootstrap`` is finite, whose ``v'`` is that value (a
    transfer strategy's corrected target, e.g. DRaT's doubly robust estimate). The loss is the sum over the twin of
    the per-network mean of ``w * (Q - y)^2`` with ``w = fb.weight`` (1 when None): an importance-weighted mean,
    not normalised by the weights' sum, so that it stays an unbiased estimate of the target distribution's error.
    ``z`` keeps its gradient (the encoder learns from this loss); the target is computed without autograd.
    """
    info: dict[str, torch.Tensor] = {}
    with torch.no_grad():
        v_next = target_vf(torch.cat([fb.next_obs, fb.z], -1)).squeeze(-1)
        if fb.bootstrap is not None:
            given = torch.isfinite(fb.bootstrap)
            v_next = torch.where(given, fb.bootstrap, v_next)
            info["train/bootstrap_share"] = given.float().mean(-1)
        y = cfg.reward_scale * fb.reward + (1.0 - fb.terminated) * cfg.discount * v_next
    q = qf(torch.cat([fb.obs, fb.action, fb.z], -1)).squeeze(-1)  # [2, N]
    err = (q - y.unsqueeze(-2)).pow(2)
    if fb.weight is not None:
        err = err * fb.weight.unsqueeze(-2)
        info["train/weight_mean"] = fb.weight.mean(-1)
    loss = err.mean(-1).sum(-1)
    return loss, {"train/qf_loss": loss.detach(), "train/q_mean": q.detach().mean((-2, -1)), **info}


def actor_value_loss(
    policy_out: PolicyOutput,
    qf: EnsembleMLP,
    vf: MLP,
    obs: torch.Tensor,
    z_detached: torch.Tensor,
    cfg: AgentConfig,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """V loss plus policy loss, one scalar (they share no parameters, so one backward serves both).

    * V: ``MSE(V(s, z), min_i Q_i(s, a~, z) - log pi(a~|s, z))`` with a fresh reparameterised action ``a~``.
    * policy: ``mean(log pi(a~|s, z) - min_i Q_i(s, a~, z))`` + mean/std/pre-activation regularisers.
    """
    sz = torch.cat([obs, z_detached], -1)
    q_new = qf(torch.cat([obs, policy_out.action, z_detached], -1), detach_params=True).squeeze(-1)
    min_q = q_new.min(-2).values
    v_pred = vf(sz).squeeze(-1)
    v_target = (min_q - policy_out.log_prob).detach()
    vf_loss = (v_pred - v_target).pow(2).mean(-1)
    pi_loss = (policy_out.log_prob - min_q).mean(-1)
    reg = (
        cfg.policy_mean_reg * policy_out.mean.pow(2).mean((-2, -1))
        + cfg.policy_std_reg * policy_out.log_std.pow(2).mean((-2, -1))
        + cfg.policy_pre_activation_reg * policy_out.pre_tanh.pow(2).sum(-1).mean(-1)
    )
    info = {
        "train/vf_loss": vf_loss.detach(),
        "train/policy_loss": (pi_loss + reg).detach(),
        "train/log_pi": policy_out.log_prob.detach().mean(-1),
        "train/v_mean": v_pred.detach().mean(-1),
    }
    return vf_loss + pi_loss + reg, info
