"""MIER's context-conditioned model p(s', r | s, a; theta, phi) and its gradient-based identification of a task.

(Mendonca et al., "Meta-reinforcement learning robust to distributional shift via model identification and
experience relabeling"; REFERENCE Part B §1.1-1.2; ``docs/mier.md``.)

* :class:`ContextModel`: one probabilistic network. Input ``[s, a, phi]`` with the task context ``phi`` tiled over
  the batch (no input normalisation, as the reference); a trunk of leaky-ReLU layers (4 x 200 in the paper's
  setting) with Xavier-uniform weights; a Gaussian head of mean and log-variance for each predicted quantity,
  ``[r, s' - s]`` (the reward and the state change; ``s`` is added back at prediction time). The log-variance is
  soft-bounded between learnable ``max_logvar`` (init 0.5) and ``min_logvar`` (init -10) per output dimension
  (:func:`soft_bound_logvar`), so the reward head and the state head have bounds of their own.
* :func:`gaussian_nll`: per-task loss, for each head the mean over its dimensions and the (valid) batch of
  ``(mu - y)^2 exp(-logvar) + logvar``, summed over the heads with equal weights.
* :meth:`ContextModel.adapt`: the inner loop. Only ``phi`` changes: ``phi <- phi - lr * clip(grad_phi L, c)``, a few
  steps, per task (the gradient of a sum over tasks of per-task losses is the per-task gradient; the clip is per
  task). With ``create_graph`` the steps stay in the autograd graph, so the meta-loss at ``phi_T`` is
  differentiated through them (full second order).
* :class:`MierModel`: the reference's two modes. ``joint``: one :class:`ContextModel` of reward and state change,
  meta-trained (dynamics-varying families). ``separate``: a meta-trained reward-only :class:`ContextModel` plus a
  state model without context input, trained by plain regression (reward-only families, where the dynamics are the
  same for every task; the reference's branch for this crashes as released).

Everything is vectorised over tasks: tensors are ``[T, N, ...]`` and ``phi`` is ``[T, context_dim]``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

LEAKY_SLOPE = 0.2
"""Negative slope of the trunk's leaky ReLU (TensorFlow's ``tf.nn.leaky_relu`` default, the reference's framework)."""
MAX_LOGVAR_INIT, MIN_LOGVAR_INIT = 0.5, -10.0


def soft_bound_logvar(raw: torch.Tensor, max_logvar: torch.Tensor, min_logvar: torch.Tensor) -> torch.Tensor:
    """PETS's soft clamp: ``lv = max - softplus(max - raw)``, then ``lv = min + softplus(lv - min)``."""
    lv = max_logvar - F.softplus(max_logvar - raw)
    return min_logvar + F.softplus(lv - min_logvar)


