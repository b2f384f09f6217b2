"""Networks of PEARL: MLPs, a batched ensemble MLP for the twin Q, the tanh-Gaussian policy.

Initialisation follows the reference (rlkit) by default (``init="rlkit"``, ``agent.init``): hidden layers get
``U(-b, b)`` weights and bias 0.1; the output layer is ``U(-3e-3, 3e-3)`` (weights and bias), the policy heads
``U(-1e-3, 1e-3)``. rlkit's ``fanin_init`` takes ``size[0]`` of the weight, which for an ``nn.Linear`` (``[out, in]``)
is the *output* size: so ``b = 1/sqrt(out_features)``, not ``1/sqrt(in_features)`` as its name suggests (a 5-input,
200-unit layer gets 0.071, not 0.447). ``init="fan_in"`` gives ``b = 1/sqrt(in_features)``, this library's scheme
before the option existed. Both schemes draw the same numbers in the same order, only scaled differently.
All randomness comes from an explicit ``torch.Generator``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn
from torch.nn import functional as F

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0

Init = Literal["rlkit", "fan_in"]
"""Hidden-layer weight bound: ``rlkit`` 1/sqrt(out_features) (the reference), ``fan_in`` 1/sqrt(in_features)."""


def hidden_bound(in_features: int, out_features: int, init: Init) -> float:
    """The bound ``b`` of a hidden layer's ``U(-b, b)`` weights under ``init`` (see the module docstring)."""
    if init == "rlkit":
        return 1.0 / math.sqrt(out_features)
    if init == "fan_in":
        return 1.0 / math.sqrt(in_features)
    raise ValueError(f"init must be 'rlkit' or 'fan_in', got {init!r}")


def _hidden_init_(
    weight: torch.Tensor, in_features: int, out_features: int, init: Init, gen: torch.Generator | None
) -> None:
    bound = hidden_bound(in_features, out_features, init)
    with torch.no_grad():
        weight.uniform_(-bound, bound, generator=gen)


