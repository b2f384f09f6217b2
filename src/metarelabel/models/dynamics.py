"""A learned Gaussian dynamics model ``p_psi(s' | s, a, task)`` for every train task at once.

One shared ReLU trunk on the normalised ``(s, a)`` and one linear head per train task predicting the mean and the
log-variance of the normalised state change ``(s' - s - mu_d) / sd_d``. The heads are one ``[n_tasks, hidden,
2 * obs_dim]`` weight tensor, gathered by task id and applied with one batched matmul, so a batch ``[T, B, ...]``
of ``T`` tasks is one forward pass (no loop over tasks). The log-variance is kept between learned soft bounds
(``max_logvar``/``min_logvar``, as in PETS/MIER's models) and the loss adds ``0.01 * (sum max - sum min)``.

Inputs and targets are normalised with per-dimension running statistics (means and variances accumulated over all
training batches, Chan's parallel update), stored as buffers so that they are checkpointed with the weights.
Densities are reported in the raw state units: ``log p(s' | s, a) = sum_k log N(s'_k; s_k + mu_k, sd_k^2)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F


@dataclass(frozen=True)
class GaussianPrediction:
    """The model's prediction of ``s'`` in raw state units: ``mean``, ``log_std`` ``[T, B, obs_dim]``."""

    mean: torch.Tensor
    log_std: torch.Tensor

    def log_prob(self, next_obs: torch.Tensor) -> torch.Tensor:
        """``[T, B]`` ``log N(next_obs; mean, diag std^2)`` summed over state dimensions."""
        z = (next_obs - self.mean) * torch.exp(-self.log_std)
        return (-0.5 * z.pow(2) - self.log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


class RunningNorm(nn.Module):
    """Per-dimension running mean and variance (buffers); ``normalize(x) = (x - mean) / sqrt(var + eps)``."""

    count: torch.Tensor
    mean: torch.Tensor
    var: torch.Tensor

    def __init__(self, dim: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.eps = eps
        self.register_buffer("count", torch.zeros(()))
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("var", torch.ones(dim))

    def update(self, x: torch.Tensor) -> None:
        """Fold in ``[N, dim]`` samples (Chan et al.'s combination of two sample moments)."""
        with torch.no_grad():
            x = x.reshape(-1, x.shape[-1]).float()
            n = float(x.shape[0])
            if n == 0:
                return
            m, v = x.mean(0), x.var(0, unbiased=False)
            c = float(self.count)
            tot = c + n
            delta = m - self.mean
            new_mean = self.mean + delta * (n / tot)
            m2 = self.var * c + v * n + delta.pow(2) * (c * n / tot)
            self.mean.copy_(new_mean)
            self.var.copy_(m2 / tot)
            self.count.fill_(tot)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / torch.sqrt(self.var + self.eps)

    @property
    def std(self) -> torch.Tensor:
        return torch.sqrt(self.var + self.eps)


class TaskDynamicsNet(nn.Module):
    """Shared trunk, per-task Gaussian heads, soft log-variance bounds (see the module docstring).

    Args:
        n_tasks: number of heads (one per train task; the head index is the task id of the replay buffers).
        obs_dim, action_dim: sizes of the spaces.
        hidden: widths of the trunk's hidden layers.
        generator: RNG of the initialisation.
    """

    def __init__(
        self,
        n_tasks: int,
        obs_dim: int,
        action_dim: int,
        hidden: tuple[int, ...] = (200, 200),
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.n_tasks, self.obs_dim, self.action_dim = n_tasks, obs_dim, action_dim
        layers: list[nn.Linear] = []
        d = obs_dim + action_dim
        for h in hidden:
            lin = nn.Linear(d, h)
            bound = 1.0 / math.sqrt(d)
            with torch.no_grad():
                lin.weight.uniform_(-bound, bound, generator=generator)
                lin.bias.zero_()
            layers.append(lin)
            d = h
        self.trunk = nn.ModuleList(layers)
        bound = 1.0 / math.sqrt(d)
        self.head_w = nn.Parameter(torch.empty(n_tasks, d, 2 * obs_dim).uniform_(-bound, bound, generator=generator))
        self.head_b = nn.Parameter(torch.zeros(n_tasks, 1, 2 * obs_dim))
        self.max_logvar = nn.Parameter(torch.full((obs_dim,), 0.5))
        self.min_logvar = nn.Parameter(torch.full((obs_dim,), -10.0))
        self.in_norm = RunningNorm(obs_dim + action_dim)
        self.out_norm = RunningNorm(obs_dim)

    def normalized(
        self, task_ids: torch.Tensor, obs: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised mean and log-variance ``[T, B, obs_dim]`` of the state change, heads ``task_ids`` ``[T]``."""
        h = self.in_norm.normalize(torch.cat([obs, action], -1))
        for lin in self.trunk:
            h = F.silu(lin(h))
        out = torch.baddbmm(self.head_b[task_ids], h, self.head_w[task_ids])
        mean, logvar = out.split(self.obs_dim, dim=-1)
        logvar = self.max_logvar - F.softplus(self.max_logvar - logvar)
        logvar = self.min_logvar + F.softplus(logvar - self.min_logvar)
        return mean, logvar

    def predict(self, task_ids: torch.Tensor, obs: torch.Tensor, action: torch.Tensor) -> GaussianPrediction:
        """``p(s' | s, a)`` of tasks ``task_ids`` ``[T]`` for ``obs`` ``[T, B, obs_dim]`` in raw units."""
        mean, logvar = self.normalized(task_ids, obs, action)
        sd = self.out_norm.std
        return GaussianPrediction(obs + self.out_norm.mean + mean * sd, 0.5 * logvar + torch.log(sd))

    def nll(
        self,
        task_ids: torch.Tensor,
        obs: torch.Tensor,
        action: torch.Tensor,
        next_obs: torch.Tensor,
        mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Training loss: mean over (masked) rows of the normalised-target Gaussian NLL (summed over dims), plus the
        log-variance bound penalty."""
        mean, logvar = self.normalized(task_ids, obs, action)
        target = self.out_norm.normalize(next_obs - obs)
        per_row = (0.5 * (target - mean).pow(2) * torch.exp(-logvar) + 0.5 * logvar).sum(-1)  # [T, B]
        if mask is None:
            loss = per_row.mean()
        else:
            m = mask.float()
            loss = (per_row * m).sum() / m.sum().clamp_min(1.0)
        return loss + 0.01 * (self.max_logvar.sum() - self.min_logvar.sum())


class TaskDynamicsModel:
    """:class:`TaskDynamicsNet` with its Adam optimiser: training steps, held-out NLL, checkpoints.

    Args:
        n_tasks, obs_dim, action_dim, hidden: see :class:`TaskDynamicsNet`.
        lr: Adam learning rate.
        device: where the model lives.
        generator: RNG of the initialisation.
    """

    def __init__(
        self,
        n_tasks: int,
        obs_dim: int,
        action_dim: int,
        hidden: tuple[int, ...],
        lr: float,
        device: torch.device,
        generator: torch.Generator | None = None,
    ) -> None:
        self.net = TaskDynamicsNet(n_tasks, obs_dim, action_dim, hidden, generator).to(device)
        self.device = device
        self.optim = torch.optim.Adam(self.net.parameters(), lr=lr)
        self.steps = 0

    def train_step(
        self,
        task_ids: torch.Tensor,
        obs: torch.Tensor,
        action: torch.Tensor,
        next_obs: torch.Tensor,
        mask: torch.Tensor | None = None,
    ) -> float:
        """One NLL step on ``[T, B, ...]`` transitions of tasks ``task_ids`` (each head on its own task's rows);
        the normalisers first fold in the (unmasked) rows. Returns the loss."""
        keep = None if mask is None else mask.bool()
        x = torch.cat([obs, action], -1)
        d = next_obs - obs
        self.net.in_norm.update(x if keep is None else x[keep])
        self.net.out_norm.update(d if keep is None else d[keep])
        loss = self.net.nll(task_ids, obs, action, next_obs, mask)
        self.optim.zero_grad(set_to_none=True)
        loss.backward()
        self.optim.step()
        self.steps += 1
        return float(loss.detach())

    def log_prob(
        self, task_ids: torch.Tensor, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor
    ) -> torch.Tensor:
        """``[T, B]`` ``log p_psi(s' | s, a, task)`` in raw state units."""
        with torch.no_grad():
            return self.net.predict(task_ids, obs, action).log_prob(next_obs)

    def per_task_nll(
        self,
        task_ids: torch.Tensor,
        obs: torch.Tensor,
        action: torch.Tensor,
        next_obs: torch.Tensor,
        mask: torch.Tensor,
    ) -> torch.Tensor:
        """``[T]`` mean ``-log p(s' | s, a)`` (raw units) over each task's masked rows (NaN where none)."""
        with torch.no_grad():
            nll = -self.log_prob(task_ids, obs, action, next_obs)
            m = mask.float()
            n = m.sum(-1)
            out = (nll * m).sum(-1) / n.clamp_min(1.0)
            return torch.where(n > 0, out, torch.full_like(out, float("nan")))

    def state_dict(self) -> dict[str, Any]:
        return {"net": self.net.state_dict(), "optim": self.optim.state_dict(), "steps": self.steps}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.net.load_state_dict(state["net"])
        self.optim.load_state_dict(state["optim"])
        self.steps = int(state["steps"])