def gaussian_nll(
    mean: torch.Tensor,
    logvar: torch.Tensor,
    target: torch.Tensor,
    heads: Sequence[int],
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Per-task Gaussian negative log-likelihood (without constants), the reference's model loss.

    Args:
        mean, logvar, target: ``[T, N, D]``.
        heads: sizes of the heads that split the last dimension (``[1, obs_dim]``: reward, state change). Each
            head contributes the mean over its dimensions; heads are summed with equal weights.
        mask: optional ``[T, N]`` of valid rows (1/0); the mean is over valid rows.

    Returns:
        ``[T]`` loss of each task.
    """
    per = (mean - target).pow(2) * torch.exp(-logvar) + logvar  # [T, N, D]
    total = mean.new_zeros(mean.shape[0])
    start = 0
    for size in heads:
        h = per[..., start : start + size].mean(-1)  # [T, N]
        if mask is None:
            total = total + h.mean(-1)
        else:
            total = total + (h * mask).sum(-1) / mask.sum(-1).clamp_min(1.0)
        start += size
    return total


class ContextModel(nn.Module):
    """A context-conditioned Gaussian model of ``[r, s' - s]`` (or of one of them).

    Args:
        obs_dim, action_dim: the family's spaces.
        context_dim: size of ``phi`` (0: no context input, e.g. the shared state model of a reward-only family).
        hidden: trunk widths (the paper: ``(200, 200, 200, 200)``).
        predict_reward, predict_state: which heads the model has (at least one).
        learn_initial_context: ``phi0`` is a trained parameter (the paper's text) instead of a fixed zero vector
            (the reference code's ``fixed_preupdate_context``).
        generator: RNG of the initial weights.
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        context_dim: int,
        hidden: Sequence[int],
        predict_reward: bool = True,
        predict_state: bool = True,
        learn_initial_context: bool = False,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if not (predict_reward or predict_state):
            raise ValueError("a ContextModel predicts the reward, the state change or both")
        self.obs_dim, self.action_dim, self.context_dim = obs_dim, action_dim, context_dim
        self.predict_reward, self.predict_state = predict_reward, predict_state
        self.heads: tuple[int, ...] = (1,) * predict_reward + (obs_dim,) * predict_state
        self.out_dim = sum(self.heads)
        layers: list[nn.Linear] = []
        d = obs_dim + action_dim + context_dim
        for h in (*hidden, 2 * self.out_dim):
            lin = nn.Linear(d, h)
            nn.init.xavier_uniform_(lin.weight, generator=generator)
            nn.init.zeros_(lin.bias)
            layers.append(lin)
            d = h
        self.layers = nn.ModuleList(layers)
        self.max_logvar = nn.Parameter(torch.full((self.out_dim,), MAX_LOGVAR_INIT))
        self.min_logvar = nn.Parameter(torch.full((self.out_dim,), MIN_LOGVAR_INIT))
        phi0 = torch.zeros(context_dim)
        if learn_initial_context:
            self.phi0: torch.Tensor = nn.Parameter(phi0)
        else:
            self.register_buffer("phi0", phi0)

    def initial_context(self, n_tasks: int) -> torch.Tensor:
        """``[n_tasks, context_dim]`` ``phi0`` of every task (a view: gradients reach a learnable ``phi0``)."""
        return self.phi0.unsqueeze(0).expand(n_tasks, self.context_dim)

    def forward(
        self, obs: torch.Tensor, action: torch.Tensor, phi: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mean, logvar)`` ``[T, N, out_dim]`` for ``obs`` ``[T, N, obs_dim]``, ``action`` ``[T, N, action_dim]``
        and ``phi`` ``[T, context_dim]`` (tiled over the ``N`` rows of its task; ignored when ``context_dim`` is 0)."""
        parts = [obs, action]
        if self.context_dim:
            if phi is None:
                raise ValueError("this model takes a context phi")
            parts.append(phi.unsqueeze(1).expand(*obs.shape[:2], self.context_dim))
        x = torch.cat(parts, -1)
        for lin in self.layers[:-1]:
            x = F.leaky_relu(lin(x), LEAKY_SLOPE)
        out = self.layers[-1](x)
        mean, raw = out[..., : self.out_dim], out[..., self.out_dim :]
        return mean, soft_bound_logvar(raw, self.max_logvar, self.min_logvar)

    def targets(self, obs: torch.Tensor, reward: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        """``[T, N, out_dim]`` regression targets: ``[r, s' - s]`` restricted to the model's heads."""
        parts = []
        if self.predict_reward:
            parts.append(reward.unsqueeze(-1))
        if self.predict_state:
            parts.append(next_obs - obs)
        return torch.cat(parts, -1)

    def nll(self, batch: ModelBatch, phi: torch.Tensor | None) -> torch.Tensor:
        """``[T]`` :func:`gaussian_nll` of ``batch`` under context ``phi`` ``[T, context_dim]``."""
        mean, logvar = self(batch.obs, batch.action, phi)
        return gaussian_nll(mean, logvar, self.targets(batch.obs, batch.reward, batch.next_obs), self.heads, batch.mask)

    def bound_penalty(self, weight: float) -> torch.Tensor:
        """``weight * (sum max_logvar - sum min_logvar)``: keeps the soft bounds tight (PETS)."""
        return weight * (self.max_logvar.sum() - self.min_logvar.sum())

    def clip_meta_gradient_(self, max_norm: float) -> None:
        """Rescale the gradients in place, as the reference clips its meta-gradient (``tf.clip_by_norm`` of each
        variable in its trainable list): the trunk (every layer's weight and bias, which the reference holds as one
        flat vector) to a global norm of ``max_norm``; each head's ``max_logvar`` and ``min_logvar`` (separate
        variables there) to ``max_norm`` on its own; a learned ``phi0`` (not in the reference) on its own."""
        trunk = [p for lin in self.layers for p in lin.parameters() if p.grad is not None]
        if trunk:
            nn.utils.clip_grad_norm_(trunk, max_norm)
        for bound in (self.max_logvar, self.min_logvar):
            if bound.grad is None:
                continue
            start = 0
            for size in self.heads:  # each head's slice of the bound is its own variable in the reference
                part = bound.grad[start : start + size]
                part.mul_(torch.clamp(max_norm / torch.linalg.vector_norm(part).clamp_min(1e-12), max=1.0))
                start += size
        if isinstance(self.phi0, nn.Parameter) and self.phi0.grad is not None:
            nn.utils.clip_grad_norm_([self.phi0], max_norm)

    def adapt(
        self,
        batch: ModelBatch,
        lrs: Sequence[float],
        clip: float,
        phi: torch.Tensor | None = None,
        create_graph: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The inner loop: ``len(lrs)`` gradient steps on ``phi`` only, ``phi <- phi - lr_k * clip(grad, clip)``.

        Args:
            batch: ``[T, N, ...]`` adaptation data of each task.
            lrs: step size of each step (meta-training: ``fast_adapt_steps`` times ``fast_adapt_lr``).
            clip: the per-task gradient is rescaled to norm ``clip`` where its norm exceeds it.
            phi: ``[T, context_dim]`` starting context (default ``phi0`` of every task).
            create_graph: keep the steps differentiable (the meta-loss is second order through them); otherwise
                the returned ``phi`` is detached.

        Returns:
            ``(phi_T, loss0)``: the adapted ``[T, context_dim]`` context and the ``[T]`` loss before the first step.
        """
        t = batch.obs.shape[0]
        phi = self.initial_context(t) if phi is None else phi
        if not create_graph:
            phi = phi.detach()
        if not phi.requires_grad:
            phi = phi.clone().requires_grad_(True)
        loss0 = None
        with torch.enable_grad():
            for lr in lrs:
                loss = self.nll(batch, phi)
                if loss0 is None:
                    loss0 = loss.detach()
                # The sum over tasks of per-task losses: its gradient in phi [T, C] is each task's own gradient.
                (grad,) = torch.autograd.grad(loss.sum(), phi, create_graph=create_graph)
                phi = phi - lr * clip_per_task(grad, clip)
                if not create_graph:
                    phi = phi.detach().requires_grad_(True)
        if loss0 is None:
            loss0 = self.nll(batch, phi).detach()
        return (phi if create_graph else phi.detach()), loss0


def clip_per_task(grad: torch.Tensor, max_norm: float) -> torch.Tensor:
    """``grad`` ``[T, C]`` with each row rescaled to norm ``max_norm`` where its norm exceeds it
    (``tf.clip_by_norm`` per task)."""
    norm = torch.linalg.vector_norm(grad, dim=-1, keepdim=True)
    return grad * torch.clamp(max_norm / norm.clamp_min(1e-12), max=1.0)


@dataclass(frozen=True)
class ModelBatch:
    """What the model trains and adapts on: ``[T, N, ...]`` tensors, with an optional ``[T, N]`` validity mask."""

    obs: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_obs: torch.Tensor
    mask: torch.Tensor | None = None


class MierModel(nn.Module):
    """MIER's model in either of the reference's modes (module docstring).

    Args:
        obs_dim, action_dim, context_dim, hidden: as :class:`ContextModel`.
        joint: one meta-trained model of reward and state change (True), or a meta-trained reward model plus a
            context-free state model trained by regression (False).
        learn_initial_context: ``phi0`` is learned (default: fixed at zero, as the reference code).
        generator: RNG of the initial weights.
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        context_dim: int,
        hidden: Sequence[int],
        joint: bool = True,
        learn_initial_context: bool = False,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.joint = joint
        self.context_dim = context_dim
        self.context_model = ContextModel(
            obs_dim, action_dim, context_dim, hidden, True, joint, learn_initial_context, generator
        )
        self.state_model = (
            None if joint else ContextModel(obs_dim, action_dim, 0, hidden, False, True, False, generator)
        )

    def initial_context(self, n_tasks: int) -> torch.Tensor:
        return self.context_model.initial_context(n_tasks)

    def adapt(
        self, batch: ModelBatch, lrs: Sequence[float], clip: float, phi: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``[T, context_dim]`` context adapted on ``batch`` (detached; see :meth:`ContextModel.adapt`)."""
        return self.context_model.adapt(batch, lrs, clip, phi)[0]

    def meta_loss(
        self, adapt_batch: ModelBatch, eval_batch: ModelBatch, lrs: Sequence[float], clip: float, bound_weight: float
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """The model's training loss for one step, second order through the inner loop.

        ``mean_tasks NLL(eval_batch; theta, phi_T)`` with ``phi_T`` adapted on ``adapt_batch``, plus the log-variance
        bound penalty; in ``separate`` mode plus the state model's plain NLL on ``eval_batch`` (and its penalty).

        Returns:
            ``(loss, phi_T detached [T, context_dim], diagnostics)``.
        """
        cm = self.context_model
        phi_t, pre = cm.adapt(adapt_batch, lrs, clip, create_graph=True)
        post = cm.nll(eval_batch, phi_t)
        loss = post.mean() + cm.bound_penalty(bound_weight)
        info = {"train/model_loss_pre_adapt": pre.mean(), "train/model_loss_post_adapt": post.detach().mean()}
        if self.state_model is not None:
            state = self.state_model.nll(eval_batch, None).mean()
            loss = loss + state + self.state_model.bound_penalty(bound_weight)
            info["train/state_model_loss"] = state.detach()
        return loss, phi_t.detach(), info

    def clip_meta_gradient_(self, max_norm: float) -> None:
        """Clip the meta-trained context model's gradients as :meth:`ContextModel.clip_meta_gradient_` does. The
        ``separate`` mode's state model is left unclipped: the reference regresses it with a plain
        ``optimizer.minimize`` (no clip)."""
        self.context_model.clip_meta_gradient_(max_norm)

    def nll(self, batch: ModelBatch, phi: torch.Tensor) -> torch.Tensor:
        """``[T]`` NLL of reward and state change (summed over the two models in ``separate`` mode)."""
        out = self.context_model.nll(batch, phi)
        if self.state_model is not None:
            out = out + self.state_model.nll(batch, None)
        return out

    def predict(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        phi: torch.Tensor,
        sample: bool = True,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(reward [T, N], next_obs [T, N, obs_dim])`` predicted for ``[T, N, ...]`` inputs under ``phi`` ``[T, C]``.

        With ``sample`` the outputs are drawn from the Gaussian (``mean + std * eps``, as the reference's
        relabeling); otherwise they are its mean.
        """

        with torch.no_grad():

            def draw(mean: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
                if not sample:
                    return mean
                eps = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
                return mean + torch.exp(0.5 * logvar) * eps

            out = draw(*self.context_model(obs, action, phi))
            reward = out[..., 0]
            if self.state_model is None:
                delta = out[..., 1:]
            else:
                delta = draw(*self.state_model(obs, action, None))
            return reward, obs + delta