def _uniform_(t: torch.Tensor, bound: float, gen: torch.Generator | None) -> None:
    with torch.no_grad():
        t.uniform_(-bound, bound, generator=gen)


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``x @ weight.T + bias``, also for weights stacked over runs.

    A plain ``[out, in]`` weight is :func:`torch.nn.functional.linear`. A stacked ``[S, out, in]`` weight (the
    seed-batched step substitutes these with :func:`torch.func.functional_call`) takes ``x`` ``[S, ..., in]`` and
    applies run s's layer to ``x[s]``, as one batched matmul.
    """
    if weight.dim() == 2:
        return F.linear(x, weight, bias)
    s = weight.shape[0]
    x3 = x.reshape(s, -1, x.shape[-1])
    return torch.baddbmm(bias.unsqueeze(1), x3, weight.transpose(1, 2)).reshape(*x.shape[:-1], weight.shape[1])


class MLP(nn.Module):
    """ReLU MLP ``in -> hidden... -> out``, initialised as rlkit by default (``init``, see the module docstring)."""

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        hidden: Sequence[int],
        gen: torch.Generator | None = None,
        init_w: float = 3e-3,
        init: Init = "rlkit",
    ) -> None:
        super().__init__()
        layers: list[nn.Linear] = []
        d = in_dim
        for h in hidden:
            lin = nn.Linear(d, h)
            _hidden_init_(lin.weight, d, h, init, gen)
            nn.init.constant_(lin.bias, 0.1)
            layers.append(lin)
            d = h
        self.hidden = nn.ModuleList(layers)
        self.out = nn.Linear(d, out_dim)
        _uniform_(self.out.weight, init_w, gen)
        _uniform_(self.out.bias, init_w, gen)

    def trunk(self, x: torch.Tensor) -> torch.Tensor:
        for lin in self.hidden:
            x = F.relu(linear(x, lin.weight, lin.bias))
        return x

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = linear(self.trunk(x), self.out.weight, self.out.bias)
        return out.float()  # fp32 out under bf16 autocast too (a no-op in fp32)


class EnsembleMLP(nn.Module):
    """``E`` independent ReLU MLPs evaluated as one batched matmul per layer (used for the twin Q).

    Weights are ``[E, in, out]``; the input ``[N, in]`` is shared by all members and the output is ``[E, N, out]``.
    Each member is initialised exactly as an :class:`MLP` would be (the same ``init`` bounds, by layer sizes).
    """

    def __init__(
        self,
        n_members: int,
        in_dim: int,
        out_dim: int,
        hidden: Sequence[int],
        gen: torch.Generator | None = None,
        init_w: float = 3e-3,
        init: Init = "rlkit",
    ) -> None:
        super().__init__()
        self.n_members = n_members
        dims = [in_dim, *hidden, out_dim]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for i, (d_in, d_out) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
            w = torch.empty(n_members, d_in, d_out)
            b = torch.empty(n_members, 1, d_out)
            last = i == len(dims) - 2
            for m in range(n_members):
                if last:
                    _uniform_(w[m], init_w, gen)
                    _uniform_(b[m], init_w, gen)
                else:
                    _hidden_init_(w[m], d_in, d_out, init, gen)
                    b[m].fill_(0.1)
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(b))

    def forward(self, x: torch.Tensor, detach_params: bool = False) -> torch.Tensor:
        """Args:
            x: ``[N, in]`` input shared by all members.
            detach_params: evaluate with detached weights, so a loss backpropagates into ``x`` only
                (the policy loss needs dQ/da but no Q weight gradients).

        Returns:
            ``[E, N, out]``.

        With weights stacked over runs (``[S, E, in, out]``, the seed-batched step), ``x`` is ``[S, N, in]`` and the
        output ``[S, E, N, out]``.
        """
        lead = self.weights[0].shape[:-2]  # (E,) or (S, E)
        h = x.unsqueeze(-3).expand(*lead, *x.shape[-2:])
        n_layers = len(self.weights)
        for i in range(n_layers):
            w, b = self.weights[i], self.biases[i]
            if detach_params:
                w, b = w.detach(), b.detach()
            n = h.shape[-2]
            h = torch.baddbmm(
                b.reshape(-1, 1, b.shape[-1]), h.reshape(-1, n, h.shape[-1]), w.reshape(-1, *w.shape[-2:])
            )
            h = h.reshape(*lead, n, w.shape[-1])
            if i < n_layers - 1:
                h = F.relu(h)
        return h.float()


@dataclass(frozen=True)
class PolicyOutput:
    """A sampled action and what the SAC losses need from it (shapes ``[..., action_dim]`` / ``[...]``)."""

    action: torch.Tensor
    log_prob: torch.Tensor
    mean: torch.Tensor
    log_std: torch.Tensor
    pre_tanh: torch.Tensor


class TanhGaussianPolicy(nn.Module):
    """``pi(a | s, z)``: a Gaussian squashed by tanh, actions in ``[-1, 1]``."""

    def __init__(
        self,
        in_dim: int,
        action_dim: int,
        hidden: Sequence[int],
        gen: torch.Generator | None = None,
        init: Init = "rlkit",
    ):
        super().__init__()
        self.net = MLP(in_dim, action_dim, hidden, gen, init_w=1e-3, init=init)
        last = hidden[-1] if hidden else in_dim
        self.log_std_head = nn.Linear(last, action_dim)
        _uniform_(self.log_std_head.weight, 1e-3, gen)
        _uniform_(self.log_std_head.bias, 1e-3, gen)

    def forward(
        self,
        x: torch.Tensor,
        deterministic: bool = False,
        generator: torch.Generator | None = None,
        eps: torch.Tensor | None = None,
    ) -> PolicyOutput:
        """A reparameterised action; ``eps`` (``[..., action_dim]`` standard-normal noise) replaces the draw from
        ``generator`` when given."""
        mean, log_std = self.distribution(x)
        std = log_std.exp()
        if deterministic:
            pre_tanh = mean
        else:
            if eps is None:
                eps = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
            pre_tanh = mean + std * eps
        action = torch.tanh(pre_tanh)
        return PolicyOutput(action, _squashed_log_prob(pre_tanh, action, mean, log_std, std), mean, log_std, pre_tanh)

    def distribution(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mean, log_std)`` ``[..., action_dim]`` of the Gaussian before the tanh (log_std clamped)."""
        h = self.net.trunk(x)
        mean = linear(h, self.net.out.weight, self.net.out.bias).float()  # fp32 arithmetic under autocast too
        log_std = linear(h, self.log_std_head.weight, self.log_std_head.bias).float().clamp(LOG_STD_MIN, LOG_STD_MAX)
        return mean, log_std

    def log_prob(self, x: torch.Tensor, pre_tanh: torch.Tensor) -> torch.Tensor:
        """``[...]`` log-density of the action ``tanh(pre_tanh)`` under ``pi(. | x)``.

        Takes the pre-tanh action so that saturated actions (``|a| = 1`` in float32) keep a finite density: no
        ``atanh`` of the stored action is needed. Equals the ``log_prob`` that :meth:`forward` reports when it
        sampled ``pre_tanh``.
        """
        mean, log_std = self.distribution(x)
        return _squashed_log_prob(pre_tanh, torch.tanh(pre_tanh), mean, log_std, log_std.exp())


def _squashed_log_prob(
    pre_tanh: torch.Tensor, action: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor, std: torch.Tensor
) -> torch.Tensor:
    """log N(pre_tanh; mean, std) - sum log(1 - tanh^2 + 1e-6): rlkit's change of variables (with its epsilon)."""
    normal_lp = -0.5 * ((pre_tanh - mean) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
    return (normal_lp - torch.log1p(1e-6 - action.pow(2))).sum(-1)
